"""Reading a residual log (CSV or Parquet) and checking the columns an audit needs."""

from __future__ import annotations

import csv
import hashlib
import io
import math
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.audit.config import (
    LARGEST,
    MAGNITUDE_RANGE,
    SMALLEST,
    AuditConfig,
    in_magnitude_range,
)
from sim.errors import UsageError

MIN_ROWS = 10  # fewest complete rows an audit (or a group) accepts [rows]
MAX_PIPE_BYTES = 1 << 31  # most bytes read from a pipe, which is held in memory [bytes]
# The longest CSV header line, its terminator (and a byte-order mark) included [bytes]:
# pyarrow's CSV block, which must hold the whole header line
HEADER_MAX_BYTES = 1 << 20
_LINE_END = re.compile(rb"\r\n|\r|\n")
FIFO_WAIT = 2.0  # how long a FIFO that no writer has opened is waited for [s]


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
        sha256: SHA-256 of the bytes read from a pipe (which cannot be read again), or None
            for a regular file.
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
    sha256: str | None = None

    @property
    def n(self) -> int:
        return self.errors.shape[0]


@dataclass(frozen=True)
class _Source:
    """Where a log's bytes are: a regular file, read by path, or a pipe, read once.

    Attributes:
        path: The path as given (for messages).
        data: The bytes of a pipe or FIFO, or None for a regular file.
    """

    path: Path
    data: bytes | None = None

    def binary(self):
        """A binary file object at the start of the log."""
        return open(self.path, "rb") if self.data is None else io.BytesIO(self.data)

    def arrow(self):
        """What pyarrow reads: the path, or a buffer of the pipe's bytes."""
        if self.data is None:
            return self.path
        import pyarrow as pa

        return pa.BufferReader(self.data)


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISCHR, "character device"),
        (stat.S_ISBLK, "block device"),
        (stat.S_ISSOCK, "socket"),
    ):
        if test(mode):
            return name
    return "special file"


def _read_pipe(path: Path) -> bytes:
    """Every byte of a pipe or FIFO, read once (its header cannot be read twice).

    The FIFO is opened without blocking, so that one no writer has opened gives one line
    after FIFO_WAIT instead of a hang; a writer that is connected is read to its end.
    """
    import select

    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise UsageError(f"FILE: cannot read '{path}' ({exc.strerror})") from None
    try:
        try:
            first = os.read(fd, 1 << 16)
        except BlockingIOError:  # a writer is connected and has not written yet
            first = None
        if first == b"":  # no writer yet: wait a little for one to connect and write
            if not select.select([fd], [], [], FIFO_WAIT)[0]:
                raise UsageError(
                    f"FILE: '{path}' is a pipe or FIFO that gave no data within "
                    f"{FIFO_WAIT:g} s (nothing writes to it)"
                )
            first = None
        os.set_blocking(fd, True)
        chunks = [first] if first else []
        total = len(first or b"")
        while chunk := os.read(fd, 1 << 20):
            total += len(chunk)
            if total > MAX_PIPE_BYTES:
                raise UsageError(
                    f"FILE: the pipe '{path}' gives more than {MAX_PIPE_BYTES >> 30} GiB; "
                    "write the log to a file and audit that"
                )
            chunks.append(chunk)
    except OSError as exc:
        raise UsageError(f"FILE: cannot read '{path}' ({exc.strerror})") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if not data:
        raise UsageError(f"FILE: '{path}' is a pipe or FIFO that gave no data")
    return data


def _open_log(path: Path) -> _Source:
    """The log at `path`: a regular file, or a pipe or FIFO (read once, into memory).

    Raises:
        UsageError: a missing, unreadable or empty file, a directory, a device or a socket.
    """
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        raise UsageError(f"FILE: '{path}' does not exist") from None
    except OSError as exc:
        raise UsageError(f"FILE: cannot read '{path}' ({exc.strerror})") from None
    if stat.S_ISDIR(mode):
        raise UsageError(f"FILE: '{path}' is a directory, not a log file")
    if stat.S_ISFIFO(mode):
        return _Source(path, _read_pipe(path))
    if not stat.S_ISREG(mode):
        raise UsageError(f"FILE: '{path}' is a {_kind(mode)}, not a log file")
    try:
        with open(path, "rb") as f:
            head = f.read(1)
    except OSError as exc:
        raise UsageError(f"FILE: cannot read '{path}' ({exc.strerror})") from None
    if not head:
        raise UsageError(f"FILE: '{path}' is empty")
    return _Source(path)


