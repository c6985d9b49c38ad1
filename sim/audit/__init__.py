"""`composim audit`: does the marginal calibration of a user's modules compose?

A residual log holds one row per synchronised sample and one error column (estimate minus
truth) per module. The composed error is a linear map e_c = sum_i w_i e_i of the module
errors: the paper's e_p + h e_v for two modules at horizon h, any weight vector for k
modules. Per composition and per group of rows the audit reports

- each module's own calibration: the coverage of its reported (or fitted) sigma;
- the dependence: the correlation matrix of the standardised errors z_i = e_i / sigma_i,
  with Fisher-z and bootstrap intervals and the p-value of "no dependence";
- the coverage each uncertainty interface would deliver for the composed error;
- the variance ratio true / independence and a one-sentence recommendation.

Methods (the same text goes into every document's "notes"):

- sigma: a module's per-row reported standard deviation (a column), a declared constant,
  or, by default, its sample standard deviation (ddof = 1), "fitted".
- truth: the composed error's variance at row r is a_r' C a_r with a_r = w * sigma_r and
  C the sample covariance (ddof = 1) of the standardised errors; with fitted sigmas C is
  the sample correlation matrix and a_r' C a_r = w' S w, S the errors' sample covariance.
- interfaces (from the marginal sigmas): independence sum a_i^2, robust (sum |a_i|)^2,
  budget sum a_i^2 + 2 sum_{i<j} |a_i a_j| RB_ij with RB_ij the upper end of |rho_ij|
  (the larger end of its Fisher and bootstrap 95% intervals), oracle the truth itself (the
  log's own covariance, evaluated in-sample), conformal the split-conformal interval of
  |e_c| / s_independence: calibrated on a seeded random half of the rows, evaluated on the
  other half.
- coverage: plug-in analytic 2 Phi(z_c s_I / s_true) - 1 (averaged over rows) with a
  bootstrap percentile interval; conformal: held-out coverage with a Wilson interval.
  empirical_coverage: the fraction of the log's composed errors inside the interface's
  interval (in-sample; held-out for conformal) with a Wilson interval.
- bootstrap: percentile intervals from resampled second moments (the k means and
  k(k+1)/2 cross products are sufficient). Up to 8,192 rows the rows are resampled; above,
  the rows are dealt at random into 8,192 blocks whose sums are resampled (a sum of L iid
  rows has L times a row's mean and covariance, so the resampled sums keep the row
  bootstrap's first two moments). With per-row sigmas the bootstrap resamples the
  dependence and averages the coverage over 256 evenly spaced rows, shifted to the
  all-row estimate.
- n needed for the tolerance: a covariance fitted on n rows gives the composed variance
  s^2 chi^2_d / d with d = n - 1 for Gaussian errors (exact, the paper's finite joint
  calibration study in closed form) and d = 2 / (2 / (n - 1) + kappa / n) for an excess
  kurtosis kappa > 0 of the composed error; the audit warns when the probability that the
  fitted interface's analytic coverage lands within the tolerance of nominal is below 90%.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

# scipy.special, not scipy.stats: the distribution functions without its import time
from scipy.special import chdtr, chdtrc, ndtr, stdtr

from estimators.interfaces import conformal_quantile
from sim import options as opt
from sim.errors import UsageError
from sim.io.formats import Column, percent, to_table
from sim.model.randomness import DEFAULT_SEED, Stream, generator
from sim.stats import metrics

CONFIDENCE = 0.95  # confidence of every interval the audit reports
MIN_ROWS = 10  # fewest complete rows an audit (or a group) accepts [rows]
BOOTSTRAP_UNITS = 8_192  # resampling units: rows, or random blocks of rows above this
BOOTSTRAP_CELLS = 1 << 22  # resample-count cells drawn at once (memory bound)
ROW_SUBSAMPLE = 256  # rows a bootstrap resample averages per-row coverage over [rows]
CURVE_ROWS = 2_048  # rows the coverage-against-horizon curve averages over [rows]
CURVE_POINTS = 121  # horizons on that curve
SCATTER_POINTS = 2_000  # error pairs handed to the scatter figure per group
TOLERANCE_PROBABILITY = 0.90  # the small-sample warning's target P(within tolerance)
SIGNIFICANCE = 0.05  # level of the dependence and homogeneity decisions
DEFAULT_LEVELS = "0.5,0.8,0.9,0.95"

GAUSSIAN_INTERFACES = ("independence", "oracle", "robust", "budget")
INTERFACE_NAMES = (*GAUSSIAN_INTERFACES, "conformal")

NOTES = {
    "sigma": "per module: reported (a column of per-row sigmas), declared (a constant "
    "given to --sigmas) or fitted (the module's sample standard deviation, ddof = 1)",
    "rho": "correlation of the standardised errors e_i / sigma_i (with fitted sigmas: the "
    "Pearson correlation of the errors); rho_ci: Fisher z; rho_ci_bootstrap: percentile",
    "p_value_independence": "two modules: t test of rho = 0; k modules: Bartlett's test of "
    "sphericity (p_value_pairs: per-pair t tests, Holm-adjusted)",
    "coverage": "independence, oracle, robust, budget: plug-in analytic coverage "
    "2 Phi(z_c s_I / s_true) - 1 with s_true from the sample covariance, averaged over rows, "
    "bootstrap percentile interval; conformal: split conformal on |e_c| / s_independence, "
    "calibrated on a seeded random half of the rows, coverage on the other half, Wilson "
    "interval",
    "empirical_coverage": "fraction of the log's composed errors inside each interface's "
    "interval (in-sample; conformal: the held-out half), Wilson interval",
    "oracle": "the log's own covariance, evaluated in-sample: what a joint-covariance "
    "interface would deliver at best",
    "budget": "declared bound |rho_ij| <= RB_ij, the larger end of the Fisher and bootstrap "
    "95% intervals of |rho_ij| (budget_bound)",
    "bootstrap": "resampled second-moment sums; rows up to 8192, random blocks of rows "
    "above (first two moments of the row bootstrap kept); per-row sigmas: dependence "
    "resampled, coverage averaged over 256 evenly spaced rows, shifted to the all-row value",
    "n_needed": "closed form: a covariance fitted on n rows gives s^2 chi2_d / d, d = n - 1 "
    "(Gaussian, exact) or 2 / (2 / (n - 1) + kappa / n) for excess kurtosis kappa > 0; "
    "n_needed: fewest rows with P(|coverage - level| <= tolerance) >= 0.9",
    "homogeneity": "Fisher z chi-square test of equal correlations across groups; a group "
    "differs when its z against the pooled rest is significant after Holm adjustment",
}


# ----------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class Composition:
    """The composed error e_c = sum_i w_i e_i.

    Attributes:
        weights: One weight per module [units of the composed error per module unit].
        horizon: The paper's horizon h [s] when the weights are (1, h), else None.
    """

    weights: tuple[float, ...]
    horizon: float | None = None

    @property
    def label(self) -> str:
        if self.horizon is not None:
            return f"h = {self.horizon:g} s"
        return "w = (" + ", ".join(f"{w:g}" for w in self.weights) + ")"


@dataclass(frozen=True)
class AuditConfig:
    """What `composim audit` was asked to do (every default resolved).

    Attributes:
        file: The residual log (CSV or Parquet).
        modules: Module names: the error columns, or the estimate columns.
        errors: Error columns (estimate minus truth), one per module, or None.
        estimate, truth: Estimate and truth columns, paired per module, or None.
        sigmas: Per module: a column of reported sigmas, a declared constant (as text) or
            "fit"; None fits every module.
        horizon: Horizons h [s] of e_1 + h e_2 (two modules), or None with --weights.
        weights: The weight vectors, one composition each.
        group_by: Column whose values split the log into audited groups, or None.
        levels: Nominal coverage levels, as written (the JSON keys).
        tolerance: Coverage tolerance of the recommendation and the small-sample
            warning [fraction].
        bootstrap: Bootstrap resamples (0: no bootstrap intervals).
        seed: Root seed of the bootstrap, the conformal split and the example log.
        drop_missing: Drop rows with missing, NaN, infinite or non-positive values.
    """

    file: str
    modules: tuple[str, ...]
    errors: tuple[str, ...] | None = None
    estimate: tuple[str, ...] | None = None
    truth: tuple[str, ...] | None = None
    sigmas: tuple[str, ...] | None = None
    horizon: tuple[float, ...] | None = (3.0,)
    weights: tuple[tuple[float, ...], ...] = ((1.0, 3.0),)
    group_by: str | None = None
    levels: tuple[str, ...] = ("0.5", "0.8", "0.9", "0.95")
    tolerance: float = 0.02
    bootstrap: int = 1000
    seed: int = DEFAULT_SEED
    drop_missing: bool = False

    @property
    def compositions(self) -> tuple[Composition, ...]:
        if self.horizon is not None:
            return tuple(Composition(w, h) for w, h in zip(self.weights, self.horizon, strict=True))
        return tuple(Composition(w) for w in self.weights)

    @property
    def target_level(self) -> str:
        """The level recommendations speak of: 0.95 when audited, else the highest."""
        values = [float(x) for x in self.levels]
        if 0.95 in values:
            return self.levels[values.index(0.95)]
        return self.levels[int(np.argmax(values))]

    def as_dict(self) -> dict:
        d = asdict(self)
        d["weights"] = [list(w) for w in self.weights]
        return d


def _column_name(text: str) -> str:
    return text


def _columns(option: str, text: str) -> tuple[str, ...]:
    return opt.name_list(option, text, _column_name)


def _weight_vectors(texts: list[str], k: int, modules) -> tuple[tuple[float, ...], ...]:
    vectors = []
    for text in texts:
        for part in str(text).split(";"):
            entries = [t.strip() for t in part.split(",")]
            if not part.strip() or any(t == "" for t in entries):
                raise UsageError(f"--weights: '{text}' is not a list of numbers W,W,... per ';'")
            w = tuple(opt.number("--weights", t) for t in entries)
            if len(w) != k:
                raise UsageError(
                    f"--weights: '{part.strip()}' has {len(w)} weights for {k} modules "
                    f"({', '.join(modules)})"
                )
            if not any(w):
                raise UsageError(f"--weights: '{part.strip()}' is all zeros")
            if w in vectors:
                raise UsageError(f"--weights: '{part.strip()}' is listed more than once")
            vectors.append(w)
    return tuple(vectors)


def audit_config(
    *,
    file: str,
    errors: str | None = None,
    estimate: str | None = None,
    truth: str | None = None,
    sigmas: str | None = None,
    horizon: str | None = None,
    weights: list[str] | None = None,
    group_by: str | None = None,
    levels: str = DEFAULT_LEVELS,
    tolerance: str = "0.02",
    bootstrap: str = "1000",
    seed: str = str(DEFAULT_SEED),
    drop_missing: bool = False,
) -> AuditConfig:
    """Parse and check the command-line strings of `composim audit` (no file access).

    Raises:
        UsageError: one line naming the option and what is wrong with it.
    """
    if estimate is not None or truth is not None:
        if errors is not None:
            raise UsageError("--errors: give either --errors or --estimate with --truth")
        if estimate is None or truth is None:
            missing = "--truth" if truth is None else "--estimate"
            raise UsageError(f"{missing}: --estimate and --truth go together, one column each")
        est, tru = _columns("--estimate", estimate), _columns("--truth", truth)
        if len(est) != len(tru):
            raise UsageError(
                f"--truth: {len(tru)} truth columns for {len(est)} estimate columns "
                "(one pair per module)"
            )
        modules, error_cols = est, None
    else:
        error_cols = _columns("--errors", errors if errors is not None else "e_p,e_v")
        modules, est, tru = error_cols, None, None
    option = "--errors" if error_cols is not None else "--estimate"
    k = len(modules)
    if k < 2:
        raise UsageError(f"{option}: an audit composes at least two modules, got {k}")
    sigma_texts = None
    if sigmas is not None:
        sigma_texts = _columns("--sigmas", sigmas) if sigmas.strip() else ()
        if len(sigma_texts) != k:
            raise UsageError(
                f"--sigmas: {len(sigma_texts)} entries for {k} modules "
                f"({', '.join(modules)}); give a column, a number or 'fit' for each"
            )
    if weights:
        if horizon is not None:
            raise UsageError("--horizon: give either --horizon (two modules) or --weights")
        vectors = _weight_vectors(weights, k, modules)
        horizons = None
    else:
        if k != 2 and horizon is None:
            raise UsageError(
                f"--weights: {k} modules need --weights W,W,... (the composed error "
                "sum w_i e_i); --horizon composes two"
            )
        if k != 2:
            raise UsageError(f"--horizon: composes two modules (e1 + h e2), got {k}; use --weights")
        horizons = opt.number_list("--horizon", horizon if horizon is not None else "3.0")[0]
        vectors = tuple((1.0, h) for h in horizons)
    _, level_texts = opt.number_list("--levels", levels, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    if group_by is not None and not group_by.strip():
        raise UsageError("--group-by: '' is not a column name")
    return AuditConfig(
        file=str(file),
        modules=modules,
        errors=error_cols,
        estimate=est,
        truth=tru,
        sigmas=sigma_texts,
        horizon=horizons,
        weights=vectors,
        group_by=group_by.strip() if group_by is not None else None,
        levels=level_texts,
        tolerance=opt.number("--tolerance", tolerance, lo=0.0, hi=1.0, lo_open=True, hi_open=True),
        bootstrap=opt.number("--bootstrap", bootstrap, lo=0, hi=1_000_000, kind=int),
        seed=opt.number("--seed", seed, lo=0, hi=2**63 - 1, kind=int),
        drop_missing=bool(drop_missing),
    )


# ----------------------------------------------------------------------------- reading logs


@dataclass(frozen=True)
class AuditLog:
    """The columns of a residual log the audit needs, checked and converted.

    Attributes:
        path: The log's path.
        file_format: "csv" or "parquet".
        rows_read: Data rows in the file.
        rows_dropped: Rows dropped by --drop-missing.
        errors: Module errors (estimate minus truth), shape (n, k).
        sigma: Reported or declared sigma per row, shape (n, k); NaN where fitted.
        sigma_source: Per module: "reported", "declared" or "fitted".
        groups: Per row the index of its group in `group_labels`, or None without
            --group-by.
        group_labels: The groups' labels (the column's values as text), in audit order.
    """

    path: str
    file_format: str
    rows_read: int
    rows_dropped: int
    errors: np.ndarray
    sigma: np.ndarray
    sigma_source: tuple[str, ...]
    groups: np.ndarray | None = None
    group_labels: tuple[str, ...] = ()

    @property
    def n(self) -> int:
        return self.errors.shape[0]


def _check_file(path: Path) -> None:
    if not path.exists():
        raise UsageError(f"FILE: '{path}' does not exist")
    if path.is_dir():
        raise UsageError(f"FILE: '{path}' is a directory, not a log file")
    try:
        with open(path, "rb") as f:
            head = f.read(1)
    except OSError as exc:
        raise UsageError(f"FILE: cannot read '{path}' ({exc.strerror})") from None
    if not head:
        raise UsageError(f"FILE: '{path}' is empty")


def _file_format(path: Path) -> str:
    if path.suffix.lower() in (".parquet", ".pq"):
        return "parquet"
    with open(path, "rb") as f:
        return "parquet" if f.read(4) == b"PAR1" else "csv"


def _first_line(message: str) -> str:
    lines = [s.strip() for s in str(message).splitlines() if s.strip()]
    return lines[0] if lines else type(message).__name__


def _csv_header(path: Path) -> list[str]:
    try:
        # utf-8-sig: a byte-order mark (spreadsheet exports) is not part of the first name,
        # as for pyarrow, which reads the data
        with open(path, encoding="utf-8-sig", newline="") as f:
            line = f.readline(1 << 20)
    except UnicodeDecodeError:
        raise UsageError(f"FILE: '{path}' is neither Parquet nor UTF-8 CSV") from None
    if "\x00" in line:
        raise UsageError(f"FILE: '{path}' is neither Parquet nor CSV (binary content)")
    names = next(csv.reader([line]), [])
    names = [n.strip() for n in names]
    if not names or all(n == "" for n in names):
        raise UsageError(f"FILE: '{path}' has no header line of column names")
    return names


def _available(names) -> str:
    shown = list(names)[:40]
    more = len(names) - len(shown)
    return ", ".join(shown) + (f" (and {more} more)" if more > 0 else "")


def _first_non_numeric(values) -> tuple[int, str] | None:
    for i, v in enumerate(values):
        if v is None:
            continue
        try:
            float(v)
        except (TypeError, ValueError):
            return i, str(v)
    return None


def _read_table(path: Path, fmt: str, numeric: dict[str, str], group: str | None):
    """Read the needed columns; `numeric` maps column -> option that asked for it."""
    import pyarrow as pa

    needed = list(dict.fromkeys([*numeric, *([group] if group else [])]))
    if fmt == "parquet":
        import pyarrow.parquet as pq

        try:
            names = list(pq.read_schema(path).names)
        except (pa.ArrowException, OSError) as exc:
            raise UsageError(f"FILE: cannot read '{path}' as Parquet: {_first_line(exc)}") from None
    else:
        names = _csv_header(path)
    for col, option in [*numeric.items(), *([(group, "--group-by")] if group else [])]:
        if col not in names:
            raise UsageError(
                f"{option}: column '{col}' is not in '{path}'; available: {_available(names)}"
            )
    try:
        if fmt == "parquet":
            table = pq.read_table(path, columns=needed)
        else:
            import pyarrow.csv as pacsv

            types = {c: pa.float64() for c in numeric}
            if group:
                types[group] = pa.string()
            table = pacsv.read_csv(
                path,
                convert_options=pacsv.ConvertOptions(include_columns=needed, column_types=types),
            )
    except pa.ArrowInvalid as exc:
        if fmt == "csv" and "conversion error" in str(exc):
            _diagnose_csv_numbers(path, numeric)
        raise UsageError(
            f"FILE: cannot read '{path}' as {fmt.upper() if fmt == 'csv' else 'Parquet'}: "
            f"{_first_line(exc)}"
        ) from None
    except (pa.ArrowException, OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"FILE: cannot read '{path}': {_first_line(exc)}") from None
    if table.num_rows == 0:
        raise UsageError(f"FILE: '{path}' has a header but no data rows")
    for col, option in numeric.items():
        t = table.column(col).type
        if not (pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_null(t)):
            found = _first_non_numeric(table.column(col).to_pylist())
            where = f": data row {found[0] + 1} holds '{found[1]}'" if found else ""
            raise UsageError(f"{option}: column '{col}' is not numeric (type {t}){where}")
    return table


def _diagnose_csv_numbers(path: Path, numeric: dict[str, str]) -> None:
    """Name the first non-numeric value of a numeric CSV column (the slow path of errors)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    table = pacsv.read_csv(
        path,
        convert_options=pacsv.ConvertOptions(
            include_columns=list(numeric), column_types={c: pa.string() for c in numeric}
        ),
    )
    for col, option in numeric.items():
        found = _first_non_numeric(table.column(col).to_pylist())
        if found is not None:
            raise UsageError(
                f"{option}: column '{col}' is not numeric: data row {found[0] + 1} "
                f"holds '{found[1]}'"
            )


