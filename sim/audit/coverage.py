"""What each uncertainty interface delivers for the composed error e_c = sum_i w_i e_i.

Per composition: the composed variances the interfaces assign (from a = w * sigma) and the
truth a' C a, their plug-in analytic coverage with its bootstrap interval, the empirical
coverage on the log, split-conformal coverage on held-out rows, the small-sample check,
and the coverage-against-horizon curve of the figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# scipy.special, not scipy.stats: the distribution functions without its import time
from scipy.special import ndtr

from estimators.composition import (
    budget_sum_variance,
    covariance_sum_variance,
    independent_sum_variance,
    worst_case_sum_variance,
)
from estimators.predictions import conformal_quantile
from sim.audit.config import CONFIDENCE, TOLERANCE_PROBABILITY, AuditConfig
from sim.audit.dependence import Dependence
from sim.stats import metrics
from sim.stats.bootstrap import percentile_interval
from sim.stats.calibration import probability_within_tolerance, rows_needed
from sim.stats.intervals import wilson_interval
from sim.stats.moments import excess_kurtosis

GAUSSIAN_INTERFACES = ("independence", "oracle", "robust", "budget")
INTERFACE_NAMES = (*GAUSSIAN_INTERFACES, "conformal")
MARGINAL_INTERFACES = ("independence", "robust", "budget")  # from the marginal sigmas alone
ROW_SUBSAMPLE = 256  # rows a bootstrap resample averages per-row coverage over [rows]
CURVE_ROWS = 2_048  # rows the coverage-against-horizon curve averages over [rows]
CURVE_POINTS = 121  # horizons on that curve


def level_dict(levels, values) -> dict:
    """{level as written: value as a float}."""
    return {lv: float(v) for lv, v in zip(levels, values, strict=True)}


def interval_list(lo, hi) -> list:
    """An interval as the document writes it: [lo, hi] as floats."""
    return [float(lo), float(hi)]


def wilson_by_level(levels, inside: np.ndarray, n: int) -> dict:
    """{level: Wilson interval [lo, hi]} of the fractions inside / n, one per level."""
    lo, hi = wilson_interval(inside, n, CONFIDENCE)
    return {x: interval_list(a, b) for x, a, b in zip(levels, lo, hi, strict=True)}


def _quad(a: np.ndarray, c: np.ndarray) -> np.ndarray:
    """a' C a over the last axis of a: the truth, one C (k, k) or a batch (B, k, k)."""
    return covariance_sum_variance(c, loadings=a)


def interface_variances(a: np.ndarray, bounds: np.ndarray) -> dict[str, np.ndarray]:
    """Composed variances the marginal interfaces assign, from a = w * sigma (..., k).

    independence sum a_i^2, robust (sum |a_i|)^2, budget sum a_i^2 + 2 sum_{i<j} |a_i a_j|
    RB_ij (`bounds` is the k x k matrix RB, its diagonal unused): `estimators.composition`.
    """
    return {
        "independence": independent_sum_variance(a),
        "robust": worst_case_sum_variance(a),
        "budget": budget_sum_variance(a, bounds),
    }


