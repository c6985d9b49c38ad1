"""Sweep files: a grid of one experiment's parameters, checked by that experiment's options.

A sweep file (`runs/*.toml`) names an experiment, fixed `[params]`, a `[grid]` of lists and
optional `[[zip]]` groups of lists that vary together. Grid points are the product of the
axes in order: the `[grid]` keys as written, then any list-valued default that the file
leaves unset (e.g. closed-loop `rho`) or that `[params]` sets to a word for a list
(`interface = "all"`), then the zip groups; the first axis varies slowest. A word for a
list (`all`, `paper` for `interface`, as on the command line) stands for its names where
it is written: in a `[grid]` list, in place; in a zip group, its row is repeated for each
name, the group's other values alike. Keys, kinds, defaults and valid ranges are the
experiment's option table (`OPTIONS` of its module, `sim.experiments.registry`), and each point's
config is built by the experiment's own `config_from`: a sweep accepts exactly what
`composim <experiment>` accepts, one value per grid point. What the file leaves to
defaults is said in `Sweep.notes`, which `run_sweep` writes to stderr.
"""

from __future__ import annotations

import codecs
import errno
import hashlib
import itertools
import json
import math
import operator
import os
import re
import stat
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sim.errors import UsageError
from sim.experiments.parameters import without_defaults_left_out
from sim.experiments.registry import sweepable
from sim.io.rundir import to_toml
from sim.options import INTEGER, NAME, NUMBER, Option

TOP_LEVEL_KEYS = ("experiment", "params", "grid", "zip")


# Each experiment's option table and config builder, of every experiment that sweeps may run
# (`sim.experiments.registry`): the one source of keys and defaults.
EXPERIMENT_OPTIONS = {name: (e.options, e.config_from) for name, e in sweepable().items()}
EXPERIMENTS = tuple(EXPERIMENT_OPTIONS)


def parameters(experiment: str) -> tuple[Option, ...]:
    """The options a sweep file may set for `experiment`, in column order."""
    return tuple(o for o in EXPERIMENT_OPTIONS[experiment][0] if o.sweep)


# Parameters of each experiment and how a sweep file spells their values.
PARAMETERS: dict[str, dict[str, str]] = {
    e: {o.key: o.sweep_kind for o in parameters(e)} for e in EXPERIMENTS
}
# Options the command line takes as lists: a sweep gives them one value per grid point.
CONDITION_PARAMETERS = {e: tuple(o.key for o in parameters(e) if o.condition) for e in EXPERIMENTS}


@dataclass(frozen=True)
class GridPoint:
    """One point of the grid: every parameter resolved, and the experiment's config.

    Attributes:
        index: Position in grid order.
        params: Resolved value of every parameter of the experiment, in column order.
        config: The single-condition config (ClosedLoopConfig, OpenLoopConfig, ...) that
            `composim <experiment>` builds from these values.
    """

    index: int
    params: dict
    config: object


@dataclass(frozen=True)
class Sweep:
    """A checked sweep file.

    Attributes:
        path: The sweep file.
        experiment: A sweepable experiment of the registry (openloop, closedloop, ...).
        resolved: The canonical resolved sweep (every default written): experiment, params,
            grid and zip, as a sweep file would state them.
        axes: Keys of each axis, in grid order (a zip group is one axis of several keys).
        points: The grid points, in grid order.
        notes: Lines for stderr about what the file leaves to defaults (a parameter the
            file does not set that takes the command line's list, a file without [grid]).
    """

    path: Path
    experiment: str
    resolved: dict
    axes: tuple[tuple[str, ...], ...]
    points: tuple[GridPoint, ...]
    notes: tuple[str, ...] = ()

    @property
    def varying(self) -> tuple[str, ...]:
        """Keys of every axis with more than one value, in grid order."""
        return tuple(k for keys in self.axes for k in keys)

    def config_hash(self) -> str:
        """sha256 of the resolved sweep and the composim version (what results depend on)."""
        from sim import __version__

        text = json.dumps({"composim": __version__, "sweep": self.resolved}, sort_keys=False)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    def config_toml(self) -> str:
        """The resolved sweep as a sweep file (re-loading it gives the same sweep)."""
        head = {k: self.resolved[k] for k in ("experiment", "params", "grid")}
        text = to_toml(head)
        for group in self.resolved["zip"]:
            text += "\n[[zip]]\n" + to_toml(group)
        return text


