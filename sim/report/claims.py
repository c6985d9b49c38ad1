"""The paper's qualitative claims, each checked on our results by a named rule.

A rule is a function of the results (`Results`) that returns (holds, our numbers in one
line), registered with `@rule` under the claim's id; `QUALITATIVE` keeps the order of
definition. `check_qualitative` runs the rule of every claim the paper makes.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

from sim.report.display import fmt_rho, pct
from sim.report.results import Results, discordant_se, same_value
from sim.report.verdicts import Z95
from sim.stats.metrics import binomial_se

QualitativeRule = Callable[[Results], tuple[bool, str]]
QUALITATIVE: dict[str, QualitativeRule] = {}  # claim id -> its rule


def rule(claim_id: str) -> Callable[[QualitativeRule], QualitativeRule]:
    """Register the decorated function as the rule of the qualitative claim `claim_id`."""

    def register(fn: QualitativeRule) -> QualitativeRule:
        QUALITATIVE[claim_id] = fn
        return fn

    return register


def check_qualitative(results: dict, numbers: dict) -> list[dict]:
    """Each qualitative claim of the paper checked on our results: yes/no and our numbers.

    Args:
        results: Our results document.
        numbers: The paper's numbers; their `qualitative` list names the claims.

    Returns:
        One dict per claim: the claim's entries plus `holds` (True, False, or None when
        no rule checks it) and `ours` (our numbers in one line).
    """
    R = Results(results)
    out = []
    for q in numbers["qualitative"]:
        fn = QUALITATIVE.get(q["id"])
        if fn is None:
            out.append({**q, "holds": None, "ours": "no rule in sim/report/claims.py"})
            continue
        holds, ours = fn(R)
        out.append({**q, "holds": bool(holds), "ours": ours})
    return out


def _paper(R: Results) -> list[str]:
    """The paper's interfaces (no extensions)."""
    return list(R.interfaces)


def _alphas(R: Results) -> list[float]:
    """The alphas of the threshold-sensitivity suite."""
    return list(R.config["sensitivity"]["alpha"])


def _at_most(R: Results, suite: str, rho: float, name: str, alpha=None) -> tuple[bool, float]:
    """Collisions of `name` <= the oracle's, up to Monte Carlo error (paired on matched trials).

    Returns:
        (holds, z of the excess a - b of the collision counts; see `discordant_se`).
    """
    c = R.contrast(suite, rho, name, alpha)
    z = (c["collisions"] - c["reference_collisions"]) / discordant_se(c)
    return z <= Z95, z


def _independence_above_oracle(
    R: Results, get, rho: float, what: str, digits: int
) -> tuple[bool, str]:
    """Independence above the oracle at `rho` at every alpha of the sensitivity suite.

    Args:
        R: Our results.
        get: `R.collisions` or `R.stops`.
        rho: The dependence at which the ordering is claimed.
        what: The quantity's name in the text ("collisions", "stop steps").
        digits: Decimals of the values in the text.

    Returns:
        (holds, both values at every alpha).
    """
    pairs = [
        (
            a,
            get("sensitivity", rho, "independence", a)[0],
            get("sensitivity", rho, "oracle", a)[0],
        )
        for a in _alphas(R)
    ]
    values = ", ".join(f"α = {a:g}: {i:.{digits}f} vs {o:.{digits}f}" for a, i, o in pairs)
    return (
        all(i > o for _, i, o in pairs),
        f"independence vs oracle {what} at ρ = {fmt_rho(rho)}: {values}",
    )


# ----------------------------------------------------------------------------- the rules


@rule("component_marginals_invariant_in_rho")
def component_marginals_invariant_in_rho(R: Results) -> tuple[bool, str]:
    """Each module's own coverage is nominal at every rho and level, up to Monte Carlo error."""
    worst_z, worst_95 = 0.0, 0.0
    for rho in R.rho:
        comp = R.components(rho)
        for module in ("position", "velocity"):
            for lv, p in comp[module].items():
                se = binomial_se(float(lv), R.samples)
                worst_z = max(worst_z, abs(p - float(lv)) / se)
                if same_value(float(lv), 0.95):
                    worst_95 = max(worst_95, abs(p - 0.95))
    se95 = binomial_se(0.95, R.samples)
    ok = worst_z <= 3.0 and worst_95 <= 0.0006 + 0.00005 + Z95 * math.sqrt(2) * se95
    return ok, (
        f"max |component coverage − nominal| {worst_z:.1f} SE over {len(R.rho)} ρ × 2 modules "
        f"× {len(R.levels)} levels; at 95%: {100 * worst_95:.3f} pp"
    )


