"""Parsing and checking of command-line values: one clear message per bad input."""

from __future__ import annotations

import math


class UsageError(Exception):
    """Bad input from the user: reported as one line and exit status 2."""


def _number(option: str, text: str, kind=float):
    try:
        value = kind(text)
    except (TypeError, ValueError):
        what = "an integer" if kind is int else "a number"
        raise UsageError(f"{option}: '{text}' is not {what}") from None
    if kind is float and not math.isfinite(value):
        raise UsageError(f"{option}: '{text}' is not a finite number")
    return value


def _check_range(option, value, lo, hi, lo_open, hi_open, text):
    bad = (lo is not None and (value <= lo if lo_open else value < lo)) or (
        hi is not None and (value >= hi if hi_open else value > hi)
    )
    if bad:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        raise UsageError(f"{option}: {text} is outside the valid range {left}{lo_s}, {hi_s}{right}")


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
