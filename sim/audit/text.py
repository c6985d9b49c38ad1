"""Text in the audit's sentences and tables: p-values, percentages, intervals and labels."""

from __future__ import annotations

from sim.errors import shown  # the one escaping function (re-exported for the audit)

__all__ = ["ci_text", "format_p", "p_clause", "pct", "shown"]


def format_p(p: float) -> str:
    """A p-value for people: 3 significant digits, scientific below 1e-4."""
    if p is None or p != p:
        return "n/a"
    if p < 1e-300:
        return "< 1e-300"
    return f"{p:.1e}" if p < 1e-4 else f"{p:.3g}"


def p_clause(p: float) -> str:
    """'p = 0.032' or 'p < 1e-300', for sentences."""
    text = format_p(p)
    return f"p {text}" if text.startswith("<") else f"p = {text}"


def pct(x: float) -> str:
    """A fraction as a percentage with one decimal: '86.5%'."""
    return f"{100.0 * x:.1f}%"


def ci_text(ci) -> str:
    """' [lo, hi]' in percent with one decimal, or '' for a missing interval."""
    if ci is None or ci[0] is None:
        return ""
    return f" [{100.0 * ci[0]:.1f}, {100.0 * ci[1]:.1f}]"
