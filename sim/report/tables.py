"""The paper run's tables (table1, sensitivity, calibration) as Markdown and CSV.

They are rendered from the results document alone and take no paper numbers, so the
tables hold our results only.
"""

from __future__ import annotations

from sim.io.formats import markdown_table, to_csv
from sim.report.display import display_name, fmt_rho, plus_minus
from sim.report.results import Results, level_key, same_value

TABLE1_HEADER = [
    "ρ",
    "Method",
    "Future cov. [%]",
    "NLL",
    "Brier",
    "ECE",
    "Coll. / 10k",
    "Stop steps",
]
CLOSED_LOOP_HEADER = [
    "ρ",
    "Method",
    "Coll. / 10k",
    "Swept / 10k",
    "Stop steps",
    "Completion time [s]",
    "Timeouts",
]
SENSITIVITY_KEYS = (
    "rho",
    "alpha",
    "interface",
    "collisions_per_10k",
    "collisions_per_10k_se",
    "stop_steps",
    "stop_steps_se",
)
CALIBRATION_HEADER = [
    "ρ",
    "n_cal",
    "Within tol. [%]",
    "Exact [%]",
    "Analytic cov. 5/50/95% [%]",
    "Test cov. 5/50/95% [%]",
]
QUANTILES = ("0.05", "0.5", "0.95")  # of the calibration table's coverage columns


def render_tables(results: dict) -> dict[str, str]:
    """Every table of a paper run from its results document alone: file name -> text."""
    return {
        "table1.md": render_table1_md(results),
        "table1.csv": to_csv(table1_rows(results)),
        "sensitivity.md": render_sensitivity_md(results),
        "sensitivity.csv": to_csv(sensitivity_rows(results)),
        "calibration.md": render_calibration_md(results),
        "calibration.csv": to_csv(calibration_rows(results)),
    }


def _heading(results: dict, title: str) -> str:
    """A table file's title line, labelled when the run is a quick one."""
    if results["protocol"] == "quick":
        return f"# {title} — {results['label']}\n"
    return f"# {title}\n"


# ----------------------------------------------------------------------------- table1


def table1_rows(results: dict) -> list[dict]:
    """One row per (rho, interface): the open-loop and closed-loop columns of Table I."""
    R = Results(results)
    rows = []
    for group, names in (("paper", R.interfaces), ("extension", R.extensions)):
        for rho in R.rho:
            for name in names:
                rows.append(_table1_row(R, group, rho, name))
    return rows


def _table1_row(R: Results, group: str, rho: float, name: str) -> dict:
    ol = R.openloop(rho, name)
    cl = R.closed("closedloop", rho, name)
    cov, cov_se = R.coverage(rho, name)
    return {
        "rho": rho,
        "interface": name,
        "group": group,
        "future_coverage": cov,
        "future_coverage_se": cov_se,
        "analytic_coverage": ol["analytic_coverage"][level_key(ol["analytic_coverage"], 0.95)],
        "nll": ol["nll"],
        "nll_se": ol["nll_se"],
        "brier": ol["brier"],
        "brier_se": ol["brier_se"],
        "ece": ol["ece"],
        "ece_se": ol["ece_se"],
        "collisions_per_10k": cl["collisions_per_10k"],
        "collisions_per_10k_se": cl["collisions_per_10k_se"],
        "swept_collisions_per_10k": cl["swept_collisions_per_10k"],
        "swept_collisions_per_10k_se": cl["swept_collisions_per_10k_se"],
        "stop_steps": cl["mean_stop_steps"],
        "stop_steps_se": cl["mean_stop_steps_se"],
        "completion_time_s": cl["mean_completion_time_s"],
        "completion_time_s_se": cl["mean_completion_time_s_se"],
        "timeouts": cl["timeouts"],
        "samples": ol["samples"],
        "trials": cl["trials"],
        "protocol": R.doc["protocol"],
    }


