"""The paper's qualitative claims, each judged on our results by a named rule.

A rule is a function of the results (`Results`) that returns a `Check`, registered with
`@rule` under the claim's id; `QUALITATIVE` keeps the order of definition.
`check_qualitative` runs the rule of every claim the paper makes.

A claim is judged on its literal words first: the bound, ordering or equality it states,
with our numbers as the paper would print them (a stated bound to its printed digits), and
a statement about expectations or sampling noise by a family-wise 95% test. Where the
words miss, the rule says whether the miss is within Monte Carlo error: whether a 95%
test cannot tell our numbers from ones of which the words are true (the difference test of
`sim.report.verdicts` for a bound on one of the paper's numbers, 1.96 standard errors of
the difference for an ordering of two of ours, paired on matched trials where a paired
error is at hand).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from statistics import NormalDist
from typing import NamedTuple

from sim.report.display import fmt_rho, pct
from sim.report.numbers import PAPER_N
from sim.report.results import Results, discordant_se, same_value
from sim.report.verdicts import Z95, Estimate, decimals_of, half_unit_of, verdict
from sim.stats.metrics import binomial_se

HOLDS, WITHIN_MC, FAILS = "holds", "within Monte Carlo error", "does not hold"  # verdicts
FAMILY_ALPHA = 0.05  # family-wise error rate of a claim about sampling noise


class Part(NamedTuple):
    """One condition of a claim: whether it holds literally, or within Monte Carlo error."""

    literal: bool
    within_mc: bool
    where: str = ""  # the condition, named in the report when it misses literally


@dataclass(frozen=True)
class Check:
    """What a rule finds on our results.

    Attributes:
        literal: The claim's words hold of our numbers.
        within_mc: They hold literally, or the miss is within Monte Carlo error.
        ours: Our numbers in one line.
    """

    literal: bool
    within_mc: bool
    ours: str

    @property
    def verdict(self) -> str:
        """HOLDS, WITHIN_MC (a literal miss within Monte Carlo error) or FAILS."""
        return HOLDS if self.literal else WITHIN_MC if self.within_mc else FAILS


QualitativeRule = Callable[[Results], Check]
QUALITATIVE: dict[str, QualitativeRule] = {}  # claim id -> its rule


def rule(claim_id: str) -> Callable[[QualitativeRule], QualitativeRule]:
    """Register the decorated function as the rule of the qualitative claim `claim_id`."""

    def register(fn: QualitativeRule) -> QualitativeRule:
        QUALITATIVE[claim_id] = fn
        return fn

    return register


def check_qualitative(results: dict, numbers: dict) -> list[dict]:
    """Each qualitative claim of the paper judged on our results.

    Args:
        results: Our results document.
        numbers: The paper's numbers; their `qualitative` list names the claims.

    Returns:
        One dict per claim: the claim's entries plus `verdict` (HOLDS, WITHIN_MC, FAILS,
        or None when no rule checks it), `holds` (whether it holds literally; None when
        unchecked), `within_mc` and `ours` (our numbers in one line).
    """
    R = Results(results)
    out = []
    for q in numbers["qualitative"]:
        fn = QUALITATIVE.get(q["id"])
        if fn is None:
            out.append(
                {
                    **q,
                    "verdict": None,
                    "holds": None,
                    "within_mc": None,
                    "ours": "no rule in sim/report/claims.py",
                }
            )
            continue
        c = fn(R)
        out.append(
            {
                **q,
                "verdict": c.verdict,
                "holds": bool(c.literal),
                "within_mc": bool(c.within_mc),
                "ours": c.ours,
            }
        )
    return out


# ----------------------------------------------------------------------------- conditions


def _check(parts: Iterable[Part], ours: str) -> Check:
    """The claim of all `parts`: literal if each is, within Monte Carlo error if each is;
    `ours` then names the conditions that miss literally."""
    parts = list(parts)
    literal = all(p.literal for p in parts)
    misses = [p.where for p in parts if not p.literal and p.where]
    if misses:
        ours += "; literal miss: " + ", ".join(misses)
    return Check(literal, literal or all(p.within_mc for p in parts), ours)


def _exact(ok: bool, where: str = "") -> Part:
    """A condition without Monte Carlo error of its own (a closed form, an identity, or a
    claim about sampling noise, which its test already allows for)."""
    return Part(ok, ok, where)


def _greater(a: float, b: float, se: float, where: str = "") -> Part:
    """a > b; within Monte Carlo error if short of it by at most 1.96 SE of a - b."""
    return Part(a > b, a - b >= -Z95 * se, where)


def _at_least(a: float, b: float, se: float, where: str = "") -> Part:
    """a >= b; within Monte Carlo error if short of it by at most 1.96 SE of a - b."""
    return Part(a >= b, a - b >= -Z95 * se, where)


def _printed_bound(
    value: Estimate, bound: float, printed: str, relation: str, n_paper: int, strict=False
) -> Part:
    """A bound the paper states on one of its numbers ("le": at most, "ge": at least;
    `strict` for "over").

    Literally: our value written to the printed digits satisfies it. Within Monte Carlo
    error: the difference test of the paper's numbers agrees (`sim.report.verdicts`).
    """
    shown = round(value.value, decimals_of(printed))
    if relation == "le":
        literal = shown < bound if strict else shown <= bound
    else:
        literal = shown > bound if strict else shown >= bound
    agrees = verdict(bound, half_unit_of(printed), value, relation, n_paper).agrees
    mark = {"le": "above", "ge": "below"}[relation]
    where = f"{value.label} {value.value:.3f} ({shown:g} as printed) {mark} the stated {bound:g}"
    return Part(literal, agrees, where)


def _family_z(m: int) -> float:
    """The |z| a family of m two-sided tests allows at family-wise level 5% (Bonferroni)."""
    return NormalDist().inv_cdf(1.0 - FAMILY_ALPHA / (2 * m))


def _where(rho: float, alpha) -> str:
    return f"ρ = {fmt_rho(rho)}" + ("" if alpha is None else f", α = {alpha:g}")


def _collision_count_above(R: Results, suite: str, rho: float, name: str, alpha=None) -> Part:
    """Collisions of `name` > the oracle's, paired on matched trials (see `discordant_se`)."""
    c = R.contrast(suite, rho, name, alpha)
    where = f"{name} not above the oracle's collisions at {_where(rho, alpha)}"
    return _greater(c["collisions"], c["reference_collisions"], discordant_se(c), where)