def _float_column(table, col: str) -> np.ndarray:
    import pyarrow as pa
    import pyarrow.compute as pc

    return np.asarray(pc.cast(table.column(col), pa.float64()).to_numpy(), dtype=float)


def _group_codes(table, col: str) -> tuple[np.ndarray, tuple[str, ...]]:
    """Per row the index of its group label (-1 where missing), and the labels in order.

    Labels are the column's values as text, ordered numerically when they all are numbers.
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    column = table.column(col)
    if not pa.types.is_string(column.type):
        column = pc.cast(column, pa.string())
    labels = [v for v in pc.unique(column).to_pylist() if v is not None]
    try:
        labels.sort(key=float)
    except ValueError:
        labels.sort()
    codes = pc.index_in(column, value_set=pa.array(labels, type=pa.string()))
    codes = np.asarray(pc.fill_null(codes, -1).to_numpy(zero_copy_only=False), dtype=np.int64)
    return codes, tuple(labels)


def _count_text(counts: dict[str, int]) -> str:
    return ", ".join(f"{n} {what}" for what, n in counts.items() if n)


def load_log(config: AuditConfig) -> AuditLog:
    """Read and check the columns of `config.file` (the file is only read, never written).

    Raises:
        UsageError: missing or unreadable file, missing or non-numeric columns, missing or
            non-finite values (unless drop_missing), fewer than MIN_ROWS complete rows,
            constant error columns.
    """
    path = Path(config.file)
    _check_file(path)
    fmt = _file_format(path)
    numeric: dict[str, str] = {}
    if config.errors is not None:
        numeric.update({c: "--errors" for c in config.errors})
    else:
        numeric.update({c: "--estimate" for c in config.estimate})
        numeric.update({c: "--truth" for c in config.truth if c not in numeric})
    sigma_plan: list[tuple[str, object]] = []  # per module: (source, column or value)
    if config.sigmas is not None:
        names = _header_names(path, fmt)
        for text in config.sigmas:
            if text in names:
                sigma_plan.append(("reported", text))
                numeric.setdefault(text, "--sigmas")
            elif text.lower() == "fit":
                sigma_plan.append(("fitted", None))
            else:
                try:
                    value = float(text)
                except ValueError:
                    raise UsageError(
                        f"--sigmas: '{text}' is not a column of '{path}', a number or 'fit'; "
                        f"available columns: {_available(names)}"
                    ) from None
                if not (math.isfinite(value) and value > 0):
                    raise UsageError(f"--sigmas: {text} is not a positive finite sigma")
                sigma_plan.append(("declared", value))
    else:
        sigma_plan = [("fitted", None)] * len(config.modules)
    table = _read_table(path, fmt, numeric, config.group_by)
    n_read = table.num_rows
    columns = {c: _float_column(table, c) for c in numeric}
    if config.errors is not None:
        errors = np.stack([columns[c] for c in config.errors], axis=1)
    else:
        errors = np.stack(
            [columns[e] - columns[t] for e, t in zip(config.estimate, config.truth, strict=True)],
            axis=1,
        )
    sigma = np.full(errors.shape, np.nan)
    for i, (source, what) in enumerate(sigma_plan):
        if source == "reported":
            sigma[:, i] = columns[what]
        elif source == "declared":
            sigma[:, i] = what
    groups, labels = _group_codes(table, config.group_by) if config.group_by else (None, ())

    bad = np.zeros(n_read, dtype=bool)
    problems = []
    for col in numeric:
        x = columns[col]
        missing = int(table.column(col).null_count)
        nan = int(np.count_nonzero(np.isnan(x))) - missing
        inf = int(np.count_nonzero(np.isinf(x)))
        nonpositive = 0
        if numeric[col] == "--sigmas" and col not in (config.errors or ()):
            with np.errstate(invalid="ignore"):
                not_positive = x <= 0
            nonpositive = int(np.count_nonzero(not_positive))
            bad |= not_positive
        bad |= ~np.isfinite(x)
        text = _count_text(
            {"missing": missing, "NaN": nan, "infinite": inf, "non-positive sigma": nonpositive}
        )
        if text:
            problems.append(f"{col}: {text}")
    if groups is not None:
        missing_groups = groups < 0
        if missing_groups.any():
            bad |= missing_groups
            problems.append(f"{config.group_by}: {int(missing_groups.sum())} missing")
    n_bad = int(bad.sum())
    if n_bad and not config.drop_missing:
        raise UsageError(
            f"FILE: {n_bad} of {n_read} rows have missing or invalid values "
            f"({'; '.join(problems)}); drop them with --drop-missing"
        )
    keep = ~bad
    errors, sigma = errors[keep], sigma[keep]
    if groups is not None:
        groups = groups[keep]
    if errors.shape[0] < MIN_ROWS:
        raise UsageError(
            f"FILE: '{path}' has {errors.shape[0]} complete rows (of {n_read}); "
            f"the audit needs at least {MIN_ROWS}"
        )
    for i, module in enumerate(config.modules):
        if np.all(errors[:, i] == errors[0, i]):
            what = (
                f"column '{module}'"
                if config.errors is not None
                else f"errors {config.estimate[i]} - {config.truth[i]}"
            )
            raise UsageError(
                f"FILE: {what} is constant (every complete row holds {errors[0, i]:g}): "
                "it carries no error information"
            )
    return AuditLog(
        path=str(path),
        file_format=fmt,
        rows_read=n_read,
        rows_dropped=n_bad,
        errors=np.ascontiguousarray(errors),
        sigma=np.ascontiguousarray(sigma),
        sigma_source=tuple(s for s, _ in sigma_plan),
        groups=groups,
        group_labels=labels,
    )


def _header_names(path: Path, fmt: str) -> list[str]:
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            return list(pq.read_schema(path).names)
        except (pa.ArrowException, OSError) as exc:
            raise UsageError(f"FILE: cannot read '{path}' as Parquet: {_first_line(exc)}") from None
    return _csv_header(path)


# ----------------------------------------------------------------------------- statistics


def wilson_interval(successes, n, confidence: float = CONFIDENCE):
    """Wilson score interval of a binomial proportion (arrays broadcast)."""
    k = np.asarray(successes, dtype=float)
    n = np.asarray(n, dtype=float)
    z = metrics.central_quantile(confidence)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denom
    half = z * np.sqrt(np.maximum(p * (1.0 - p), 0.0) / n + z * z / (4.0 * n * n)) / denom
    return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)


def fisher_interval(r, n: int, confidence: float = CONFIDENCE):
    """Fisher-z interval tanh(atanh(r) -+ z_c / sqrt(n - 3)) of a correlation."""
    z = metrics.central_quantile(confidence)
    with np.errstate(divide="ignore"):
        centre = np.arctanh(np.clip(np.asarray(r, dtype=float), -1.0, 1.0))
    half = z / math.sqrt(n - 3)
    return np.tanh(centre - half), np.tanh(centre + half)


def correlation_p_value(r, n: int):
    """Two-sided p-value of rho = 0 from t = r sqrt((n - 2) / (1 - r^2)), t_{n-2}."""
    r = np.asarray(r, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = r * np.sqrt((n - 2) / np.maximum(1.0 - r * r, 0.0))
    return 2.0 * stdtr(n - 2, -np.abs(t))


def bartlett_sphericity(correlation: np.ndarray, n: int) -> tuple[float, int, float]:
    """Bartlett's test that a k x k correlation matrix is the identity: (chi2, df, p)."""
    k = correlation.shape[0]
    df = k * (k - 1) // 2
    sign, logdet = np.linalg.slogdet(correlation)
    if sign <= 0:
        return math.inf, df, 0.0
    statistic = -(n - 1 - (2 * k + 5) / 6.0) * logdet
    return float(statistic), df, float(chdtrc(df, statistic))


