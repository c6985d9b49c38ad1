"""Rendering result rows as a table for people, JSON or CSV."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Sequence

LIST_FORMS = ("columns", "joined")  # how `flatten` writes a list: see its docstring


def flatten(row: dict, prefix: str = "", *, lists: str = "joined") -> dict:
    """One flat record of a row: every cell a single value, for CSV and Parquet.

    Nested dicts become prefixed keys: {"coverage": {"0.95": x}} -> {"coverage_0.95": x}.

    Args:
        row: A result row (JSON-like: dicts, lists, scalars).
        prefix: Put before every key.
        lists: "columns": a list becomes one column per element, numbered from 0
            ({"rho_ci": [a, b]} -> rho_ci_0, rho_ci_1; a matrix -> name_0_0, name_0_1, ...),
            so that every cell holds one value (tidy CSV); an empty list is one empty cell.
            "joined": the elements' text joined by spaces in one cell, as the paper's
            pinned results files hold them.

    Returns:
        Column name -> value, in the row's order.
    """
    if lists not in LIST_FORMS:
        raise ValueError(f"lists: '{lists}' is not one of {', '.join(LIST_FORMS)}")
    out = {}
    for key, value in row.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}_", lists=lists))
        elif isinstance(value, list | tuple) and lists == "joined":
            out[name] = " ".join(str(v) for v in value)
        elif isinstance(value, list | tuple):
            elements = {str(i): v for i, v in enumerate(value)}
            out.update(flatten(elements, f"{name}_", lists=lists) if value else {name: None})
        else:
            out[name] = value
    return out


def to_json(document: dict) -> str:
    """Deterministic JSON (insertion order, full float precision); NaN becomes null."""

    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(document), indent=2, allow_nan=False) + "\n"


def to_csv(rows: Sequence[dict], *, lists: str = "joined") -> str:
    """One CSV line per row, nested values flattened; columns in first-seen order.

    Args:
        rows: The result rows.
        lists: How a list is written (`flatten`): "columns" for tidy CSV, one value per
            cell, as every command writes; "joined" keeps the form of the pinned results
            files of the paper (the default, for them).
    """
    flat = [flatten(r, lists=lists) for r in rows]
    columns: list[str] = []
    for r in flat:
        columns.extend(k for k in r if k not in columns)
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(flat)
    return buffer.getvalue()


Column = tuple[str, Callable[[dict], object]]


def percent(x: float) -> str:
    return f"{100.0 * x:.2f}%"


def fixed(digits: int) -> Callable[[float], str]:
    return lambda x: f"{x:.{digits}f}"


def to_table(rows: Sequence[dict], columns: Sequence[Column]) -> str:
    """An aligned plain-text table: text columns left-aligned, numbers right-aligned."""
    cells = [[h for h, _ in columns]]
    for r in rows:
        cells.append([str(f(r)) for _, f in columns])
    widths = [max(len(row[i]) for row in cells) for i in range(len(columns))]

    def is_text(i):
        return all(not _numeric(row[i]) for row in cells[1:])

    text_cols = [is_text(i) for i in range(len(columns))]
    lines = []
    for n, row in enumerate(cells):
        parts = [
            c.ljust(widths[i]) if text_cols[i] else c.rjust(widths[i]) for i, c in enumerate(row)
        ]
        lines.append("  ".join(parts).rstrip())
        if n == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines) + "\n"


def _numeric(text: str) -> bool:
    try:
        float(text.rstrip("%"))
    except ValueError:
        return False
    return True


MARKDOWN_ALIGN = {"l": ":---", "r": "---:", "c": ":---:"}  # column alignment -> rule cell


def markdown_table(header: Sequence[str], align: str, rows: Sequence[Sequence[str]]) -> str:
    """A GitHub-flavoured Markdown table, one line per row, ending in a newline.

    Args:
        header: The column titles, written as given.
        align: One letter per column: "l" left, "r" right, "c" centred.
        rows: The body cells, already formatted; a "|" inside a cell is escaped.

    Returns:
        The table's text.
    """
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(MARKDOWN_ALIGN[a] for a in align) + "|",
    ]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"
