"""Reading a residual log (CSV or Parquet) and checking the columns an audit needs."""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.audit.config import AuditConfig
from sim.errors import UsageError

MIN_ROWS = 10  # fewest complete rows an audit (or a group) accepts [rows]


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


def _header_names(path: Path, fmt: str) -> list[str]:
    """The log's column names (Parquet schema or CSV header line)."""
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            return list(pq.read_schema(path).names)
        except (pa.ArrowException, OSError) as exc:
            raise UsageError(f"FILE: cannot read '{path}' as Parquet: {_first_line(exc)}") from None
    return _csv_header(path)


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
    names = _header_names(path, fmt)
    for col, option in [*numeric.items(), *([(group, "--group-by")] if group else [])]:
        if col not in names:
            raise UsageError(
                f"{option}: column '{col}' is not in '{path}'; available: {_available(names)}"
            )
    try:
        table = _read_columns(path, fmt, needed, numeric, group)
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


def _read_columns(path: Path, fmt: str, needed: list[str], numeric, group: str | None):
    """The pyarrow table of the needed columns (CSV: numbers as float64, the group as text)."""
    import pyarrow as pa

    if fmt == "parquet":
        import pyarrow.parquet as pq

        return pq.read_table(path, columns=needed)
    import pyarrow.csv as pacsv

    types = {c: pa.float64() for c in numeric}
    if group:
        types[group] = pa.string()
    return pacsv.read_csv(
        path,
        convert_options=pacsv.ConvertOptions(include_columns=needed, column_types=types),
    )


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


def _numeric_columns(config: AuditConfig) -> dict[str, str]:
    """The error (or estimate and truth) columns, each mapped to the option naming it."""
    numeric: dict[str, str] = {}
    if config.errors is not None:
        numeric.update({c: "--errors" for c in config.errors})
    else:
        numeric.update({c: "--estimate" for c in config.estimate})
        numeric.update({c: "--truth" for c in config.truth if c not in numeric})
    return numeric


def _sigma_plan(config: AuditConfig, path: Path, fmt: str) -> list[tuple[str, object]]:
    """Per module (source, column or value): ("reported", column), ("declared", sigma) or
    ("fitted", None).

    An entry of --sigmas is a column when the log has one of that name, else "fit", else a
    positive number.
    """
    if config.sigmas is None:
        return [("fitted", None)] * len(config.modules)
    names = _header_names(path, fmt)
    plan: list[tuple[str, object]] = []
    for text in config.sigmas:
        if text in names:
            plan.append(("reported", text))
        elif text.lower() == "fit":
            plan.append(("fitted", None))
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
            plan.append(("declared", value))
    return plan


def _errors_and_sigmas(config: AuditConfig, columns: dict, sigma_plan: list):
    """(errors, sigma), each (n, k): estimate minus truth, and the per-row sigmas (NaN: fit)."""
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
    return errors, sigma


def _count_text(counts: dict[str, int]) -> str:
    return ", ".join(f"{n} {what}" for what, n in counts.items() if n)


def _invalid_rows(config: AuditConfig, table, columns: dict, numeric: dict[str, str], groups):
    """(per row: has an invalid value, one text per column that has some)."""
    bad = np.zeros(table.num_rows, dtype=bool)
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
    return bad, problems


def _check_errors(config: AuditConfig, path: Path, errors: np.ndarray, n_read: int) -> None:
    """Enough complete rows, and no module whose errors are one constant."""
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
    numeric = _numeric_columns(config)
    sigma_plan = _sigma_plan(config, path, fmt)
    for source, column in sigma_plan:
        if source == "reported":
            numeric.setdefault(column, "--sigmas")
    table = _read_table(path, fmt, numeric, config.group_by)
    n_read = table.num_rows
    columns = {c: _float_column(table, c) for c in numeric}
    errors, sigma = _errors_and_sigmas(config, columns, sigma_plan)
    groups, labels = _group_codes(table, config.group_by) if config.group_by else (None, ())
    bad, problems = _invalid_rows(config, table, columns, numeric, groups)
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
    _check_errors(config, path, errors, n_read)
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


def file_inside(directory: Path, file: Path) -> bool:
    """Whether `file` lies inside `directory` (replacing it would delete the log)."""
    try:
        Path(os.path.realpath(file)).relative_to(os.path.realpath(directory))
    except ValueError:
        return False
    return True
