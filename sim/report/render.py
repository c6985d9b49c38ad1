"""report.md and summary.md: our results beside every number the paper states.

Each number comes with our 95% Monte Carlo interval and a verdict computed by a difference
test (`sim.report.verdicts`); the paper's numbers are only ever compared against, never
used to compute or adjust a result.
"""

from __future__ import annotations

import math

from sim.experiments.paper import QUICK_FACTOR
from sim.experiments.trial import TrialConfig
from sim.io.formats import markdown_table
from sim.io.results import load_results
from sim.report.claims import FAILS, HOLDS, WITHIN_MC, check_qualitative
from sim.report.comparison import compare_all
from sim.report.display import fmt_rho, pct, plus_minus
from sim.report.numbers import NUMBERS_FILE, load_paper_numbers
from sim.report.results import Results, level_key, same_value
from sim.report.tables import render_tables
from sim.report.verdicts import Z95, Comparison, decimals_of
from sim.stats.metrics import binomial_se

QUANTITY_NAMES = {
    "future_coverage": "future coverage [%]",
    "analytic_coverage": "analytic coverage (Eq. 5) [%]",
    "nll": "NLL [nats]",
    "brier": "Brier",
    "ece": "ECE",
    "collisions_per_10k": "collisions / 10k",
    "stop_steps": "stop steps",
    "stop_steps_difference": "extra stop steps",
    "collision_ratio": "collision ratio",
    "component_coverage": "component coverage [%]",
    "component_coverage_max_deviation": "max component deviation [pp]",
    "oracle_coverage_max_deviation": "max oracle deviation [pp]",
    "fraction_within_tolerance": "fraction within 2 pp [%]",
}
RELATION_MARK = {"eq": "", "approx": "≈ ", "le": "≤ ", "ge": "≥ "}
COMPARISON_HEADER = [
    "Quantity",
    "Setting",
    "Paper",
    "Ours",
    "Our 95% MC interval",
    "Verdict",
    "Reason",
]
VERDICT_CELL = {
    HOLDS: "yes",
    WITHIN_MC: "holds within Monte Carlo error, not literally",
    FAILS: "**no**",
    None: "not checked",
}

PROTOCOL_DETAILS = (
    "The closed loop needs choices the paper leaves open; composim takes them from its "
    "specification (SPEC.md, section 4), and the closed-loop agreements below hold under "
    "them: the conflict radius r = 0.50 m of the risk q = P(|Y| <= r) (the open-loop "
    "conflict threshold; the specification chose it because mean stop steps then land "
    "near the paper's), the commit rule (the robot no longer stops once x > 0.30 m), the "
    "collision test after each move, a goal tolerance of 1e-9 m, and a timeout after 150 "
    "steps. These settings move the results (`composim closedloop --radius` shows by "
    "how much: a tenth of a metre of radius moves the stop steps at rho = -0.9 by about "
    "a step). Since the commit line equals the "
    "collision half-width, a robot at x = -0.2, 0 or +0.2 m that decides to stop stays "
    "inside the collision box: most collisions at rho = -0.9 are of that kind (the "
    "obstacle runs into a robot waiting in its lane). The empirical interface's "
    "calibration set is a draw of its own (our seed's, not the paper's), so its rows are "
    "compared with the draw-to-draw spread in mind.\n"
)
VERDICT_METHOD = (
    "Both the paper's number and ours are Monte Carlo estimates of the same quantity under "
    "the same protocol, so the fair check is a two-sample difference test that counts both "
    "runs' errors, not whether the paper's number falls in our own interval. A number "
    "**agrees** when |ours − paper| ≤ 1.96 · SE(ours − paper) + half a unit of the paper's "
    "last printed digit (its printing precision). SE(ours − paper): for proportions "
    "(coverage, collision rates, fractions) the pooled two-sample binomial error "
    "√(p̄(1 − p̄)(1/n + 1/n_paper)); for other estimates (NLL, Brier, ECE, stop steps, "
    "differences and ratios) our SE scaled to both runs, SE·√(1 + n/n_paper) "
    "(= √2·SE at the paper's sample sizes). Closed forms (Eq. 5) have no Monte Carlo "
    "error and must match to the printed digit. Bound claims (≤, ≥) agree when ours is "
    'not beyond the bound by more than the same tolerance. "Our 95% MC interval" is '
    "ours ± 1.96 SE. ECE's SE is a binned plug-in (it ignores the bias of |·| near 0). "
    "Each difference gets a computed reason: *paper's arithmetic* (a closed form the "
    "paper misprints), *calibration draw* (the empirical interface depends on its own "
    "calibration samples, which no test-sample SE covers), *Monte Carlo* (within 3 SE of "
    "the difference), or *unexplained*.\n"
)
QUALITATIVE_METHOD = (
    "Each claim is judged on its literal words first: the bound, ordering or equality it "
    "states, with our numbers as the paper would print them (a stated bound to its printed "
    'digits: 0.037 pp, printed 0.04, is not "within 0.03 percentage points"), and a '
    'statement about expectations or sampling noise ("identical in expectation", "arise '
    'only from finite Monte Carlo sampling") by a family-wise 95% test (Bonferroni over '
    "the comparisons it covers). A claim **holds** when its words are true of our numbers. "
    "A literal miss **holds within Monte Carlo error, not literally** when a 95% test "
    "cannot tell our numbers from ones of which the words are true: for a bound on one of "
    "the paper's numbers, the difference test above; for an ordering of two of ours, "
    "1.96 standard errors of their difference (paired on matched trials for collisions "
    "and stop steps against the oracle, unpaired otherwise). Otherwise it does **not** "
    "hold. The Check column says how each claim's words are read.\n"
)


