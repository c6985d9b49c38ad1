"""Every number the paper states beside our estimate of it, with a verdict and a reason.

`compare_all` walks the paper's Table I and the numbers of its text; `estimates_for`
finds our estimate (or estimates, for a claim over many settings) of each quantity.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from sim.report.display import fmt_rho
from sim.report.explanations import explain
from sim.report.numbers import PAPER_N
from sim.report.results import Results, level_key
from sim.report.verdicts import Comparison, Estimate, half_unit_of, verdict
from sim.stats.metrics import binomial_se

# The columns of the paper's Table I, with the suite each comes from.
TABLE1_QUANTITIES = (
    ("future_coverage", "open_loop"),
    ("nll", "open_loop"),
    ("brier", "open_loop"),
    ("ece", "open_loop"),
    ("collisions_per_10k", "closed_loop"),
    ("stop_steps", "closed_loop"),
)
MODULES = ("position", "velocity")  # the two estimator modules, as the results name them


def compare_all(results: dict, numbers: dict) -> list[Comparison]:
    """Every number of the paper beside ours, with its verdict and (if it differs) a reason."""
    R = Results(results)
    out = [
        _compare_table1(R, row, quantity, suite, numbers)
        for row in numbers["table1"]
        for quantity, suite in TABLE1_QUANTITIES
    ]
    out += [_compare_claim(R, claim) for claim in numbers["claim"]]
    for c in out:
        if not c.agrees:
            c.category, c.reason = explain(c, R, numbers)
    return out


def _compare_table1(R: Results, row: dict, quantity: str, suite: str, numbers: dict) -> Comparison:
    """One column of one Table I row against ours."""
    spec = {
        "rho": row["rho"],
        "interface": row["interface"],
        "suite": suite,
        "alpha": numbers["protocol"]["alpha"] if suite == "closed_loop" else None,
        "level": numbers["protocol"]["headline_level"],
    }
    return _compare(
        R,
        source="Table I",
        quantity=quantity,
        printed=f"{row[quantity]:.{numbers['table1_decimals'][quantity]}f}",
        paper=row[quantity],
        relation="eq",
        spec=spec,
        line=row.get("line"),
    )


def _compare_claim(R: Results, claim: dict) -> Comparison:
    """One number of the paper's text against ours."""
    return _compare(
        R,
        source=claim["id"],
        quantity=claim["quantity"],
        printed=claim.get("printed", str(claim["value"])),
        paper=claim["value"],
        relation=claim["relation"],
        spec=claim,
        rendered=claim.get("rendered", True),
        line=claim.get("line"),
    )


def _compare(R, *, source, quantity, printed, paper, relation, spec, rendered=True, line=None):
    """One paper number against our estimates of it; no estimates if we do not compute it."""
    suite = spec.get("suite", "open_loop")
    try:
        estimates = estimates_for(quantity, spec, R)
    except (KeyError, StopIteration):
        estimates = []
    n_paper = PAPER_N.get(suite)
    half = half_unit_of(printed)
    verdicts = [verdict(paper, half, e, relation, n_paper) for e in estimates]
    return Comparison(
        source=source,
        where=where(spec.get("rho"), spec.get("interface"), spec.get("alpha"))
        or spec.get("scope", ""),
        quantity=quantity,
        printed=printed,
        paper=paper,
        relation=relation,
        suite=suite,
        spec=spec,
        estimates=estimates,
        verdicts=verdicts,
        rendered=rendered,
        line=line,
    )


def where(rho, interface, alpha=None) -> str:
    """A setting as the report names it: "ρ = +0.9, oracle, α = 0.05" (None parts left out)."""
    parts = []
    if rho is not None:
        parts.append(f"ρ = {fmt_rho(rho)}")
    if interface is not None:
        parts.append(interface)
    if alpha is not None:
        parts.append(f"α = {alpha:g}")
    return ", ".join(parts)


# ----------------------------------------------------------------------------- our estimates


def estimates_for(quantity: str, spec: dict, R: Results) -> list[Estimate]:
    """Our estimates of a paper quantity (one, or several for a claim over many settings).

    Args:
        quantity: The quantity's key, e.g. "future_coverage" (see `ESTIMATORS`).
        spec: The Table I row or claim: its rho, interface, suite, alpha, level, n_cal.
        R: Our results.

    Raises:
        KeyError: for a quantity composim does not compute.
        StopIteration: for a setting our results do not hold.
    """
    return ESTIMATORS[quantity](quantity, spec, R)


def _suite_key(spec: dict) -> str:
    """The results document's closed-loop suite of a paper suite."""
    suite = spec.get("suite", "open_loop")
    return "sensitivity" if suite == "closed_loop_sensitivity" else "closedloop"


def _future_coverage(quantity: str, spec: dict, R: Results) -> list[Estimate]:
    """Monte Carlo coverage of the composed interval at the claim's level [%]."""
    rho, name = spec.get("rho"), spec.get("interface")
    p, se = R.coverage(rho, name, spec.get("level", 0.95))
    return [Estimate(where(rho, name), 100 * p, 100 * se, "proportion", R.samples, 100)]


