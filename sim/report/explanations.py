"""Why a paper number differs from ours: a one-line reason from computed categories.

Categories, tried in order: the paper's arithmetic (a closed form that the paper
misprints), a different calibration draw (the empirical interface depends on its
calibration samples, which the SE of the test sample does not cover), Monte Carlo error
(within 3 SE of the difference), else unexplained.
"""

from __future__ import annotations

import itertools
import math

from sim.report.results import Results, discordant_se, same_value
from sim.report.verdicts import Z95, Comparison, Estimate, Verdict, decimals_of

CLOSED_LOOP_SUITES = ("closed_loop", "closed_loop_sensitivity")


def explain(c: Comparison, R: Results, numbers: dict) -> tuple[str, str]:
    """A one-line reason for a difference, from computed categories.

    Args:
        c: A comparison whose verdicts do not all agree.
        R: Our results.
        numbers: The paper's numbers.

    Returns:
        (category, reason): the category is "not compared", "paper's arithmetic",
        "calibration draw", "Monte Carlo" or "unexplained".
    """
    if not c.estimates:
        return "not compared", "composim does not compute this quantity"
    i = c.worst
    e, v = c.estimates[i], c.verdicts[i]
    if e.kind == "exact":
        return "paper's arithmetic", _arithmetic_reason(c, e, numbers)
    interface = c.spec.get("interface")
    rho = c.spec.get("rho")
    if interface == "empirical" and rho is not None and c.suite in ("open_loop", "closed_loop"):
        found = _calibration_draw(c, v, R, numbers, rho)
        if found is not None:
            return "calibration draw", found
    if v.z <= 3.0:
        return (
            "Monte Carlo",
            f"Monte Carlo: {v.z:.1f} SE of the difference "
            f"(ours {v.difference:+.{decimals_of(c.printed) + 1}f}){_seeds_note(c, v, numbers)}",
        )
    return (
        "unexplained",
        f"not Monte Carlo error ({v.z:.1f} SE of the difference): the paper's protocol or "
        "implementation differs from ours here",
    )


def _arithmetic_reason(c: Comparison, e: Estimate, numbers: dict) -> str:
    """A closed form the paper prints otherwise than its stated constants give."""
    p = numbers["protocol"]
    return (
        f"paper's arithmetic: Eq. 5 gives {e.value:.{decimals_of(c.printed)}f} with the "
        f"stated constants (σp = {p['sigma_p']:.2f} m, σv = {p['sigma_v']:.2f} m/s, "
        f"H = {p['horizon']:g} s; exact value {e.value:.4f})"
    )


def _seeds_note(c: Comparison, v: Verdict, numbers: dict) -> str:
    """How far apart the paper's own two seeds are on a closed-loop number, if it states both.

    The paper reports the closed loop at its default alpha twice (Table I and Appendix A,
    different seeds): their gap is a measure of its Monte Carlo error.
    """
    if c.suite not in CLOSED_LOOP_SUITES or c.quantity not in ("collisions_per_10k", "stop_steps"):
        return ""
    alpha = c.spec.get("alpha") or numbers["protocol"]["alpha"]
    if not same_value(alpha, numbers["protocol"]["alpha"]):
        return ""
    rho, interface = c.spec.get("rho"), c.spec.get("interface")
    a = _table1_value(numbers, rho, interface, c.quantity)
    b = _sensitivity_value(numbers, rho, interface, c.quantity, alpha)
    if a is None or b is None:
        return ""
    k = abs(a - b) / v.se_difference if v.se_difference > 0 else math.inf
    return (
        f"; the paper's own two seeds (Table I, Appendix A) give {a:g} and "
        f"{b:g} here, {k:.1f} SE apart"
    )


def _table1_value(numbers: dict, rho, interface, quantity):
    for row in numbers["table1"]:
        if same_value(row["rho"], rho) and row["interface"] == interface:
            return row[quantity]
    return None


def _sensitivity_value(numbers: dict, rho, interface, quantity, alpha):
    for c in numbers["claim"]:
        if (
            c["suite"] == "closed_loop_sensitivity"
            and c["quantity"] == quantity
            and same_value(c.get("rho"), rho)
            and c.get("interface") == interface
            and same_value(c.get("alpha"), alpha)
        ):
            return c["value"]
    return None


# ----------------------------------------------------------------------------- calibration draw