def render_comparison(results: dict) -> dict[str, str]:
    """report.md and summary.md: our results beside the paper's numbers (read here only)."""
    numbers = load_paper_numbers()
    return {
        "report.md": render_report(results, numbers),
        "summary.md": render_summary(results, numbers),
    }


def render_run_directory(run_dir) -> dict[str, str]:
    """The tables and report of a paper run directory, rendered again from its results.json."""
    results = load_results(run_dir)
    return {**render_tables(results), **render_comparison(results)}


def render_summary(results: dict, numbers: dict) -> str:
    """summary.md: the headline verdict counts and where everything is."""
    comparisons = compare_all(results, numbers)
    qualitative = check_qualitative(results, numbers)
    agree, differ = _count(comparisons)
    title = "# composim paper"
    if results["protocol"] == "quick":
        title += f" — {results['label']}"
    return (
        f"{title}\n\n"
        f"- Paper numbers: {agree} agree, {differ} differ (report.md).\n"
        f"- Qualitative claims: {_claim_counts(qualitative)} (report.md).\n"
        "- Tables: table1.md/.csv, sensitivity.md/.csv, calibration.md/.csv; every number in "
        "results.json; per-trial outcomes in trials.parquet; condition rows in summary.csv.\n"
        "- Figures: figure1.png, figure2.png, reliability.png; recordings under recordings/.\n"
    )


def render_report(results: dict, numbers: dict) -> str:
    """report.md: every number the paper states beside ours, with verdicts and reasons."""
    R = Results(results)
    comparisons = compare_all(results, numbers)
    qualitative = check_qualitative(results, numbers)
    table1 = [c for c in comparisons if c.source == "Table I"]
    claims = [c for c in comparisons if c.source != "Table I"]
    out = _introduction(R)
    out += _summary_section(R, comparisons, qualitative)
    out += ["## Protocol details the paper does not state\n", PROTOCOL_DETAILS]
    out += ["## How a verdict is computed\n", VERDICT_METHOD]
    out += _differences_section(comparisons)
    out += _table1_section(table1)
    out += _text_numbers_section(claims)
    out += _qualitative_section(qualitative)
    out += [
        _component_section(R),
        _analytic_section(R, numbers),
        _instructive_section(R),
        _extension_section(R),
    ]
    return "\n".join(out)


# ----------------------------------------------------------------------------- report.md's parts
# Each part is a list of blocks that render_report joins with newlines.


