"""Rendering a paper run: the tables (from results.json) and the comparison with the paper.

`render_tables` turns a results document (what `sim.experiments.paper` saves as results.json) into
table1, sensitivity and calibration as Markdown and CSV; it takes no paper numbers, so the
tables hold our results only. `render_report` sets every number the paper states
(sim/data/paper_numbers.toml) beside ours, with our 95% Monte Carlo interval and a verdict
computed by a difference test; the paper's numbers are only ever compared against, never
used to compute or adjust a result. This is the one module that opens the numbers file.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from sim.io.formats import to_csv
from sim.stats.metrics import binomial_se

Z95 = 1.959963984540054  # two-sided 95% normal quantile
# Sample sizes behind the paper's numbers, per suite (paper_numbers.toml [protocol]).
PAPER_N = {
    "open_loop": 300_000,
    "closed_loop": 30_000,
    "closed_loop_sensitivity": 30_000,
    "finite_calibration": 400,
}
DISPLAY = {
    "independence": "Independence",
    "empirical": "Empirical",
    "oracle": "Oracle",
    "robust": "Robust",
}


def load_paper_numbers() -> dict:
    """The paper's numbers (package data sim/data/paper_numbers.toml), for comparison only."""
    with resources.files("sim").joinpath("data/paper_numbers.toml").open("rb") as f:
        return tomllib.load(f)


def display_name(interface: str) -> str:
    if interface.startswith("budget:"):
        return f"Budget (ρ̄ = {interface.split(':', 1)[1]})"
    return DISPLAY.get(interface, interface)


def fmt_rho(rho: float) -> str:
    if rho == 0:
        return "0.0"
    return f"{rho:+.1f}".replace("-", "−")


def _same(a, b) -> bool:
    return a is not None and b is not None and abs(float(a) - float(b)) < 1e-9


def _level_key(levels, level: float) -> str:
    return next(k for k in levels if _same(float(k), level))


# ----------------------------------------------------------------------------- results access


class Results:
    """Look-ups into a results document by (suite, rho, interface, alpha)."""

    def __init__(self, doc: dict) -> None:
        self.doc = doc
        self.quick = doc["protocol"] == "quick"
        cfg = doc["config"]
        self.config = cfg
        self.samples = cfg["samples"]
        self.trials = cfg["trials"]
        self.alpha = cfg["alpha"]
        self.rho = cfg["rho"]
        self.interfaces = cfg["interfaces"]
        self.extensions = cfg["extensions"]
        self.levels = cfg["levels"]

    def openloop(self, rho, interface) -> dict:
        return next(
            r for r in self.doc["openloop"] if _same(r["rho"], rho) and r["interface"] == interface
        )

    def closed(self, suite, rho, interface, alpha=None) -> dict:
        alpha = self.alpha if alpha is None else alpha
        return next(
            r
            for r in self.doc[suite]["rows"]
            if _same(r["rho"], rho) and r["interface"] == interface and _same(r["alpha"], alpha)
        )

    def contrast(self, suite, rho, interface, alpha=None) -> dict:
        alpha = self.alpha if alpha is None else alpha
        return next(
            r
            for r in self.doc[suite]["contrasts"]
            if _same(r["rho"], rho) and r["interface"] == interface and _same(r["alpha"], alpha)
        )

    def calibration(self, rho, n_cal) -> dict:
        return next(
            r for r in self.doc["calibration"] if _same(r["rho"], rho) and r["n_cal"] == n_cal
        )

    def components(self, rho) -> dict:
        return next(r for r in self.doc["components"] if _same(r["rho"], rho))

    def analytic(self, rho) -> dict:
        return next(r for r in self.doc["analytic_coverage"] if _same(r["rho"], rho))

    # values with their Monte Carlo standard errors

    def coverage(self, rho, interface, level=0.95) -> tuple[float, float]:
        row = self.openloop(rho, interface)
        p = row["coverage"][_level_key(row["coverage"], level)]
        return p, binomial_se(p, row["samples"])

    def score(self, name, rho, interface) -> tuple[float, float]:
        row = self.openloop(rho, interface)
        return row[name], row[f"{name}_se"]

    def collisions(self, suite, rho, interface, alpha=None) -> tuple[float, float]:
        row = self.closed(suite, rho, interface, alpha)
        return row["collisions_per_10k"], row["collisions_per_10k_se"]

    def stops(self, suite, rho, interface, alpha=None) -> tuple[float, float]:
        row = self.closed(suite, rho, interface, alpha)
        return row["mean_stop_steps"], row["mean_stop_steps_se"]


# ----------------------------------------------------------------------------- tables


def table1_rows(results: dict) -> list[dict]:
    """One row per (rho, interface): the open-loop and closed-loop columns of Table I."""
    R = Results(results)
    rows = []
    for group, names in (("paper", R.interfaces), ("extension", R.extensions)):
        for rho in R.rho:
            for name in names:
                ol = R.openloop(rho, name)
                cl = R.closed("closedloop", rho, name)
                cov, cov_se = R.coverage(rho, name)
                rows.append(
                    {
                        "rho": rho,
                        "interface": name,
                        "group": group,
                        "future_coverage": cov,
                        "future_coverage_se": cov_se,
                        "analytic_coverage": ol["analytic_coverage"][
                            _level_key(ol["analytic_coverage"], 0.95)
                        ],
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
                        "protocol": results["protocol"],
                    }
                )
    return rows


def _md_table(header: list[str], align: str, rows: list[list[str]]) -> str:
    marks = {"l": ":---", "r": "---:", "c": ":---:"}
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(marks[a] for a in align) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _pm(value: float, se: float, digits: int) -> str:
    return f"{value:.{digits}f} ± {se:.{digits}f}"


def _heading(results: dict, title: str) -> str:
    if results["protocol"] == "quick":
        return f"# {title} — {results['label']}\n"
    return f"# {title}\n"