def _collision_count_at_most(R: Results, suite: str, rho: float, name: str, alpha=None):
    """Collisions of `name` <= the oracle's, paired on matched trials.

    Returns:
        (the condition, z of the excess a - b of the collision counts).
    """
    c = R.contrast(suite, rho, name, alpha)
    excess, se = c["collisions"] - c["reference_collisions"], discordant_se(c)
    where = f"{name} above the oracle's collisions at {_where(rho, alpha)} by {excess} events"
    return _at_least(0, excess, se, where), excess / se


def _stops_above_oracle(R: Results, suite: str, rho: float, name: str, alpha=None) -> Part:
    """Mean stop steps of `name` > the oracle's, paired on matched trials."""
    c = R.contrast(suite, rho, name, alpha)
    where = f"{name} not above the oracle's stop steps at {_where(rho, alpha)}"
    return _greater(c["stop_steps_difference"], 0.0, c["stop_steps_difference_se"], where)


def _paper(R: Results) -> list[str]:
    """The paper's interfaces (no extensions)."""
    return list(R.interfaces)


def _alphas(R: Results) -> list[float]:
    """The alphas of the threshold-sensitivity suite."""
    return list(R.config["sensitivity"]["alpha"])


def _independence_above_oracle(R: Results, rho: float, what: str) -> Check:
    """Independence above the oracle at `rho` at every alpha of the sensitivity suite.

    Args:
        R: Our results.
        rho: The dependence at which the ordering is claimed.
        what: "collisions" or "stop steps".
    """
    get, digits, above = (
        (R.collisions, 1, _collision_count_above)
        if what == "collisions"
        else (R.stops, 2, _stops_above_oracle)
    )
    parts, values = [], []
    for a in _alphas(R):
        i = get("sensitivity", rho, "independence", a)[0]
        o = get("sensitivity", rho, "oracle", a)[0]
        parts.append(above(R, "sensitivity", rho, "independence", a))
        values.append(f"α = {a:g}: {i:.{digits}f} vs {o:.{digits}f}")
    return _check(
        parts, f"independence vs oracle {what} at ρ = {fmt_rho(rho)}: " + ", ".join(values)
    )