@dataclass(frozen=True)
class _Axis:
    keys: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]  # command-line spellings, one tuple per value
    label: str  # where the file sets it, for messages
    note: str = ""  # how a word such as 'all' was expanded, for messages


MAX_POINTS = 100_000  # grid points a sweep may have unless --max-points says otherwise
PLAN_PROGRESS_POINTS = 10_000  # grids from this size on report progress while planned
PLAN_PROGRESS_INTERVAL_S = 1.0  # [s] between two planning progress lines


def load_sweep(
    path: Path | str,
    *,
    max_points: int = MAX_POINTS,
    log: Callable[[str], None] | None = None,
) -> Sweep:
    """Read and check a sweep file.

    Args:
        max_points: The largest grid accepted; the grid is counted from its axes before any
            point is planned.
        log: Receives progress lines while a grid of PLAN_PROGRESS_POINTS or more is planned.

    Raises:
        UsageError: a missing or malformed file (also: not a regular file, larger than
            SWEEP_FILE_MAX_BYTES, nested too deeply for the parser, a dotted key of more
            than MAX_KEY_PARTS parts), an unknown key, a wrong type, an empty list, zip
            lists of unequal length, a duplicated value, a value the command line would
            refuse, or more than `max_points` grid points; the message names the file and
            the key.
    """
    path = Path(path)
    reader = _SweepReader(str(path), _read_toml(path))
    grid, zipped = reader.grid_axes(), reader.zip_axes()
    # axes in order: the [grid] keys, then the list-valued defaults left unset, then the zips
    axes = grid + reader.default_axes() + zipped
    size = math.prod(len(a.rows) for a in axes)
    if size > max_points:
        raise UsageError(
            f"{reader.name}: the grid has {size:,} grid points, more than --max-points "
            f"{max_points:,} (raise --max-points to run it)"
        )
    planner = _Planner(reader.name, reader.experiment, reader.where)
    points = planner.points(reader.fixed, axes, size, log)
    resolved = _resolve(reader.experiment, points, axes, reader.name)
    return Sweep(
        path=path,
        experiment=reader.experiment,
        resolved=resolved,
        axes=tuple(a.keys for a in axes if len(a.rows) > 1),
        points=tuple(points),
        notes=_notes(reader, size),
    )


def _notes(reader: _SweepReader, size: int) -> tuple[str, ...]:
    """What a sweep file leaves to defaults, said on stderr before the sweep runs: the
    parameters it does not set whose command-line default is a list (each an axis of the
    grid), and a file without [grid] or [[zip]] axes (one grid point, or the axes that
    defaults and [params] words such as interface = "all" make)."""
    taken = [(k, n) for k, n in reader.defaulted if n > 1]
    points = "one grid point" if size == 1 else f"{size:,} grid points"
    defaults = "the command line's default " + ", ".join(f"{k} ({n} values)" for k, n in taken)
    if not reader.grid and not reader.zips:
        words = [
            f"params.{k} = '{reader.params[k].strip()}' ({len(v)} values)"
            for k, v in reader.expanded.items()
            if len(v) > 1
        ]
        sources = ([defaults] if taken else []) + words
        whence = f", from {' and '.join(sources)}" if sources else ""
        return (f"sweep: {reader.name} has no [grid]: {points}{whence}",)
    if taken:
        keys = " and ".join(k for k, _ in taken)
        verb = "is" if len(taken) == 1 else "are"
        return (
            f"sweep: {keys} {verb} not set in {reader.name}: the grid takes {defaults}; {points}",
        )
    return ()