def _sd_ratio(s_i, s_true):
    """s_I / s_true, infinite where the truth has no spread (covered with certainty)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(s_true > 0, s_i / s_true, np.inf)


@dataclass(frozen=True)
class ComposedErrors:
    """One group's composed errors and the variances every interface assigns them.

    Attributes:
        levels: Nominal levels as written (the document's keys).
        lv: The same as floats.
        z_c: {level: z_c}, the half-width of each central standard-normal interval.
        errors: Composed errors e_c, shape (n, H), one column per composition.
        a: w * sigma: (n, H, k) with per-row sigmas, else (H, k).
        per_row: Whether the sigmas vary by row.
        covariance: Sample covariance C of the standardised errors (k, k).
        true_var: a' C a, shape (n, H) or (H,).
        variances: {interface: variance} of the Gaussian interfaces, shaped as true_var.
        scores: |e_c| / s_independence, the conformal scores, shape (n, H).
        cal, ev: The conformal calibration and evaluation rows.
    """

    levels: tuple[str, ...]
    lv: list[float]
    z_c: dict[float, float]
    errors: np.ndarray
    a: np.ndarray
    per_row: bool
    covariance: np.ndarray
    true_var: np.ndarray
    variances: dict[str, np.ndarray]
    scores: np.ndarray
    cal: np.ndarray
    ev: np.ndarray


def composed_errors(
    config: AuditConfig, e, sigma, cz, bounds, per_row: bool, split: np.ndarray
) -> ComposedErrors:
    """The composed errors of every composition of `config` and their variances.

    Args:
        config: The audit (its compositions and levels).
        e: Module errors (n, k).
        sigma: Per-row sigmas (n, k), fitted ones filled in.
        cz: Sample covariance of the standardised errors (k, k).
        bounds: Budget bounds RB (k, k).
        per_row: Whether the sigmas vary by row.
        split: A random permutation of the rows: the first half calibrates conformal.
    """
    W = np.array([c.weights for c in config.compositions])  # (H, k)
    lv = [float(x) for x in config.levels]
    ec = e @ W.T  # (n, H)
    a = sigma[:, None, :] * W[None] if per_row else sigma[0] * W
    true_var = _quad(a, cz)
    variances = interface_variances(a, bounds)
    variances["oracle"] = true_var
    n = e.shape[0]
    scores = np.abs(ec) / np.sqrt(variances["independence"])  # (n, H) broadcast
    return ComposedErrors(
        levels=config.levels,
        lv=lv,
        z_c={x: metrics.central_quantile(x) for x in lv},
        errors=ec,
        a=a,
        per_row=per_row,
        covariance=cz,
        true_var=true_var,
        variances=variances,
        scores=np.broadcast_to(scores, ec.shape),
        cal=split[: n // 2],
        ev=split[n // 2 :],
    )


def _gaussian_coverages(data: ComposedErrors, h: int, s_true: np.ndarray):
    """Per Gaussian interface: plug-in analytic coverage, and empirical coverage with CI."""
    n = data.errors.shape[0]
    cov, emp, emp_ci = {}, {}, {}
    for name in GAUSSIAN_INTERFACES:
        s_i = np.sqrt(data.variances[name][..., h])
        if name == "oracle":  # the log's own covariance: matched by construction
            analytic = data.lv
        else:  # 2 Phi(z_c s_I / s_true) - 1, the ratio formed once for every level
            ratio = _sd_ratio(s_i, s_true)
            analytic = [float(np.mean(metrics.analytic_coverage(ratio, 1.0, x))) for x in data.lv]
        inside = np.array(
            [np.count_nonzero(np.abs(data.errors[:, h]) <= data.z_c[x] * s_i) for x in data.lv]
        )
        cov[name] = level_dict(data.levels, analytic)
        emp[name] = level_dict(data.levels, inside / n)
        emp_ci[name] = wilson_by_level(data.levels, inside, n)
    return cov, emp, emp_ci


def _bootstrap_coverages(data: ComposedErrors, h, sub, fitted, dep: Dependence) -> dict:
    """Plug-in coverage of each Gaussian interface in every bootstrap resample.

    In a resample the truth is a' C_b a; fitted sigmas are re-fitted (scaled by the
    resample's standard deviation of z), reported and declared sigmas stay as reported.
    With per-row sigmas the coverage is averaged over the rows `sub`.

    Returns:
        {interface: [{"point", "resamples"} per level]}: "point" is the estimate on the
        same rows (the caller shifts the interval by the all-row estimate minus it).
    """
    cz_b, sd_b = dep.bootstrap.covariance, dep.bootstrap.sd
    d_b = np.where(fitted, sd_b, 1.0)  # (B, k)
    a_h = data.a[sub, h, :] if data.per_row else data.a[h][None, :]  # (S, k)
    true_b = _quad(a_h, cz_b)  # (B, S)
    var_b = interface_variances(a_h[None, :, :] * d_b[:, None, :], dep.bounds)
    var_0 = interface_variances(a_h, dep.bounds)
    true_0 = _quad(a_h, data.covariance)
    s_true_b, s_true_0 = np.sqrt(np.maximum(true_b, 0.0)), np.sqrt(np.maximum(true_0, 0.0))
    out = {"oracle": [{"resamples": np.full(len(cz_b), x), "point": x} for x in data.lv]}
    for name in MARGINAL_INTERFACES:
        # 2 Phi(z_c s_I / s_true) - 1 (metrics.analytic_coverage), the ratio formed once
        ratio_b = _sd_ratio(np.sqrt(var_b[name]), s_true_b)
        ratio_0 = _sd_ratio(np.sqrt(var_0[name]), s_true_0)
        out[name] = [
            {
                "resamples": np.mean(2.0 * ndtr(metrics.central_quantile(x) * ratio_b), axis=1)
                - 1.0,
                "point": float(np.mean(metrics.analytic_coverage(ratio_0, 1.0, x))),
            }
            for x in data.lv
        ]
    return out


def _coverage_intervals(data: ComposedErrors, h, cov, fitted, dep: Dependence) -> dict:
    """Per Gaussian interface: the bootstrap percentile interval of the plug-in coverage,
    shifted to the all-row estimate (None per level without --bootstrap)."""
    if dep.bootstrap is None:
        return {name: {x: None for x in data.levels} for name in GAUSSIAN_INTERFACES}
    n = data.errors.shape[0]
    sub = np.unique(np.linspace(0, n - 1, min(n, ROW_SUBSAMPLE)).astype(np.int64))
    boot_cov = _bootstrap_coverages(data, h, sub, fitted, dep)
    cov_ci = {}
    for name in GAUSSIAN_INTERFACES:
        cis = {}
        for x_text, values in zip(data.levels, boot_cov[name], strict=True):
            shift = cov[name][x_text] - values["point"]
            lo, hi = percentile_interval(values["resamples"], CONFIDENCE)
            cis[x_text] = interval_list(
                np.clip(lo + shift, 0.0, 1.0), np.clip(hi + shift, 0.0, 1.0)
            )
        cov_ci[name] = cis
    return cov_ci


def _conformal(data: ComposedErrors, h: int):
    """(held-out coverage per level, its Wilson intervals, a warning or None)."""
    inside, infinite = [], []
    for x_text, x in zip(data.levels, data.lv, strict=True):
        q = conformal_quantile(data.scores[data.cal, h], x)
        if not math.isfinite(q):
            infinite.append(x_text)
        inside.append(np.count_nonzero(data.scores[data.ev, h] <= q))
    inside = np.array(inside)
    m = len(data.ev)
    warning = None
    if infinite:
        warning = (
            f"conformal: {len(data.cal)} calibration rows are too few for level "
            f"{', '.join(infinite)} (the interval is unbounded)"
        )
    return level_dict(data.levels, inside / m), wilson_by_level(data.levels, inside, m), warning


def _sample_size(config: AuditConfig, n: int, kurt: float):
    """(P(within tolerance), rows needed, a warning or None) for an excess kurtosis kurt."""
    target = float(config.target_level)
    p_within = probability_within_tolerance(n, target, config.tolerance, kurt)
    needed = rows_needed(target, config.tolerance, kurt, TOLERANCE_PROBABILITY)
    warning = None
    if n < needed:
        warning = (
            f"small sample: a joint covariance fitted on n = {n} rows lands within "
            f"{100 * config.tolerance:g} points of nominal {100 * target:g}% with "
            f"probability {100 * p_within:.0f}%; about {needed} rows are needed for "
            f"{100 * TOLERANCE_PROBABILITY:.0f}%"
        )
    return p_within, needed, warning


def composition_statistics(
    config: AuditConfig, data: ComposedErrors, h: int, fitted, dep: Dependence
) -> dict:
    """Every statistic of composition h: variances, coverages, sample size, warnings."""
    s_true = np.sqrt(data.true_var[..., h])
    cov, emp, emp_ci = _gaussian_coverages(data, h, s_true)
    cov_ci = _coverage_intervals(data, h, cov, fitted, dep)
    conformal, conformal_ci, conformal_warning = _conformal(data, h)
    cov["conformal"] = emp["conformal"] = conformal
    cov_ci["conformal"] = emp_ci["conformal"] = conformal_ci
    with np.errstate(divide="ignore", invalid="ignore"):
        # a composed error that cancels exactly (s_true = 0) is 0 / 0: kurtosis 0
        kurt = excess_kurtosis(data.errors[:, h] / s_true)
    p_within, needed, size_warning = _sample_size(config, len(data.errors), kurt)
    mean_true = float(np.mean(data.true_var[..., h]))
    return {
        "variance_ratio": mean_true / float(np.mean(data.variances["independence"][..., h])),
        "composed_std": {
            "true": math.sqrt(mean_true),
            **{
                name: float(np.sqrt(np.mean(data.variances[name][..., h])))
                for name in MARGINAL_INTERFACES
            },
        },
        "coverage": cov,
        "coverage_ci": cov_ci,
        "empirical_coverage": emp,
        "empirical_coverage_ci": emp_ci,
        "excess_kurtosis": kurt,
        "probability_within_tolerance": p_within,
        "n_needed": needed,
        "warnings": [w for w in (conformal_warning, size_warning) if w is not None],
    }


def horizon_curve(config: AuditConfig, sigma, cz, bounds, per_row) -> dict | None:
    """Plug-in coverage at the target level on a fine grid of horizons (--horizon only)."""
    if config.horizon is None:
        return None
    hs = config.horizon
    lo, hi = min(0.0, *hs), max(0.0, *hs)
    if hi > 0:
        hi *= 1.25
    if lo < 0:
        lo *= 1.25
    if lo == hi:
        hi = 1.0
    grid = np.linspace(lo, hi, CURVE_POINTS)
    W = np.stack([np.ones_like(grid), grid], axis=1)  # (G, 2)
    if per_row:
        n = sigma.shape[0]
        rows = np.unique(np.linspace(0, n - 1, min(n, CURVE_ROWS)).astype(np.int64))
        a = sigma[rows][:, None, :] * W[None]  # (S, G, 2)
    else:
        a = sigma[0] * W  # (G, 2)
    true = _quad(a, cz)
    variances = interface_variances(a, bounds)
    level = float(config.target_level)
    curve = {"oracle": np.full(grid.shape, level)}
    for name in MARGINAL_INTERFACES:
        c = metrics.analytic_coverage(np.sqrt(variances[name]), np.sqrt(true), level)
        curve[name] = c.mean(axis=0) if per_row else c
    return {"horizon": grid, "coverage": curve}