# ----------------------------------------------------------------------------- the rules


@rule("component_marginals_invariant_in_rho")
def component_marginals_invariant_in_rho(R: Results) -> Check:
    """Each module's own coverage is nominal in expectation at every rho and level (a
    family-wise test), and its 95% coverage within 0.06 pp of nominal (Sec. V)."""
    zs, worst_95 = [], 0.0
    for rho in R.rho:
        comp = R.components(rho)
        for module in ("position", "velocity"):
            for lv, p in comp[module].items():
                zs.append(abs(p - float(lv)) / binomial_se(float(lv), R.samples))
                if same_value(float(lv), 0.95):
                    worst_95 = max(worst_95, abs(p - 0.95))
    limit = _family_z(len(zs))
    se95 = 100 * binomial_se(0.95, R.samples)
    deviation = Estimate(
        "the largest component deviation [pp]", 100 * worst_95, se95, "mean", R.samples
    )
    parts = [
        _exact(max(zs) <= limit, f"a component coverage {max(zs):.1f} SE from nominal"),
        _printed_bound(deviation, 0.06, "0.06", "le", PAPER_N["open_loop"]),
    ]
    return _check(
        parts,
        f"max |component coverage − nominal| {max(zs):.1f} SE over {len(R.rho)} ρ × 2 modules "
        f"× {len(R.levels)} levels (family-wise 95% limit {limit:.1f} SE); at 95%: "
        f"{100 * worst_95:.3f} pp (stated: within 0.06 pp)",
    )


@rule("coverage_differences_only_monte_carlo")
def coverage_differences_only_monte_carlo(R: Results) -> Check:
    """Every Monte Carlo coverage is within the family-wise 95% limit of its analytic value."""
    worst, count, where = 0.0, 0, ""
    for row in R.doc["openloop"]:
        for lv, p in row["coverage"].items():
            a = row["analytic_coverage"][lv]
            se = binomial_se(a, row["samples"])
            z = abs(p - a) / se if se > 0 else (0.0 if p == a else math.inf)
            count += 1
            if z > worst:
                worst, where = z, f"ρ = {fmt_rho(row['rho'])}, {row['interface']}, {float(lv):.0%}"
    limit = _family_z(count)
    return _check(
        [_exact(worst <= limit, f"{worst:.1f} SE at {where}")],
        f"max |MC − analytic| = {worst:.1f} SE over {count} (ρ, interface, level) ({where}); "
        f"family-wise 95% limit {limit:.1f} SE",
    )


@rule("ind_coverage_decreasing_in_rho")
def ind_coverage_decreasing_in_rho(R: Results) -> Check:
    """Independence's 95% coverage falls strictly as rho grows."""
    cov = [R.coverage(rho, "independence") for rho in R.rho]
    parts = [
        _greater(a, b, math.hypot(sa, sb), f"not falling from ρ = {fmt_rho(r1)} to {fmt_rho(r2)}")
        for (r1, (a, sa)), (r2, (b, sb)) in itertools.pairwise(zip(R.rho, cov, strict=True))
    ]
    return _check(parts, " → ".join(pct(c) for c, _ in cov) + " %")