def holm(p_values) -> np.ndarray:
    """Holm's step-down adjustment of a family of p-values (same order as given)."""
    p = np.asarray(p_values, dtype=float).ravel()
    m = p.size
    order = np.argsort(p, kind="stable")
    adjusted = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adjusted
    return out.reshape(np.shape(p_values))


def correlation_homogeneity(r, n) -> tuple[float, int, float]:
    """Fisher z chi-square test that groups share one correlation: (Q, df, p)."""
    z = np.arctanh(np.clip(np.asarray(r, dtype=float), -1 + 1e-15, 1 - 1e-15))
    w = np.asarray(n, dtype=float) - 3.0
    pooled = np.sum(w * z) / np.sum(w)
    q = float(np.sum(w * (z - pooled) ** 2))
    df = len(z) - 1
    return q, df, float(chdtrc(df, q))


def group_difference_p_values(r, n) -> np.ndarray:
    """Per group: two-sided p-value of its Fisher z against the pooled rest (unadjusted)."""
    z = np.arctanh(np.clip(np.asarray(r, dtype=float), -1 + 1e-15, 1 - 1e-15))
    w = np.asarray(n, dtype=float) - 3.0
    out = np.empty(len(z))
    for g in range(len(z)):
        rest = np.arange(len(z)) != g
        z_rest = np.sum(w[rest] * z[rest]) / np.sum(w[rest])
        se = math.sqrt(1.0 / w[g] + 1.0 / np.sum(w[rest]))
        out[g] = 2.0 * ndtr(-abs(z[g] - z_rest) / se)
    return out