@rule("coverage_differences_only_monte_carlo")
def coverage_differences_only_monte_carlo(R: Results) -> tuple[bool, str]:
    """Every Monte Carlo coverage is within 3 binomial SE of its analytic value."""
    worst, count, where = 0.0, 0, ""
    for row in R.doc["openloop"]:
        for lv, p in row["coverage"].items():
            a = row["analytic_coverage"][lv]
            se = binomial_se(a, row["samples"])
            z = abs(p - a) / se if se > 0 else (0.0 if p == a else math.inf)
            count += 1
            if z > worst:
                worst, where = z, f"ρ = {fmt_rho(row['rho'])}, {row['interface']}, {float(lv):.0%}"
    return (
        worst <= 3.0,
        f"max |MC − analytic| = {worst:.1f} SE over {count} (ρ, interface, level) ({where})",
    )


@rule("ind_coverage_decreasing_in_rho")
def ind_coverage_decreasing_in_rho(R: Results) -> tuple[bool, str]:
    """Independence's 95% coverage falls strictly as rho grows."""
    cov = [R.coverage(rho, "independence")[0] for rho in R.rho]
    ok = all(a > b for a, b in itertools.pairwise(cov))
    return ok, " → ".join(pct(c) for c in cov) + " %"


@rule("ind_overconfident_positive_underconfident_negative_all_levels")
def ind_overconfident_positive_underconfident_negative_all_levels(R: Results) -> tuple[bool, str]:
    """At every level independence undercovers at rho > 0, overcovers at rho < 0, falls in rho."""
    good = 0
    for lv in R.levels:
        level = float(lv)
        cov = [(rho, R.coverage(rho, "independence", level)[0]) for rho in R.rho]
        sided = all((c < level) if rho > 0 else (c > level) for rho, c in cov if rho != 0)
        falling = all(a[1] > b[1] for a, b in itertools.pairwise(cov))
        good += sided and falling
    return good == len(R.levels), f"holds at {good} of {len(R.levels)} levels"


@rule("analytic_matches_empirical_ind_coverage")
def analytic_matches_empirical_ind_coverage(R: Results) -> tuple[bool, str]:
    """Eq. 5 matches independence's Monte Carlo coverage (0.2 pp or 3 SE)."""
    diffs = []
    for row in R.doc["analytic_coverage"]:
        mc, se = R.coverage(row["rho"], "independence", row["level"])
        diffs.append((row["rho"], abs(mc - row["coverage"]), se))
    ok = all(d <= max(0.002, 3 * se) for _, d, se in diffs)
    return ok, "; ".join(f"ρ = {fmt_rho(r)}: |Eq. 5 − MC| = {100 * d:.3f} pp" for r, d, _ in diffs)


@rule("oracle_calibrated_all_rho")
def oracle_calibrated_all_rho(R: Results) -> tuple[bool, str]:
    """The oracle covers 95% at every rho (the paper's 0.03 pp, up to Monte Carlo error)."""
    dev = max(abs(R.coverage(rho, "oracle")[0] - 0.95) for rho in R.rho)
    se = binomial_se(0.95, R.samples)
    literal = dev <= 0.0003 + 0.00005
    within_mc = dev <= 0.00035 + Z95 * math.sqrt(2) * se
    note = "meets" if literal else "exceeds"
    return within_mc, (
        f"max |oracle coverage − 95%| = {100 * dev:.3f} pp; {note} the literal 0.03 pp "
        f"(each coverage has SE {100 * se:.3f} pp)"
    )


@rule("ind_worse_proper_scores_rho+0.9")
def ind_worse_proper_scores_at_rho_plus_0_9(R: Results) -> tuple[bool, str]:
    """At rho = +0.9 independence has a worse NLL and Brier score than the oracle."""
    n_i, n_o = R.score("nll", 0.9, "independence")[0], R.score("nll", 0.9, "oracle")[0]
    b_i, b_o = R.score("brier", 0.9, "independence")[0], R.score("brier", 0.9, "oracle")[0]
    return n_i > n_o and b_i > b_o, (
        f"NLL {n_i:.3f} vs {n_o:.3f} ({n_i / n_o:.3f}×), Brier {b_i:.4f} vs {b_o:.4f} "
        f"({b_i / b_o:.3f}×)"
    )