def render_table1_md(results: dict) -> str:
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
    header = ["ρ", "Method", "Future cov. [%]", "NLL", "Brier", "ECE", "Coll. / 10k", "Stop steps"]

    def cells(group):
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
                    _pm(r["collisions_per_10k"], r["collisions_per_10k_se"], 1),
                    _pm(r["stop_steps"], r["stop_steps_se"], 2),
                ]
            )
            last = r["rho"]
        return lines

    out.append(_md_table(header, "rlrrrrrr", cells("paper")))
    if R.extensions:
        names = ", ".join(f"`{n}`" for n in R.extensions)
        out.append(
            f"\n## Extension (not in the paper): {names}\n\n"
            "The declared-bound interface of the paper's Eq. 6 with |ρ| ≤ ρ̄ "
            "(ρ̄ = 1 is the robust bound), on the same samples and matched trials.\n"
        )
        out.append(_md_table(header, "rlrrrrrr", cells("extension")))
    out.append(
        "\n## Closed loop, every column\n\nSwept: collisions of the continuous-time (swept) "
        "test. Completion time: mean time to the goal [s].\n"
    )
    detail = [
        [
            fmt_rho(r["rho"]),
            display_name(r["interface"]),
            _pm(r["collisions_per_10k"], r["collisions_per_10k_se"], 1),
            _pm(r["swept_collisions_per_10k"], r["swept_collisions_per_10k_se"], 1),
            _pm(r["stop_steps"], r["stop_steps_se"], 2),
            _pm(r["completion_time_s"], r["completion_time_s_se"], 2),
            str(r["timeouts"]),
        ]
        for r in rows
    ]
    out.append(
        _md_table(
            [
                "ρ",
                "Method",
                "Coll. / 10k",
                "Swept / 10k",
                "Stop steps",
                "Completion time [s]",
                "Timeouts",
            ],
            "rlrrrrr",
            detail,
        )
    )
    return "\n".join(out)


SENSITIVITY_KEYS = (
    "rho",
    "alpha",
    "interface",
    "collisions_per_10k",
    "collisions_per_10k_se",
    "stop_steps",
    "stop_steps_se",
)


def sensitivity_rows(results: dict) -> list[dict]:
    rows = []
    for r in results["sensitivity"]["rows"]:
        rows.append(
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
                "group": "paper"
                if r["interface"] in results["config"]["interfaces"]
                else "extension",
                "protocol": results["protocol"],
            }
        )
    return rows


def render_sensitivity_md(results: dict) -> str:
    cfg = results["config"]["sensitivity"]
    rows = sensitivity_rows(results)
    alphas = cfg["alpha"]
    out = [_heading(results, "Planner-threshold sensitivity (the paper's Appendix A)")]
    out.append(
        f"Seed {cfg['seed']} (the main seed + 1; the paper does not state its seed). "
        f"{cfg['trials']:,} matched trials per condition; ± is one Monte Carlo standard error. "
        f"Interfaces in `code` are composim extensions, not in the paper.\n"
    )
    for rho in cfg["rho"]:
        header = ["Method"]
        header += [f"Coll. / 10k, α = {a:g}" for a in alphas]
        header += [f"Stop steps, α = {a:g}" for a in alphas]
        lines = []
        for name in cfg["interfaces"]:
            sel = {r["alpha"]: r for r in rows if _same(r["rho"], rho) and r["interface"] == name}
            label = display_name(name)
            if name not in results["config"]["interfaces"]:
                label = f"`{name}`"
            line = [label]
            line += [
                _pm(sel[a]["collisions_per_10k"], sel[a]["collisions_per_10k_se"], 1)
                for a in alphas
            ]
            line += [_pm(sel[a]["stop_steps"], sel[a]["stop_steps_se"], 2) for a in alphas]
            lines.append(line)
        out.append(f"\n## ρ = {fmt_rho(rho)}\n")
        out.append(_md_table(header, "l" + "r" * (2 * len(alphas)), lines))
    return "\n".join(out)


def calibration_rows(results: dict) -> list[dict]:
    """The rows of `composim calibration` (plus their SE and the exact fraction)."""
    return [{**r, "protocol": results["protocol"]} for r in results["calibration"]]


def render_calibration_md(results: dict) -> str:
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
            _pm(100 * r["fraction_within_tolerance"], 100 * r["fraction_within_tolerance_se"], 1),
            f"{100 * r['exact_fraction_within_tolerance']:.1f}",
            " / ".join(
                f"{100 * r['analytic_coverage_quantiles'][q]:.2f}" for q in ("0.05", "0.5", "0.95")
            ),
            " / ".join(
                f"{100 * r['test_coverage_quantiles'][q]:.2f}" for q in ("0.05", "0.5", "0.95")
            ),
        ]
        for r in results["calibration"]
    ]
    header = [
        "ρ",
        "n_cal",
        "Within tol. [%]",
        "Exact [%]",
        "Analytic cov. 5/50/95% [%]",
        "Test cov. 5/50/95% [%]",
    ]
    out.append(_md_table(header, "rrrrrr", lines))
    return "\n".join(out)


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


def render_comparison(results: dict) -> dict[str, str]:
    """report.md and summary.md: our results beside the paper's numbers (read here only)."""
    numbers = load_paper_numbers()
    return {
        "report.md": render_report(results, numbers),
        "summary.md": render_summary(results, numbers),
    }


def render_run_directory(run_dir) -> dict[str, str]:
    """The tables and report of a paper run directory, rendered again from its results.json."""
    from sim.io.results import load_results

    results = load_results(Path(run_dir))
    return {**render_tables(results), **render_comparison(results)}


# ----------------------------------------------------------------------------- verdicts


@dataclass(frozen=True)
class Estimate:
    """One of our numbers in the paper's unit, with its Monte Carlo standard error.

    Attributes:
        label: Where it comes from, e.g. "ρ = +0.9, oracle".
        value: Our value [paper's unit].
        se: Our Monte Carlo standard error [paper's unit]; 0 for a closed form.
        kind: "proportion" (binomial, pooled test), "mean" (any other estimate) or "exact".
        n: Our sample size behind it (samples, trials or repetitions).
        scale: Paper's unit per fraction (100 for percent, 1e4 per 10k, else 1).
    """

    label: str
    value: float
    se: float
    kind: str
    n: int = 0
    scale: float = 1.0