@rule("ind_overconfident_positive_underconfident_negative_all_levels")
def ind_overconfident_positive_underconfident_negative_all_levels(R: Results) -> Check:
    """At every level independence undercovers at rho > 0, overcovers at rho < 0, falls in rho."""
    parts, good = [], 0
    for lv in R.levels:
        level = float(lv)
        cov = [(rho, *R.coverage(rho, "independence", level)) for rho in R.rho]
        where = f"{level:.0%} at ρ = "
        here = [
            _greater(level, c, se, where + f"{fmt_rho(rho)}: not under")
            if rho > 0
            else _greater(c, level, se, where + f"{fmt_rho(rho)}: not over")
            for rho, c, se in cov
            if rho != 0
        ]
        here += [
            _greater(a, b, math.hypot(sa, sb), where + f"{fmt_rho(r2)}: not below {fmt_rho(r1)}")
            for (r1, a, sa), (r2, b, sb) in itertools.pairwise(cov)
        ]
        good += all(p.literal for p in here)
        parts += here
    return _check(parts, f"holds at {good} of {len(R.levels)} levels")


@rule("analytic_matches_empirical_ind_coverage")
def analytic_matches_empirical_ind_coverage(R: Results) -> Check:
    """Eq. 5 matches independence's Monte Carlo coverage ("closely": within 0.2 pp)."""
    parts, text = [], []
    for row in R.doc["analytic_coverage"]:
        mc, se = R.coverage(row["rho"], "independence", row["level"])
        d = abs(mc - row["coverage"])
        parts.append(_greater(0.002, d, se, f"ρ = {fmt_rho(row['rho'])}: over 0.2 pp"))
        text.append(f"ρ = {fmt_rho(row['rho'])}: |Eq. 5 − MC| = {100 * d:.3f} pp")
    return _check(parts, "; ".join(text))


@rule("oracle_calibrated_all_rho")
def oracle_calibrated_all_rho(R: Results) -> Check:
    """The oracle's 95% coverage is within 0.03 pp of nominal at every rho (as printed)."""
    dev, where = max((abs(R.coverage(rho, "oracle")[0] - 0.95), rho) for rho in R.rho)
    se = 100 * binomial_se(0.95, R.samples)
    deviation = Estimate("the oracle's deviation [pp]", 100 * dev, se, "mean", R.samples)
    return _check(
        [_printed_bound(deviation, 0.03, "0.03", "le", PAPER_N["open_loop"])],
        f"max |oracle coverage − 95%| = {100 * dev:.3f} pp (ρ = {fmt_rho(where)}); stated: "
        f"within 0.03 pp; each coverage has SE {se:.3f} pp",
    )


@rule("ind_worse_proper_scores_rho+0.9")
def ind_worse_proper_scores_at_rho_plus_0_9(R: Results) -> Check:
    """At rho = +0.9 independence has a worse NLL and Brier score than the oracle."""
    (n_i, sn_i), (n_o, sn_o) = R.score("nll", 0.9, "independence"), R.score("nll", 0.9, "oracle")
    (b_i, sb_i), (b_o, sb_o) = (
        R.score("brier", 0.9, "independence"),
        R.score("brier", 0.9, "oracle"),
    )
    parts = [
        _greater(n_i, n_o, math.hypot(sn_i, sn_o), "NLL not higher"),
        _greater(b_i, b_o, math.hypot(sb_i, sb_o), "Brier not higher"),
    ]
    return _check(
        parts,
        f"NLL {n_i:.3f} vs {n_o:.3f} ({n_i / n_o:.3f}×), Brier {b_i:.4f} vs {b_o:.4f} "
        f"({b_i / b_o:.3f}×)",
    )


@rule("ind_ece_grows_away_from_rho0")
def ind_ece_grows_away_from_rho0(R: Results) -> Check:
    """Independence's ECE is least at rho = 0, larger at +0.9, largest at -0.9."""
    e = {rho: R.score("ece", rho, "independence") for rho in (0.0, 0.9, -0.9)}
    parts = [
        _greater(e[0.9][0], e[0.0][0], math.hypot(e[0.9][1], e[0.0][1]), "+0.9 not above 0"),
        _greater(e[-0.9][0], e[0.9][0], math.hypot(e[-0.9][1], e[0.9][1]), "−0.9 not above +0.9"),
    ]
    return _check(
        parts,
        f"ECE {e[0.0][0]:.3f} (ρ = 0) < {e[0.9][0]:.3f} (+0.9) < {e[-0.9][0]:.3f} (−0.9)",
    )