class _SweepReader:
    """The checks of one sweep file, each naming the file and the key it refuses.

    Attributes:
        fixed: key -> command-line spelling of every single-valued parameter.
        where: key -> where the file sets it (for messages).
    """

    def __init__(self, name: str, doc: dict) -> None:
        self.name, self.doc = name, doc
        unknown = [k for k in doc if k not in TOP_LEVEL_KEYS]
        if unknown:
            self.fail(f"unknown key '{unknown[0]}'; valid: {', '.join(TOP_LEVEL_KEYS)}")
        experiment = doc.get("experiment")
        if experiment is None:
            self.fail(f"'experiment' is missing; one of {', '.join(EXPERIMENTS)}")
        if experiment not in EXPERIMENTS:
            self.fail(f"experiment: {_show(experiment)} is not one of {', '.join(EXPERIMENTS)}")
        self.experiment = experiment
        self.kinds = PARAMETERS[experiment]
        self.params = doc.get("params", {})
        self.grid = doc.get("grid", {})
        self.zips = doc.get("zip", [])
        if not isinstance(self.params, dict):
            self.fail("params: expected a table [params]")
        if not isinstance(self.grid, dict):
            self.fail("grid: expected a table [grid]")
        if not isinstance(self.zips, list) or not all(isinstance(g, dict) for g in self.zips):
            self.fail("zip: expected [[zip]] tables")
        self.where: dict[str, str] = {}
        self.fixed: dict[str, str] = {}
        self.expanded: dict[str, tuple[str, ...]] = {}  # params set to a word such as 'all'
        self.defaulted: list[tuple[str, int]] = []  # (key, values) of the defaults taken
        self.words = {  # words for lists of names (interface 'all', 'paper'), per key; each
            # list is made when a word is used (`all` holds the installed plug-ins')
            o.key: o.expand
            for o in parameters(self.experiment)
            if o.expand and o.condition
        }
        for key, value in self.params.items():
            self.claim(key, f"params.{key}")
            text = self.text(key, f"params.{key}", value)
            if self.word(key, text):
                self.expanded[key] = self.expand(key, [text])
            else:
                self.fixed[key] = text

    def fail(self, message: str):
        raise UsageError(f"{self.name}: {message}")

    def claim(self, key: str, label: str) -> None:
        """Record where `key` is set; refuse an unknown key or a key set twice."""
        if key not in self.kinds:
            valid = ", ".join(self.kinds)
            self.fail(f"unknown key '{label}' for experiment '{self.experiment}'; valid: {valid}")
        if key in self.where:
            self.fail(f"'{key}' is set twice ({self.where[key]} and {label})")
        self.where[key] = label

    def text(self, key: str, label: str, value) -> str:
        return _cli_text(self.name, label, self.kinds[key], value)

    def texts(self, key: str, label: str, values) -> list[str]:
        return [self.text(key, label, v) for v in _values(self.name, label, values)]

    def word(self, key: str, text: str) -> bool:
        """Whether `text` is a word that stands for a list of names (interface 'all')."""
        return text.strip() in self.words.get(key, {})

    def expand(self, key: str, texts: list[str]) -> tuple[str, ...]:
        """`texts` with each word replaced by the names it stands for, in place."""
        out: list[str] = []
        for t in texts:
            out.extend(self.words[key][t.strip()] if self.word(key, t) else (t,))
        return tuple(out)

    def note(self, key: str, texts) -> str:
        """What the words among `texts` stand for, for messages ('' when there are none)."""
        used = dict.fromkeys(t.strip() for t in texts if self.word(key, t))
        shown = "; ".join(f"'{w}' stands for {', '.join(self.words[key][w])}" for w in used)
        return f" ({shown})" if shown else ""

    def grid_axes(self) -> list[_Axis]:
        axes = []
        for key, values in self.grid.items():
            label = f"grid.{key}"
            self.claim(key, label)
            texts = self.texts(key, label, values)
            rows = tuple((t,) for t in self.expand(key, texts)) if key in self.words else None
            axes.append(
                _Axis((key,), rows or tuple((t,) for t in texts), label, self.note(key, texts))
            )
        return axes

    def zip_axes(self) -> list[_Axis]:
        axes = []
        for number, group in enumerate(self.zips, start=1):
            label = f"zip#{number}"
            if not group:
                self.fail(f"{label}: the group is empty")
            columns = []
            for key, values in group.items():
                self.claim(key, f"{label}.{key}")
                columns.append(self.texts(key, f"{label}.{key}", values))
            if len({len(c) for c in columns}) > 1:
                sizes = ", ".join(f"{k}: {len(c)}" for k, c in zip(group, columns, strict=True))
                self.fail(f"{label}: the lists have unequal lengths ({sizes})")
            # a word such as 'all' stands for its names at that row: the row is repeated
            # for each name, the group's other values alike
            rows = [
                row
                for written in zip(*columns, strict=True)
                for row in itertools.product(
                    *(
                        self.expand(k, [t]) if k in self.words else (t,)
                        for k, t in zip(group, written, strict=True)
                    )
                )
            ]
            note = "".join(self.note(k, c) for k, c in zip(group, columns, strict=True))
            axes.append(_Axis(tuple(group), tuple(rows), label, note))
        return axes

    def default_axes(self) -> list[_Axis]:
        """An axis for each list-valued default the file leaves unset (e.g. closed-loop rho)
        and for each such parameter that [params] sets to a word such as interface 'all'."""
        axes = []
        defaults = {o.key: o.default for o in EXPERIMENT_OPTIONS[self.experiment][0]}
        for key in CONDITION_PARAMETERS[self.experiment]:
            if key in self.expanded:
                texts, label = list(self.expanded[key]), self.where[key]
                note = self.note(key, [self.params[key]])
            elif key in self.where:
                continue
            else:
                texts = [t.strip() for t in str(defaults[key]).split(",")]
                self.where[key] = label = f"{key} (the command line's default)"
                note = ""
                self.defaulted.append((key, len(texts)))
            if len(texts) == 1:
                self.fixed[key] = texts[0]
            else:
                axes.append(_Axis((key,), tuple((t,) for t in texts), label, note))
        return axes


