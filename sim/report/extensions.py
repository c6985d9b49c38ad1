"""The extension studies' files: their rows as CSV and a README.md that reads them out.

The studies themselves (beyond the paper, nothing here enters its tables) are computed by
`sim.experiments.extensions`.
"""

from __future__ import annotations

from sim.experiments.extensions import BUDGET_BOUNDS
from sim.io.formats import Column, fixed, percent, to_csv, to_table

DEPENDENCE_BAND_LEVEL = "0.5"  # the level whose conformal band the dependence table shows
SHOWN_COMPARISON_RHO = (-0.9, 0.0, 0.9)  # the paired comparisons the README lists

TEMPORAL_COLUMNS: list[Column] = [
    ("phi", lambda r: f"{r['temporal_phi']:g}"),
    ("rho", lambda r: f"{r['rho']:+.1f}"),
    ("interface", lambda r: r["interface"]),
    ("coll/10k", lambda r: fixed(1)(r["collisions_per_10k"])),
    ("±se", lambda r: fixed(1)(r["collisions_per_10k_se"])),
    ("stop steps", lambda r: fixed(2)(r["mean_stop_steps"])),
    ("±se ", lambda r: fixed(2)(r["mean_stop_steps_se"])),
]
COMPARISON_COLUMNS: list[Column] = [
    ("rho", lambda r: f"{r['rho']:+.1f}"),
    ("a", lambda r: r["interface_a"]),
    ("b", lambda r: r["interface_b"]),
    ("only a", lambda r: r["only_a_collided"]),
    ("only b", lambda r: r["only_b_collided"]),
    ("McNemar p", lambda r: f"{r['mcnemar_p']:.2g}"),
    ("stop a-b", lambda r: f"{r['stop_steps_diff']:+.3f}"),
    (
        "95% CI",
        lambda r: f"[{r['stop_steps_diff_ci'][0]:+.3f}, {r['stop_steps_diff_ci'][1]:+.3f}]",
    ),
]


def render_extension_tables(extensions: dict[str, list[dict]], results: dict) -> dict[str, str]:
    """The extension studies as CSV files and one README.md that reads them out.

    Args:
        extensions: The studies' rows by table name (results.json's `extensions`).
        results: The paper run's results document (for its protocol and label).

    Returns:
        File name (inside the run directory's extensions folder) -> text.
    """
    files = {f"{name}.csv": to_csv(rows) for name, rows in extensions.items()}
    files["README.md"] = _readme(extensions, results)
    return files


def r_levels(rows: list[dict]) -> list[str]:
    """The coverage levels of the dependence rows, as written."""
    return list(rows[0]["coverage"]) if rows else []


def _dependence_columns(rows: list[dict]) -> list[Column]:
    """The dependence table's columns: one coverage column per level of its rows."""
    level = DEPENDENCE_BAND_LEVEL
    return [
        ("marginals", lambda r: r["marginals"]),
        ("copula", lambda r: r["dependence"]),
        ("rho", lambda r: f"{r['achieved_rho']:+.3f}"),
        ("interface", lambda r: r["interface"]),
        ("pos cov95", lambda r: percent(r["component_coverage"]["position"])),
        ("vel cov95", lambda r: percent(r["component_coverage"]["velocity"])),
        *[(f"cov@{lv}", lambda r, lv=lv: percent(r["coverage"][lv])) for lv in r_levels(rows)],
        (
            f"conformal band@{level}",
            lambda r: (
                f"[{100 * r['conformal_band'][level][0]:.1f}, "
                f"{100 * r['conformal_band'][level][1]:.1f}]"
                if r.get("conformal_band")
                else ""
            ),
        ),
    ]


def _code_block_table(rows: list[dict], columns: list[Column]) -> str:
    """An aligned plain-text table in a Markdown code block (wide tables stay readable)."""
    return "```\n" + to_table(rows, columns) + "```\n"


def _readme(extensions: dict[str, list[dict]], results: dict) -> str:
    """README.md: what each study shows, with its table."""
    quick = results.get("protocol") == "quick"
    title = "# Beyond the paper" + (f" ({results['label']})" if quick else "")
    dependence = extensions["dependence"]
    guarantee = extensions["budget_guarantee"]
    holds = all(r["bound_covers_rho"] == r["at_least_nominal"] for r in guarantee)
    bounds = ", ".join(f"{b:g}" for b in BUDGET_BOUNDS)
    n_rho = len({r["rho"] for r in guarantee})
    shown_comparisons = [c for c in extensions["comparisons"] if c["rho"] in SHOWN_COMPARISON_RHO]
    return f"""{title}

Studies composim adds to the reproduction; nothing here enters the paper's tables.
Each CSV beside this file holds every number shown.

## Dependence that is not Gaussian (`dependence.csv`, `dependence.png`)

Both modules keep a calibrated marginal of standard deviation sigma (their own central
intervals cover at nominal), a copula couples them with Pearson correlation rho (its
parameter solved for rho), h = 3 s. The oracle knows the true composed variance, yet its
Gaussian interval misses when the composed error is not Gaussian; the distribution-free
conformal interface does not (its band: the 95% range of split-conformal coverage given one
calibration set of n_cal = 1000, Beta(k, n + 1 - k)).

{_code_block_table(dependence, _dependence_columns(dependence))}
## Coverage maps (`coverage_map.csv`, `coverage_map.png`)

Analytic 95% coverage (paper Eq. 5) over horizon h and rho: independence is conservative
where h rho < 0 and overconfident where h rho > 0; robust and budget are conservative
exactly where their bound covers h rho.

## The budget interface's guarantee (`budget_guarantee.csv`, `budget_guarantee.png`)

budget:RB at h = 3 s covers at least nominally exactly when rho <= RB, for every RB in
{bounds} and rho on a grid of {n_rho} values: {"holds" if holds else "DOES NOT HOLD"}.

## Errors correlated in time (`temporal.csv`, `temporal.png`)

Each error follows a stationary AR(1) across steps with coefficient phi (phi = 0 is the
paper's protocol, bit for bit); marginals and within-step dependence are unchanged.

{_code_block_table(extensions["temporal"], TEMPORAL_COLUMNS)}
## Paired statistics on matched trials (`comparisons.csv`)

The main closed-loop table's interfaces compared pairwise on the same trials: discordant
collisions with the exact McNemar p-value, and the mean stop-step difference with its
paired bootstrap 95% interval.

{_code_block_table(shown_comparisons, COMPARISON_COLUMNS)}"""