def _introduction(R: Results) -> list[str]:
    """The title (labelled for a quick run) and what was run."""
    title = "# composim paper: reproduction report"
    if R.quick:
        title += f" — {R.doc['label']}"
    cfg = R.config
    return [
        title,
        "",
        f"Reproduction of *Marginal Calibration Does Not Compose* "
        f"({'quick run' if R.quick else 'paper protocol'}): seed {cfg['seed']} "
        f"(sensitivity suite {cfg['sensitivity']['seed']}), {R.samples:,} open-loop samples, "
        f"{R.trials:,} closed-loop trials per condition, {cfg['calibration_reps']} calibration "
        f"repetitions. Paper numbers from `sim/{NUMBERS_FILE}` (compared, never used "
        f"by the code that computes ours).\n",
    ]


def _summary_section(
    R: Results, comparisons: list[Comparison], qualitative: list[dict]
) -> list[str]:
    """The verdict counts, by reason, and the qualitative verdicts."""
    agree, differ = _count(comparisons)
    n_table1 = sum(1 for c in comparisons if c.source == "Table I")
    differing = [c for c in comparisons if c.estimates and not c.agrees]
    by_cat: dict[str, int] = {}
    for c in differing:
        by_cat[c.category] = by_cat.get(c.category, 0) + 1
    cats = ", ".join(f"{k}: {v}" for k, v in sorted(by_cat.items(), key=lambda kv: -kv[1]))
    # the text repeats some of Table I's numbers: count each differing number once
    distinct = {(c.quantity, c.suite, c.where, c.paper) for c in differing}
    mc = [c for c in comparisons if c.estimates and c.estimates[0].kind != "exact"]
    out = ["## Summary\n"]
    out.append(
        f"- {len(comparisons)} paper numbers ({n_table1} in Table I, "
        f"{len(comparisons) - n_table1} in the text): **{agree} agree, {differ} differ**"
        + (f" ({cats})" if cats else "")
        + (
            f"; {len(distinct)} distinct numbers differ (the text repeats some of Table I)."
            if differ
            else "."
        )
    )
    out.append(
        f"- A 95% test flags about 1 in 20 comparisons by chance alone: ~{0.05 * len(mc):.0f} "
        f"of the {len(mc)} Monte Carlo comparisons (they are not independent: matched trials "
        f"and shared samples move rows together)."
    )
    within = [f"`{q['id']}`" for q in qualitative if q["verdict"] == WITHIN_MC]
    failing = [f"`{q['id']}`" for q in qualitative if q["verdict"] == FAILS]
    out.append(
        f"- Qualitative claims: **{_claim_counts(qualitative)}** on our results"
        + (f"; within Monte Carlo error only: {', '.join(within)}" if within else "")
        + (f"; not holding: {', '.join(failing)}" if failing else "")
        + "."
    )
    if R.quick:
        out.append(
            f"- {R.doc['label']}: intervals are about {math.sqrt(QUICK_FACTOR):.1f}× wider "
            "than a full run's."
        )
    out.append("")
    return out


def _differences_section(comparisons: list[Comparison]) -> list[str]:
    """One line per differing number: the paper's, ours, and the reason."""
    out = ["## Differences\n"]
    diffs = [c for c in comparisons if c.estimates and not c.agrees]
    for c in diffs:
        ours, _ = _cells(c)
        src = "Table I" if c.source == "Table I" else f"`{c.source}`"
        out.append(
            f"- {src}, {QUANTITY_NAMES.get(c.quantity, c.quantity)} at {c.where}: paper "
            f"{c.printed.replace(chr(92) + '%', '')}, ours {ours} — {c.reason}."
        )
    if not diffs:
        out.append("None.")
    out.append("")
    return out


def _table1_section(table1: list[Comparison]) -> list[str]:
    """Every number of the paper's Table I beside ours."""
    rows = [_comparison_row(c, False) for c in table1]
    return ["## Table I\n", markdown_table(COMPARISON_HEADER, "llrrrll", rows)]


def _text_numbers_section(claims: list[Comparison]) -> list[str]:
    """The numbers of the paper's text, with where each is stated."""
    return [
        "## Numbers stated in the text\n",
        "`rendered = false` claims come from a second abstract paragraph that is commented "
        "out in the .tex and does not appear in the PDF.\n",
        markdown_table(
            ["Claim", *COMPARISON_HEADER], "lllrrrll", [_comparison_row(c, True) for c in claims]
        ),
    ]