@rule("ind_ece_grows_away_from_rho0")
def ind_ece_grows_away_from_rho0(R: Results) -> tuple[bool, str]:
    """Independence's ECE is least at rho = 0, larger at +0.9, largest at -0.9."""
    e = {rho: R.score("ece", rho, "independence")[0] for rho in (0.0, 0.9, -0.9)}
    return e[0.0] < e[0.9] < e[-0.9], (
        f"ECE {e[0.0]:.3f} (ρ = 0) < {e[0.9]:.3f} (+0.9) < {e[-0.9]:.3f} (−0.9)"
    )


@rule("positive_dependence_collision_ratio")
def positive_dependence_collision_ratio(R: Results) -> tuple[bool, str]:
    """At rho = +0.9 independence collides more often than the oracle."""
    c = R.contrast("closedloop", 0.9, "independence")
    ratio = c["collision_ratio"]
    ok = ratio is not None and ratio > 1
    text = (
        "no oracle collisions" if ratio is None else f"{ratio:.2f}× ± {c['collision_ratio_se']:.2f}"
    )
    return (
        ok,
        f"independence / oracle collisions at ρ = +0.9: {text} "
        f"({c['collisions']} vs {c['reference_collisions']} events)",
    )


@rule("negative_dependence_caution_not_calibration")
def negative_dependence_caution_not_calibration(R: Results) -> tuple[bool, str]:
    """At rho = -0.9 independence collides less but stops more, and is worse calibrated."""
    ci, co = (
        R.collisions("closedloop", -0.9, "independence")[0],
        R.collisions("closedloop", -0.9, "oracle")[0],
    )
    si, so = (
        R.stops("closedloop", -0.9, "independence")[0],
        R.stops("closedloop", -0.9, "oracle")[0],
    )
    ei, eo = R.score("ece", -0.9, "independence")[0], R.score("ece", -0.9, "oracle")[0]
    return ci < co and si > so and ei > eo, (
        f"collisions {ci:.1f} vs {co:.1f}, stop steps {si:.2f} vs {so:.2f} "
        f"(+{si - so:.2f}), ECE {ei:.3f} vs {eo:.3f} (independence vs oracle, ρ = −0.9)"
    )


@rule("empirical_matches_oracle_coverage")
def empirical_matches_oracle_coverage(R: Results) -> tuple[bool, str]:
    """The empirical interface covers within 2 pp of 95% with the oracle's ECE at rho = +-0.9."""
    parts, ok = [], True
    for rho in (-0.9, 0.9):
        cov = R.coverage(rho, "empirical")[0]
        ee, eo = R.score("ece", rho, "empirical")[0], R.score("ece", rho, "oracle")[0]
        ok &= abs(cov - 0.95) < 0.02 and abs(ee - eo) < 0.01
        parts.append(f"ρ = {fmt_rho(rho)}: coverage {pct(cov)}%, ECE {ee:.3f} vs oracle {eo:.3f}")
    return ok, "; ".join(parts)


@rule("finite_calibration_improves_with_n")
def finite_calibration_improves_with_n(R: Results) -> tuple[bool, str]:
    """More calibration samples put more fitted coverages within tolerance."""
    ok, parts = True, []
    n_grid = R.config["calibration"]["n_cal"]
    for rho in R.config["calibration"]["rho"]:
        rows = [R.calibration(rho, n) for n in n_grid]
        f = {
            r["n_cal"]: (r["fraction_within_tolerance"], r["fraction_within_tolerance_se"])
            for r in rows
        }
        ok &= 250 in f and f[250][0] + Z95 * f[250][1] >= 0.92
        ok &= 1000 in f and f[1000][0] + Z95 * f[1000][1] >= 0.99
        for a, b in itertools.pairwise(rows):
            drop = a["fraction_within_tolerance"] - b["fraction_within_tolerance"]
            ok &= drop <= 2 * math.hypot(
                a["fraction_within_tolerance_se"], b["fraction_within_tolerance_se"]
            )
        parts.append(
            f"ρ = {fmt_rho(rho)}: "
            + ", ".join(f"{100 * r['fraction_within_tolerance']:.1f}" for r in rows)
        )
    return ok, "% within 2 pp for n_cal = " + "/".join(map(str, n_grid)) + ": " + "; ".join(parts)