@rule("positive_dependence_collision_ratio")
def positive_dependence_collision_ratio(R: Results) -> Check:
    """At rho = +0.9 independence collides more often than the oracle (ratio > 1)."""
    c = R.contrast("closedloop", 0.9, "independence")
    ratio = c["collision_ratio"]
    text = (
        "no oracle collisions" if ratio is None else f"{ratio:.2f}× ± {c['collision_ratio_se']:.2f}"
    )
    return _check(
        [_collision_count_above(R, "closedloop", 0.9, "independence")],
        f"independence / oracle collisions at ρ = +0.9: {text} "
        f"({c['collisions']} vs {c['reference_collisions']} events)",
    )


@rule("negative_dependence_caution_not_calibration")
def negative_dependence_caution_not_calibration(R: Results) -> Check:
    """At rho = -0.9 independence collides less but stops more, and is worse calibrated."""
    ci, co = (
        R.collisions("closedloop", -0.9, "independence")[0],
        R.collisions("closedloop", -0.9, "oracle")[0],
    )
    si, so = (
        R.stops("closedloop", -0.9, "independence")[0],
        R.stops("closedloop", -0.9, "oracle")[0],
    )
    (ei, sei), (eo, seo) = R.score("ece", -0.9, "independence"), R.score("ece", -0.9, "oracle")
    c = R.contrast("closedloop", -0.9, "independence")
    parts = [
        _greater(
            c["reference_collisions"], c["collisions"], discordant_se(c), "collisions not fewer"
        ),
        _stops_above_oracle(R, "closedloop", -0.9, "independence"),
        _greater(ei, eo, math.hypot(sei, seo), "ECE not higher"),
    ]
    return _check(
        parts,
        f"collisions {ci:.1f} vs {co:.1f}, stop steps {si:.2f} vs {so:.2f} "
        f"(+{si - so:.2f}), ECE {ei:.3f} vs {eo:.3f} (independence vs oracle, ρ = −0.9)",
    )


@rule("empirical_matches_oracle_coverage")
def empirical_matches_oracle_coverage(R: Results) -> Check:
    """The empirical interface covers within 2 pp of 95% with the oracle's ECE (to 0.01) at
    rho = +-0.9."""
    parts, text = [], []
    for rho in (-0.9, 0.9):
        cov, se = R.coverage(rho, "empirical")
        (ee, see), (eo, seo) = R.score("ece", rho, "empirical"), R.score("ece", rho, "oracle")
        parts += [
            _greater(0.02, abs(cov - 0.95), se, f"ρ = {fmt_rho(rho)}: coverage off by 2 pp"),
            _greater(0.01, abs(ee - eo), math.hypot(see, seo), f"ρ = {fmt_rho(rho)}: ECE off"),
        ]
        text.append(f"ρ = {fmt_rho(rho)}: coverage {pct(cov)}%, ECE {ee:.3f} vs oracle {eo:.3f}")
    return _check(parts, "; ".join(text))