def _qualitative_section(qualitative: list[dict]) -> list[str]:
    """Each qualitative claim, how its words are read, its verdict, and our numbers."""
    rows = [
        [
            f"`{q['id']}` ({q['section']}, {q['kind']})",
            q["check"],
            VERDICT_CELL[q["verdict"]],
            q["ours"],
        ]
        for q in qualitative
    ]
    return [
        "## Qualitative claims\n",
        QUALITATIVE_METHOD,
        markdown_table(["Claim", "Check", "Holds", "Ours"], "llll", rows),
    ]


def _component_section(R: Results) -> str:
    """Each module's own 95% coverage at every rho."""
    se = binomial_se(0.95, R.samples)
    rows = []
    for rho in R.rho:
        comp = R.components(rho)
        p = comp["position"][level_key(comp["position"], 0.95)]
        v = comp["velocity"][level_key(comp["velocity"], 0.95)]
        rows.append(
            [fmt_rho(rho), pct(p), pct(v), f"{100 * max(abs(p - 0.95), abs(v - 0.95)):.3f}"]
        )
    return (
        "## Component calibration\n\n"
        f"Each module's own 95% coverage at every ρ ({R.samples:,} samples, binomial SE "
        f"{100 * se:.3f} pp). The position error is σp·z1 at every ρ, so its coverage is the "
        "same number in every row: only the velocity error's draws change with ρ.\n\n"
        + markdown_table(["ρ", "Position [%]", "Velocity [%]", "Max |dev| [pp]"], "rrrr", rows)
    )


def _analytic_section(R: Results, numbers: dict) -> str:
    """Eq. 5 beside the paper's printed value and our Monte Carlo coverage."""
    rows = []
    for a in R.doc["analytic_coverage"]:
        mc, se = R.coverage(a["rho"], "independence", a["level"])
        paper = next(
            (
                c
                for c in numbers["claim"]
                if c["quantity"] == "analytic_coverage" and same_value(c.get("rho"), a["rho"])
            ),
            None,
        )
        rows.append(
            [
                fmt_rho(a["rho"]),
                f"{a['std_interface'] ** 2:.4f}",
                f"{a['std_true'] ** 2:.4f}",
                f"{100 * a['coverage']:.3f}",
                paper["printed"] if paper else "",
                f"{100 * mc:.3f} ± {100 * se:.3f}",
            ]
        )
    return (
        "\n## Analytic coverage (Eq. 5)\n\n"
        "C = 2Φ(z·s_ind/s_true) − 1 for the nominal 95% independence interval, from "
        "`sim.stats.metrics.analytic_coverage`.\n\n"
        + markdown_table(
            ["ρ", "s_ind² [m²]", "s_true² [m²]", "Eq. 5 [%]", "Paper [%]", "Monte Carlo [%]"],
            "rrrrrr",
            rows,
        )
    )


def _instructive_section(R: Results) -> str:
    """The instructive trials, their outcomes and the command that replays each."""
    lines = ["\n## Instructive trials\n"]
    for t in R.doc["instructive_trials"]:
        if t["index"] is None:
            lines.append(f"- {t['rule']}: no trial qualifies.")
            continue
        outcome = ", ".join(
            f"{n}: {'collided' if o['collided'] else 'clear'}, {o['stop_steps']} stops"
            for n, o in t["outcomes"].items()
        )
        match = "reproduces" if t["replay_matches_batch"] else "DOES NOT reproduce"
        trials = f" --trials {R.trials}" if R.trials != TrialConfig().trials else ""
        lines.append(
            f"- {t['rule']}: trial {t['index']} ({outcome}). The pymunk replay {match} the "
            f"batch outcomes. `composim trial --rho={t['rho']:g} --index {t['index']}"
            f"{trials}` replays it."
        )
    return "\n".join(lines) + "\n"