@dataclass(frozen=True)
class Verdict:
    """A difference test of one paper number against one of ours.

    Attributes:
        agrees: Whether the paper's number is within the test's tolerance of ours.
        difference: Ours minus the paper's [paper's unit].
        se_difference: Standard error of the difference (both runs' Monte Carlo error).
        tolerance: 1.96 se_difference plus half a unit of the paper's last printed digit.
        z: |difference| / se_difference (inf for a closed form that differs).
    """

    agrees: bool
    difference: float
    se_difference: float
    tolerance: float
    z: float


def difference_se(estimate: Estimate, paper_value: float, n_paper: int | None) -> float:
    """Standard error of (ours - paper) when both are Monte Carlo estimates of one quantity.

    Proportions use the pooled two-sample binomial error sqrt(p (1 - p) (1/n + 1/n_paper));
    other estimates sqrt(se^2 + se_paper^2), the paper's error taken as ours scaled to its
    sample size: se sqrt(1 + n / n_paper) (sqrt(2) se at equal sizes).
    """
    if estimate.kind == "exact":
        return 0.0
    n_p = n_paper or estimate.n
    if estimate.kind == "proportion":
        p_ours = estimate.value / estimate.scale
        p_paper = min(max(paper_value / estimate.scale, 0.0), 1.0)
        pooled = (p_ours * estimate.n + p_paper * n_p) / (estimate.n + n_p)
        return estimate.scale * math.sqrt(
            max(pooled * (1.0 - pooled), 0.0) * (1.0 / estimate.n + 1.0 / n_p)
        )
    return estimate.se * math.sqrt(1.0 + estimate.n / n_p) if estimate.n else estimate.se * 2**0.5


def verdict(
    paper_value: float,
    half_unit: float,
    estimate: Estimate,
    relation: str = "eq",
    n_paper: int | None = None,
) -> Verdict:
    """Does the paper's number agree with ours? A two-sided 95% difference test.

    Agrees when |ours - paper| <= 1.96 SE(ours - paper) + half a unit of the paper's last
    printed digit. For a bound claim ("le": the paper's quantity is at most its value, "ge":
    at least), ours agrees when it does not exceed the bound by more than that tolerance.
    """
    se = difference_se(estimate, paper_value, n_paper)
    diff = estimate.value - paper_value
    tol = Z95 * se + half_unit + 1e-9 * max(1.0, abs(paper_value))
    if relation == "le":
        agrees = diff <= tol
    elif relation == "ge":
        agrees = -diff <= tol
    else:
        agrees = abs(diff) <= tol
    z = abs(diff) / se if se > 0 else (0.0 if abs(diff) <= tol else math.inf)
    return Verdict(bool(agrees), diff, se, tol, z)


def half_unit_of(printed: str) -> float:
    """Half a unit of the last printed digit: "86.47" -> 0.005, "100\\%" -> 0.5."""
    digits = "".join(c for c in printed if c.isdigit() or c == ".")
    decimals = len(digits.split(".", 1)[1]) if "." in digits else 0
    return 0.5 * 10.0**-decimals


def decimals_of(printed: str) -> int:
    digits = "".join(c for c in printed if c.isdigit() or c == ".")
    return len(digits.split(".", 1)[1]) if "." in digits else 0


# ----------------------------------------------------------------------------- our estimates


def _suite_key(suite: str) -> str:
    return "sensitivity" if suite == "closed_loop_sensitivity" else "closedloop"


def _where(rho, interface, alpha=None) -> str:
    parts = []
    if rho is not None:
        parts.append(f"ρ = {fmt_rho(rho)}")
    if interface is not None:
        parts.append(interface)
    if alpha is not None:
        parts.append(f"α = {alpha:g}")
    return ", ".join(parts)