def _file_format(source: _Source) -> str:
    if source.path.suffix.lower() in (".parquet", ".pq"):
        return "parquet"
    with source.binary() as f:
        return "parquet" if f.read(4) == b"PAR1" else "csv"


def _first_line(message: str) -> str:
    lines = [s.strip() for s in str(message).splitlines() if s.strip()]
    return lines[0] if lines else type(message).__name__


def _header_line(source: _Source) -> bytes:
    """The CSV's first line as bytes, its terminator included (a byte-order mark too).

    Raises:
        UsageError: the line is longer than HEADER_MAX_BYTES.
    """
    with source.binary() as f:
        head = f.read(HEADER_MAX_BYTES + 2)  # + 2: a "\r\n" just at the limit
    end = _LINE_END.search(head)
    line = head[: end.end()] if end else head
    if len(line) > HEADER_MAX_BYTES:
        raise UsageError(
            f"FILE: the header line of '{source.path}' is longer than "
            f"{HEADER_MAX_BYTES >> 20} MiB, the most the audit reads: is it a CSV log? (keep "
            "the columns the audit reads, or shorten their names)"
        )
    return line


def _csv_header(source: _Source) -> list[str]:
    path = source.path
    try:
        # utf-8-sig: a byte-order mark (spreadsheet exports) is not part of the first name,
        # as for pyarrow, which reads the data
        line = _header_line(source).decode("utf-8-sig")
    except UnicodeDecodeError:
        raise UsageError(f"FILE: '{path}' is neither Parquet nor UTF-8 CSV") from None
    if "\x00" in line:
        raise UsageError(f"FILE: '{path}' is neither Parquet nor CSV (binary content)")
    if not line.endswith(("\n", "\r")):  # a file of one line: a quote it leaves open shows
        line += "\n"
    try:
        names = next(csv.reader([line]), [])
    except csv.Error as exc:
        if "field larger than field limit" in str(exc):
            raise UsageError(
                f"FILE: the header line of '{path}' holds a column name longer than "
                f"{csv.field_size_limit()} characters: is it a CSV log?"
            ) from None
        raise UsageError(f"FILE: cannot read the header line of '{path}' as CSV ({exc})") from None
    if any("\n" in n or "\r" in n for n in names):
        raise UsageError(
            f"FILE: the header line of '{path}' ends inside a quoted column name (a quote left "
            "open, or a line break in a name); column names are one line"
        )
    names = [n.strip() for n in names]
    if not names or all(n == "" for n in names):
        raise UsageError(f"FILE: '{path}' has no header line of column names")
    _check_separator(path, names)
    return names


def _header_names(source: _Source, fmt: str) -> list[str]:
    """The log's column names (Parquet schema or CSV header line)."""
    if fmt == "parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            return list(pq.read_schema(source.arrow()).names)
        except (pa.ArrowException, OSError) as exc:
            raise UsageError(
                f"FILE: cannot read '{source.path}' as Parquet: {_first_line(exc)}"
            ) from None
    return _csv_header(source)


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


def _is_number_type(t) -> bool:
    import pyarrow as pa

    return (
        pa.types.is_integer(t)
        or pa.types.is_floating(t)
        or pa.types.is_decimal(t)
        or pa.types.is_null(t)
    )


def _read_table(source: _Source, fmt: str, numeric: dict[str, str], group: str | None):
    """Read the needed columns; `numeric` maps column -> option that asked for it."""
    import pyarrow as pa

    path = source.path
    if group is not None and group in numeric:
        raise UsageError(
            f"--group-by: column '{group}' is audited as numbers ({numeric[group]}); group by "
            "a column that labels the rows (a regime, a run)"
        )
    needed = list(dict.fromkeys([*numeric, *([group] if group else [])]))
    names = _header_names(source, fmt)
    asked = [*numeric.items(), *([(group, "--group-by")] if group else [])]
    for col, option in asked:
        if col not in names:
            raise UsageError(
                f"{option}: column '{col}' is not in '{path}'; available: {_available(names)}"
            )
    for col, option in asked:
        _check_unique(path, names, col, option)
    try:
        table = _read_columns(source, fmt, needed, numeric, group, names)
    except pa.ArrowInvalid as exc:
        if fmt == "csv" and "invalid UTF8" in str(exc):
            raise UsageError(f"FILE: '{path}' is neither Parquet nor UTF-8 CSV") from None
        if fmt == "csv" and "conversion error" in str(exc):
            _diagnose_csv_numbers(source, numeric, names)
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
        if not _is_number_type(t):
            found = _first_non_numeric(table.column(col).to_pylist())
            where = f": data row {found[0] + 1} holds '{found[1]}'" if found else ""
            raise UsageError(f"{option}: column '{col}' is not numeric (type {t}){where}")
    return table