def _extension_section(R: Results) -> str:
    """The extension interfaces' headline numbers (empty when the run has none)."""
    if not R.extensions:
        return ""
    rows = []
    for name in R.extensions:
        for rho in R.rho:
            cov = R.coverage(rho, name)[0]
            c = R.collisions("closedloop", rho, name)
            s = R.stops("closedloop", rho, name)
            rows.append([fmt_rho(rho), f"`{name}`", pct(cov), plus_minus(*c, 1), plus_minus(*s, 2)])
    return (
        "\n## Extension (not in the paper)\n\n"
        "The declared-bound interface of Eq. 6, |ρ| ≤ ρ̄, run on the same samples and matched "
        "trials; the paper reports no numbers for it.\n\n"
        + markdown_table(
            ["ρ", "Interface", "Future cov. [%]", "Coll. / 10k", "Stop steps"], "rlrrr", rows
        )
    )


# ----------------------------------------------------------------------------- comparison cells


def _claim_counts(qualitative: list[dict]) -> str:
    """The qualitative verdicts in one phrase: "23 of 24 hold literally; 1 within MC error; 0
    do not hold" (and how many no rule checks, if any)."""
    checked = [q for q in qualitative if q["verdict"] is not None]
    n = {v: sum(1 for q in checked if q["verdict"] == v) for v in (HOLDS, WITHIN_MC, FAILS)}
    text = (
        f"{n[HOLDS]} of {len(checked)} hold literally; {n[WITHIN_MC]} within Monte Carlo "
        f"error, not literally; {n[FAILS]} do not hold"
    )
    unchecked = len(qualitative) - len(checked)
    return text + (f"; {unchecked} not checked" if unchecked else "")


def _count(cs: list[Comparison]) -> tuple[int, int]:
    """(agree, differ) over the comparisons that have an estimate."""
    compared = [c for c in cs if c.estimates]
    agree = sum(c.agrees for c in compared)
    return agree, len(compared) - agree


def _comparison_row(c: Comparison, with_source: bool) -> list[str]:
    """One comparison's cells; with `with_source`, led by the claim id and where it stands."""
    ours, interval = _cells(c)
    paper = RELATION_MARK.get(c.relation, "") + c.printed.replace("\\%", "").replace(
        "over ", ""
    ).replace("nearly ", "")
    where = c.where
    if c.spec.get("scope") and not c.spec.get("rho"):
        where = c.spec["scope"]
    row = [
        QUANTITY_NAMES.get(c.quantity, c.quantity),
        where,
        paper,
        ours,
        interval,
        _verdict_cell(c),
        c.reason,
    ]
    if with_source:
        src = f"{c.spec.get('section', '')}, l. {c.line}" if c.line else c.spec.get("section", "")
        if not c.rendered:
            src += " (commented-out abstract)"
        row.insert(0, f"`{c.source}` ({src})")
    return row


def _verdict_cell(c: Comparison) -> str:
    if not c.estimates:
        return "not compared"
    return "agrees" if c.agrees else "**differs**"


def _cells(c: Comparison) -> tuple[str, str]:
    """(ours, our 95% MC interval) as shown in the report."""
    if not c.estimates:
        return "n/a", ""
    d = decimals_of(c.printed) + 1
    e = c.estimates[0] if len(c.estimates) == 1 else c.estimates[c.worst]
    if e.kind == "exact":
        interval = "exact"
    else:
        lo, hi = e.value - Z95 * e.se, e.value + Z95 * e.se
        if c.quantity != "stop_steps_difference":
            lo = max(lo, 0.0)  # every other quantity is non-negative
        if e.scale == 100:
            hi = min(hi, 100.0)  # a percentage
        interval = f"[{_show(lo, d)}, {_show(hi, d)}]"
    ours = _show(e.value, d)
    if len(c.estimates) > 1:
        lo = min(x.value for x in c.estimates)
        hi = max(x.value for x in c.estimates)
        ours = (
            f"{_show(lo, d)} – {_show(hi, d)} ({len(c.estimates)} values; "
            f"worst {e.label}: {_show(e.value, d)})"
        )
    return ours, interval


def _show(value: float, decimals: int) -> str:
    """A value with `decimals` decimals, or "n/a" for a missing or infinite one."""
    if value is None or not math.isfinite(value):
        return "n/a"
    return f"{value:.{decimals}f}"