@rule("finite_calibration_improves_with_n")
def finite_calibration_improves_with_n(R: Results) -> Check:
    """Over 92% of fitted coverages within tolerance at n_cal = 250, nearly all (>= 99%) at
    1000, and the fraction non-decreasing in n_cal."""
    parts, text = [], []
    n_grid = R.config["calibration"]["n_cal"]
    n_paper = PAPER_N["finite_calibration"]
    for rho in R.config["calibration"]["rho"]:
        rows = [R.calibration(rho, n) for n in n_grid]
        f = {r["n_cal"]: (r["fraction_within_tolerance"], r["reps"]) for r in rows}
        p250, reps = f.get(250, (math.nan, 1))
        over = Estimate(
            f"ρ = {fmt_rho(rho)}, n_cal = 250 [%]", 100 * p250, 0.0, "proportion", reps, 100.0
        )
        parts.append(_printed_bound(over, 92.0, "over 92\\%", "ge", n_paper, strict=True))
        p1000, reps = f.get(1000, (math.nan, 1))
        se = math.sqrt(2) * binomial_se(0.99, reps)  # ours and the paper's, at the bound
        parts.append(_at_least(p1000, 0.99, se, f"ρ = {fmt_rho(rho)}, n_cal = 1000: below 99%"))
        for a, b in itertools.pairwise(rows):
            fa, fb = a["fraction_within_tolerance"], b["fraction_within_tolerance"]
            se = math.hypot(a["fraction_within_tolerance_se"], b["fraction_within_tolerance_se"])
            where = f"ρ = {fmt_rho(rho)}: falls from n_cal = {a['n_cal']} to {b['n_cal']}"
            parts.append(_at_least(fb, fa, se, where))
        text.append(
            f"ρ = {fmt_rho(rho)}: "
            + ", ".join(f"{100 * r['fraction_within_tolerance']:.1f}" for r in rows)
        )
    return _check(
        parts, "% within 2 pp for n_cal = " + "/".join(map(str, n_grid)) + ": " + "; ".join(text)
    )


@rule("robust_safe_under_positive_dependence")
def robust_safe_under_positive_dependence(R: Results) -> Check:
    """At rho = +0.9 robust collides no more than the oracle and less than half as often as
    independence, and covers at least 95%."""
    cr, sr = R.collisions("closedloop", 0.9, "robust")
    co = R.collisions("closedloop", 0.9, "oracle")[0]
    ci, si = R.collisions("closedloop", 0.9, "independence")
    cov, se = R.coverage(0.9, "robust")
    below, z = _collision_count_at_most(R, "closedloop", 0.9, "robust")
    parts = [
        below,
        _greater(0.5 * ci, cr, math.hypot(0.5 * si, sr), "not under half of independence's"),
        _at_least(cov, 0.95, se, "coverage under 95%"),
    ]
    return _check(
        parts,
        f"collisions robust {cr:.1f}, oracle {co:.1f} (paired z = {z:+.1f}), independence "
        f"{ci:.1f}; robust coverage {pct(cov)}%",
    )


@rule("robust_conservative_under_negative_dependence")
def robust_conservative_under_negative_dependence(R: Results) -> Check:
    """At rho = -0.9 robust has the highest coverage, ECE and stop steps."""
    names = _paper(R)
    cov = {n: R.coverage(-0.9, n) for n in names}
    ece = {n: R.score("ece", -0.9, n) for n in names}
    stop = {n: R.stops("closedloop", -0.9, n) for n in names}
    parts = [
        _greater(d["robust"][0], d[n][0], math.hypot(d["robust"][1], d[n][1]), f"{what} ≤ {n}'s")
        for what, d in (("coverage", cov), ("ECE", ece), ("stop steps", stop))
        for n in names
        if n != "robust"
    ]
    others = sorted(v for n, (v, _) in stop.items() if n != "robust")
    return _check(
        parts,
        f"robust at ρ = −0.9: coverage {pct(cov['robust'][0])}%, ECE {ece['robust'][0]:.3f}, "
        f"stop steps {stop['robust'][0]:.2f} (next highest: {others[-1]:.2f})",
    )


@rule("robust_safer_but_more_conservative_everywhere")
def robust_safer_but_more_conservative_everywhere(R: Results) -> Check:
    """At every Table I rho robust collides no more than the oracle and stops more."""
    parts, text = [], []
    for rho in (-0.9, 0.0, 0.9):
        cr, co = (
            R.collisions("closedloop", rho, "robust")[0],
            R.collisions("closedloop", rho, "oracle")[0],
        )
        sr, so = R.stops("closedloop", rho, "robust")[0], R.stops("closedloop", rho, "oracle")[0]
        below, z = _collision_count_at_most(R, "closedloop", rho, "robust")
        parts += [below, _stops_above_oracle(R, "closedloop", rho, "robust")]
        text.append(
            f"ρ = {fmt_rho(rho)}: coll. {cr:.1f} vs {co:.1f} (paired z = {z:+.1f}), "
            f"stops {sr:.2f} vs {so:.2f}"
        )
    return _check(parts, "robust vs oracle, " + "; ".join(text))