SEPARATORS = {";": "';'", "\t": "tabs", "|": "'|'"}  # what a log not comma-separated may use


def _check_separator(path: Path, names: list[str]) -> None:
    """Refuse a CSV whose header is one column holding another separator (a spreadsheet
    export with ';', a tab-separated log), saying so: the audit reads commas only (and a
    log of one column is never audited: it composes at least two)."""
    if len(names) != 1:
        return
    for sep, said in SEPARATORS.items():
        if sep in names[0]:
            raise UsageError(
                f"FILE: '{path}' seems to be separated by {said}, not commas: its header is "
                f"the one column '{names[0]}'; the audit reads comma-separated CSV (write the "
                "log with ',' between values and '.' as the decimal point)"
            )


def _check_unique(path: Path, names: list[str], col: str, option: str) -> None:
    """Refuse a column the audit reads that the log holds more than once (which one?)."""
    places = [i + 1 for i, n in enumerate(names) if n == col]
    if len(places) > 1:
        shown = ", ".join(str(i) for i in places[:5]) + (", ..." if len(places) > 5 else "")
        raise UsageError(
            f"{option}: column '{col}' appears {len(places)} times in '{path}' (columns "
            f"{shown}): the audit cannot tell which one to read; rename the others"
        )


def _csv_read_options(names: list[str]):
    """pyarrow reads the data under the header names as composim parsed them (stripped of
    spaces, as the options' names are), skipping the header line."""
    import pyarrow.csv as pacsv

    return pacsv.ReadOptions(column_names=names, skip_rows=1)


def _csv_null_values() -> list[str]:
    """pyarrow's spellings of a missing CSV value, less those of NaN: a literal 'nan' is
    read as NaN and counted as NaN, not as missing."""
    import pyarrow.csv as pacsv

    return [v for v in pacsv.ConvertOptions().null_values if v.lower().lstrip("-") != "nan"]


def _read_columns(source: _Source, fmt: str, needed: list[str], numeric, group, names):
    """The pyarrow table of the needed columns (CSV: numbers as float64, the group as text)."""
    import pyarrow as pa

    if fmt == "parquet":
        import pyarrow.parquet as pq

        return pq.read_table(source.arrow(), columns=needed)
    import pyarrow.csv as pacsv

    types = {c: pa.float64() for c in numeric}
    if group:
        types[group] = pa.string()
    return pacsv.read_csv(
        source.arrow(),
        read_options=_csv_read_options(names),
        convert_options=pacsv.ConvertOptions(
            include_columns=needed, column_types=types, null_values=_csv_null_values()
        ),
    )


def _diagnose_csv_numbers(source: _Source, numeric: dict[str, str], names: list[str]) -> None:
    """Name the first non-numeric value of a numeric CSV column (the slow path of errors)."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    try:
        table = pacsv.read_csv(
            source.arrow(),
            read_options=_csv_read_options(names),
            convert_options=pacsv.ConvertOptions(
                include_columns=list(numeric),
                column_types={c: pa.string() for c in numeric},
                null_values=_csv_null_values(),
                strings_can_be_null=True,
            ),
        )
    except pa.ArrowInvalid as exc:  # bytes that are no text: no value to name
        if "invalid UTF8" in str(exc):
            raise UsageError(f"FILE: '{source.path}' is neither Parquet nor UTF-8 CSV") from None
        return
    for col, option in numeric.items():
        found = _first_non_numeric(table.column(col).to_pylist())
        if found is not None:
            raise UsageError(
                f"{option}: column '{col}' is not numeric: data row {found[0] + 1} "
                f"holds '{found[1]}'"
            )


def _as_doubles(column) -> np.ndarray:
    import pyarrow as pa
    import pyarrow.compute as pc

    # unsafe: an integer beyond 2^53 (or a decimal) becomes the nearest double, as a
    # double's arithmetic would round it anyway
    doubles = pc.cast(column, pa.float64(), safe=False)
    return np.asarray(doubles.to_numpy(zero_copy_only=False), dtype=float)


def _float_column(table, col: str) -> np.ndarray:
    return _as_doubles(table.column(col))


def _group_text(column, col: str):
    """The group column as text, or one line saying why its values cannot be labels."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if pa.types.is_string(column.type):
        return column
    try:
        return pc.cast(column, pa.string())
    except pa.ArrowInvalid:
        # binary values that are not UTF-8: labels are text, in tables and JSON alike
        for i, v in enumerate(column.to_pylist()):
            if isinstance(v, bytes):
                try:
                    v.decode("utf-8")
                except UnicodeDecodeError:
                    raise UsageError(
                        f"--group-by: column '{col}' holds bytes that are not UTF-8 text "
                        f"(data row {i + 1}); group labels are text"
                    ) from None
        raise UsageError(f"--group-by: column '{col}' cannot be read as text labels") from None
    except (pa.ArrowNotImplementedError, pa.ArrowTypeError):
        raise UsageError(
            f"--group-by: column '{col}' (type {column.type}) cannot label groups; group "
            "labels are text, numbers, booleans or dates"
        ) from None