def estimates_for(quantity: str, spec: dict, R: Results) -> list[Estimate]:
    """Our estimates of a paper quantity (one, or several for a claim over many settings).

    Raises:
        KeyError: for a quantity composim does not compute.
    """
    rho, name = spec.get("rho"), spec.get("interface")
    suite = spec.get("suite", "open_loop")
    alpha = spec.get("alpha")
    if quantity == "future_coverage":
        p, se = R.coverage(rho, name, spec.get("level", 0.95))
        return [Estimate(_where(rho, name), 100 * p, 100 * se, "proportion", R.samples, 100)]
    if quantity == "analytic_coverage":
        row = R.analytic(rho)
        return [Estimate(_where(rho, name), 100 * row["coverage"], 0.0, "exact")]
    if quantity in ("nll", "brier", "ece"):
        value, se = R.score(quantity, rho, name)
        return [Estimate(_where(rho, name), value, se, "mean", R.samples)]
    if quantity in ("collisions_per_10k", "stop_steps"):
        key = _suite_key(suite)
        row = R.closed(key, rho, name, alpha)
        if quantity == "collisions_per_10k":
            return [
                Estimate(
                    _where(rho, name, row["alpha"]),
                    row["collisions_per_10k"],
                    row["collisions_per_10k_se"],
                    "proportion",
                    row["trials"],
                    1e4,
                )
            ]
        return [
            Estimate(
                _where(rho, name, row["alpha"]),
                row["mean_stop_steps"],
                row["mean_stop_steps_se"],
                "mean",
                row["trials"],
            )
        ]
    if quantity in ("stop_steps_difference", "collision_ratio"):
        c = R.contrast(_suite_key(suite), rho, name, alpha)
        label = f"{_where(rho, name, c['alpha'])} vs {c['reference']}"
        n = R.closed(_suite_key(suite), rho, name, alpha)["trials"]
        if quantity == "stop_steps_difference":
            return [
                Estimate(
                    label, c["stop_steps_difference"], c["stop_steps_difference_se"], "mean", n
                )
            ]
        ratio = c["collision_ratio"]
        se = c["collision_ratio_se"]
        return [
            Estimate(
                label,
                math.nan if ratio is None else ratio,
                math.nan if se is None else se,
                "mean",
                n,
            )
        ]
    if quantity == "component_coverage":
        out = []
        for rho_ in R.rho:
            comp = R.components(rho_)
            for module in ("position", "velocity"):
                p = comp[module][_level_key(comp[module], spec.get("level", 0.95))]
                out.append(
                    Estimate(
                        f"ρ = {fmt_rho(rho_)}, {module}",
                        100 * p,
                        100 * binomial_se(p, R.samples),
                        "proportion",
                        R.samples,
                        100,
                    )
                )
        return out
    if quantity in ("component_coverage_max_deviation", "oracle_coverage_max_deviation"):
        level = spec.get("level", 0.95)
        values = []
        for rho_ in R.rho:
            if quantity == "oracle_coverage_max_deviation":
                values.append(
                    (R.coverage(rho_, "oracle", level)[0], f"ρ = {fmt_rho(rho_)}, oracle")
                )
            else:
                comp = R.components(rho_)
                for module in ("position", "velocity"):
                    key = _level_key(comp[module], level)
                    values.append((comp[module][key], f"ρ = {fmt_rho(rho_)}, {module}"))
        p, label = max(values, key=lambda v: abs(v[0] - level))
        se = 100 * binomial_se(level, R.samples)
        return [
            Estimate(
                f"max over {len(values)}: {label}", 100 * abs(p - level), se, "mean", R.samples
            )
        ]
    if quantity == "fraction_within_tolerance":
        out = []
        for rho_ in R.config["calibration"]["rho"]:
            row = R.calibration(rho_, spec["n_cal"])
            p = row["fraction_within_tolerance"]
            out.append(
                Estimate(
                    f"ρ = {fmt_rho(rho_)}, n_cal = {spec['n_cal']}",
                    100 * p,
                    100 * row["fraction_within_tolerance_se"],
                    "proportion",
                    row["reps"],
                    100,
                )
            )
        return out
    raise KeyError(quantity)


# ----------------------------------------------------------------------------- comparisons


@dataclass
class Comparison:
    """One paper number beside ours."""

    source: str  # "Table I" or a claim id
    where: str
    quantity: str
    printed: str
    paper: float
    relation: str
    suite: str
    spec: dict
    estimates: list[Estimate]
    verdicts: list[Verdict]
    reason: str = ""
    category: str = ""
    rendered: bool = True
    line: int | None = None

    @property
    def agrees(self) -> bool:
        return all(v.agrees for v in self.verdicts)

    @property
    def worst(self) -> int:
        def key(i):
            v = self.verdicts[i]
            return (not v.agrees, v.z if math.isfinite(v.z) else 1e300)

        return max(range(len(self.verdicts)), key=key)


TABLE1_QUANTITIES = (
    ("future_coverage", "open_loop"),
    ("nll", "open_loop"),
    ("brier", "open_loop"),
    ("ece", "open_loop"),
    ("collisions_per_10k", "closed_loop"),
    ("stop_steps", "closed_loop"),
)


def _printed(value: float, decimals: int) -> str:
    return f"{value:.{decimals}f}"


def compare_all(results: dict, numbers: dict) -> list[Comparison]:
    """Every number of the paper beside ours, with its verdict and (if it differs) a reason."""
    R = Results(results)
    out = []
    decimals = numbers["table1_decimals"]
    for row in numbers["table1"]:
        for quantity, suite in TABLE1_QUANTITIES:
            spec = {
                "rho": row["rho"],
                "interface": row["interface"],
                "suite": suite,
                "alpha": numbers["protocol"]["alpha"] if suite == "closed_loop" else None,
                "level": numbers["protocol"]["headline_level"],
            }
            printed = _printed(row[quantity], decimals[quantity])
            out.append(
                _compare(
                    R,
                    source="Table I",
                    quantity=quantity,
                    printed=printed,
                    paper=row[quantity],
                    relation="eq",
                    spec=spec,
                    line=row.get("line"),
                )
            )
    for claim in numbers["claim"]:
        printed = claim.get("printed", str(claim["value"]))
        out.append(
            _compare(
                R,
                source=claim["id"],
                quantity=claim["quantity"],
                printed=printed,
                paper=claim["value"],
                relation=claim["relation"],
                spec=claim,
                rendered=claim.get("rendered", True),
                line=claim.get("line"),
            )
        )
    for c in out:
        if not c.agrees:
            c.category, c.reason = explain(c, R, numbers)
    return out


def _compare(R, *, source, quantity, printed, paper, relation, spec, rendered=True, line=None):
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
        where=_where(spec.get("rho"), spec.get("interface"), spec.get("alpha"))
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


def _table1_value(numbers: dict, rho, interface, quantity):
    for row in numbers["table1"]:
        if _same(row["rho"], rho) and row["interface"] == interface:
            return row[quantity]
    return None


def _sensitivity_value(numbers: dict, rho, interface, quantity, alpha):
    for c in numbers["claim"]:
        if (
            c["suite"] == "closed_loop_sensitivity"
            and c["quantity"] == quantity
            and _same(c.get("rho"), rho)
            and c.get("interface") == interface
            and _same(c.get("alpha"), alpha)
        ):
            return c["value"]
    return None


def _variance_offset_from_coverage(coverage: float, level: float) -> float:
    """Composed-variance ratio - 1 implied by a coverage under a Gaussian law (Eq. 5 inverted)."""
    from scipy.special import ndtri

    z = float(ndtri(0.5 * (1 + level)))
    return (float(ndtri(0.5 * (1 + coverage))) / z) ** 2 - 1.0