@rule("joint_covariance_restores_behaviour")
def joint_covariance_restores_behaviour(R: Results) -> Check:
    """Empirical's collisions and stops are closer to the oracle's than independence's are."""
    parts, text = [], []
    for rho in (-0.9, 0.9):
        for what, get, d in (("coll.", R.collisions, 1), ("stops", R.stops, 2)):
            (e, se_e), (o, _), (i, se_i) = (
                get("closedloop", rho, n) for n in ("empirical", "oracle", "independence")
            )
            where = f"ρ = {fmt_rho(rho)} {what}: empirical not nearer the oracle"
            parts.append(_greater(abs(i - o), abs(e - o), math.hypot(se_e, se_i), where))
            text.append(
                f"ρ = {fmt_rho(rho)} {what}: empirical {e:.{d}f}, oracle {o:.{d}f}, "
                f"independence {i:.{d}f}"
            )
    return _check(parts, "; ".join(text))


@rule("sens_positive_collision_ordering_all_alpha")
def sens_positive_collision_ordering_all_alpha(R: Results) -> Check:
    """At rho = +0.9 independence collides more than the oracle at every alpha."""
    return _independence_above_oracle(R, 0.9, "collisions")


@rule("sens_negative_stop_ordering_all_alpha")
def sens_negative_stop_ordering_all_alpha(R: Results) -> Check:
    """At rho = -0.9 independence stops more than the oracle at every alpha."""
    return _independence_above_oracle(R, -0.9, "stop steps")


@rule("sens_robust_follows_oracle_positive")
def sens_robust_follows_oracle_positive(R: Results) -> Check:
    """At rho = +0.9 robust collides no more than the oracle, and nearer the oracle's than
    independence's collisions, at every alpha."""
    parts, text = [], []
    for a in _alphas(R):
        (r, _), (o, so), (i, si) = (
            R.collisions("sensitivity", 0.9, n, a) for n in ("robust", "oracle", "independence")
        )
        below, z = _collision_count_at_most(R, "sensitivity", 0.9, "robust", a)
        nearer = _greater(
            abs(r - i), abs(r - o), math.hypot(so, si), f"α = {a:g}: nearer independence"
        )
        parts += [below, nearer]
        text.append(f"α = {a:g}: {r:.1f} / {o:.1f} / {i:.1f} (paired z = {z:+.1f})")
    return _check(
        parts,
        "collisions robust / oracle / independence at ρ = +0.9 (paired on matched trials): "
        + ", ".join(text),
    )


@rule("sens_robust_stops_most_negative")
def sens_robust_stops_most_negative(R: Results) -> Check:
    """At rho = -0.9 robust stops most, then independence, then the oracle, at every alpha."""
    parts, text = [], []
    for a in _alphas(R):
        (r, sr), (i, si), (o, _) = (
            R.stops("sensitivity", -0.9, n, a) for n in ("robust", "independence", "oracle")
        )
        parts += [
            _greater(r, i, math.hypot(sr, si), f"robust not above independence at α = {a:g}"),
            _stops_above_oracle(R, "sensitivity", -0.9, "independence", a),
        ]
        text.append(f"α = {a:g}: {r:.2f} > {i:.2f} > {o:.2f}")
    return _check(
        parts, "stop steps robust > independence > oracle at ρ = −0.9: " + ", ".join(text)
    )