def probability_within_tolerance(
    n: int, level: float, tolerance: float, kurtosis: float = 0.0
) -> float:
    """P(|analytic coverage - level| <= tolerance) for a covariance fitted on n rows.

    The fitted composed variance is s^2 X / d with X ~ chi2_d: d = n - 1 for Gaussian
    errors (exact) and d = 2 / (2 / (n - 1) + kappa / n) for an excess kurtosis kappa > 0.
    The coverage 2 Phi(z_c sqrt(X / d)) - 1 is monotone in X, so the event is an interval.
    """
    z = metrics.central_quantile(level)
    kappa = max(float(kurtosis), 0.0)
    d = 2.0 / (2.0 / (n - 1) + kappa / n)
    lo_level, hi_level = level - tolerance, level + tolerance
    x_lo = 0.0 if lo_level <= 0 else d * (metrics.central_quantile(lo_level) / z) ** 2
    x_hi = math.inf if hi_level >= 1 else d * (metrics.central_quantile(hi_level) / z) ** 2
    return float(chdtr(d, x_hi) - chdtr(d, x_lo))


def rows_needed(
    level: float,
    tolerance: float,
    kurtosis: float = 0.0,
    probability: float = TOLERANCE_PROBABILITY,
) -> int:
    """Fewest rows n for which probability_within_tolerance(n, ...) >= probability."""
    lo, hi = 3, 4
    while probability_within_tolerance(hi, level, tolerance, kurtosis) < probability:
        lo, hi = hi, hi * 2
        if hi > 10**12:
            return hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if probability_within_tolerance(mid, level, tolerance, kurtosis) >= probability:
            hi = mid
        else:
            lo = mid
    return hi


def _moment_features(u: np.ndarray) -> np.ndarray:
    """Per row: u_i, the products u_i u_j (i <= j) and a 1 (the row count)."""
    i, j = np.triu_indices(u.shape[1])
    return np.concatenate([u, u[:, i] * u[:, j], np.ones((u.shape[0], 1))], axis=1)


def _covariance_from_sums(sums: np.ndarray, k: int) -> np.ndarray:
    """Sample covariances (ddof = 1) from sums of `_moment_features`, shape (..., k, k)."""
    count = sums[..., -1:]
    mean = sums[..., :k] / count
    i, j = np.triu_indices(k)
    flat = (sums[..., k:-1] / count - mean[..., i] * mean[..., j]) * (count / (count - 1.0))
    out = np.empty((*sums.shape[:-1], k, k))
    out[..., i, j] = flat
    out[..., j, i] = flat
    return out


