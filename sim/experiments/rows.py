"""Checks of a result row read back from a file: its columns and the kind of each value.

An experiment's `check_row(config, row)` (named in its registry entry) states its columns
with these tests, so that a row that is not one it can write is refused by name.
"""

from __future__ import annotations


def is_count(value) -> bool:
    """A non-negative integer (not a bool)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def is_number(value) -> bool:
    """An int or a float (not a bool)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def is_fraction(value) -> bool:
    """A number in [0, 1]."""
    return is_number(value) and 0.0 <= value <= 1.0


def is_share(value, count: int) -> bool:
    """A fraction of `count` samples, k / count, as `np.mean` of booleans gives it."""
    return is_fraction(value) and round(value * count) / count == value


def row_problem(row: dict, expected: dict[str, tuple]) -> str | None:
    """Why `row` does not have exactly the keys of `expected`, each of the kind that the
    check beside it accepts, or None. A check is (test, what it accepts, nested keys)."""
    if set(row) != set(expected):
        odd = sorted(set(row) ^ set(expected))[0]
        what = "missing" if odd in expected else "not a column of this experiment"
        return f"rows: '{odd}' is {what}"
    for key, (test, what, keys) in expected.items():
        value = row[key]
        if keys is None:
            values = [value]
        elif not isinstance(value, dict) or set(value) != set(keys):
            return f"rows: {key}: expected the keys {', '.join(keys)}"
        else:
            values = list(value.values())
        if not all(test(v) for v in values):
            return f"rows: {key}: expected {what}"
    return None