@rule("sens_conclusions_unchanged_vs_table1")
def sens_conclusions_unchanged_vs_table1(R: Results) -> Check:
    """The sensitivity suite at the default alpha keeps Table I's orderings, and its values
    differ from Table I's by Monte Carlo error only (a family-wise test)."""
    a = R.alpha
    (sr, ss_r), (si, ss_i) = (
        R.stops("sensitivity", -0.9, n, a) for n in ("robust", "independence")
    )
    orderings = [
        _collision_count_above(R, "sensitivity", 0.9, "independence", a),
        _collision_count_at_most(R, "sensitivity", 0.9, "robust", a)[0],
        _greater(sr, si, math.hypot(ss_r, ss_i), "robust stops not above independence's"),
        _stops_above_oracle(R, "sensitivity", -0.9, "independence", a),
    ]
    # Appendix A reports these three; empirical also changes its calibration set with the seed.
    compared = ("independence", "oracle", "robust")
    zs = []
    for rho in (-0.9, 0.9):
        for n in compared:
            for get in (R.collisions, R.stops):
                m, m_se = get("closedloop", rho, n)
                s, s_se = get("sensitivity", rho, n, a)
                se = math.hypot(m_se, s_se)
                zs.append(abs(m - s) / se if se > 0 else (0.0 if m == s else math.inf))
    limit = _family_z(len(zs))
    ordered = all(p.literal for p in orderings)
    return _check(
        [*orderings, _exact(max(zs) <= limit, f"the seeds differ by {max(zs):.1f} SE")],
        f"orderings at α = {a:g} {'hold' if ordered else 'do not hold'}; our two seeds differ "
        f"by at most {max(zs):.1f} SE over ρ = ±0.9 × {len(compared)} interfaces × 2 "
        f"quantities (family-wise 95% limit {limit:.1f} SE)",
    )


@rule("robust_bound_is_budget_at_rho_bar_1")
def robust_bound_is_budget_at_rho_bar_1(R: Results) -> Check:
    """Robust is budget:1, and the true variance lies in the Eq. 6 band."""
    b = R.doc["budget_identity"]
    ok = b["max_abs_difference_robust_budget1"] <= 1e-12 and b["true_variance_in_band"]
    return _check(
        [_exact(ok)],
        f"max |robust − budget:1| variance {b['max_abs_difference_robust_budget1']:.1e} m² over "
        f"h ∈ [−6, 6] s; budget:1 at H: {b['budget1_variance_at_horizon']:.4f} m²; true variance "
        f"in the Eq. 6 band: {'yes' if b['true_variance_in_band'] else 'no'}",
    )


@rule("ind_equals_oracle_at_rho0")
def ind_equals_oracle_at_rho0(R: Results) -> Check:
    """At rho = 0 independence and the oracle give identical results."""
    keys = ("variance", "coverage", "analytic_coverage", "nll", "brier", "ece")
    a, b = R.openloop(0.0, "independence"), R.openloop(0.0, "oracle")
    open_same = all(a[k] == b[k] for k in keys)
    x, y = R.closed("closedloop", 0.0, "independence"), R.closed("closedloop", 0.0, "oracle")
    closed_same = all(x[k] == y[k] for k in x if k != "interface")
    return _check(
        [_exact(open_same and closed_same)],
        f"open-loop metrics identical: {'yes' if open_same else 'no'}; closed-loop outcomes "
        f"identical: {'yes' if closed_same else 'no'}",
    )


@rule("sens_monotone_in_alpha")
def sens_monotone_in_alpha(R: Results) -> Check:
    """Collisions rise and stop steps fall with alpha, for every interface."""
    parts, text = [], []
    for n in ("independence", "oracle", "robust"):
        c = [R.collisions("sensitivity", 0.9, n, a) for a in _alphas(R)]
        s = [R.stops("sensitivity", -0.9, n, a) for a in _alphas(R)]
        parts += [
            _greater(q, p, math.hypot(sp, sq), f"{n}'s collisions not rising")
            for (p, sp), (q, sq) in itertools.pairwise(c)
        ]
        parts += [
            _greater(p, q, math.hypot(sp, sq), f"{n}'s stop steps not falling")
            for (p, sp), (q, sq) in itertools.pairwise(s)
        ]
        text.append(
            f"{n}: coll. {'/'.join(f'{v:.1f}' for v, _ in c)}, "
            f"stops {'/'.join(f'{v:.2f}' for v, _ in s)}"
        )
    return _check(parts, "; ".join(text))