def _group_codes(table, col: str) -> tuple[np.ndarray, tuple[str, ...]]:
    """Per row the index of its group label (-1 where missing), and the labels in order.

    Labels are the column's values as text, ordered numerically when they all are numbers.
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    column = _group_text(table.column(col), col)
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


def _sigma_plan(config: AuditConfig, source: _Source, fmt: str) -> list[tuple[str, object]]:
    """Per module (source, column or value): ("reported", column), ("declared", sigma) or
    ("fitted", None).

    An entry of --sigmas is a column when the log has one of that name, else "fit", else a
    positive number.
    """
    if config.sigmas is None:
        return [("fitted", None)] * len(config.modules)
    names = _header_names(source, fmt)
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
                    f"--sigmas: '{text}' is not a column of '{source.path}', a number or "
                    f"'fit'; available columns: {_available(names)}"
                ) from None
            if not (math.isfinite(value) and value > 0):
                raise UsageError(f"--sigmas: {text} is not a positive finite sigma")
            if not in_magnitude_range(value):
                raise UsageError(
                    f"--sigmas: {text} is outside the audit's range (a magnitude from "
                    f"{MAGNITUDE_RANGE})"
                )
            plan.append(("declared", value))
    return plan


def _difference(table, columns: dict, estimate: str, truth: str) -> np.ndarray:
    """estimate - truth: formed in integers when both columns hold integers (exact beyond
    2^53, where doubles would round both and lose the error), then as doubles."""
    import pyarrow as pa
    import pyarrow.compute as pc

    a, b = table.column(estimate), table.column(truth)
    if pa.types.is_integer(a.type) and pa.types.is_integer(b.type):
        exact = pa.decimal128(20, 0)  # holds every int64 and uint64 value
        return _as_doubles(pc.subtract(pc.cast(a, exact), pc.cast(b, exact)))
    return columns[estimate] - columns[truth]


def _errors_and_sigmas(config: AuditConfig, table, columns: dict, sigma_plan: list):
    """(errors, sigma), each (n, k): estimate minus truth, and the per-row sigmas (NaN: fit)."""
    if config.errors is not None:
        errors = np.stack([columns[c] for c in config.errors], axis=1)
    else:
        errors = np.stack(
            [
                _difference(table, columns, e, t)
                for e, t in zip(config.estimate, config.truth, strict=True)
            ],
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


def _out_of_range(col: str, option: str, x: np.ndarray, is_sigma: bool) -> tuple[int, int]:
    """(values beyond LARGEST, sigmas below SMALLEST) of one column; a column that holds
    no usable value inside the range is refused as a whole (its units, not a few rows)."""
    with np.errstate(invalid="ignore"):
        usable = np.isfinite(x) & (x > 0) if is_sigma else np.isfinite(x)
        large = usable & (np.abs(x) > LARGEST)
        small = usable & (x < SMALLEST) if is_sigma else np.zeros_like(usable)
    out = large | small
    if out.any() and not (usable & ~out).any():
        extreme = np.max(np.abs(x[large])) if large.any() else np.min(x[small])
        side = "up to" if large.any() else "down to"
        what = "sigmas" if is_sigma else "values"
        raise UsageError(
            f"{option}: column '{col}' holds {what} {side} {extreme:.3g} in magnitude, outside "
            f"the audit's range {MAGNITUDE_RANGE}: rescale it (other units)"
        )
    return int(np.count_nonzero(large)), int(np.count_nonzero(small))


def _invalid_rows(config: AuditConfig, table, columns: dict, numeric: dict[str, str], groups):
    """(per row: has an invalid value, one text per column that has some)."""
    bad = np.zeros(table.num_rows, dtype=bool)
    problems = []
    for col in numeric:
        x = columns[col]
        is_sigma = numeric[col] == "--sigmas" and col not in (config.errors or ())
        missing = int(table.column(col).null_count)
        nan = int(np.count_nonzero(np.isnan(x))) - missing
        inf = int(np.count_nonzero(np.isinf(x)))
        large, small = _out_of_range(col, numeric[col], x, is_sigma)
        nonpositive = 0
        with np.errstate(invalid="ignore"):
            if is_sigma:
                not_positive = x <= 0
                nonpositive = int(np.count_nonzero(not_positive))
                bad |= x < SMALLEST  # the non-positive ones too
            bad |= ~np.isfinite(x) | (np.abs(x) > LARGEST)
        text = _count_text(
            {
                "missing": missing,
                "NaN": nan,
                "infinite": inf,
                f"beyond {LARGEST:g}": large,
                "non-positive sigma": nonpositive,
                f"sigma below {SMALLEST:g}": small,
            }
        )
        if text:
            problems.append(f"{col}: {text}")
    if groups is not None:
        missing_groups = groups < 0
        if missing_groups.any():
            bad |= missing_groups
            problems.append(f"{config.group_by}: {int(missing_groups.sum())} missing")
    return bad, problems


def too_small(errors: np.ndarray) -> list[int]:
    """The modules (column indices) whose largest |error| is below SMALLEST."""
    return [i for i in range(errors.shape[1]) if not np.max(np.abs(errors[:, i])) >= SMALLEST]


def _error_name(config: AuditConfig, i: int) -> str:
    if config.errors is not None:
        return f"column '{config.modules[i]}'"
    return f"errors {config.estimate[i]} - {config.truth[i]}"


def _check_errors(config: AuditConfig, path: Path, errors: np.ndarray, n_read: int) -> None:
    """Enough complete rows, no module whose errors are one constant or all below SMALLEST."""
    if errors.shape[0] < MIN_ROWS:
        raise UsageError(
            f"FILE: '{path}' has {errors.shape[0]} complete rows (of {n_read}); "
            f"the audit needs at least {MIN_ROWS}"
        )
    for i in range(len(config.modules)):
        if np.all(errors[:, i] == errors[0, i]):
            raise UsageError(
                f"FILE: {_error_name(config, i)} is constant (every complete row holds "
                f"{errors[0, i]:g}): it carries no error information"
            )
    for i in too_small(errors):
        option = "--errors" if config.errors is not None else "--estimate"
        largest = float(np.max(np.abs(errors[:, i])))
        raise UsageError(
            f"{option}: {_error_name(config, i)} holds errors no larger than {largest:.3g} in "
            f"magnitude, below the audit's range {MAGNITUDE_RANGE}: rescale it (other units)"
        )


def load_log(config: AuditConfig) -> AuditLog:
    """Read and check the columns of `config.file` (the file is only read, never written).

    A regular file is read by path; a pipe or FIFO (`composim audit <(zcat log.csv.gz)`)
    is read once, into memory.

    Raises:
        UsageError: missing or unreadable file, a directory, device or socket, missing or
            non-numeric columns, missing or non-finite values (unless drop_missing),
            values outside the audit's magnitude range, fewer than MIN_ROWS complete rows,
            constant error columns.
    """
    path = Path(config.file)
    source = _open_log(path)
    fmt = _file_format(source)
    numeric = _numeric_columns(config)
    sigma_plan = _sigma_plan(config, source, fmt)
    for kind, column in sigma_plan:
        if kind == "reported":
            numeric.setdefault(column, "--sigmas")
    table = _read_table(source, fmt, numeric, config.group_by)
    n_read = table.num_rows
    columns = {c: _float_column(table, c) for c in numeric}
    errors, sigma = _errors_and_sigmas(config, table, columns, sigma_plan)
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
        sha256=None if source.data is None else hashlib.sha256(source.data).hexdigest(),
    )


def file_inside(directory: Path, file: Path) -> bool:
    """Whether `file` lies inside `directory` (replacing it would delete the log)."""
    try:
        Path(os.path.realpath(file)).relative_to(os.path.realpath(directory))
    except ValueError:
        return False
    return True