SWEEP_FILE_MAX_BYTES = 8 << 20  # a sweep file lists axes: a few kB (a long zip: a few MB)
# A sweep file's keys are at most two deep (`params.trials`); tomllib's time and memory grow
# with the square of a dotted key's length (a key 100,000 deep takes tens of GB), so a chain
# of more dotted parts than this is refused before the parse.
MAX_KEY_PARTS = 8
_BASIC = r"""(?:[^"\\\n]++|\\[^\n]?)*+"""  # a basic string's body: no newline
_KEY_PART = r"(?:[A-Za-z0-9_-]++|\"" + _BASIC + r""""|'[^'\n]*+')"""  # bare or quoted
_TOKENS = re.compile(
    # MAX_KEY_PARTS parts each followed by a dot, outside strings and comments
    r"(?P<key>(?<![A-Za-z0-9_-])(?:"
    + _KEY_PART
    + r"[ \t]*+\.[ \t]*+){"
    + str(MAX_KEY_PARTS)
    + "})"
    # strings and comments, skipped whole (a value such as "a.b.c" is not a key)
    + r'''|"""[\s\S]*?"""|'{3}[\s\S]*?'{3}'''
    # a string the line ends before it closes is skipped to the end of the line
    + r'|"'
    + _BASIC
    + r"""(?:"|(?=\n)|\Z)|'[^'\n]*+(?:'|(?=\n)|\Z)|#[^\n]*+"""
)


def _deep_dotted_key(text: str) -> bool:
    """Whether the TOML text has a dotted key (or table name) of more than MAX_KEY_PARTS
    parts; linear in the text (possessive quantifiers: no backtracking into a part)."""
    return any(m.lastgroup == "key" for m in _TOKENS.finditer(text))


def _read_toml(path: Path) -> dict:
    data = _read_sweep_file(path)
    try:
        if data.startswith(codecs.BOM_UTF8):  # written by some editors; not part of the TOML
            data = data[len(codecs.BOM_UTF8) :]
        text = data.decode("utf-8")
        if _deep_dotted_key(text):
            raise UsageError(
                f"{path}: malformed TOML: a dotted key of more than {MAX_KEY_PARTS} parts "
                "(a sweep file's keys are at most two deep, as in params.trials)"
            )
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{path}: malformed TOML: {exc}") from None
    except UnicodeDecodeError:
        raise UsageError(f"{path}: malformed TOML: the file is not UTF-8 text") from None
    except ValueError as exc:  # e.g. an integer of more digits than Python converts (4,300)
        why = "an integer of more digits than Python reads" if "digits" in str(exc) else exc
        raise UsageError(f"{path}: malformed TOML: {why}") from None
    except (RecursionError, MemoryError):
        raise UsageError(
            f"{path}: malformed TOML: arrays or tables nested too deeply for a sweep file"
        ) from None