def _calibration_draw(c: Comparison, v: Verdict, R: Results, numbers: dict, rho) -> str | None:
    """The reason for an empirical difference if its own calibration draw explains it.

    The empirical interface's composed variance is fitted on its own calibration samples,
    which differ between the paper's run and ours; no test-sample SE covers that. Computed
    checks: coverage, the draw-to-draw s.d. of the coverage (exact chi2 law); other
    open-loop metrics, our samples' metric at the paper's implied variance (the variance
    response); closed-loop metrics, whether the paper's oracle (which has no calibration
    draw) agrees with ours once the two runs' empirical-minus-oracle gaps are set aside.
    """
    spread = R.doc["empirical_calibration_spread"]
    ours = R.openloop(rho, "empirical")["variance"] / _true_variance(R, rho) - 1.0
    paper_cov = _table1_value(numbers, rho, "empirical", "future_coverage")
    theirs = None if paper_cov is None else _variance_offset_from_coverage(paper_cov / 100, 0.95)
    head = (
        f"different calibration draw (empirical depends on its {spread['n_cal']:,} calibration "
        f"samples): ours fits the composed variance {ours:+.1%} off the truth"
    )
    if theirs is not None:
        head += f", the paper's {theirs:+.1%} (from its {paper_cov:.2f}% coverage)"
    if c.quantity == "future_coverage":
        return _coverage_draw(head, v, spread)
    if c.suite == "open_loop" and theirs is not None:
        return _open_loop_draw(head, c, v, R, rho, theirs)
    if c.suite == "closed_loop":
        return _closed_loop_draw(head, c, v, R, numbers, rho)
    return None


def _coverage_draw(head: str, v: Verdict, spread: dict) -> str | None:
    """Coverage: within 1.96 s.d. of two independent draws (the test SE added)?"""
    sd = 100 * spread["coverage_sd"]
    k = abs(v.difference) / math.hypot(v.se_difference, math.sqrt(2) * sd)
    if k <= Z95:
        return (
            f"{head}; the draw-to-draw s.d. of the coverage is {sd:.2f} pp and the "
            f"difference is {k:.1f} s.d. of two draws"
        )
    return None


def _open_loop_draw(head, c: Comparison, v: Verdict, R: Results, rho, theirs) -> str | None:
    """Another open-loop metric: do our samples give the paper's at its implied variance?"""
    predicted = _response_at(R, rho, c.quantity, 1.0 + theirs)
    if predicted is not None and abs(predicted - c.paper) <= v.tolerance:
        d = decimals_of(c.printed) + 1
        return (
            f"{head}; with the paper's variance our samples give {predicted:.{d}f} "
            f"(paper {c.printed})"
        )
    return None


def _closed_loop_draw(head, c: Comparison, v: Verdict, R: Results, numbers, rho) -> str | None:
    """A closed-loop metric: do the oracles agree once both empirical-oracle gaps are removed?"""
    paper_gap = _gap(numbers, rho, c.quantity)
    if paper_gap is None:
        return None
    get = R.collisions if c.quantity == "collisions_per_10k" else R.stops
    ours_gap = get("closedloop", rho, "empirical")[0] - get("closedloop", rho, "oracle")[0]
    ours_value = c.paper + v.difference
    oracle_part = (c.paper - paper_gap) - (ours_value - ours_gap)  # paper's - our oracle
    if not abs(oracle_part) <= v.tolerance:  # (written so that a NaN is no explanation)
        return None
    k = R.contrast("closedloop", rho, "empirical")
    if c.quantity == "stop_steps":
        gap_se = k["stop_steps_difference_se"]
    else:
        gap_se = 1e4 * discordant_se(k) / R.trials
    d = decimals_of(c.printed) + 1
    return (
        f"{head}; empirical − oracle is {paper_gap:+.{d}f} in the paper and "
        f"{ours_gap:+.{d}f} ± {gap_se:.{d}f} (paired SE) here, while the oracles "
        "(no calibration draw) agree within Monte Carlo error, so the difference lies "
        "in the empirical interface (not checked that the paper's implied variance "
        "would produce the paper's gap)"
    )


def _gap(numbers: dict, rho, quantity: str) -> float | None:
    """The paper's empirical minus oracle on a Table I quantity."""
    a = _table1_value(numbers, rho, "empirical", quantity)
    b = _table1_value(numbers, rho, "oracle", quantity)
    return None if a is None or b is None else a - b


def _true_variance(R: Results, rho: float) -> float:
    """The true composed variance at the open-loop horizon [m^2]."""
    ol = R.config["openloop"]
    sp, sv, h = ol["sigma_p"], ol["sigma_v"], ol["horizon"][0]
    return sp * sp + h * h * sv * sv + 2 * h * rho * sp * sv


def _variance_offset_from_coverage(coverage: float, level: float) -> float:
    """Composed-variance ratio - 1 implied by a coverage under a Gaussian law (Eq. 5 inverted)."""
    from scipy.special import ndtri

    z = float(ndtri(0.5 * (1 + level)))
    return (float(ndtri(0.5 * (1 + coverage))) / z) ** 2 - 1.0


def _response_at(R: Results, rho: float, quantity: str, ratio: float) -> float | None:
    """Our open-loop metric for a Gaussian interface with variance ratio `ratio` (interpolated
    linearly in the ratio on the same samples; None outside the computed range)."""
    rows = sorted(
        (r for r in R.doc.get("variance_response", []) if same_value(r["rho"], rho)),
        key=lambda r: r["ratio"],
    )
    for a, b in itertools.pairwise(rows):
        if a["ratio"] <= ratio <= b["ratio"]:
            w = (ratio - a["ratio"]) / (b["ratio"] - a["ratio"])
            return (1 - w) * a[quantity] + w * b[quantity]
    return None
