"""Options declared once: name, type, default, valid range and help, read by every front end.

Each experiment states its parameters as a table of `Option`s. The command line builds its
parser from the table, the sweep-file checker takes its keys, kinds and defaults from it,
and the experiment's config builder reads the values it parses. A bad value is refused with
one line naming the option (`UsageError`).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from sim.errors import UsageError

# How a sweep file spells a value of each kind.
NUMBER, INTEGER, NAME, LEVELS = "number", "integer", "name", "levels"


def _number(option: str, text: str, kind=float):
    try:
        value = kind(text)
    except (TypeError, ValueError):
        what = "an integer" if kind is int else "a number"
        raise UsageError(f"{option}: '{text}' is not {what}") from None
    if kind is float and not math.isfinite(value):
        raise UsageError(f"{option}: '{text}' is not a finite number")
    return value


def _bound(x) -> str:
    """A range bound as a message shows it: `g` (1e+09) where that is its exact value,
    else every digit (2**63 - 1 is 9223372036854775807, not 9.22337e+18)."""
    short = f"{x:g}"
    if float(short) == x:
        return short
    return str(x) if isinstance(x, int) else repr(float(x))


def valid_range(lo=None, hi=None, lo_open=False, hi_open=False) -> str:
    """A range as messages show it: ``[0, 1)``, ``(0, inf)``."""
    left = "(" if lo_open or lo is None else "["  # an infinite end is never in the range
    right = ")" if hi_open or hi is None else "]"
    lo_s = "-inf" if lo is None else _bound(lo)
    hi_s = "inf" if hi is None else _bound(hi)
    return f"{left}{lo_s}, {hi_s}{right}"


def in_range(value, lo=None, hi=None, lo_open=False, hi_open=False) -> bool:
    return not (
        (lo is not None and (value <= lo if lo_open else value < lo))
        or (hi is not None and (value >= hi if hi_open else value > hi))
    )


def _check_range(option, value, lo, hi, lo_open, hi_open, text):
    if not in_range(value, lo, hi, lo_open, hi_open):
        shown = valid_range(lo, hi, lo_open, hi_open)
        raise UsageError(f"{option}: {text} is outside the valid range {shown}")


def check_value(
    where: str, value, *, kind=float, lo=None, hi=None, lo_open=False, hi_open=False, why=""
):
    """Refuse a field of a config made in Python that the options would refuse.

    Raises:
        ValueError: naming `where` (``CrossingScenario.dt``) and the valid range: a value
            that is not a finite number (an integer for `kind` int) or outside the range
            (`why` says where a bound comes from).
    """
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ValueError(f"{where}: {value!r} is not an integer")
    elif isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{where}: {value!r} is not a finite number")
    if not in_range(value, lo, hi, lo_open, hi_open):
        shown = valid_range(lo, hi, lo_open, hi_open)
        raise ValueError(f"{where}: {value!r} is outside the valid range {shown}{why}")


def check_fields(config, table: Sequence[Option]) -> None:
    """Check every numeric field of `config` that an option of `table` sets against that
    option's kind and range (each value of a list), as the command line checks its text.

    A config is made per grid point of a sweep, so plain ints and floats in range pass on
    a fast path; anything else goes through `check_value`, which names what is wrong.

    Raises:
        ValueError: naming the config's class, the field and its valid range.
    """
    for attribute, many, kind, lo, hi, lo_open, hi_open in _field_checks(table):
        value = getattr(config, attribute)
        if many:
            if not isinstance(value, tuple | list) or not value:
                where = f"{type(config).__name__}.{attribute}"
                raise ValueError(f"{where}: expected a non-empty tuple, got {value!r}")
            values = value
        else:
            values = (value,)
        for v in values:
            t = type(v)
            ok = (t is int or (t is float and kind is float and v - v == 0.0)) and (
                (lo is None or (v > lo if lo_open else v >= lo))
                and (hi is None or (v < hi if hi_open else v <= hi))
            )
            if not ok:
                where = f"{type(config).__name__}.{attribute}"
                rng = dict(lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open)
                check_value(where, v, kind=kind, **rng)


_FIELD_CHECKS: dict[int, tuple] = {}


def _field_checks(table: Sequence[Option]) -> tuple:
    """(attribute, many, kind, lo, hi, lo_open, hi_open) of each numeric plain field."""
    key = id(table)
    cached = _FIELD_CHECKS.get(key)
    if cached is None or cached[0] is not table:
        checks = tuple(
            (o.attribute, o.many, o.kind, o.lo, o.hi, o.lo_open, o.hi_open)
            for o in table
            if o.kind is not str and not o.levels and "." not in o.attribute
        )
        cached = _FIELD_CHECKS[key] = (table, checks)
    return cached[1]


def number(option, text, *, lo=None, hi=None, lo_open=False, hi_open=False, kind=float):
    """Parse one number and check it against its valid range."""
    value = _number(option, str(text).strip(), kind)
    _check_range(option, value, lo, hi, lo_open, hi_open, str(text).strip())
    return value


def number_list(option, text, *, lo=None, hi=None, lo_open=False, hi_open=False, kind=float):
    """Parse a comma-separated list of numbers, each in range, with no duplicates.

    Returns:
        (values, texts): the numbers and their spellings as given.
    """
    texts = [t.strip() for t in str(text).split(",")]
    if not text or not str(text).strip() or any(t == "" for t in texts):
        raise UsageError(f"{option}: '{text}' is not a comma-separated list of numbers")
    values = [
        number(option, t, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, kind=kind) for t in texts
    ]
    if len(set(values)) != len(values):
        dup = next(t for t, v in zip(texts, values, strict=True) if values.count(v) > 1)
        raise UsageError(f"{option}: '{dup}' is listed more than once")
    return tuple(values), tuple(texts)


def name_list(option, text, parse):
    """Parse a comma-separated list of names, each checked (and canonicalised) by `parse`."""
    texts = [t.strip() for t in str(text).split(",")]
    if not str(text).strip() or any(t == "" for t in texts):
        raise UsageError(f"{option}: '{text}' is not a comma-separated list of names")
    names = []
    for t in texts:
        try:
            names.append(parse(t))
        except ValueError as exc:
            raise UsageError(f"{option}: {exc}") from None
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise UsageError(f"{option}: '{dup}' is listed more than once")
    return tuple(names)


class Words(Mapping):
    """Words that stand for lists of names, each list made when the word is read (so that
    it holds the installed plug-ins' names, and may refuse while one is broken).

    Args:
        words: Word -> a function giving its list.
    """

    def __init__(self, words: dict[str, Callable[[], tuple]]) -> None:
        self._words = dict(words)

    def __getitem__(self, word: str) -> tuple:
        return self._words[word]()

    def __contains__(self, word: object) -> bool:  # without making the list
        return word in self._words

    def __iter__(self):
        return iter(self._words)

    def __len__(self) -> int:
        return len(self._words)


@dataclass(frozen=True)
class Option:
    """One parameter of an experiment, as every front end sees it.

    Attributes:
        key: The name in configs and sweep files (``sigma_p``); the command line writes it
            ``--sigma-p``.
        default: The default as the command line spells it.
        help: One line for ``--help`` (or a function giving it, when it names what is
            registered: made when the help is shown, after the plug-ins are found).
        kind: float, int or str (a name checked by `parse`).
        many: A comma-separated list on the command line (a sweep gives one value per grid
            point unless `levels`).
        levels: A list of levels kept as written (``0.5,0.95``); a sweep sets it as a whole.
        lo, hi, lo_open, hi_open: The valid range of a number.
        parse: For names: text -> canonical name, raising ValueError when invalid.
        field: The config attribute holding the resolved value (default: `key`).
        sweep: Whether a sweep file may set it (False for how a run is done, not what).
        expand: Words that stand for a list of names (``all``).
    """

    key: str
    default: str
    help: str | Callable[[], str]
    kind: type = float
    many: bool = False
    levels: bool = False
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    parse: Callable[[str], object] | None = None
    field: str | None = None
    sweep: bool = True
    expand: Mapping[str, tuple] | None = None

    @property
    def help_text(self) -> str:
        """The line for ``--help``."""
        return self.help() if callable(self.help) else self.help

    @property
    def flag(self) -> str:
        """The command-line spelling, ``--sigma-p``."""
        return "--" + self.key.replace("_", "-")

    @property
    def sweep_kind(self) -> str:
        """How a sweep file gives one value: number, integer, name or levels."""
        if self.levels:
            return LEVELS
        return {float: NUMBER, int: INTEGER, str: NAME}[self.kind]

    @property
    def condition(self) -> bool:
        """A list on the command line that a sweep varies one value per grid point."""
        return self.many and not self.levels

    @property
    def attribute(self) -> str:
        return self.field or self.key

    def read(self, text: str):
        """The checked value of `text`: a number, a name, or a tuple of them when `many`.

        Levels are returned as their spellings (tuple of str), as results key them.

        Raises:
            UsageError: one line naming the option.
        """
        rng = dict(lo=self.lo, hi=self.hi, lo_open=self.lo_open, hi_open=self.hi_open)
        if self.kind is str:
            if self.expand and str(text).strip() in self.expand:
                return tuple(self.expand[str(text).strip()])
            if self.many:
                return name_list(self.flag, text, self.parse)
            try:
                return self.parse(str(text).strip()) if self.parse else str(text).strip()
            except ValueError as exc:
                raise UsageError(f"{self.flag}: {exc}") from None
        if self.levels:
            return number_list(self.flag, text, kind=self.kind, **rng)[1]
        if self.many:
            return number_list(self.flag, text, kind=self.kind, **rng)[0]
        return number(self.flag, text, kind=self.kind, **rng)

    @property
    def value(self):
        """The parsed default (for dataclass defaults: one source for every default)."""
        return self.read(self.default)

    def with_default(self, default: str, help: str | None = None) -> Option:
        """The same option with another default (and help), for one command."""
        from dataclasses import replace

        return replace(self, default=default, help=self.help if help is None else help)


OptionTable = Sequence[Option]


def read_all(table: OptionTable, texts: Mapping[str, str]) -> dict[str, object]:
    """Parse every option of `table` from its text (its default when absent), in table order."""
    return {o.key: o.read(texts.get(o.key, o.default)) for o in table}


def defaults(table: OptionTable) -> dict[str, str]:
    """The default text of every option of `table`."""
    return {o.key: o.default for o in table}


def config_fields(table: OptionTable, values: Mapping[str, object]) -> dict[str, object]:
    """Config keyword arguments of the options that map to a plain config field."""
    return {o.attribute: values[o.key] for o in table if "." not in o.attribute}