def explain(c: Comparison, R: Results, numbers: dict) -> tuple[str, str]:
    """A one-line reason for a difference, from computed categories.

    Categories, tried in order: the paper's arithmetic (a closed form that the paper
    misprints), a different calibration draw (the empirical interface depends on its
    calibration samples, which the SE of the test sample does not cover), Monte Carlo
    error (within 3 SE of the difference), else unexplained.
    """
    if not c.estimates:
        return "not compared", "composim does not compute this quantity"
    i = c.worst
    e, v = c.estimates[i], c.verdicts[i]
    if e.kind == "exact":
        p = numbers["protocol"]
        return (
            "paper's arithmetic",
            f"paper's arithmetic: Eq. 5 gives {e.value:.{decimals_of(c.printed)}f} with the "
            f"stated constants (σp = {p['sigma_p']:.2f} m, σv = {p['sigma_v']:.2f} m/s, "
            f"H = {p['horizon']:g} s; exact value {e.value:.4f})",
        )
    interface = c.spec.get("interface")
    rho = c.spec.get("rho")
    if interface == "empirical" and rho is not None and c.suite in ("open_loop", "closed_loop"):
        found = _calibration_draw(c, v, R, numbers, rho)
        if found is not None:
            return "calibration draw", found
    if v.z <= 3.0:
        note = ""
        if c.suite in ("closed_loop", "closed_loop_sensitivity") and c.quantity in (
            "collisions_per_10k",
            "stop_steps",
        ):
            alpha = c.spec.get("alpha") or numbers["protocol"]["alpha"]
            if _same(alpha, numbers["protocol"]["alpha"]):
                a = _table1_value(numbers, rho, interface, c.quantity)
                b = _sensitivity_value(numbers, rho, interface, c.quantity, alpha)
                if a is not None and b is not None:
                    k = abs(a - b) / v.se_difference if v.se_difference > 0 else math.inf
                    note = (
                        f"; the paper's own two seeds (Table I, Appendix A) give {a:g} and "
                        f"{b:g} here, {k:.1f} SE apart"
                    )
        return (
            "Monte Carlo",
            f"Monte Carlo: {v.z:.1f} SE of the difference "
            f"(ours {v.difference:+.{decimals_of(c.printed) + 1}f}){note}",
        )
    return (
        "unexplained",
        f"not Monte Carlo error ({v.z:.1f} SE of the difference): the paper's protocol or "
        "implementation differs from ours here",
    )


def _response_at(R: Results, rho: float, quantity: str, ratio: float) -> float | None:
    """Our open-loop metric for a Gaussian interface with variance ratio `ratio` (interpolated
    linearly in the ratio on the same samples; None outside the computed range)."""
    rows = sorted(
        (r for r in R.doc.get("variance_response", []) if _same(r["rho"], rho)),
        key=lambda r: r["ratio"],
    )
    for a, b in itertools.pairwise(rows):
        if a["ratio"] <= ratio <= b["ratio"]:
            w = (ratio - a["ratio"]) / (b["ratio"] - a["ratio"])
            return (1 - w) * a[quantity] + w * b[quantity]
    return None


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
    true_var = _true_variance(R, rho)
    ours = R.openloop(rho, "empirical")["variance"] / true_var - 1.0
    paper_cov = _table1_value(numbers, rho, "empirical", "future_coverage")
    theirs = None if paper_cov is None else _variance_offset_from_coverage(paper_cov / 100, 0.95)
    head = (
        f"different calibration draw (empirical depends on its {spread['n_cal']:,} calibration "
        f"samples): ours fits the composed variance {ours:+.1%} off the truth"
    )
    if theirs is not None:
        head += f", the paper's {theirs:+.1%} (from its {paper_cov:.2f}% coverage)"
    d = decimals_of(c.printed) + 1
    if c.quantity == "future_coverage":
        sd = 100 * spread["coverage_sd"]
        k = abs(v.difference) / math.hypot(v.se_difference, math.sqrt(2) * sd)
        if k <= Z95:
            return (
                f"{head}; the draw-to-draw s.d. of the coverage is {sd:.2f} pp and the "
                f"difference is {k:.1f} s.d. of two draws"
            )
        return None
    if c.suite == "open_loop" and theirs is not None:
        predicted = _response_at(R, rho, c.quantity, 1.0 + theirs)
        if predicted is not None and abs(predicted - c.paper) <= v.tolerance:
            return (
                f"{head}; with the paper's variance our samples give {predicted:.{d}f} "
                f"(paper {c.printed})"
            )
        return None
    if c.suite == "closed_loop":
        paper_gap = _gap(numbers, rho, c.quantity)
        if paper_gap is None:
            return None
        get = R.collisions if c.quantity == "collisions_per_10k" else R.stops
        ours_gap = get("closedloop", rho, "empirical")[0] - get("closedloop", rho, "oracle")[0]
        ours_value = c.paper + v.difference
        oracle_part = (c.paper - paper_gap) - (ours_value - ours_gap)  # paper's - our oracle
        if abs(oracle_part) <= v.tolerance:
            k = R.contrast("closedloop", rho, "empirical")
            if c.quantity == "stop_steps":
                gap_se = k["stop_steps_difference_se"]
            else:
                discordant = k["collisions"] + k["reference_collisions"] - 2 * k["both_collided"]
                gap_se = 1e4 * math.sqrt(max(discordant, 1)) / R.trials
            return (
                f"{head}; empirical − oracle is {paper_gap:+.{d}f} in the paper and "
                f"{ours_gap:+.{d}f} ± {gap_se:.{d}f} (paired SE) here, while the oracles "
                "(no calibration draw) agree within Monte Carlo error, so the difference lies "
                "in the empirical interface (not checked that the paper's implied variance "
                "would produce the paper's gap)"
            )
    return None


def _gap(numbers: dict, rho, quantity: str) -> float | None:
    a = _table1_value(numbers, rho, "empirical", quantity)
    b = _table1_value(numbers, rho, "oracle", quantity)
    return None if a is None or b is None else a - b


def _true_variance(R: Results, rho: float) -> float:
    ol = R.config["openloop"]
    sp, sv, h = ol["sigma_p"], ol["sigma_v"], ol["horizon"][0]
    return sp * sp + h * h * sv * sv + 2 * h * rho * sp * sv