def render_table1_md(results: dict) -> str:
    """table1.md: the paper's Table I columns, the extensions, then every closed-loop column."""
    R = Results(results)
    rows = table1_rows(results)
    out = [_heading(results, "Table 1: composim's reproduction of the paper's Table I")]
    out.append(
        f"Seed {R.config['seed']}. Future coverage: nominal 95% interval, percent of "
        f"{R.samples:,} held-out samples. NLL [nats]; Brier score and ECE (15 bins) of the "
        f"conflict risk. Coll. / 10k: discrete collisions per 10,000 of {R.trials:,} matched "
        f"closed-loop trials at α = {R.alpha:g}; stop steps: mean per trial. ± is one Monte "
        f"Carlo standard error. Empirical fits the joint covariance on "
        f"{R.config['n_cal']:,} calibration samples.\n"
    )
    out.append(markdown_table(TABLE1_HEADER, "rlrrrrrr", _table1_cells(rows, "paper")))
    if R.extensions:
        names = ", ".join(f"`{n}`" for n in R.extensions)
        out.append(
            f"\n## Extension (not in the paper): {names}\n\n"
            "The declared-bound interface of the paper's Eq. 6 with |ρ| ≤ ρ̄ "
            "(ρ̄ = 1 is the robust bound), on the same samples and matched trials.\n"
        )
        out.append(markdown_table(TABLE1_HEADER, "rlrrrrrr", _table1_cells(rows, "extension")))
    out.append(
        "\n## Closed loop, every column\n\nSwept: collisions of the continuous-time (swept) "
        "test. Completion time: mean time to the goal [s].\n"
    )
    out.append(markdown_table(CLOSED_LOOP_HEADER, "rlrrrrr", _closed_loop_cells(rows)))
    return "\n".join(out)


def _table1_cells(rows: list[dict], group: str) -> list[list[str]]:
    """The Table I cells of one group ("paper" or "extension"); ρ is written once per block."""
    lines, last = [], None
    for r in rows:
        if r["group"] != group:
            continue
        lines.append(
            [
                fmt_rho(r["rho"]) if r["rho"] != last else "",
                display_name(r["interface"]),
                f"{100 * r['future_coverage']:.2f}",
                f"{r['nll']:.3f}",
                f"{r['brier']:.3f}",
                f"{r['ece']:.3f}",
                plus_minus(r["collisions_per_10k"], r["collisions_per_10k_se"], 1),
                plus_minus(r["stop_steps"], r["stop_steps_se"], 2),
            ]
        )
        last = r["rho"]
    return lines


def _closed_loop_cells(rows: list[dict]) -> list[list[str]]:
    """Every closed-loop column of every table1 row."""
    return [
        [
            fmt_rho(r["rho"]),
            display_name(r["interface"]),
            plus_minus(r["collisions_per_10k"], r["collisions_per_10k_se"], 1),
            plus_minus(r["swept_collisions_per_10k"], r["swept_collisions_per_10k_se"], 1),
            plus_minus(r["stop_steps"], r["stop_steps_se"], 2),
            plus_minus(r["completion_time_s"], r["completion_time_s_se"], 2),
            str(r["timeouts"]),
        ]
        for r in rows
    ]


# ----------------------------------------------------------------------------- sensitivity


def sensitivity_rows(results: dict) -> list[dict]:
    """One row per (rho, alpha, interface) of the threshold-sensitivity suite."""
    paper_interfaces = results["config"]["interfaces"]
    return [
        {
            "rho": r["rho"],
            "alpha": r["alpha"],
            "interface": r["interface"],
            "collisions_per_10k": r["collisions_per_10k"],
            "collisions_per_10k_se": r["collisions_per_10k_se"],
            "stop_steps": r["mean_stop_steps"],
            "stop_steps_se": r["mean_stop_steps_se"],
            "swept_collisions_per_10k": r["swept_collisions_per_10k"],
            "completion_time_s": r["mean_completion_time_s"],
            "trials": r["trials"],
            "seed": results["config"]["sensitivity"]["seed"],
            "group": "paper" if r["interface"] in paper_interfaces else "extension",
            "protocol": results["protocol"],
        }
        for r in results["sensitivity"]["rows"]
    ]


