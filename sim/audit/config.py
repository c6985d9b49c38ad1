"""What `composim audit` is asked to do: its options, checked into an AuditConfig.

Beside the options, the fixed choices of the audit's method that every step shares.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sim import options as opt
from sim.errors import UsageError
from sim.model.randomness import DEFAULT_SEED

DEFAULT_LEVELS = "0.5,0.8,0.9,0.95"
CONFIDENCE = 0.95  # confidence of every interval the audit reports
SIGNIFICANCE = 0.05  # level of the dependence and homogeneity decisions
TOLERANCE_PROBABILITY = 0.90  # the small-sample warning's target P(within tolerance)

# The magnitudes the audit computes with. Its composed variances are products of up to six
# factors (weights, sigmas, standardised errors), summed over rows; with every value the
# log or the options give inside SMALLEST..LARGEST, every intermediate stays within about
# 1e-250..1e250, far inside the doubles' 1e-308..1e308, so no square overflows to inf or
# underflows to 0. Outside it a log is refused (the column and this range named), never
# audited into NaN.
SMALLEST = 1e-30  # floor of every |sigma| and |nonzero weight|, and of a module's largest |error|
LARGEST = 1e30  # largest |value| of any column the audit reads, and of any weight or sigma
MAGNITUDE_RANGE = f"{SMALLEST:g} to {LARGEST:g}"  # the range as messages write it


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
        return target_level(self.levels)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["weights"] = [list(w) for w in self.weights]
        return d


def target_level(levels) -> str:
    """Of the levels as written, 0.95 when listed, else the highest."""
    values = [float(x) for x in levels]
    if 0.95 in values:
        return levels[values.index(0.95)]
    return levels[int(np.argmax(values))]


def _column_name(text: str) -> str:
    return text


def _columns(option: str, text: str) -> tuple[str, ...]:
    return opt.name_list(option, text, _column_name)


def _module_columns(errors, estimate, truth):
    """(modules, error columns, estimate columns, truth columns) from the three options."""
    if estimate is None and truth is None:
        error_cols = _columns("--errors", errors if errors is not None else "e_p,e_v")
        return error_cols, error_cols, None, None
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
    return est, None, est, tru


def in_magnitude_range(value: float, zero: bool = False) -> bool:
    """Whether |value| lies in SMALLEST..LARGEST (or is 0, when `zero` allows it)."""
    return (zero and value == 0) or SMALLEST <= abs(value) <= LARGEST


def _check_magnitude(option: str, text: str, value: float, zero: bool) -> None:
    if not in_magnitude_range(value, zero):
        what = "0 or a magnitude" if zero else "a magnitude"
        raise UsageError(
            f"{option}: {text} is outside the audit's range ({what} from {MAGNITUDE_RANGE})"
        )


def _sigma_texts(sigmas: str | None, modules) -> tuple[str, ...] | None:
    """Per module the --sigmas entry as written, or None (fit every module).

    'fit' alone fits every module. Entries may repeat: two modules may declare one sigma or
    read one column.
    """
    if sigmas is None:
        return None
    texts = tuple(t.strip() for t in sigmas.split(",")) if sigmas.strip() else ()
    if any(t == "" for t in texts):
        raise UsageError(f"--sigmas: '{sigmas}' is not a comma-separated list of entries")
    if len(texts) == 1 and texts[0].lower() == "fit":
        return ("fit",) * len(modules)
    if len(texts) != len(modules):
        entries = "entry" if len(texts) == 1 else "entries"
        raise UsageError(
            f"--sigmas: {len(texts)} {entries} for {len(modules)} modules "
            f"({', '.join(modules)}); give a column, a number or 'fit' for each, or 'fit' alone"
        )
    return texts


def _weight_vectors(texts: list[str], k: int, modules) -> tuple[tuple[float, ...], ...]:
    vectors = []
    for text in texts:
        for part in str(text).split(";"):
            entries = [t.strip() for t in part.split(",")]
            if not part.strip() or any(t == "" for t in entries):
                raise UsageError(f"--weights: '{text}' is not a list of numbers W,W,... per ';'")
            w = tuple(opt.number("--weights", t) for t in entries)
            for t, x in zip(entries, w, strict=True):
                _check_magnitude("--weights", t, x, zero=True)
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


def _compositions(horizon: str | None, weights: list[str] | None, modules):
    """(horizons or None, weight vectors): --weights, else e1 + h e2 per --horizon."""
    k = len(modules)
    if weights:
        if horizon is not None:
            raise UsageError("--horizon: give either --horizon (two modules) or --weights")
        return None, _weight_vectors(weights, k, modules)
    if k != 2 and horizon is None:
        raise UsageError(
            f"--weights: {k} modules need --weights W,W,... (the composed error "
            "sum w_i e_i); --horizon composes two"
        )
    if k != 2:
        raise UsageError(f"--horizon: composes two modules (e1 + h e2), got {k}; use --weights")
    horizons, texts = opt.number_list("--horizon", horizon if horizon is not None else "3.0")
    for t, h in zip(texts, horizons, strict=True):
        _check_magnitude("--horizon", t, h, zero=True)
    return horizons, tuple((1.0, h) for h in horizons)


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

    The options are checked in the order of the arguments, so the first bad one is named.

    Raises:
        UsageError: one line naming the option and what is wrong with it.
    """
    modules, error_cols, est, tru = _module_columns(errors, estimate, truth)
    if len(modules) < 2:
        option = "--errors" if error_cols is not None else "--estimate"
        raise UsageError(f"{option}: an audit composes at least two modules, got {len(modules)}")
    sigma_texts = _sigma_texts(sigmas, modules)
    horizons, vectors = _compositions(horizon, weights, modules)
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