# ----------------------------------------------------------------------------- qualitative


QualitativeRule = Callable[[Results], tuple[bool, str]]
QUALITATIVE: dict[str, QualitativeRule] = {}


def rule(name: str):
    def register(fn: QualitativeRule) -> QualitativeRule:
        QUALITATIVE[name] = fn
        return fn

    return register


def _pp(x: float) -> str:
    return f"{100 * x:.2f}"


@rule("component_marginals_invariant_in_rho")
def _(R: Results):
    worst_z, worst_95 = 0.0, 0.0
    for rho in R.rho:
        comp = R.components(rho)
        for module in ("position", "velocity"):
            for lv, p in comp[module].items():
                se = binomial_se(float(lv), R.samples)
                worst_z = max(worst_z, abs(p - float(lv)) / se)
                if _same(float(lv), 0.95):
                    worst_95 = max(worst_95, abs(p - 0.95))
    se95 = binomial_se(0.95, R.samples)
    ok = worst_z <= 3.0 and worst_95 <= 0.0006 + 0.00005 + Z95 * math.sqrt(2) * se95
    return ok, (
        f"max |component coverage − nominal| {worst_z:.1f} SE over {len(R.rho)} ρ × 2 modules "
        f"× {len(R.levels)} levels; at 95%: {100 * worst_95:.3f} pp"
    )


@rule("coverage_differences_only_monte_carlo")
def _(R: Results):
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
def _(R: Results):
    cov = [R.coverage(rho, "independence")[0] for rho in R.rho]
    ok = all(a > b for a, b in itertools.pairwise(cov))
    return ok, " → ".join(_pp(c) for c in cov) + " %"


@rule("ind_overconfident_positive_underconfident_negative_all_levels")
def _(R: Results):
    good = 0
    for lv in R.levels:
        level = float(lv)
        cov = [(rho, R.coverage(rho, "independence", level)[0]) for rho in R.rho]
        sided = all((c < level) if rho > 0 else (c > level) for rho, c in cov if rho != 0)
        falling = all(a[1] > b[1] for a, b in itertools.pairwise(cov))
        good += sided and falling
    return good == len(R.levels), f"holds at {good} of {len(R.levels)} levels"


@rule("analytic_matches_empirical_ind_coverage")
def _(R: Results):
    diffs = []
    for row in R.doc["analytic_coverage"]:
        mc, se = R.coverage(row["rho"], "independence", row["level"])
        diffs.append((row["rho"], abs(mc - row["coverage"]), se))
    ok = all(d <= max(0.002, 3 * se) for _, d, se in diffs)
    return ok, "; ".join(f"ρ = {fmt_rho(r)}: |Eq. 5 − MC| = {100 * d:.3f} pp" for r, d, _ in diffs)


@rule("oracle_calibrated_all_rho")
def _(R: Results):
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
def _(R: Results):
    n_i, n_o = R.score("nll", 0.9, "independence")[0], R.score("nll", 0.9, "oracle")[0]
    b_i, b_o = R.score("brier", 0.9, "independence")[0], R.score("brier", 0.9, "oracle")[0]
    return n_i > n_o and b_i > b_o, (
        f"NLL {n_i:.3f} vs {n_o:.3f} ({n_i / n_o:.3f}×), Brier {b_i:.4f} vs {b_o:.4f} "
        f"({b_i / b_o:.3f}×)"
    )


@rule("ind_ece_grows_away_from_rho0")
def _(R: Results):
    e = {rho: R.score("ece", rho, "independence")[0] for rho in (0.0, 0.9, -0.9)}
    return e[0.0] < e[0.9] < e[-0.9], (
        f"ECE {e[0.0]:.3f} (ρ = 0) < {e[0.9]:.3f} (+0.9) < {e[-0.9]:.3f} (−0.9)"
    )


@rule("positive_dependence_collision_ratio")
def _(R: Results):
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
def _(R: Results):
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
def _(R: Results):
    parts, ok = [], True
    for rho in (-0.9, 0.9):
        cov = R.coverage(rho, "empirical")[0]
        ee, eo = R.score("ece", rho, "empirical")[0], R.score("ece", rho, "oracle")[0]
        ok &= abs(cov - 0.95) < 0.02 and abs(ee - eo) < 0.01
        parts.append(f"ρ = {fmt_rho(rho)}: coverage {_pp(cov)}%, ECE {ee:.3f} vs oracle {eo:.3f}")
    return ok, "; ".join(parts)


@rule("finite_calibration_improves_with_n")
def _(R: Results):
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
def _(R: Results):
    cr = R.collisions("closedloop", 0.9, "robust")[0]
    co = R.collisions("closedloop", 0.9, "oracle")[0]
    ci = R.collisions("closedloop", 0.9, "independence")[0]
    cov = R.coverage(0.9, "robust")[0]
    below, z = _at_most(R, "closedloop", 0.9, "robust")
    ok = below and cr < 0.5 * ci and cov >= 0.95
    return ok, (
        f"collisions robust {cr:.1f}, oracle {co:.1f} (paired z = {z:+.1f}), independence "
        f"{ci:.1f}; robust coverage {_pp(cov)}%"
    )


def _paper(R: Results) -> list[str]:
    return list(R.interfaces)


def _at_most(R: Results, suite: str, rho: float, name: str, alpha=None) -> tuple[bool, float]:
    """Collisions of `name` <= the oracle's, up to Monte Carlo error (paired on matched trials).

    The count difference a - b of matched binary outcomes has standard error ~sqrt of the
    number of discordant trials, a + b - 2 n11 (McNemar).

    Returns:
        (holds, z of the excess a - b).
    """
    c = R.contrast(suite, rho, name, alpha)
    a, b, both = c["collisions"], c["reference_collisions"], c["both_collided"]
    se = math.sqrt(max(a + b - 2 * both, 1))
    z = (a - b) / se
    return z <= Z95, z