def render_sensitivity_md(results: dict) -> str:
    """sensitivity.md: collisions and stop steps per alpha, one table per rho."""
    cfg = results["config"]["sensitivity"]
    rows = sensitivity_rows(results)
    alphas = cfg["alpha"]
    out = [_heading(results, "Planner-threshold sensitivity (the paper's Appendix A)")]
    out.append(
        f"Seed {cfg['seed']} (the main seed + 1; the paper does not state its seed). "
        f"{cfg['trials']:,} matched trials per condition; ± is one Monte Carlo standard error. "
        f"Interfaces in `code` are composim extensions, not in the paper.\n"
    )
    header = ["Method"]
    header += [f"Coll. / 10k, α = {a:g}" for a in alphas]
    header += [f"Stop steps, α = {a:g}" for a in alphas]
    for rho in cfg["rho"]:
        lines = [_sensitivity_cells(results, rows, rho, name, alphas) for name in cfg["interfaces"]]
        out.append(f"\n## ρ = {fmt_rho(rho)}\n")
        out.append(markdown_table(header, "l" + "r" * (2 * len(alphas)), lines))
    return "\n".join(out)


def _sensitivity_cells(results: dict, rows: list[dict], rho, name: str, alphas) -> list[str]:
    """One interface's line at one rho: its name (`code` if an extension), then per alpha."""
    sel = {r["alpha"]: r for r in rows if same_value(r["rho"], rho) and r["interface"] == name}
    label = display_name(name)
    if name not in results["config"]["interfaces"]:
        label = f"`{name}`"
    line = [label]
    line += [
        plus_minus(sel[a]["collisions_per_10k"], sel[a]["collisions_per_10k_se"], 1) for a in alphas
    ]
    line += [plus_minus(sel[a]["stop_steps"], sel[a]["stop_steps_se"], 2) for a in alphas]
    return line


# ----------------------------------------------------------------------------- calibration


def calibration_rows(results: dict) -> list[dict]:
    """The rows of `composim calibration` (plus their SE and the exact fraction)."""
    return [{**r, "protocol": results["protocol"]} for r in results["calibration"]]


def render_calibration_md(results: dict) -> str:
    """calibration.md: the finite joint calibration study, one line per (rho, n_cal)."""
    cfg = results["config"]["calibration"]
    out = [_heading(results, "Finite joint calibration (the paper's Sec. IV-C)")]
    out.append(
        f"{cfg['reps']} repetitions per (ρ, n_cal); each fits the joint covariance on n_cal "
        f"calibration samples and is tested on {cfg['test_samples']:,} disjoint samples. "
        f"Within tol.: fraction of repetitions whose analytic {cfg['level']:.0%} coverage is "
        f"within {100 * cfg['tolerance']:g} percentage points of nominal, ± binomial SE; "
        "exact: the same probability from the χ² law of the fitted variance. Quantiles are "
        "over repetitions.\n"
    )
    lines = [
        [
            fmt_rho(r["rho"]),
            str(r["n_cal"]),
            plus_minus(
                100 * r["fraction_within_tolerance"], 100 * r["fraction_within_tolerance_se"], 1
            ),
            f"{100 * r['exact_fraction_within_tolerance']:.1f}",
            _quantiles(r["analytic_coverage_quantiles"]),
            _quantiles(r["test_coverage_quantiles"]),
        ]
        for r in results["calibration"]
    ]
    out.append(markdown_table(CALIBRATION_HEADER, "rrrrrr", lines))
    return "\n".join(out)


def _quantiles(quantiles: dict) -> str:
    """The 5/50/95% quantiles of a coverage in percent: "93.10 / 95.02 / 96.80"."""
    return " / ".join(f"{100 * quantiles[q]:.2f}" for q in QUANTILES)