def _read_sweep_file(path: Path) -> bytes:
    """The bytes of a sweep file: a regular file (through links) of at most
    SWEEP_FILE_MAX_BYTES; refuses anything else in one line saying what it is."""
    try:
        info = os.stat(path)
    except OSError as exc:
        raise UsageError(_unreadable(path, exc)) from None
    if not stat.S_ISREG(info.st_mode):
        kind = "a folder" if stat.S_ISDIR(info.st_mode) else "a FIFO, device or socket"
        raise UsageError(f"sweep file '{path}' is not a file: it is {kind}")
    if info.st_size > SWEEP_FILE_MAX_BYTES:
        raise UsageError(
            f"sweep file '{path}' has {info.st_size:,} bytes, more than a sweep file's "
            f"{SWEEP_FILE_MAX_BYTES:,}"
        )
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        with os.fdopen(fd, "rb") as f:
            if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):  # replaced since the stat
                raise UsageError(f"sweep file '{path}' is not a file: it was replaced")
            data = f.read(SWEEP_FILE_MAX_BYTES + 1)
    except OSError as exc:
        raise UsageError(_unreadable(path, exc)) from None
    if len(data) > SWEEP_FILE_MAX_BYTES:
        raise UsageError(f"sweep file '{path}' is larger than {SWEEP_FILE_MAX_BYTES:,} bytes")
    return data


def _unreadable(path: Path, exc: OSError) -> str:
    """What a path that cannot be opened is: missing, a link to nothing, a loop, ..."""
    if exc.errno == errno.ENOENT:
        if os.path.islink(path):
            target = os.readlink(path)
            return f"sweep file '{path}' is a symbolic link to '{target}', which does not exist"
        return f"sweep file '{path}' does not exist"
    if exc.errno == errno.ELOOP:
        return f"sweep file '{path}' is a symbolic link loop (its links never reach a file)"
    if exc.errno == errno.ENOTDIR:
        return f"sweep file '{path}': a part of the path is not a folder"
    return f"sweep file '{path}': cannot read it ({exc.strerror or exc})"


MAX_INTEGER_BITS = 256  # beyond every option's range; longer integers are not spelt out


def _show(value) -> str:
    if isinstance(value, int) and not isinstance(value, bool) and _too_long(value):
        return f"an integer of {value.bit_length():,} bits"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, bool | int | float):
        return json.dumps(value) if not isinstance(value, float) else repr(value)
    return f"a {type(value).__name__}"


def _too_long(value: int) -> bool:
    """An integer too long to spell (TOML's hexadecimal 0xfff... has no digit limit)."""
    return value.bit_length() > MAX_INTEGER_BITS


def _integer_text(name: str, label: str, value: int) -> str:
    if _too_long(value):
        raise UsageError(
            f"{name}: {label}: an integer of {value.bit_length():,} bits is outside every "
            "valid range"
        )
    return str(value)


def _values(name: str, label: str, values) -> list:
    if not isinstance(values, list):
        raise UsageError(f"{name}: {label}: expected a list of values, got {_show(values)}")
    if not values:
        raise UsageError(f"{name}: {label}: the list is empty")
    return values


def _cli_text(name: str, label: str, kind: str, value) -> str:
    """Check a TOML value's type and spell it as the command line would read it."""

    def wrong(expected: str):
        hint = " (values that vary go in [grid])" if isinstance(value, list) else ""
        raise UsageError(f"{name}: {label}: expected {expected}, got {_show(value)}{hint}")

    if kind == NUMBER:
        if isinstance(value, bool) or not isinstance(value, int | float):
            wrong("a number")
        return repr(value) if isinstance(value, float) else _integer_text(name, label, value)
    if kind == INTEGER:
        if isinstance(value, bool) or not isinstance(value, int):
            wrong("an integer")
        return _integer_text(name, label, value)
    if kind == NAME:
        if not isinstance(value, str):
            wrong("a string")
        if "," in value:
            raise UsageError(
                f"{name}: {label}: '{value}' names more than one value (list them in [grid])"
            )
        return value
    # LEVELS: a list of levels, one level, or the command line's comma-separated spelling
    if isinstance(value, str):
        return value
    if isinstance(value, int | float) and not isinstance(value, bool):
        value = [value]
    ok = isinstance(value, list) and all(
        isinstance(v, str) or (isinstance(v, int | float) and not isinstance(v, bool))
        for v in value
    )
    if not ok:
        raise UsageError(
            f"{name}: {label}: expected a list of levels such as [0.5, 0.95], got {_show(value)}"
        )
    return ",".join(
        repr(v)
        if isinstance(v, float)
        else v
        if isinstance(v, str)
        else _integer_text(name, label, v)
        for v in value
    )


_OPTION = re.compile(r"^--([a-z0-9-]+): (.*)$", re.DOTALL)