@rule("robust_conservative_under_negative_dependence")
def _(R: Results):
    names = _paper(R)
    cov = {n: R.coverage(-0.9, n)[0] for n in names}
    ece = {n: R.score("ece", -0.9, n)[0] for n in names}
    stop = {n: R.stops("closedloop", -0.9, n)[0] for n in names}
    ok = all(max(d, key=d.get) == "robust" for d in (cov, ece, stop))
    return ok, (
        f"robust at ρ = −0.9: coverage {_pp(cov['robust'])}%, ECE {ece['robust']:.3f}, "
        f"stop steps {stop['robust']:.2f} (next highest: {sorted(stop.values())[-2]:.2f})"
    )


@rule("robust_safer_but_more_conservative_everywhere")
def _(R: Results):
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
def _(R: Results):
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


def _alphas(R: Results) -> list[float]:
    return list(R.config["sensitivity"]["alpha"])


@rule("sens_positive_collision_ordering_all_alpha")
def _(R: Results):
    pairs = [
        (
            a,
            R.collisions("sensitivity", 0.9, "independence", a)[0],
            R.collisions("sensitivity", 0.9, "oracle", a)[0],
        )
        for a in _alphas(R)
    ]
    return all(
        i > o for _, i, o in pairs
    ), "independence vs oracle collisions at ρ = +0.9: " + ", ".join(
        f"α = {a:g}: {i:.1f} vs {o:.1f}" for a, i, o in pairs
    )


@rule("sens_negative_stop_ordering_all_alpha")
def _(R: Results):
    pairs = [
        (
            a,
            R.stops("sensitivity", -0.9, "independence", a)[0],
            R.stops("sensitivity", -0.9, "oracle", a)[0],
        )
        for a in _alphas(R)
    ]
    return all(
        i > o for _, i, o in pairs
    ), "independence vs oracle stop steps at ρ = −0.9: " + ", ".join(
        f"α = {a:g}: {i:.2f} vs {o:.2f}" for a, i, o in pairs
    )


@rule("sens_robust_follows_oracle_positive")
def _(R: Results):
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
def _(R: Results):
    ok, parts = True, []
    for a in _alphas(R):
        r, i, o = (
            R.stops("sensitivity", -0.9, n, a)[0] for n in ("robust", "independence", "oracle")
        )
        ok &= r > i > o
        parts.append(f"α = {a:g}: {r:.2f} > {i:.2f} > {o:.2f}")
    return ok, "stop steps robust > independence > oracle at ρ = −0.9: " + ", ".join(parts)


@rule("sens_conclusions_unchanged_vs_table1")
def _(R: Results):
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
def _(R: Results):
    b = R.doc["budget_identity"]
    ok = b["max_abs_difference_robust_budget1"] <= 1e-12 and b["true_variance_in_band"]
    return ok, (
        f"max |robust − budget:1| variance {b['max_abs_difference_robust_budget1']:.1e} m² over "
        f"h ∈ [−6, 6] s; budget:1 at H: {b['budget1_variance_at_horizon']:.4f} m²; true variance "
        f"in the Eq. 6 band: {'yes' if b['true_variance_in_band'] else 'no'}"
    )


@rule("ind_equals_oracle_at_rho0")
def _(R: Results):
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
def _(R: Results):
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


def check_qualitative(results: dict, numbers: dict) -> list[dict]:
    """Each qualitative claim of the paper checked on our results: yes/no and our numbers."""
    R = Results(results)
    out = []
    for q in numbers["qualitative"]:
        fn = QUALITATIVE.get(q["id"])
        if fn is None:
            out.append({**q, "holds": None, "ours": "no rule in sim/report.py"})
            continue
        holds, ours = fn(R)
        out.append({**q, "holds": bool(holds), "ours": ours})
    return out


# ----------------------------------------------------------------------------- report.md


def _show(value: float, decimals: int) -> str:
    if value is None or not math.isfinite(value):
        return "n/a"
    return f"{value:.{decimals}f}"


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


def _verdict_cell(c: Comparison) -> str:
    if not c.estimates:
        return "not compared"
    return "agrees" if c.agrees else "**differs**"


def _comparison_row(c: Comparison, with_source: bool) -> list[str]:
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


def _count(cs: list[Comparison]) -> tuple[int, int]:
    compared = [c for c in cs if c.estimates]
    agree = sum(c.agrees for c in compared)
    return agree, len(compared) - agree


