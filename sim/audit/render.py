"""The audit for readers: the JSON document, the terminal table and audit.md."""

from __future__ import annotations

import re
from pathlib import Path

from sim.audit.analysis import AuditResult
from sim.audit.config import AuditConfig, Composition, target_level
from sim.audit.logs import AuditLog
from sim.audit.text import ci_text, format_p, p_clause, shown
from sim.io.formats import Column, percent, to_table

# the methods in short, written into every document's "notes" and into audit.md
NOTES = {
    "sigma": "per module: reported (a column of per-row sigmas), declared (a constant "
    "given to --sigmas) or fitted (the module's sample standard deviation, ddof = 1)",
    "rho": "correlation of the standardised errors e_i / sigma_i (with fitted sigmas: the "
    "Pearson correlation of the errors); rho_ci: Fisher z; rho_ci_bootstrap: percentile",
    "p_value_independence": "two modules: t test of rho = 0; k modules: Bartlett's test of "
    "sphericity (p_value_pairs: per-pair t tests, Holm-adjusted)",
    "coverage": "independence, oracle, robust, budget: plug-in analytic coverage "
    "2 Phi(z_c s_I / s_true) - 1 with s_true from the sample covariance, averaged over rows, "
    "bootstrap percentile interval; conformal: split conformal on |e_c| / s_independence, "
    "calibrated on a seeded random half of the rows, coverage on the other half, Wilson "
    "interval",
    "empirical_coverage": "fraction of the log's composed errors inside each interface's "
    "interval (in-sample; conformal: the held-out half), Wilson interval",
    "oracle": "the log's own covariance, evaluated in-sample: what a joint-covariance "
    "interface would deliver at best",
    "budget": "declared bound |rho_ij| <= RB_ij, the larger end of the Fisher and bootstrap "
    "95% intervals of |rho_ij| (budget_bound)",
    "bootstrap": "resampled second-moment sums; rows up to 8192, random blocks of rows "
    "above (first two moments of the row bootstrap kept); per-row sigmas: dependence "
    "resampled, coverage averaged over 256 evenly spaced rows, shifted to the all-row value",
    "n_needed": "closed form: a covariance fitted on n rows gives s^2 chi2_d / d, d = n - 1 "
    "(Gaussian, exact) or 2 / (2 / (n - 1) + kappa / n) for excess kurtosis kappa > 0; "
    "n_needed: fewest rows with P(|coverage - level| <= tolerance) >= 0.9",
    "homogeneity": "Fisher z chi-square test of equal correlations across groups; a group "
    "differs when its z against the pooled rest is significant after Holm adjustment",
}


def audit_document(config: AuditConfig, log: AuditLog, result: AuditResult) -> dict:
    """The JSON document: config, input, notes, homogeneity, warnings, rows."""
    return {
        "config": config.as_dict(),
        "input": {
            "file": log.path,
            "format": log.file_format,
            "rows": log.rows_read,
            "rows_used": log.n,
            "rows_dropped": log.rows_dropped,
            "sigma_source": dict(zip(config.modules, log.sigma_source, strict=True)),
        },
        "notes": NOTES,
        "homogeneity": result.homogeneity,
        "warnings": result.warnings,
        "rows": result.rows,
    }


def _sigma_note(document: dict) -> str:
    sources = document["input"]["sigma_source"]
    config = document["config"]
    parts = []
    for i, (module, source) in enumerate(sources.items()):
        if source == "fitted":
            parts.append(f"{module} fitted as its sample standard deviation")
        elif source == "declared":
            parts.append(f"{module} declared {config['sigmas'][i]}")
        else:
            parts.append(f"{module} reported in column {config['sigmas'][i]}")
    return "sigmas: " + "; ".join(parts)


def _composition_text(row: dict) -> str:
    if row["horizon"] is not None:
        return f"{row['horizon']:g}"
    return ",".join(f"{w:g}" for w in row["weights"])


def _comp_label(row: dict) -> str:
    return Composition(tuple(row["weights"]), row["horizon"]).label


def _group_text(row: dict) -> str:
    if row["group"] is None:
        return "all"
    return row["group"] + ("*" if row["dependence_differs"] else "")


def _where(config: dict, row: dict) -> str:
    """'all rows' or 'GROUP_BY = label', then the composition."""
    where = "all rows" if row["group"] is None else f"{config['group_by']} = {row['group']}"
    return f"{where}, {_comp_label(row)}"


def _pct_ci(value, ci) -> str:
    return percent(value) + ci_text(ci)