@rule("robust_safe_under_positive_dependence")
def robust_safe_under_positive_dependence(R: Results) -> tuple[bool, str]:
    """At rho = +0.9 robust collides no more than the oracle, far less than independence."""
    cr = R.collisions("closedloop", 0.9, "robust")[0]
    co = R.collisions("closedloop", 0.9, "oracle")[0]
    ci = R.collisions("closedloop", 0.9, "independence")[0]
    cov = R.coverage(0.9, "robust")[0]
    below, z = _at_most(R, "closedloop", 0.9, "robust")
    ok = below and cr < 0.5 * ci and cov >= 0.95
    return ok, (
        f"collisions robust {cr:.1f}, oracle {co:.1f} (paired z = {z:+.1f}), independence "
        f"{ci:.1f}; robust coverage {pct(cov)}%"
    )


@rule("robust_conservative_under_negative_dependence")
def robust_conservative_under_negative_dependence(R: Results) -> tuple[bool, str]:
    """At rho = -0.9 robust has the highest coverage, ECE and stop steps."""
    names = _paper(R)
    cov = {n: R.coverage(-0.9, n)[0] for n in names}
    ece = {n: R.score("ece", -0.9, n)[0] for n in names}
    stop = {n: R.stops("closedloop", -0.9, n)[0] for n in names}
    ok = all(max(d, key=d.get) == "robust" for d in (cov, ece, stop))
    return ok, (
        f"robust at ρ = −0.9: coverage {pct(cov['robust'])}%, ECE {ece['robust']:.3f}, "
        f"stop steps {stop['robust']:.2f} (next highest: {sorted(stop.values())[-2]:.2f})"
    )


@rule("robust_safer_but_more_conservative_everywhere")
def robust_safer_but_more_conservative_everywhere(R: Results) -> tuple[bool, str]:
    """At every Table I rho robust collides no more than the oracle and stops more."""
    ok, parts = True, []
    for rho in (-0.9, 0.0, 0.9):
        cr, co = (
            R.collisions("closedloop", rho, "robust")[0],
            R.collisions("closedloop", rho, "oracle")[0],
        )
        sr, so = R.stops("closedloop", rho, "robust")[0], R.stops("closedloop", rho, "oracle")[0]
        below, z = _at_most(R, "closedloop", rho, "robust")
        ok &= below and sr > so
        parts.append(
            f"ρ = {fmt_rho(rho)}: coll. {cr:.1f} vs {co:.1f} (paired z = {z:+.1f}), "
            f"stops {sr:.2f} vs {so:.2f}"
        )
    return ok, "robust vs oracle, " + "; ".join(parts)


@rule("joint_covariance_restores_behaviour")
def joint_covariance_restores_behaviour(R: Results) -> tuple[bool, str]:
    """Empirical's collisions and stops are closer to the oracle's than independence's are."""
    ok, parts = True, []
    for rho in (-0.9, 0.9):
        for what, get, d in (("coll.", R.collisions, 1), ("stops", R.stops, 2)):
            e, o, i = (
                get("closedloop", rho, n)[0] for n in ("empirical", "oracle", "independence")
            )
            ok &= abs(e - o) < abs(i - o)
            parts.append(
                f"ρ = {fmt_rho(rho)} {what}: empirical {e:.{d}f}, oracle {o:.{d}f}, "
                f"independence {i:.{d}f}"
            )
    return ok, "; ".join(parts)


@rule("sens_positive_collision_ordering_all_alpha")
def sens_positive_collision_ordering_all_alpha(R: Results) -> tuple[bool, str]:
    """At rho = +0.9 independence collides more than the oracle at every alpha."""
    return _independence_above_oracle(R, R.collisions, 0.9, "collisions", 1)


@rule("sens_negative_stop_ordering_all_alpha")
def sens_negative_stop_ordering_all_alpha(R: Results) -> tuple[bool, str]:
    """At rho = -0.9 independence stops more than the oracle at every alpha."""
    return _independence_above_oracle(R, R.stops, -0.9, "stop steps", 2)


@rule("sens_robust_follows_oracle_positive")
def sens_robust_follows_oracle_positive(R: Results) -> tuple[bool, str]:
    """At rho = +0.9 robust's collisions follow the oracle's, not independence's, at every alpha."""
    ok, parts = True, []
    for a in _alphas(R):
        r, o, i = (
            R.collisions("sensitivity", 0.9, n, a)[0] for n in ("robust", "oracle", "independence")
        )
        below, z = _at_most(R, "sensitivity", 0.9, "robust", a)
        ok &= below and abs(r - o) < abs(r - i)
        parts.append(f"α = {a:g}: {r:.1f} / {o:.1f} / {i:.1f} (paired z = {z:+.1f})")
    return ok, (
        "collisions robust / oracle / independence at ρ = +0.9 (robust ≤ oracle up to Monte "
        "Carlo error, paired on matched trials): " + ", ".join(parts)
    )