def _analytic_coverage(quantity: str, spec: dict, R: Results) -> list[Estimate]:
    """Eq. 5's coverage of the independence interval [%] (a closed form)."""
    rho, name = spec.get("rho"), spec.get("interface")
    row = R.analytic(rho)
    return [Estimate(where(rho, name), 100 * row["coverage"], 0.0, "exact")]


def _score(quantity: str, spec: dict, R: Results) -> list[Estimate]:
    """An open-loop score: NLL [nats], Brier or ECE."""
    rho, name = spec.get("rho"), spec.get("interface")
    value, se = R.score(quantity, rho, name)
    return [Estimate(where(rho, name), value, se, "mean", R.samples)]


def _closed_loop(quantity: str, spec: dict, R: Results) -> list[Estimate]:
    """Collisions per 10k trials, or mean stop steps, of one condition."""
    rho, name = spec.get("rho"), spec.get("interface")
    row = R.closed(_suite_key(spec), rho, name, spec.get("alpha"))
    label = where(rho, name, row["alpha"])
    if quantity == "collisions_per_10k":
        return [
            Estimate(
                label,
                row["collisions_per_10k"],
                row["collisions_per_10k_se"],
                "proportion",
                row["trials"],
                1e4,
            )
        ]
    return [
        Estimate(label, row["mean_stop_steps"], row["mean_stop_steps_se"], "mean", row["trials"])
    ]


def _contrast(quantity: str, spec: dict, R: Results) -> list[Estimate]:
    """A paired difference or ratio against the reference interface, on matched trials."""
    rho, name, alpha = spec.get("rho"), spec.get("interface"), spec.get("alpha")
    c = R.contrast(_suite_key(spec), rho, name, alpha)
    label = f"{where(rho, name, c['alpha'])} vs {c['reference']}"
    n = R.closed(_suite_key(spec), rho, name, alpha)["trials"]
    if quantity == "stop_steps_difference":
        return [
            Estimate(label, c["stop_steps_difference"], c["stop_steps_difference_se"], "mean", n)
        ]
    # no ratio without a reference collision
    ratio, se = c["collision_ratio"], c["collision_ratio_se"]
    return [
        Estimate(
            label,
            math.nan if ratio is None else ratio,
            math.nan if se is None else se,
            "mean",
            n,
        )
    ]


def _component_coverage(quantity: str, spec: dict, R: Results) -> list[Estimate]:
    """Each module's own coverage at every rho."""
    out = []
    for rho in R.rho:
        comp = R.components(rho)
        for module in MODULES:
            p = comp[module][level_key(comp[module], spec.get("level", 0.95))]
            out.append(
                Estimate(
                    f"ρ = {fmt_rho(rho)}, {module}",
                    100 * p,
                    100 * binomial_se(p, R.samples),
                    "proportion",
                    R.samples,
                    100,
                )
            )
    return out


def _max_deviation(quantity: str, spec: dict, R: Results) -> list[Estimate]:
    """The largest |coverage - nominal| of the modules (or of the oracle) over every rho."""
    level = spec.get("level", 0.95)
    values = []
    for rho in R.rho:
        if quantity == "oracle_coverage_max_deviation":
            values.append((R.coverage(rho, "oracle", level)[0], f"ρ = {fmt_rho(rho)}, oracle"))
        else:
            comp = R.components(rho)
            for module in MODULES:
                key = level_key(comp[module], level)
                values.append((comp[module][key], f"ρ = {fmt_rho(rho)}, {module}"))
    p, label = max(values, key=lambda v: abs(v[0] - level))
    se = 100 * binomial_se(level, R.samples)
    return [
        Estimate(f"max over {len(values)}: {label}", 100 * abs(p - level), se, "mean", R.samples)
    ]


def _fraction_within_tolerance(quantity: str, spec: dict, R: Results) -> list[Estimate]:
    """The finite-calibration fraction at the claim's n_cal, for every rho of that study."""
    out = []
    for rho in R.config["calibration"]["rho"]:
        row = R.calibration(rho, spec["n_cal"])
        out.append(
            Estimate(
                f"ρ = {fmt_rho(rho)}, n_cal = {spec['n_cal']}",
                100 * row["fraction_within_tolerance"],
                100 * row["fraction_within_tolerance_se"],
                "proportion",
                row["reps"],
                100,
            )
        )
    return out


Estimator = Callable[[str, dict, Results], list[Estimate]]
# Our estimates of each quantity the paper states; a quantity not listed is not compared.
ESTIMATORS: dict[str, Estimator] = {
    "future_coverage": _future_coverage,
    "analytic_coverage": _analytic_coverage,
    "nll": _score,
    "brier": _score,
    "ece": _score,
    "collisions_per_10k": _closed_loop,
    "stop_steps": _closed_loop,
    "stop_steps_difference": _contrast,
    "collision_ratio": _contrast,
    "component_coverage": _component_coverage,
    "component_coverage_max_deviation": _max_deviation,
    "oracle_coverage_max_deviation": _max_deviation,
    "fraction_within_tolerance": _fraction_within_tolerance,
}
