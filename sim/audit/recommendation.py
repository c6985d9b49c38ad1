"""The audit's one-sentence advice per row: which interface to use, what to add to it."""

from __future__ import annotations

from sim.audit.config import SIGNIFICANCE, AuditConfig, Composition
from sim.audit.dependence import module_pairs
from sim.audit.text import ci_text, p_clause, pct


def _cross_covariances(config: AuditConfig, row: dict) -> str:
    """The cross-covariances to report: the significant pairs (all pairs when none is)."""
    pairs = module_pairs(len(config.modules))
    p = row["p_value_pairs"]
    chosen = [(i, j) for i, j in pairs if p[i][j] < SIGNIFICANCE] or pairs
    names = [f"{config.modules[i]}-{config.modules[j]}" for i, j in chosen]
    if len(names) == 1:
        return f"the {names[0]} cross-covariance"
    return "the " + ", ".join(names[:-1]) + f" and {names[-1]} cross-covariances"


def _group_tail(config: AuditConfig, row: dict, homogeneity) -> str:
    """On the pooled row, when groups differ in dependence: '; ... calibrate per group'."""
    p_groups = None if homogeneity is None else homogeneity.get("p_value")
    if row["group"] is None and p_groups is not None and p_groups < SIGNIFICANCE:
        return (
            f"; the dependence differs between {config.group_by} groups "
            f"({p_clause(p_groups)}), so calibrate per group"
        )
    return ""


def _miscalibrated(row: dict, lv: str, tol: float) -> list[tuple]:
    """(module, its marginal entry, coverage, interval) of each module whose own interval
    misses nominal by more than the tolerance, its interval excluding nominal."""
    c = float(lv)
    bad = []
    for module, m in row["marginal"].items():
        mc, (mlo, mhi) = m["coverage"][lv], m["coverage_ci"][lv]
        if abs(mc - c) > tol and not (mlo <= c <= mhi):
            bad.append((module, m, mc, (mlo, mhi)))
    return bad


def _jointly_gaussian(row: dict, lv: str, tol: float) -> bool:
    """Whether a Gaussian with the log's own covariance covers nominal on the log."""
    c = float(lv)
    oracle = row["empirical_coverage"]["oracle"][lv]
    lo, hi = row["empirical_coverage_ci"]["oracle"][lv]
    return abs(oracle - c) <= tol or lo <= c <= hi


def _budget_fallback(row: dict, lv: str, tol: float) -> str:
    """'; without joint data, budget ... covers x%' when the budget bounds reach nominal."""
    budget = row["coverage"]["budget"][lv]
    reaches = budget >= float(lv) - tol
    if reaches and "budget_bound" in row:
        return f"; without joint data, budget:{row['budget_bound']:.2f} covers {pct(budget)}"
    if reaches:
        return f"; without joint data, the budget bounds cover {pct(budget)}"
    return ""


def recommendation(config: AuditConfig, row: dict, comp: Composition, homogeneity) -> str:
    """One sentence: which interface to use and what the modules' interface must add.

    In order: recalibrate a module whose reported sigma misses; calibrate at system level
    when the errors are not jointly Gaussian (or a fitted module misses); report the
    cross-covariances when independence under- or over-covers; else independence is
    adequate.
    """
    lv = config.target_level
    c, tol = float(lv), config.tolerance
    nominal = f"{100.0 * c:g}%"
    cov = row["coverage"]["independence"][lv]
    cov_text = f"{pct(cov)}{ci_text(row['coverage_ci']['independence'][lv])}"
    ind = f"independence covers {cov_text} for a nominal {nominal} at {comp.label}"
    tail = _group_tail(config, row, homogeneity)
    bad = _miscalibrated(row, lv, tol)
    reported_bad = [b for b in bad if b[1]["sigma_source"] != "fitted"]
    if reported_bad:
        module, _, mc, ci = reported_bad[0]
        return (
            f"recalibrate {module} first: its own {nominal} interval covers {pct(mc)}"
            f"{ci_text(ci)}; {ind}{tail}"
        )
    if not _jointly_gaussian(row, lv, tol) or bad:
        return (
            f"calibrate the composed error at system level (conformal covers "
            f"{pct(row['coverage']['conformal'][lv])} on held-out rows): the errors are not "
            f"jointly Gaussian (a Gaussian with the log's own covariance covers "
            f"{pct(row['empirical_coverage']['oracle'][lv])}), and {ind}{tail}"
        )
    if cov < c - tol:
        fallback = _budget_fallback(row, lv, tol)
        return f"report {_cross_covariances(config, row)}; {ind}{fallback}{tail}"
    if cov > c + tol:
        return (
            f"report {_cross_covariances(config, row)} to tighten the interval: "
            f"independence is conservative, it covers {cov_text} for a nominal {nominal} at "
            f"{comp.label}{tail}"
        )
    p = row["p_value_independence"]
    if p >= SIGNIFICANCE:
        return f"independence is adequate, no dependence detected ({p_clause(p)}): {ind}{tail}"
    return (
        f"independence is adequate: the dependence ({p_clause(p)}) moves coverage by less "
        f"than {100 * tol:g} points, {ind}{tail}"
    )