def _dependence_table(document: dict, lv: str) -> str:
    """Per row: the dependence, the variance ratio and each interface's coverage at lv."""
    config = document["config"]
    cols: list[Column] = [("group", _group_text)]
    cols.append(("h [s]" if config["horizon"] is not None else "weights", _composition_text))
    cols.append(("n", lambda r: r["n"]))
    if len(config["modules"]) == 2:
        cols.append(("rho", lambda r: f"{r['rho']:+.3f}"))
        cols.append(("rho 95% CI", lambda r: f"[{r['rho_ci'][0]:+.3f}, {r['rho_ci'][1]:+.3f}]"))
    cols += [
        ("p indep", lambda r: format_p(r["p_value_independence"])),
        ("var ratio", lambda r: f"{r['variance_ratio']:.3f}"),
        (
            "independence",
            lambda r: _pct_ci(
                r["coverage"]["independence"][lv], r["coverage_ci"]["independence"][lv]
            ),
        ),
        ("on log", lambda r: percent(r["empirical_coverage"]["independence"][lv])),
        ("robust", lambda r: percent(r["coverage"]["robust"][lv])),
        ("budget", lambda r: percent(r["coverage"]["budget"][lv])),
        ("conformal", lambda r: percent(r["coverage"]["conformal"][lv])),
    ]
    return to_table(document["rows"], cols).rstrip("\n")


def _homogeneity_lines(document: dict) -> list[str]:
    """The test of equal correlations across groups, when there is one."""
    config, hom = document["config"], document["homogeneity"]
    if config["group_by"] is None or hom is None or hom.get("p_value") is None:
        return []
    differing = ", ".join(hom["groups_differing"]) or "none"
    return [
        f"equal correlations across {config['group_by']} groups: "
        f"{p_clause(hom['p_value'])} (Fisher z chi-square); groups whose dependence "
        f"differs from the rest (*, Holm): {differing}"
    ]


def _marginal_table(document: dict, lv: str) -> str:
    """Per group (once, whatever the compositions) and module: its own calibration."""
    seen = set()
    marginal_rows = []
    for r in document["rows"]:
        if r["group"] in seen:
            continue
        seen.add(r["group"])
        for module, m in r["marginal"].items():
            marginal_rows.append({"group": _group_text(r), "module": module, **m})
    mcols: list[Column] = [
        ("group", lambda r: r["group"]),
        ("module", lambda r: r["module"]),
        ("sigma", lambda r: f"{r['sigma']:.4g}"),
        ("source", lambda r: r["sigma_source"]),
        ("bias", lambda r: f"{r['mean']:+.4f}"),
    ]
    for x in document["config"]["levels"]:
        mcols.append((f"cov@{x}", lambda r, x=x: percent(r["coverage"][x])))
    mcols.append((f"{lv} CI", lambda r: ci_text(r["coverage_ci"][lv]).strip()))
    return to_table(marginal_rows, mcols).rstrip("\n")


def _warning_lines(document: dict) -> list[str]:
    """The document's warnings, then each row's (where it applies), each once."""
    config = document["config"]
    warnings = list(document["warnings"])
    for r in document["rows"]:
        warnings += [f"{_where(config, r)}: {w}" for w in r["warnings"]]
    if not warnings:
        return []
    return ["", "Warnings"] + [f"- {w}" for w in dict.fromkeys(warnings)]


def _shown_document(value):
    """The document with every text escaped for display (`shown`): group labels, column
    names and the warnings that quote them come from the log."""
    if isinstance(value, str):
        return shown(value)
    if isinstance(value, dict):
        return {shown(k) if isinstance(k, str) else k: _shown_document(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_shown_document(v) for v in value]
    return value


def audit_table(document: dict) -> str:
    """The audit for people: dependence and coverage, marginals, recommendations, notes.

    Text from the log is escaped (`shown`): a label holding an escape sequence or a line
    break shows as ``\\x1b`` or ``\\n``, one table row per group.
    """
    document = _shown_document(document)
    config = document["config"]
    lv = target_level(config["levels"])
    inp = document["input"]
    lines = [
        f"composim audit: {inp['file']} ({inp['rows_used']} of {inp['rows']} rows; modules "
        f"{', '.join(config['modules'])})",
        _sigma_note(document),
        "",
        f"Dependence and composed coverage at nominal {100 * float(lv):g}% (plug-in "
        "[bootstrap 95% CI]; on log: in-sample; conformal: held-out half)",
        _dependence_table(document, lv),
        *_homogeneity_lines(document),
        "",
        "Marginal calibration (coverage of each module's own interval)",
        _marginal_table(document, lv),
        "",
        "Recommendations",
        *(f"- {_where(config, r)}: {r['recommendation']}" for r in document["rows"]),
        *_warning_lines(document),
    ]
    return "\n".join(lines) + "\n"


def _fence(text: str) -> str:
    """A code fence longer than any run of backticks in `text`, which so cannot close it."""
    longest = max((len(run) for run in re.findall(r"`+", text)), default=0)
    return "`" * max(3, longest + 1)


def audit_markdown(document: dict, figures: list[str]) -> str:
    """audit.md: the table text (in a code block no label can close), the methods and the
    figures."""
    table = audit_table(document).rstrip("\n")
    fence = _fence(table)
    text = ["# composim audit", "", fence, table, fence, ""]
    text += ["## Methods", ""]
    text += [f"- **{key}**: {value}" for key, value in document["notes"].items()]
    if figures:
        text += ["", "## Figures", ""]
        text += [f"![{Path(f).stem}]({f})" for f in figures]
    return "\n".join(text) + "\n"
