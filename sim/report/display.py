"""How the report writes names and values: interfaces, ρ, percentages and ± intervals."""

from __future__ import annotations

DISPLAY = {
    "independence": "Independence",
    "empirical": "Empirical",
    "oracle": "Oracle",
    "robust": "Robust",
}


def display_name(interface: str) -> str:
    """The paper's name of an interface ("Oracle"; "Budget (ρ̄ = 0.5)" for budget:0.5)."""
    if interface.startswith("budget:"):
        return f"Budget (ρ̄ = {interface.split(':', 1)[1]})"
    return DISPLAY.get(interface, interface)


def fmt_rho(rho: float) -> str:
    """ρ as the paper prints it: one decimal, signed, with a true minus ("−0.9", "0.0")."""
    if rho == 0:
        return "0.0"
    return f"{rho:+.1f}".replace("-", "−")


def pct(fraction: float) -> str:
    """A fraction in percent with two decimals, without the sign: 0.95 -> "95.00"."""
    return f"{100 * fraction:.2f}"


def plus_minus(value: float, se: float, digits: int) -> str:
    """A value and its standard error with `digits` decimals: "12.3 ± 0.4"."""
    return f"{value:.{digits}f} ± {se:.{digits}f}"