class _Planner:
    """The grid points of one sweep, each config built by the experiment's `config_from`.

    Every option's text is parsed once, not once per grid point: a grid point's values are
    the parsed fixed values with each axis's parsed row laid over them (parsed values are
    immutable numbers, names and tuples, so points may share them).
    """

    def __init__(self, name: str, experiment: str, where: dict[str, str]) -> None:
        self.name, self.where = name, where
        self.table, self.build = EXPERIMENT_OPTIONS[experiment]
        self.options = {o.key: o for o in self.table}
        # (key, getter, one value per point, levels) of each parameter, in column order
        self.columns = [
            (o.key, operator.attrgetter(o.attribute), o.condition, o.levels)
            for o in parameters(experiment)
        ]

    def fail(self, exc: UsageError):
        """The option's error, naming where the sweep file sets it."""
        match = _OPTION.match(str(exc))
        if match is None:
            raise UsageError(f"{self.name}: {exc}") from None
        key = match.group(1).replace("-", "_")
        raise UsageError(f"{self.name}: {self.where.get(key, key)}: {match.group(2)}") from None

    def read(self, texts: dict[str, str]) -> dict[str, object]:
        try:
            return {k: self.options[k].read(t) for k, t in texts.items()}
        except UsageError as exc:
            self.fail(exc)

    def points(self, fixed, axes, size: int, log) -> list[GridPoint]:
        base = self.read({o.key: fixed.get(o.key, o.default) for o in self.table})
        rows = [
            [self.read(dict(zip(axis.keys, row, strict=True))) for row in axis.rows]
            for axis in axes
        ]
        report = log if log is not None and size >= PLAN_PROGRESS_POINTS else None
        if report:
            report(f"sweep: planning {size:,} grid points")
        last = time.perf_counter()
        points = []
        for combo in itertools.product(*rows):
            values = dict(base)
            for parsed in combo:
                values.update(parsed)
            try:
                config = self.build(values)
            except UsageError as exc:
                self.fail(exc)
            points.append(GridPoint(len(points), self.parameters(config), config))
            if report and time.perf_counter() - last >= PLAN_PROGRESS_INTERVAL_S:
                last = time.perf_counter()
                report(f"sweep: planned {len(points):,} of {size:,} grid points")
        return points

    def parameters(self, config) -> dict:
        """Every parameter of a single-condition config, resolved, in column order."""
        values = {}
        for key, get, condition, levels in self.columns:
            value = get(config)
            if condition:
                (value,) = value  # one value per grid point (checked by _cli_text for names)
            values[key] = list(value) if levels else value
        return values


def _token(row: tuple) -> str:
    """A comparable spelling of an axis row: -0.0 is the same value as 0.0."""
    return json.dumps([v + 0.0 if isinstance(v, float) else v for v in row])


def _resolve(experiment: str, points: list[GridPoint], axes: list[_Axis], name: str) -> dict:
    """The canonical resolved sweep; refuses an axis that lists a value twice."""
    axis_keys = {k for a in axes if len(a.rows) > 1 for k in a.keys}
    first = points[0].params
    params = {k: v for k, v in first.items() if k not in axis_keys}
    # resolved values of each axis row, read off the points (row-major product)
    stride = 1
    strides = []
    for axis in reversed(axes):
        strides.append(stride)
        stride *= len(axis.rows)
    strides.reverse()
    grid: dict[str, list] = {}
    zips: list[dict[str, list]] = []
    for axis, s in zip(axes, strides, strict=True):
        if len(axis.rows) == 1:
            params.update({k: first[k] for k in axis.keys})
            continue
        rows = [tuple(points[i * s].params[k] for k in axis.keys) for i in range(len(axis.rows))]
        seen: dict[str, int] = {}
        for i, row in enumerate(rows):
            token = _token(row)
            if token in seen:
                shown = ", ".join(_show(v) for v in row)
                raise UsageError(
                    f"{name}: {axis.label}: {shown} is listed more than once{axis.note}"
                )
            seen[token] = i
        columns = {k: [r[j] for r in rows] for j, k in enumerate(axis.keys)}
        if axis.label.startswith("zip#"):
            zips.append(columns)
        else:
            grid.update(columns)
    params = without_defaults_left_out(
        {k: params[k] for k in PARAMETERS[experiment] if k in params}
    )
    return {"experiment": experiment, "params": params, "grid": grid, "zip": zips}