def render_report(results: dict, numbers: dict) -> str:
    """report.md: every number the paper states beside ours, with verdicts and reasons."""
    R = Results(results)
    comparisons = compare_all(results, numbers)
    qualitative = check_qualitative(results, numbers)
    table1 = [c for c in comparisons if c.source == "Table I"]
    claims = [c for c in comparisons if c.source != "Table I"]
    agree, differ = _count(comparisons)
    mc = [c for c in comparisons if c.estimates and c.estimates[0].kind != "exact"]
    title = "# composim paper: reproduction report"
    if R.quick:
        title += f" — {results['label']}"
    out = [title, ""]
    cfg = R.config
    out.append(
        f"Reproduction of *Marginal Calibration Does Not Compose* "
        f"({'quick run' if R.quick else 'paper protocol'}): seed {cfg['seed']} "
        f"(sensitivity suite {cfg['sensitivity']['seed']}), {R.samples:,} open-loop samples, "
        f"{R.trials:,} closed-loop trials per condition, {cfg['calibration_reps']} calibration "
        f"repetitions. Paper numbers from `sim/data/paper_numbers.toml` (compared, never used "
        f"by the code that computes ours).\n"
    )
    out.append("## Summary\n")
    holds = sum(1 for q in qualitative if q["holds"])
    checked = sum(1 for q in qualitative if q["holds"] is not None)
    by_cat: dict[str, int] = {}
    for c in comparisons:
        if c.estimates and not c.agrees:
            by_cat[c.category] = by_cat.get(c.category, 0) + 1
    cats = ", ".join(f"{k}: {v}" for k, v in sorted(by_cat.items(), key=lambda kv: -kv[1]))
    distinct = {
        (c.quantity, c.suite, c.where, c.paper) for c in comparisons if c.estimates and not c.agrees
    }
    out.append(
        f"- {len(comparisons)} paper numbers ({len(table1)} in Table I, {len(claims)} in the "
        f"text): **{agree} agree, {differ} differ**"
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
    out.append(f"- Qualitative claims: **{holds} of {checked} hold** on our results.")
    if R.quick:
        out.append(
            f"- {results['label']}: intervals are about {math.sqrt(10):.1f}× wider than a "
            "full run's."
        )
    out.append("")
    out.append("## Protocol details the paper does not state\n")
    out.append(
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
    out.append("## How a verdict is computed\n")
    out.append(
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
    diffs = [c for c in comparisons if c.estimates and not c.agrees]
    out.append("## Differences\n")
    if diffs:
        for c in diffs:
            ours, _ = _cells(c)
            src = "Table I" if c.source == "Table I" else f"`{c.source}`"
            out.append(
                f"- {src}, {QUANTITY_NAMES.get(c.quantity, c.quantity)} at {c.where}: paper "
                f"{c.printed.replace(chr(92) + '%', '')}, ours {ours} — {c.reason}."
            )
    else:
        out.append("None.")
    out.append("")
    out.append("## Table I\n")
    header = ["Quantity", "Setting", "Paper", "Ours", "Our 95% MC interval", "Verdict", "Reason"]
    out.append(_md_table(header, "llrrrll", [_comparison_row(c, False) for c in table1]))
    out.append("## Numbers stated in the text\n")
    out.append(
        "`rendered = false` claims come from a second abstract paragraph that is commented "
        "out in the .tex and does not appear in the PDF.\n"
    )
    header = ["Claim", *header]
    out.append(_md_table(header, "lllrrrll", [_comparison_row(c, True) for c in claims]))
    out.append("## Qualitative claims\n")
    qrows = [
        [
            f"`{q['id']}` ({q['section']}, {q['kind']})",
            q["check"],
            {True: "yes", False: "**no**", None: "not checked"}[q["holds"]],
            q["ours"],
        ]
        for q in qualitative
    ]
    out.append(_md_table(["Claim", "Check", "Holds", "Ours"], "llll", qrows))
    out.append(_component_section(R))
    out.append(_analytic_section(R, numbers))
    out.append(_instructive_section(R))
    out.append(_extension_section(R))
    return "\n".join(out)


def _component_section(R: Results) -> str:
    se = binomial_se(0.95, R.samples)
    rows = []
    for rho in R.rho:
        comp = R.components(rho)
        p = comp["position"][_level_key(comp["position"], 0.95)]
        v = comp["velocity"][_level_key(comp["velocity"], 0.95)]
        rows.append(
            [fmt_rho(rho), _pp(p), _pp(v), f"{100 * max(abs(p - 0.95), abs(v - 0.95)):.3f}"]
        )
    return (
        "## Component calibration\n\n"
        f"Each module's own 95% coverage at every ρ ({R.samples:,} samples, binomial SE "
        f"{100 * se:.3f} pp). The position error is σp·z1 at every ρ, so its coverage is the "
        "same number in every row: only the velocity error's draws change with ρ.\n\n"
        + _md_table(["ρ", "Position [%]", "Velocity [%]", "Max |dev| [pp]"], "rrrr", rows)
    )


def _analytic_section(R: Results, numbers: dict) -> str:
    rows = []
    for a in R.doc["analytic_coverage"]:
        mc, se = R.coverage(a["rho"], "independence", a["level"])
        paper = next(
            (
                c
                for c in numbers["claim"]
                if c["quantity"] == "analytic_coverage" and _same(c.get("rho"), a["rho"])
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
        + _md_table(
            ["ρ", "s_ind² [m²]", "s_true² [m²]", "Eq. 5 [%]", "Paper [%]", "Monte Carlo [%]"],
            "rrrrrr",
            rows,
        )
    )


def _instructive_section(R: Results) -> str:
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
        lines.append(
            f"- {t['rule']}: trial {t['index']} ({outcome}). The pymunk replay {match} the "
            f"batch outcomes. `composim trial --rho={t['rho']:g} --index {t['index']}"
            f"{' --trials ' + str(R.trials) if R.trials != 30000 else ''}` replays it."
        )
    return "\n".join(lines) + "\n"


def _extension_section(R: Results) -> str:
    if not R.extensions:
        return ""
    rows = []
    for name in R.extensions:
        for rho in R.rho:
            cov = R.coverage(rho, name)[0]
            c = R.collisions("closedloop", rho, name)
            s = R.stops("closedloop", rho, name)
            rows.append([fmt_rho(rho), f"`{name}`", _pp(cov), _pm(*c, 1), _pm(*s, 2)])
    return (
        "\n## Extension (not in the paper)\n\n"
        "The declared-bound interface of Eq. 6, |ρ| ≤ ρ̄, run on the same samples and matched "
        "trials; the paper reports no numbers for it.\n\n"
        + _md_table(
            ["ρ", "Interface", "Future cov. [%]", "Coll. / 10k", "Stop steps"], "rlrrr", rows
        )
    )


def render_summary(results: dict, numbers: dict) -> str:
    """summary.md: the headline verdict counts and where everything is."""
    comparisons = compare_all(results, numbers)
    qualitative = check_qualitative(results, numbers)
    agree, differ = _count(comparisons)
    holds = sum(1 for q in qualitative if q["holds"])
    title = "# composim paper"
    if results["protocol"] == "quick":
        title += f" — {results['label']}"
    return (
        f"{title}\n\n"
        f"- Paper numbers: {agree} agree, {differ} differ (report.md).\n"
        f"- Qualitative claims: {holds} of {len(qualitative)} hold (report.md).\n"
        "- Tables: table1.md/.csv, sensitivity.md/.csv, calibration.md/.csv; every number in "
        "results.json; per-trial outcomes in trials.parquet; condition rows in summary.csv.\n"
        "- Figures: figure1.png, figure2.png, reliability.png; recordings under recordings/.\n"
    )