def bootstrap_covariances(
    u: np.ndarray, resamples: int, rng: np.random.Generator, units: int = BOOTSTRAP_UNITS
) -> np.ndarray:
    """Bootstrap sample covariances (ddof = 1) of the rows of u, shape (resamples, k, k).

    Each resample needs only the sums of the moment features (k means, k(k+1)/2 cross
    products, the row count). Up to `units` rows those sums are taken over resampled rows
    (multinomial counts); above, the rows are dealt at random into `units` blocks and the
    block sums are resampled, which keeps the mean and covariance of the row bootstrap's
    sums (a sum of L iid rows has L times a row's mean and covariance).
    """
    n, k = u.shape
    features = _moment_features(u - u.mean(axis=0))
    if n > units:
        starts = (np.arange(units, dtype=np.int64) * n) // units
        features = np.add.reduceat(features[rng.permutation(n)], starts, axis=0)
    g = features.shape[0]
    out = np.empty((resamples, k, k))
    per = max(1, BOOTSTRAP_CELLS // g)
    for start in range(0, resamples, per):
        b = min(per, resamples - start)
        draws = rng.integers(0, g, size=(b, g)) + (np.arange(b) * g)[:, None]
        counts = np.bincount(draws.ravel(), minlength=b * g).reshape(b, g)
        out[start : start + b] = _covariance_from_sums(counts.astype(float) @ features, k)
    return out


def _quad(a: np.ndarray, c: np.ndarray) -> np.ndarray:
    """a' C a over the last axis of a, for one symmetric k x k matrix C."""
    k = a.shape[-1]
    out = np.zeros(a.shape[:-1])
    for i in range(k):
        out = out + c[i, i] * a[..., i] * a[..., i]
        for j in range(i + 1, k):
            out = out + 2.0 * c[i, j] * a[..., i] * a[..., j]
    return out


def _quad_batched(a: np.ndarray, c: np.ndarray) -> np.ndarray:
    """a_s' C_b a_s for rows a (S, k) and matrices c (B, k, k): shape (B, S)."""
    i, j = np.triu_indices(a.shape[1])
    products = a[:, i] * a[:, j] * np.where(i == j, 1.0, 2.0)  # (S, m)
    return c[:, i, j] @ products.T


def interface_variances(a: np.ndarray, bounds: np.ndarray) -> dict[str, np.ndarray]:
    """Composed variances the marginal interfaces assign, from a = w * sigma (..., k).

    independence sum a_i^2, robust (sum |a_i|)^2, budget sum a_i^2 + 2 sum_{i<j} |a_i a_j|
    RB_ij (`bounds` is the k x k matrix RB, its diagonal unused).
    """
    k = a.shape[-1]
    absolute = np.abs(a)
    independence = np.sum(a * a, axis=-1)
    cross = np.zeros(a.shape[:-1])
    for i in range(k):
        for j in range(i + 1, k):
            cross = cross + 2.0 * bounds[i, j] * absolute[..., i] * absolute[..., j]
    return {
        "independence": independence,
        "robust": np.sum(absolute, axis=-1) ** 2,
        "budget": independence + cross,
    }


def _percentiles(values: np.ndarray, axis: int = 0) -> np.ndarray:
    lo = 0.5 * (1.0 - CONFIDENCE)
    with np.errstate(invalid="ignore"):
        return np.nanquantile(values, [lo, 1.0 - lo], axis=axis)


def _excess_kurtosis(x: np.ndarray) -> float:
    if not np.all(np.isfinite(x)):  # a composed error that cancels exactly
        return 0.0
    x = x - x.mean()
    m2 = float(np.mean(x * x))
    return float(np.mean(x**4) / (m2 * m2) - 3.0) if m2 > 0 else 0.0


def _lag1_autocorrelation(x: np.ndarray) -> float:
    x = x - x.mean()
    denom = float(np.dot(x, x))
    return float(np.dot(x[:-1], x[1:]) / denom) if denom > 0 else 0.0


# ----------------------------------------------------------------------------- the audit


@dataclass
class GroupDetail:
    """What the figures draw for one group (viz reads these; it decides nothing).

    Attributes:
        label: Group label, or None for the pooled log.
        n: Rows of the group.
        standardised: Whether the errors below are e_i / sigma_i (per-row sigmas), else
            the raw errors.
        errors_sample: Up to SCATTER_POINTS evenly spaced error rows, shape (m, k).
        error_covariance: Their sample covariance (k, k).
        independence_sd: Per-module standard deviation independence assumes for them
            (1 for standardised errors, else the fitted or declared sigma).
        curve: With --horizon and curves=True: {"horizon": grid [s], "coverage":
            {interface: array}} at the target level (plug-in analytic), else None.
    """

    label: str | None
    n: int
    standardised: bool
    errors_sample: np.ndarray
    error_covariance: np.ndarray
    independence_sd: np.ndarray
    curve: dict | None = None


@dataclass
class AuditResult:
    """Rows of the audit document plus the arrays behind its figures."""

    rows: list[dict]
    homogeneity: dict | None
    warnings: list[str]
    details: list[GroupDetail] = field(default_factory=list)


def _level_dict(levels, values) -> dict:
    return {lv: float(v) for lv, v in zip(levels, values, strict=True)}


def _interval_list(lo, hi) -> list:
    return [float(lo), float(hi)]


def _analyse_group(label, key, e, sigma_rows, sources, config: AuditConfig, curves: bool) -> dict:
    """Every statistic of one group (or the pooled log), before the cross-group tests."""
    n, k = e.shape
    comps = config.compositions
    W = np.array([c.weights for c in comps])  # (H, k)
    levels = config.levels
    lv = [float(x) for x in levels]
    fitted = np.array([s == "fitted" for s in sources])
    per_row = any(s == "reported" for s in sources)
    sd_fit = e.std(axis=0, ddof=1)
    sigma = np.where(fitted, sd_fit, sigma_rows)
    z = e / sigma
    cz = np.cov(z, rowvar=False)
    sd_z = np.sqrt(np.diag(cz))
    R = np.clip(cz / np.outer(sd_z, sd_z), -1.0, 1.0)
    np.fill_diagonal(R, 1.0)
    pairs = list(zip(*np.triu_indices(k, 1), strict=True))
    warnings: list[str] = []

    # dependence
    fisher_lo, fisher_hi = fisher_interval(R, n)
    p_pairs = np.ones((k, k))
    raw = np.array([correlation_p_value(R[i, j], n) for i, j in pairs])
    adjusted = holm(raw) if k > 2 else raw
    for (i, j), p in zip(pairs, adjusted, strict=True):
        p_pairs[i, j] = p_pairs[j, i] = p
    if k == 2:
        p_indep, test = float(raw[0]), "t"
    else:
        p_indep, test = bartlett_sphericity(R, n)[2], "bartlett"
    boot = None
    if config.bootstrap > 0:
        rng = generator(config.seed, Stream.BOOTSTRAP, key, 0)
        cz_b = bootstrap_covariances(z, config.bootstrap, rng)
        # a resample of a short log can hold one value of a column (variance 0, or -1e-17
        # of rounding): its correlation is undefined (NaN), which the percentiles skip
        with np.errstate(invalid="ignore", divide="ignore"):
            sd_b = np.sqrt(np.einsum("bii->bi", cz_b))
            r_b = cz_b / (sd_b[:, :, None] * sd_b[:, None, :])
        boot_lo, boot_hi = _percentiles(r_b)
        boot = {"cov": cz_b, "sd": sd_b, "lo": boot_lo, "hi": boot_hi}
    ends = [np.abs(fisher_lo), np.abs(fisher_hi)]
    if boot is not None:
        ends += [np.abs(boot["lo"]), np.abs(boot["hi"])]
    bounds = np.minimum(1.0, np.nan_to_num(np.max(ends, axis=0), nan=1.0))
    np.fill_diagonal(bounds, 1.0)

    # marginal calibration
    z_c = {x: metrics.central_quantile(x) for x in lv}
    marginal = {}
    for i, module in enumerate(config.modules):
        inside = [np.count_nonzero(np.abs(e[:, i]) <= z_c[x] * sigma[:, i]) for x in lv]
        lo, hi = wilson_interval(np.array(inside), n)
        mean = float(e[:, i].mean())
        t_bias = mean / (sd_fit[i] / math.sqrt(n))
        p_bias = float(2.0 * stdtr(n - 1, -abs(t_bias)))
        rep = float(np.sqrt(np.mean(sigma[:, i] ** 2)))
        marginal[module] = {
            "sigma_source": sources[i],
            "sigma": rep,
            "mean": mean,
            "p_value_bias": p_bias,
            "coverage": _level_dict(levels, np.array(inside) / n),
            "coverage_ci": {
                x: _interval_list(a, b) for x, a, b in zip(levels, lo, hi, strict=True)
            },
        }
        if p_bias < 0.001 and abs(mean) > 0.1 * sd_fit[i]:
            warnings.append(
                f"{module} has a bias of {mean:.3g} ({abs(mean) / sd_fit[i]:.2f} sigma, "
                f"{p_clause(p_bias)}): its intervals are centred off the truth"
            )
        phi = _lag1_autocorrelation(z[:, i])
        if abs(phi) > 0.1 and abs(phi) * math.sqrt(n) > 3.29:
            n_eff = n * (1 - phi) / (1 + phi)
            warnings.append(
                f"{module} is serially correlated (lag-1 autocorrelation {phi:+.2f}): every "
                f"interval assumes independent rows and is too narrow; effective n is about "
                f"{max(n_eff, 1):.0f}"
            )

    # composed errors and the interfaces
    ec = e @ W.T  # (n, H)
    a = sigma[:, None, :] * W[None] if per_row else sigma[0] * W  # (n, H, k) or (H, k)
    true_var = _quad(a, cz)
    variances = interface_variances(a, bounds)
    variances["oracle"] = true_var
    split = generator(config.seed, Stream.BOOTSTRAP, key, 1).permutation(n)
    cal, ev = split[: n // 2], split[n // 2 :]
    scores = np.abs(ec) / np.sqrt(variances["independence"])  # (n, H) broadcast
    scores = np.broadcast_to(scores, ec.shape)

    comps_out = []
    sub = np.unique(np.linspace(0, n - 1, min(n, ROW_SUBSAMPLE)).astype(np.int64))
    for h in range(len(comps)):
        s_true = np.sqrt(true_var[..., h])
        cov, cov_ci, emp, emp_ci = {}, {}, {}, {}
        for name in GAUSSIAN_INTERFACES:
            s_i = np.sqrt(variances[name][..., h])
            if name == "oracle":  # the log's own covariance: matched by construction
                analytic = lv
            else:  # 2 Phi(z_c s_I / s_true) - 1, the ratio formed once for every level
                with np.errstate(divide="ignore", invalid="ignore"):
                    ratio = np.where(s_true > 0, s_i / s_true, np.inf)
                analytic = [float(np.mean(metrics.analytic_coverage(ratio, 1.0, x))) for x in lv]
            inside = np.array([np.count_nonzero(np.abs(ec[:, h]) <= z_c[x] * s_i) for x in lv])
            lo, hi = wilson_interval(inside, n)
            cov[name] = _level_dict(levels, analytic)
            emp[name] = _level_dict(levels, inside / n)
            emp_ci[name] = {x: _interval_list(p, q) for x, p, q in zip(levels, lo, hi, strict=True)}
        if boot is not None:
            boot_cov = _bootstrap_coverages(a, h, per_row, sub, fitted, bounds, cz, boot, lv)
            for name in GAUSSIAN_INTERFACES:
                cis = {}
                for x_text, values in zip(levels, boot_cov[name], strict=True):
                    shift = cov[name][x_text] - values["point"]
                    lo, hi = _percentiles(values["resamples"])
                    cis[x_text] = _interval_list(
                        np.clip(lo + shift, 0.0, 1.0), np.clip(hi + shift, 0.0, 1.0)
                    )
                cov_ci[name] = cis
        else:
            cov_ci = {name: {x: None for x in levels} for name in GAUSSIAN_INTERFACES}
        inside_conf, infinite = [], []
        for x_text, x in zip(levels, lv, strict=True):
            q = conformal_quantile(scores[cal, h], x)
            if not math.isfinite(q):
                infinite.append(x_text)
            inside_conf.append(np.count_nonzero(scores[ev, h] <= q))
        inside_conf = np.array(inside_conf)
        lo, hi = wilson_interval(inside_conf, len(ev))
        cov["conformal"] = emp["conformal"] = _level_dict(levels, inside_conf / len(ev))
        cov_ci["conformal"] = emp_ci["conformal"] = {
            x: _interval_list(p, q) for x, p, q in zip(levels, lo, hi, strict=True)
        }
        comp_warnings = []
        if infinite:
            comp_warnings.append(
                f"conformal: {len(cal)} calibration rows are too few for level "
                f"{', '.join(infinite)} (the interval is unbounded)"
            )
        with np.errstate(divide="ignore", invalid="ignore"):
            kurt = _excess_kurtosis(ec[:, h] / s_true)
        target = float(config.target_level)
        p_within = probability_within_tolerance(n, target, config.tolerance, kurt)
        needed = rows_needed(target, config.tolerance, kurt)
        if n < needed:
            comp_warnings.append(
                f"small sample: a joint covariance fitted on n = {n} rows lands within "
                f"{100 * config.tolerance:g} points of nominal {100 * target:g}% with "
                f"probability {100 * p_within:.0f}%; about {needed} rows are needed for "
                f"{100 * TOLERANCE_PROBABILITY:.0f}%"
            )
        mean_true = float(np.mean(true_var[..., h]))
        comps_out.append(
            {
                "variance_ratio": mean_true / float(np.mean(variances["independence"][..., h])),
                "composed_std": {
                    "true": math.sqrt(mean_true),
                    **{
                        name: float(np.sqrt(np.mean(variances[name][..., h])))
                        for name in ("independence", "robust", "budget")
                    },
                },
                "coverage": cov,
                "coverage_ci": cov_ci,
                "empirical_coverage": emp,
                "empirical_coverage_ci": emp_ci,
                "excess_kurtosis": kurt,
                "probability_within_tolerance": p_within,
                "n_needed": needed,
                "warnings": comp_warnings,
            }
        )

    sample = np.unique(np.linspace(0, n - 1, min(n, SCATTER_POINTS)).astype(np.int64))
    # with per-row sigmas only the standardised errors share one law: draw those
    shown = z if per_row else e
    detail = GroupDetail(
        label=label,
        n=n,
        standardised=per_row,
        errors_sample=shown[sample].copy(),
        error_covariance=cz if per_row else np.cov(e, rowvar=False),
        independence_sd=np.ones(k) if per_row else sigma[0].copy(),
        curve=_horizon_curve(config, sigma, cz, bounds, per_row) if curves else None,
    )
    return {
        "label": label,
        "n": n,
        "correlation": R,
        "fisher": (fisher_lo, fisher_hi),
        "bootstrap": None if boot is None else (boot["lo"], boot["hi"]),
        "p_pairs": p_pairs,
        "p_independence": p_indep,
        "test": test,
        "bounds": bounds,
        "marginal": marginal,
        "compositions": comps_out,
        "warnings": warnings,
        "detail": detail,
    }


def _bootstrap_coverages(a, h, per_row, sub, fitted, bounds, cz, boot, levels) -> dict:
    """Plug-in coverage of each Gaussian interface in every bootstrap resample.

    In a resample the truth is a' C_b a; fitted sigmas are re-fitted (scaled by the
    resample's standard deviation of z), reported and declared sigmas stay as reported.
    With per-row sigmas the coverage is averaged over the rows `sub`.

    Returns:
        {interface: [{"point", "resamples"} per level]}: "point" is the estimate on the
        same rows (the caller shifts the interval by the all-row estimate minus it).
    """
    cz_b, sd_b = boot["cov"], boot["sd"]
    d_b = np.where(fitted, sd_b, 1.0)  # (B, k)
    a_h = a[sub, h, :] if per_row else a[h][None, :]  # (S, k)
    true_b = _quad_batched(a_h, cz_b)  # (B, S)
    var_b = interface_variances(a_h[None, :, :] * d_b[:, None, :], bounds)
    var_0 = interface_variances(a_h, bounds)
    true_0 = _quad(a_h, cz)
    s_true_b, s_true_0 = np.sqrt(np.maximum(true_b, 0.0)), np.sqrt(np.maximum(true_0, 0.0))
    out = {"oracle": [{"resamples": np.full(len(cz_b), x), "point": x} for x in levels]}
    for name in ("independence", "robust", "budget"):
        # 2 Phi(z_c s_I / s_true) - 1 (metrics.analytic_coverage), the ratio formed once
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio_b = np.where(s_true_b > 0, np.sqrt(var_b[name]) / s_true_b, np.inf)
            ratio_0 = np.where(s_true_0 > 0, np.sqrt(var_0[name]) / s_true_0, np.inf)
        out[name] = [
            {
                "resamples": np.mean(2.0 * ndtr(metrics.central_quantile(x) * ratio_b), axis=1)
                - 1.0,
                "point": float(np.mean(metrics.analytic_coverage(ratio_0, 1.0, x))),
            }
            for x in levels
        ]
    return out


def _horizon_curve(config, sigma, cz, bounds, per_row) -> dict | None:
    """Plug-in coverage at the target level on a fine grid of horizons (--horizon only)."""
    if config.horizon is None:
        return None
    hs = config.horizon
    lo, hi = min(0.0, *hs), max(0.0, *hs)
    if hi > 0:
        hi *= 1.25
    if lo < 0:
        lo *= 1.25
    if lo == hi:
        hi = 1.0
    grid = np.linspace(lo, hi, CURVE_POINTS)
    W = np.stack([np.ones_like(grid), grid], axis=1)  # (G, 2)
    if per_row:
        n = sigma.shape[0]
        rows = np.unique(np.linspace(0, n - 1, min(n, CURVE_ROWS)).astype(np.int64))
        a = sigma[rows][:, None, :] * W[None]  # (S, G, 2)
    else:
        a = sigma[0] * W  # (G, 2)
    true = _quad(a, cz)
    variances = interface_variances(a, bounds)
    level = float(config.target_level)
    curve = {"oracle": np.full(grid.shape, level)}
    for name in ("independence", "robust", "budget"):
        c = metrics.analytic_coverage(np.sqrt(variances[name]), np.sqrt(true), level)
        curve[name] = c.mean(axis=0) if per_row else c
    return {"horizon": grid, "coverage": curve}


def p_clause(p: float) -> str:
    """'p = 0.032' or 'p < 1e-300', for sentences."""
    text = format_p(p)
    return f"p {text}" if text.startswith("<") else f"p = {text}"


def format_p(p: float) -> str:
    """A p-value for people: 3 significant digits, scientific below 1e-4."""
    if p is None or p != p:
        return "n/a"
    if p < 1e-300:
        return "< 1e-300"
    return f"{p:.1e}" if p < 1e-4 else f"{p:.3g}"


def run_audit(config: AuditConfig, log: AuditLog, *, curves: bool = False) -> AuditResult:
    """Audit the pooled log and each group; rows in order pooled, then groups.

    Args:
        config: What to audit.
        log: The checked columns of the log.
        curves: Also compute the coverage-against-horizon curves of the figures.
    """
    warnings: list[str] = []
    if log.rows_dropped:
        warnings.append(
            f"--drop-missing dropped {log.rows_dropped} of {log.rows_read} rows with missing "
            "or invalid values"
        )
    if 0 < config.bootstrap < 200:
        warnings.append(
            f"--bootstrap {config.bootstrap}: percentile intervals from fewer than 200 "
            "resamples are rough"
        )
    analyses = [_analyse_group(None, 0, log.errors, log.sigma, log.sigma_source, config, curves)]
    if log.groups is not None:
        for key, label in enumerate(log.group_labels, start=1):
            mask = log.groups == key - 1
            e = log.errors[mask]
            if e.shape[0] < MIN_ROWS:
                warnings.append(
                    f"group {config.group_by} = {label} has {e.shape[0]} rows (fewer than "
                    f"{MIN_ROWS}): not audited"
                )
                continue
            constant = [m for i, m in enumerate(config.modules) if np.all(e[:, i] == e[0, i])]
            if constant:
                warnings.append(
                    f"group {config.group_by} = {label}: {', '.join(constant)} constant: "
                    "not audited"
                )
                continue
            analyses.append(
                _analyse_group(label, key, e, log.sigma[mask], log.sigma_source, config, curves)
            )
    homogeneity = _homogeneity(config, analyses[1:]) if log.groups is not None else None
    rows = []
    for analysis in analyses:
        for h, comp in enumerate(config.compositions):
            rows.append(_row(config, analysis, h, comp, homogeneity))
    return AuditResult(
        rows=rows,
        homogeneity=homogeneity,
        warnings=warnings,
        details=[a["detail"] for a in analyses],
    )


def _homogeneity(config: AuditConfig, groups: list[dict]) -> dict | None:
    """Equality of correlations across groups, per module pair, and the differing groups."""
    if len(groups) < 2:
        return {
            "test": "fisher-z chi-square",
            "p_value": None,
            "pairs": [],
            "groups_differing": [],
            "note": "fewer than two audited groups",
        }
    k = len(config.modules)
    pairs = list(zip(*np.triu_indices(k, 1), strict=True))
    n = [g["n"] for g in groups]
    results, per_group = [], []
    for i, j in pairs:
        r = [g["correlation"][i, j] for g in groups]
        q, df, p = correlation_homogeneity(r, n)
        results.append(
            {
                "modules": [config.modules[i], config.modules[j]],
                "rho": [float(x) for x in r],
                "statistic": q,
                "df": df,
                "p_value": p,
            }
        )
        per_group.append(group_difference_p_values(r, n))
    p_pairs = holm([x["p_value"] for x in results])
    for x, p in zip(results, p_pairs, strict=True):
        x["p_value_holm"] = float(p)
    per_group = holm(np.array(per_group))  # (pairs, groups), one family
    group_p = per_group.min(axis=0)
    labels = [g["label"] for g in groups]
    return {
        "test": "fisher-z chi-square",
        "p_value": float(np.min(p_pairs)),
        "pairs": results,
        "group_p_values": {lab: float(p) for lab, p in zip(labels, group_p, strict=True)},
        "groups_differing": [
            lab for lab, p in zip(labels, group_p, strict=True) if p < SIGNIFICANCE
        ],
    }


def _matrix(m) -> list:
    return [[float(x) for x in row] for row in m]


def _interval_matrix(lo, hi) -> list:
    k = lo.shape[0]
    return [
        [[1.0, 1.0] if i == j else [float(lo[i, j]), float(hi[i, j])] for j in range(k)]
        for i in range(k)
    ]


def _row(config: AuditConfig, analysis: dict, h: int, comp: Composition, homogeneity) -> dict:
    k = len(config.modules)
    stats_h = analysis["compositions"][h]
    fisher_lo, fisher_hi = analysis["fisher"]
    row: dict = {
        "group": analysis["label"],
        "horizon": comp.horizon,
        "weights": list(comp.weights),
        "n": analysis["n"],
    }
    if k == 2:
        row["rho"] = float(analysis["correlation"][0, 1])
        row["rho_ci"] = _interval_list(fisher_lo[0, 1], fisher_hi[0, 1])
        boot = analysis["bootstrap"]
        row["rho_ci_bootstrap"] = (
            None if boot is None else _interval_list(boot[0][0, 1], boot[1][0, 1])
        )
    row["correlation"] = _matrix(analysis["correlation"])
    row["correlation_ci"] = _interval_matrix(fisher_lo, fisher_hi)
    if analysis["bootstrap"] is not None:
        row["correlation_ci_bootstrap"] = _interval_matrix(*analysis["bootstrap"])
    else:
        row["correlation_ci_bootstrap"] = None
    row["p_value_independence"] = analysis["p_independence"]
    row["independence_test"] = analysis["test"]
    row["p_value_pairs"] = _matrix(analysis["p_pairs"])
    row["variance_ratio"] = stats_h["variance_ratio"]
    row["composed_std"] = stats_h["composed_std"]
    if k == 2:
        row["budget_bound"] = float(analysis["bounds"][0, 1])
    row["budget_bounds"] = _matrix(analysis["bounds"])
    for key in ("coverage", "coverage_ci", "empirical_coverage", "empirical_coverage_ci"):
        row[key] = stats_h[key]
    row["marginal"] = analysis["marginal"]
    row["excess_kurtosis"] = stats_h["excess_kurtosis"]
    row["probability_within_tolerance"] = stats_h["probability_within_tolerance"]
    row["n_needed"] = stats_h["n_needed"]
    differs, p_group = None, None
    if homogeneity is not None and analysis["label"] is not None:
        p_group = homogeneity.get("group_p_values", {}).get(analysis["label"])
        differs = analysis["label"] in homogeneity["groups_differing"]
    row["p_value_homogeneity"] = None if homogeneity is None else homogeneity["p_value"]
    row["p_value_group_difference"] = p_group
    row["dependence_differs"] = differs
    row["warnings"] = analysis["warnings"] + stats_h["warnings"]
    row["recommendation"] = recommendation(config, row, comp, homogeneity)
    return row


# ----------------------------------------------------------------------------- recommendation


def _pct(x: float) -> str:
    return f"{100.0 * x:.1f}%"


def _ci_text(ci) -> str:
    if ci is None or ci[0] is None:
        return ""
    return f" [{100.0 * ci[0]:.1f}, {100.0 * ci[1]:.1f}]"


def _cross_covariances(config: AuditConfig, row: dict) -> str:
    k = len(config.modules)
    pairs = list(zip(*np.triu_indices(k, 1), strict=True))
    p = row["p_value_pairs"]
    chosen = [(i, j) for i, j in pairs if p[i][j] < SIGNIFICANCE] or pairs
    names = [f"{config.modules[i]}-{config.modules[j]}" for i, j in chosen]
    if len(names) == 1:
        return f"the {names[0]} cross-covariance"
    return "the " + ", ".join(names[:-1]) + f" and {names[-1]} cross-covariances"


def recommendation(config: AuditConfig, row: dict, comp: Composition, homogeneity) -> str:
    """One sentence: which interface to use and what the modules' interface must add."""
    lv = config.target_level
    c, tol = float(lv), config.tolerance
    nominal = f"{100.0 * c:g}%"
    cov = row["coverage"]["independence"][lv]
    ind = (
        f"independence covers {_pct(cov)}{_ci_text(row['coverage_ci']['independence'][lv])} "
        f"for a nominal {nominal} at {comp.label}"
    )
    p = row["p_value_independence"]
    oracle_emp = row["empirical_coverage"]["oracle"][lv]
    oracle_lo, oracle_hi = row["empirical_coverage_ci"]["oracle"][lv]
    gaussian = abs(oracle_emp - c) <= tol or oracle_lo <= c <= oracle_hi
    tail = ""
    p_groups = None if homogeneity is None else homogeneity.get("p_value")
    if row["group"] is None and p_groups is not None and p_groups < SIGNIFICANCE:
        tail = (
            f"; the dependence differs between {config.group_by} groups "
            f"({p_clause(p_groups)}), so calibrate per group"
        )
    bad = []
    for module, m in row["marginal"].items():
        mc, (mlo, mhi) = m["coverage"][lv], m["coverage_ci"][lv]
        if abs(mc - c) > tol and not (mlo <= c <= mhi):
            bad.append((module, m, mc, (mlo, mhi)))
    reported_bad = [b for b in bad if b[1]["sigma_source"] != "fitted"]
    if reported_bad:
        module, _, mc, ci = reported_bad[0]
        return (
            f"recalibrate {module} first: its own {nominal} interval covers {_pct(mc)}"
            f"{_ci_text(ci)}; {ind}{tail}"
        )
    if not gaussian or bad:
        return (
            f"calibrate the composed error at system level (conformal covers "
            f"{_pct(row['coverage']['conformal'][lv])} on held-out rows): the errors are not "
            f"jointly Gaussian (a Gaussian with the log's own covariance covers "
            f"{_pct(oracle_emp)}), and {ind}{tail}"
        )
    if cov < c - tol:
        budget = row["coverage"]["budget"][lv]
        fallback = ""
        if budget >= c - tol and "budget_bound" in row:
            fallback = (
                f"; without joint data, budget:{row['budget_bound']:.2f} covers {_pct(budget)}"
            )
        elif budget >= c - tol:
            fallback = f"; without joint data, the budget bounds cover {_pct(budget)}"
        return f"report {_cross_covariances(config, row)}; {ind}{fallback}{tail}"
    if cov > c + tol:
        return (
            f"report {_cross_covariances(config, row)} to tighten the interval: "
            f"independence is conservative, it covers {_pct(cov)}"
            f"{_ci_text(row['coverage_ci']['independence'][lv])} for a nominal {nominal} at "
            f"{comp.label}{tail}"
        )
    if p >= SIGNIFICANCE:
        return f"independence is adequate, no dependence detected ({p_clause(p)}): {ind}{tail}"
    return (
        f"independence is adequate: the dependence ({p_clause(p)}) moves coverage by less "
        f"than {100 * tol:g} points, {ind}{tail}"
    )


# ----------------------------------------------------------------------------- documents


def audit_document(config: AuditConfig, log: AuditLog, result: AuditResult) -> dict:
    """The JSON document: config, input, notes, homogeneity, warnings, rows."""
    return {
        "config": config.as_dict(),
        "input": {
            "file": log.path,
            "format": log.file_format,
            "rows": log.rows_read,
            "rows_used": log.n,
            "rows_dropped": log.rows_dropped,
            "sigma_source": dict(zip(config.modules, log.sigma_source, strict=True)),
        },
        "notes": NOTES,
        "homogeneity": result.homogeneity,
        "warnings": result.warnings,
        "rows": result.rows,
    }


def _sigma_note(document: dict) -> str:
    sources = document["input"]["sigma_source"]
    config = document["config"]
    parts = []
    for i, (module, source) in enumerate(sources.items()):
        if source == "fitted":
            parts.append(f"{module} fitted as its sample standard deviation")
        elif source == "declared":
            parts.append(f"{module} declared {config['sigmas'][i]}")
        else:
            parts.append(f"{module} reported in column {config['sigmas'][i]}")
    return "sigmas: " + "; ".join(parts)


def _composition_text(row: dict) -> str:
    if row["horizon"] is not None:
        return f"{row['horizon']:g}"
    return ",".join(f"{w:g}" for w in row["weights"])


def _group_text(row: dict) -> str:
    if row["group"] is None:
        return "all"
    return row["group"] + ("*" if row["dependence_differs"] else "")


def _pct_ci(value, ci) -> str:
    return percent(value) + _ci_text(ci)


def audit_table(document: dict) -> str:
    """The audit for people: dependence and coverage, marginals, recommendations, notes."""
    config = document["config"]
    rows = document["rows"]
    lv = _target(config)
    k = len(config["modules"])
    horizon_mode = config["horizon"] is not None
    inp = document["input"]
    lines = [
        f"composim audit: {inp['file']} ({inp['rows_used']} of {inp['rows']} rows; modules "
        f"{', '.join(config['modules'])})",
        _sigma_note(document),
        "",
        f"Dependence and composed coverage at nominal {100 * float(lv):g}% (plug-in "
        "[bootstrap 95% CI]; on log: in-sample; conformal: held-out half)",
    ]
    cols: list[Column] = [("group", _group_text)]
    cols.append(("h [s]" if horizon_mode else "weights", _composition_text))
    cols.append(("n", lambda r: r["n"]))
    if k == 2:
        cols.append(("rho", lambda r: f"{r['rho']:+.3f}"))
        cols.append(("rho 95% CI", lambda r: f"[{r['rho_ci'][0]:+.3f}, {r['rho_ci'][1]:+.3f}]"))
    cols += [
        ("p indep", lambda r: format_p(r["p_value_independence"])),
        ("var ratio", lambda r: f"{r['variance_ratio']:.3f}"),
        (
            "independence",
            lambda r: _pct_ci(
                r["coverage"]["independence"][lv], r["coverage_ci"]["independence"][lv]
            ),
        ),
        ("on log", lambda r: percent(r["empirical_coverage"]["independence"][lv])),
        ("robust", lambda r: percent(r["coverage"]["robust"][lv])),
        ("budget", lambda r: percent(r["coverage"]["budget"][lv])),
        ("conformal", lambda r: percent(r["coverage"]["conformal"][lv])),
    ]
    lines.append(to_table(rows, cols).rstrip("\n"))
    if config["group_by"] is not None and document["homogeneity"] is not None:
        hom = document["homogeneity"]
        if hom.get("p_value") is not None:
            differing = ", ".join(hom["groups_differing"]) or "none"
            lines.append(
                f"equal correlations across {config['group_by']} groups: "
                f"{p_clause(hom['p_value'])} (Fisher z chi-square); groups whose dependence "
                f"differs from the rest (*, Holm): {differing}"
            )
    lines += ["", "Marginal calibration (coverage of each module's own interval)"]
    seen = set()
    marginal_rows = []
    for r in rows:
        if r["group"] in seen:
            continue
        seen.add(r["group"])
        for module, m in r["marginal"].items():
            marginal_rows.append({"group": _group_text(r), "module": module, **m})
    mcols: list[Column] = [
        ("group", lambda r: r["group"]),
        ("module", lambda r: r["module"]),
        ("sigma", lambda r: f"{r['sigma']:.4g}"),
        ("source", lambda r: r["sigma_source"]),
        ("bias", lambda r: f"{r['mean']:+.4f}"),
    ]
    for x in config["levels"]:
        mcols.append((f"cov@{x}", lambda r, x=x: percent(r["coverage"][x])))
    mcols.append((f"{lv} CI", lambda r: _ci_text(r["coverage_ci"][lv]).strip()))
    lines.append(to_table(marginal_rows, mcols).rstrip("\n"))
    lines += ["", "Recommendations"]
    for r in rows:
        where = "all rows" if r["group"] is None else f"{config['group_by']} = {r['group']}"
        lines.append(f"- {where}, {_comp_label(r)}: {r['recommendation']}")
    warnings = list(document["warnings"])
    for r in rows:
        where = "all rows" if r["group"] is None else f"{config['group_by']} = {r['group']}"
        warnings += [f"{where}, {_comp_label(r)}: {w}" for w in r["warnings"]]
    if warnings:
        lines += ["", "Warnings"]
        lines += [f"- {w}" for w in dict.fromkeys(warnings)]
    return "\n".join(lines) + "\n"


def _comp_label(row: dict) -> str:
    if row["horizon"] is not None:
        return f"h = {row['horizon']:g} s"
    return "w = (" + ", ".join(f"{w:g}" for w in row["weights"]) + ")"


def _target(config: dict) -> str:
    values = [float(x) for x in config["levels"]]
    if 0.95 in values:
        return config["levels"][values.index(0.95)]
    return config["levels"][int(np.argmax(values))]


def audit_markdown(document: dict, figures: list[str]) -> str:
    """audit.md: the table text, the methods and the figures."""
    text = ["# composim audit", "", "```", audit_table(document).rstrip("\n"), "```", ""]
    text += ["## Methods", ""]
    text += [f"- **{key}**: {value}" for key, value in document["notes"].items()]
    if figures:
        text += ["", "## Figures", ""]
        text += [f"![{Path(f).stem}]({f})" for f in figures]
    return "\n".join(text) + "\n"


# ----------------------------------------------------------------------------- example log

EXAMPLE_REGIMES = {"clear": 0.1, "rain": 0.8}  # regime -> error correlation rho
EXAMPLE_EPISODES = ("clear", "clear", "rain", "clear", "rain", "clear") * 2
EXAMPLE_EPISODE_ROWS = 500  # rows per episode [rows]
EXAMPLE_DT = 0.1  # time between synchronised samples [s]


def example_log_text(seed: int = DEFAULT_SEED) -> str:
    """A synthetic residual log (CSV) with a known correlation in two regimes.

    Twelve episodes of 500 rows, 4,000 "clear" (rho = 0.1) and 2,000 "rain" (rho = 0.8).
    Each row's modules report sigma_p ~ U[0.2, 0.4] m and sigma_v ~ U[0.15, 0.25] m/s
    (both 1.5 times larger in rain) and their errors are drawn with exactly those sigmas:
    e_p = sigma_p z1, e_v = sigma_v (rho z1 + sqrt(1 - rho^2) z2), so each module is
    calibrated on its own. Truth: an obstacle at p = -4 + v t with v ~ U[0.5, 1.0] m/s per
    episode; p_hat = p + e_p, v_hat = v + e_v.
    """
    rng = generator(seed, Stream.AUDIT_EXAMPLE)
    m = EXAMPLE_EPISODE_ROWS
    lines = ["t_s,regime,p,v,p_hat,v_hat,e_p,e_v,sigma_p,sigma_v"]
    for episode, regime in enumerate(EXAMPLE_EPISODES):
        rho = EXAMPLE_REGIMES[regime]
        scale = 1.5 if regime == "rain" else 1.0
        sigma_p = scale * rng.uniform(0.2, 0.4, m)
        sigma_v = scale * rng.uniform(0.15, 0.25, m)
        z = rng.standard_normal((2, m))
        e_p = sigma_p * z[0]
        e_v = sigma_v * (rho * z[0] + math.sqrt(1.0 - rho * rho) * z[1])
        speed = rng.uniform(0.5, 1.0)
        t = (episode * m + np.arange(m)) * EXAMPLE_DT
        p = -4.0 + speed * (np.arange(m) * EXAMPLE_DT)
        for i in range(m):
            lines.append(
                f"{t[i]:.1f},{regime},{p[i]:.6f},{speed:.6f},{p[i] + e_p[i]:.6f},"
                f"{speed + e_v[i]:.6f},{e_p[i]:.6f},{e_v[i]:.6f},{sigma_p[i]:.6f},"
                f"{sigma_v[i]:.6f}"
            )
    return "\n".join(lines) + "\n"


def write_example_log(path: Path, seed: int = DEFAULT_SEED, force: bool = False) -> Path:
    """Write `example_log_text(seed)` to `path` atomically (refusing to overwrite)."""
    from sim.io.rundir import atomic_write_text, check_new_output

    path = Path(path)
    if path.is_dir():
        raise UsageError(f"--example: '{path}' is a directory, not a file")
    check_new_output(path, force, "example log")
    try:
        atomic_write_text(path, example_log_text(seed))
    except OSError as exc:
        raise UsageError(f"--example: cannot write '{path}' ({exc.strerror})") from None
    return path


def file_inside(directory: Path, file: Path) -> bool:
    """Whether `file` lies inside `directory` (so replacing the directory would delete it)."""
    try:
        Path(os.path.realpath(file)).relative_to(os.path.realpath(directory))
    except ValueError:
        return False
    return True
