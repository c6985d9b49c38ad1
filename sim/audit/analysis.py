"""The audit itself: every statistic of the pooled log and of each group, as document rows.

Methods (render.NOTES writes them, in short, into every document's "notes"):

- sigma: a module's per-row reported standard deviation (a column), a declared constant,
  or, by default, its sample standard deviation (ddof = 1), "fitted".
- truth: the composed error's variance at row r is a_r' C a_r with a_r = w * sigma_r and
  C the sample covariance (ddof = 1) of the standardised errors; with fitted sigmas C is
  the sample correlation matrix and a_r' C a_r = w' S w, S the errors' sample covariance.
- interfaces (from the marginal sigmas): independence sum a_i^2, robust (sum |a_i|)^2,
  budget sum a_i^2 + 2 sum_{i<j} |a_i a_j| RB_ij with RB_ij the upper end of |rho_ij|
  (the larger end of its Fisher and bootstrap 95% intervals), oracle the truth itself (the
  log's own covariance, evaluated in-sample), conformal the split-conformal interval of
  |e_c| / s_independence: calibrated on a seeded random half of the rows, evaluated on the
  other half.
- coverage: plug-in analytic 2 Phi(z_c s_I / s_true) - 1 (averaged over rows) with a
  bootstrap percentile interval; conformal: held-out coverage with a Wilson interval.
  empirical_coverage: the fraction of the log's composed errors inside the interface's
  interval (in-sample; held-out for conformal) with a Wilson interval.
- bootstrap: percentile intervals from resampled second moments (the k means and
  k(k+1)/2 cross products are sufficient). Up to 8,192 rows the rows are resampled; above,
  the rows are dealt at random into 8,192 blocks whose sums are resampled (a sum of L iid
  rows has L times a row's mean and covariance, so the resampled sums keep the row
  bootstrap's first two moments). With per-row sigmas the bootstrap resamples the
  dependence and averages the coverage over 256 evenly spaced rows, shifted to the
  all-row estimate.
- n needed for the tolerance: a covariance fitted on n rows gives the composed variance
  s^2 chi^2_d / d with d = n - 1 for Gaussian errors (exact, the paper's finite joint
  calibration study in closed form) and d = 2 / (2 / (n - 1) + kappa / n) for an excess
  kurtosis kappa > 0 of the composed error; the audit warns when the probability that the
  fitted interface's analytic coverage lands within the tolerance of nominal is below 90%.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# scipy.special, not scipy.stats: the distribution functions without its import time
from scipy.special import stdtr

from sim.audit.config import MAGNITUDE_RANGE, AuditConfig, Composition
from sim.audit.coverage import (
    composed_errors,
    composition_statistics,
    horizon_curve,
    interval_list,
    level_dict,
    wilson_by_level,
)
from sim.audit.dependence import Dependence, dependence, homogeneity
from sim.audit.logs import MIN_ROWS, AuditLog, too_small
from sim.audit.recommendation import recommendation
from sim.audit.text import p_clause
from sim.model.randomness import Stream, generator
from sim.stats import metrics
from sim.stats.moments import lag1_autocorrelation

SCATTER_POINTS = 2_000  # error pairs handed to the scatter figure per group


@dataclass
class GroupDetail:
    """What the figures draw for one group (viz reads these; it decides nothing).

    Attributes:
        label: Group label, or None for the pooled log.
        n: Rows of the group.
        standardised: Whether the errors below are e_i / sigma_i (per-row sigmas), else
            the raw errors.
        errors_sample: Up to SCATTER_POINTS evenly spaced error rows, shape (m, k).
        error_covariance: Their sample covariance (k, k).
        independence_sd: Per-module standard deviation independence assumes for them
            (1 for standardised errors, else the fitted or declared sigma).
        curve: With --horizon and curves=True: {"horizon": grid [s], "coverage":
            {interface: array}} at the target level (plug-in analytic), else None.
    """

    label: str | None
    n: int
    standardised: bool
    errors_sample: np.ndarray
    error_covariance: np.ndarray
    independence_sd: np.ndarray
    curve: dict | None = None


@dataclass
class AuditResult:
    """Rows of the audit document plus the arrays behind its figures."""

    rows: list[dict]
    homogeneity: dict | None
    warnings: list[str]
    details: list[GroupDetail] = field(default_factory=list)


@dataclass(frozen=True)
class GroupAnalysis:
    """Every statistic of one group (or the pooled log), before the cross-group tests.

    Attributes:
        label: Group label, or None for the pooled log.
        n: Rows of the group.
        dependence: The standardised errors' dependence.
        marginal: Per module its own calibration (the document's "marginal" entry).
        compositions: Per composition its statistics (`composition_statistics`).
        warnings: The group's warnings (bias, serial correlation).
        detail: What the figures draw.
    """

    label: str | None
    n: int
    dependence: Dependence
    marginal: dict
    compositions: list[dict]
    warnings: list[str]
    detail: GroupDetail


def _module_warnings(module: str, e_i, z_i, sd_fit: float, p_bias: float) -> list[str]:
    """A significant bias and a serial correlation of one module's errors."""
    n = len(e_i)
    mean = float(e_i.mean())
    warnings = []
    if p_bias < 0.001 and abs(mean) > 0.1 * sd_fit:
        warnings.append(
            f"{module} has a bias of {mean:.3g} ({abs(mean) / sd_fit:.2f} sigma, "
            f"{p_clause(p_bias)}): its intervals are centred off the truth"
        )
    phi = lag1_autocorrelation(z_i)
    if abs(phi) > 0.1 and abs(phi) * math.sqrt(n) > 3.29:
        n_eff = n * (1 - phi) / (1 + phi)
        warnings.append(
            f"{module} is serially correlated (lag-1 autocorrelation {phi:+.2f}): every "
            f"interval assumes independent rows and is too narrow; effective n is about "
            f"{max(n_eff, 1):.0f}"
        )
    return warnings


def _marginal_calibration(config: AuditConfig, e, sigma, z, sd_fit, sources):
    """(per module: sigma, bias and the coverage of its own interval; the warnings)."""
    n = e.shape[0]
    lv = [float(x) for x in config.levels]
    z_c = {x: metrics.central_quantile(x) for x in lv}
    marginal, warnings = {}, []
    for i, module in enumerate(config.modules):
        inside = np.array([np.count_nonzero(np.abs(e[:, i]) <= z_c[x] * sigma[:, i]) for x in lv])
        mean = float(e[:, i].mean())
        t_bias = mean / (sd_fit[i] / math.sqrt(n))
        p_bias = float(2.0 * stdtr(n - 1, -abs(t_bias)))
        marginal[module] = {
            "sigma_source": sources[i],
            "sigma": float(np.sqrt(np.mean(sigma[:, i] ** 2))),
            "mean": mean,
            "p_value_bias": p_bias,
            "coverage": level_dict(config.levels, inside / n),
            "coverage_ci": wilson_by_level(config.levels, inside, n),
        }
        warnings += _module_warnings(module, e[:, i], z[:, i], sd_fit[i], p_bias)
    return marginal, warnings


def _group_detail(label, e, z, sigma, cz, per_row: bool, curve) -> GroupDetail:
    n, k = e.shape
    sample = np.unique(np.linspace(0, n - 1, min(n, SCATTER_POINTS)).astype(np.int64))
    # with per-row sigmas only the standardised errors share one law: draw those
    shown = z if per_row else e
    return GroupDetail(
        label=label,
        n=n,
        standardised=per_row,
        errors_sample=shown[sample].copy(),
        error_covariance=cz if per_row else np.cov(e, rowvar=False),
        independence_sd=np.ones(k) if per_row else sigma[0].copy(),
        curve=curve,
    )


def _analyse_group(label, key, e, sigma_rows, sources, config: AuditConfig, curves: bool):
    """Every statistic of one group (or the pooled log), before the cross-group tests.

    Args:
        label: Group label, or None for the pooled log.
        key: The group's key of the random streams (0: the pooled log).
        e: Module errors (n, k).
        sigma_rows: Reported or declared sigmas (n, k), NaN where fitted.
        sources: Per module "reported", "declared" or "fitted".
        config: The audit.
        curves: Also compute the coverage-against-horizon curve.
    """
    n = e.shape[0]
    fitted = np.array([s == "fitted" for s in sources])
    per_row = any(s == "reported" for s in sources)
    sd_fit = e.std(axis=0, ddof=1)
    sigma = np.where(fitted, sd_fit, sigma_rows)
    z = e / sigma
    cz = np.cov(z, rowvar=False)
    # each group has its own streams, (key, 0) the bootstrap and (key, 1) the conformal
    # split, so what one group draws does not depend on the others
    dep = dependence(z, cz, config.bootstrap, generator(config.seed, Stream.BOOTSTRAP, key, 0))
    marginal, warnings = _marginal_calibration(config, e, sigma, z, sd_fit, sources)
    split = generator(config.seed, Stream.BOOTSTRAP, key, 1).permutation(n)
    data = composed_errors(config, e, sigma, cz, dep.bounds, per_row, split)
    compositions = [
        composition_statistics(config, data, h, fitted, dep)
        for h in range(len(config.compositions))
    ]
    curve = horizon_curve(config, sigma, cz, dep.bounds, per_row) if curves else None
    return GroupAnalysis(
        label=label,
        n=n,
        dependence=dep,
        marginal=marginal,
        compositions=compositions,
        warnings=warnings,
        detail=_group_detail(label, e, z, sigma, cz, per_row, curve),
    )


def _run_warnings(config: AuditConfig, log: AuditLog) -> list[str]:
    warnings = []
    if log.rows_dropped:
        warnings.append(
            f"--drop-missing dropped {log.rows_dropped} of {log.rows_read} rows with missing "
            "or invalid values"
        )
    if 0 < config.bootstrap < 200:
        warnings.append(
            f"--bootstrap {config.bootstrap}: percentile intervals from fewer than 200 "
            "resamples are rough"
        )
    return warnings


def _analyse_groups(config: AuditConfig, log: AuditLog, curves: bool):
    """(the analyses of the groups with enough rows, a warning for each group skipped)."""
    analyses, warnings = [], []
    for key, label in enumerate(log.group_labels, start=1):
        mask = log.groups == key - 1
        e = log.errors[mask]
        if e.shape[0] < MIN_ROWS:
            warnings.append(
                f"group {config.group_by} = {label} has {e.shape[0]} rows (fewer than "
                f"{MIN_ROWS}): not audited"
            )
            continue
        constant = [m for i, m in enumerate(config.modules) if np.all(e[:, i] == e[0, i])]
        if constant:
            warnings.append(
                f"group {config.group_by} = {label}: {', '.join(constant)} constant: not audited"
            )
            continue
        small = [config.modules[i] for i in too_small(e)]
        if small:  # the pooled log is in range, this group's errors are not
            warnings.append(
                f"group {config.group_by} = {label}: {', '.join(small)} errors below the "
                f"audit's range {MAGNITUDE_RANGE} in magnitude: not audited"
            )
            continue
        analyses.append(
            _analyse_group(label, key, e, log.sigma[mask], log.sigma_source, config, curves)
        )
    return analyses, warnings


def run_audit(config: AuditConfig, log: AuditLog, *, curves: bool = False) -> AuditResult:
    """Audit the pooled log and each group; rows in order pooled, then groups.

    Args:
        config: What to audit.
        log: The checked columns of the log.
        curves: Also compute the coverage-against-horizon curves of the figures.
    """
    warnings = _run_warnings(config, log)
    analyses = [_analyse_group(None, 0, log.errors, log.sigma, log.sigma_source, config, curves)]
    hom = None
    if log.groups is not None:
        groups, skipped = _analyse_groups(config, log, curves)
        analyses += groups
        warnings += skipped
        hom = homogeneity(
            config.modules,
            [g.label for g in groups],
            [g.n for g in groups],
            [g.dependence.correlation for g in groups],
        )
    rows = []
    for analysis in analyses:
        for h, comp in enumerate(config.compositions):
            rows.append(_row(config, analysis, h, comp, hom))
    return AuditResult(
        rows=rows,
        homogeneity=hom,
        warnings=warnings,
        details=[a.detail for a in analyses],
    )


def _matrix(m) -> list:
    return [[float(x) for x in row] for row in m]


def _interval_matrix(lo, hi) -> list:
    k = lo.shape[0]
    return [
        [[1.0, 1.0] if i == j else [float(lo[i, j]), float(hi[i, j])] for j in range(k)]
        for i in range(k)
    ]


def _dependence_entries(dep: Dependence, k: int) -> dict:
    """The row's correlation entries: rho and its intervals (two modules), the matrices."""
    row = {}
    boot = dep.bootstrap
    if k == 2:
        row["rho"] = float(dep.correlation[0, 1])
        row["rho_ci"] = interval_list(dep.fisher_lo[0, 1], dep.fisher_hi[0, 1])
        row["rho_ci_bootstrap"] = (
            None if boot is None else interval_list(boot.lo[0, 1], boot.hi[0, 1])
        )
    row["correlation"] = _matrix(dep.correlation)
    row["correlation_ci"] = _interval_matrix(dep.fisher_lo, dep.fisher_hi)
    row["correlation_ci_bootstrap"] = None if boot is None else _interval_matrix(boot.lo, boot.hi)
    row["p_value_independence"] = dep.p_independence
    row["independence_test"] = dep.test
    row["p_value_pairs"] = _matrix(dep.p_pairs)
    return row


def _row(config: AuditConfig, analysis: GroupAnalysis, h: int, comp: Composition, hom) -> dict:
    """One document row: a group (or the pooled log) at one composition."""
    k = len(config.modules)
    stats_h = analysis.compositions[h]
    dep = analysis.dependence
    row: dict = {
        "group": analysis.label,
        "horizon": comp.horizon,
        "weights": list(comp.weights),
        "n": analysis.n,
        **_dependence_entries(dep, k),
        "variance_ratio": stats_h["variance_ratio"],
        "composed_std": stats_h["composed_std"],
    }
    if k == 2:
        row["budget_bound"] = float(dep.bounds[0, 1])
    row["budget_bounds"] = _matrix(dep.bounds)
    for key in ("coverage", "coverage_ci", "empirical_coverage", "empirical_coverage_ci"):
        row[key] = stats_h[key]
    row["marginal"] = analysis.marginal
    for key in ("excess_kurtosis", "probability_within_tolerance", "n_needed"):
        row[key] = stats_h[key]
    differs, p_group = None, None
    if hom is not None and analysis.label is not None:
        p_group = hom.get("group_p_values", {}).get(analysis.label)
        differs = analysis.label in hom["groups_differing"]
    row["p_value_homogeneity"] = None if hom is None else hom["p_value"]
    row["p_value_group_difference"] = p_group
    row["dependence_differs"] = differs
    row["warnings"] = analysis.warnings + stats_h["warnings"]
    row["recommendation"] = recommendation(config, row, comp, hom)
    return row