@rule("sens_robust_stops_most_negative")
def sens_robust_stops_most_negative(R: Results) -> tuple[bool, str]:
    """At rho = -0.9 robust stops most, then independence, then the oracle, at every alpha."""
    ok, parts = True, []
    for a in _alphas(R):
        r, i, o = (
            R.stops("sensitivity", -0.9, n, a)[0] for n in ("robust", "independence", "oracle")
        )
        ok &= r > i > o
        parts.append(f"α = {a:g}: {r:.2f} > {i:.2f} > {o:.2f}")
    return ok, "stop steps robust > independence > oracle at ρ = −0.9: " + ", ".join(parts)


@rule("sens_conclusions_unchanged_vs_table1")
def sens_conclusions_unchanged_vs_table1(R: Results) -> tuple[bool, str]:
    """The sensitivity suite at the default alpha keeps Table I's orderings and numbers."""
    a = R.alpha
    ci, co, cr = (
        R.collisions("sensitivity", 0.9, n, a)[0] for n in ("independence", "oracle", "robust")
    )
    sr, si, so = (
        R.stops("sensitivity", -0.9, n, a)[0] for n in ("robust", "independence", "oracle")
    )
    ordered = ci > co >= cr and sr > si > so
    # Appendix A reports these three; empirical also changes its calibration set with the seed.
    compared = ("independence", "oracle", "robust")
    worst = 0.0
    for rho in (-0.9, 0.9):
        for n in compared:
            for get in (R.collisions, R.stops):
                m, m_se = get("closedloop", rho, n)
                s, s_se = get("sensitivity", rho, n, a)
                se = math.hypot(m_se, s_se)
                z = abs(m - s) / se if se > 0 else (0.0 if m == s else math.inf)
                worst = max(worst, z)
    return ordered and worst <= 3.0, (
        f"orderings at α = {a:g} {'hold' if ordered else 'do not hold'}; our two seeds differ "
        f"by at most {worst:.1f} SE over ρ = ±0.9 × {len(compared)} interfaces × 2 quantities"
    )


@rule("robust_bound_is_budget_at_rho_bar_1")
def robust_bound_is_budget_at_rho_bar_1(R: Results) -> tuple[bool, str]:
    """Robust is budget:1, and the true variance lies in the Eq. 6 band."""
    b = R.doc["budget_identity"]
    ok = b["max_abs_difference_robust_budget1"] <= 1e-12 and b["true_variance_in_band"]
    return ok, (
        f"max |robust − budget:1| variance {b['max_abs_difference_robust_budget1']:.1e} m² over "
        f"h ∈ [−6, 6] s; budget:1 at H: {b['budget1_variance_at_horizon']:.4f} m²; true variance "
        f"in the Eq. 6 band: {'yes' if b['true_variance_in_band'] else 'no'}"
    )


@rule("ind_equals_oracle_at_rho0")
def ind_equals_oracle_at_rho0(R: Results) -> tuple[bool, str]:
    """At rho = 0 independence and the oracle give identical results."""
    keys = ("variance", "coverage", "analytic_coverage", "nll", "brier", "ece")
    a, b = R.openloop(0.0, "independence"), R.openloop(0.0, "oracle")
    open_same = all(a[k] == b[k] for k in keys)
    x, y = R.closed("closedloop", 0.0, "independence"), R.closed("closedloop", 0.0, "oracle")
    closed_same = all(x[k] == y[k] for k in x if k != "interface")
    return open_same and closed_same, (
        f"open-loop metrics identical: {'yes' if open_same else 'no'}; closed-loop outcomes "
        f"identical: {'yes' if closed_same else 'no'}"
    )


@rule("sens_monotone_in_alpha")
def sens_monotone_in_alpha(R: Results) -> tuple[bool, str]:
    """Collisions rise and stop steps fall with alpha, for every interface."""
    ok, parts = True, []
    for n in ("independence", "oracle", "robust"):
        c = [R.collisions("sensitivity", 0.9, n, a)[0] for a in _alphas(R)]
        s = [R.stops("sensitivity", -0.9, n, a)[0] for a in _alphas(R)]
        ok &= all(p < q for p, q in itertools.pairwise(c))
        ok &= all(p > q for p, q in itertools.pairwise(s))
        parts.append(
            f"{n}: coll. {'/'.join(f'{v:.1f}' for v in c)}, stops {'/'.join(f'{v:.2f}' for v in s)}"
        )
    return ok, "; ".join(parts)
