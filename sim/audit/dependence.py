"""The dependence between module errors: correlations, their intervals, tests and bounds.

Per group: the correlation matrix of the standardised errors with Fisher-z and bootstrap
intervals, the tests of no dependence and the budget bounds; across groups: whether they
share one dependence (Fisher-z homogeneity, Holm-adjusted).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.audit.config import CONFIDENCE, SIGNIFICANCE
from sim.stats.bootstrap import bootstrap_covariances, percentile_interval
from sim.stats.intervals import (
    bartlett_sphericity,
    correlation_homogeneity,
    correlation_p_value,
    fisher_interval,
    group_difference_p_values,
    holm,
)


@dataclass(frozen=True)
class BootstrapDependence:
    """Bootstrap resamples of the standardised errors' covariance.

    Attributes:
        covariance: Resampled covariances, shape (B, k, k).
        sd: Their standard deviations (square roots of the diagonals), shape (B, k).
        lo, hi: Percentile interval of each correlation, shape (k, k).
    """

    covariance: np.ndarray
    sd: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


@dataclass(frozen=True)
class Dependence:
    """The dependence of one group's standardised errors.

    Attributes:
        correlation: Correlation matrix R (k, k).
        fisher_lo, fisher_hi: Fisher-z interval of each correlation (k, k).
        p_pairs: Per pair the p-value of rho_ij = 0 (Holm-adjusted for k > 2), 1 on the
            diagonal (k, k).
        p_independence: p-value of "no dependence": the t test (k = 2) or Bartlett's.
        test: "t" or "bartlett".
        bootstrap: The bootstrap resamples, or None without --bootstrap.
        bounds: Budget bounds RB_ij, the larger end of the Fisher and bootstrap intervals
            of |rho_ij| (k, k), 1 on the diagonal.
    """

    correlation: np.ndarray
    fisher_lo: np.ndarray
    fisher_hi: np.ndarray
    p_pairs: np.ndarray
    p_independence: float
    test: str
    bootstrap: BootstrapDependence | None
    bounds: np.ndarray


def module_pairs(k: int) -> list[tuple[int, int]]:
    """The pairs (i, j), i < j, of k modules, row by row."""
    return list(zip(*np.triu_indices(k, 1), strict=True))


def correlation_matrix(cz: np.ndarray) -> np.ndarray:
    """The correlation matrix of a covariance, clipped to [-1, 1] with an exact diagonal."""
    sd = np.sqrt(np.diag(cz))
    R = np.clip(cz / np.outer(sd, sd), -1.0, 1.0)
    np.fill_diagonal(R, 1.0)
    return R


def _independence_tests(R: np.ndarray, n: int):
    """(per-pair p-values (k, k), p-value of no dependence, the test's name)."""
    k = R.shape[0]
    pairs = module_pairs(k)
    p_pairs = np.ones((k, k))
    raw = np.array([correlation_p_value(R[i, j], n) for i, j in pairs])
    adjusted = holm(raw) if k > 2 else raw
    for (i, j), p in zip(pairs, adjusted, strict=True):
        p_pairs[i, j] = p_pairs[j, i] = p
    if k == 2:
        return p_pairs, float(raw[0]), "t"
    return p_pairs, bartlett_sphericity(R, n)[2], "bartlett"


def _bootstrap(z: np.ndarray, resamples: int, rng: np.random.Generator) -> BootstrapDependence:
    cz_b = bootstrap_covariances(z, resamples, rng)
    # a resample of a short log can hold one value of a column (variance 0, or -1e-17
    # of rounding): its correlation is undefined (NaN), which the percentiles skip
    with np.errstate(invalid="ignore", divide="ignore"):
        sd_b = np.sqrt(np.einsum("bii->bi", cz_b))
        r_b = cz_b / (sd_b[:, :, None] * sd_b[:, None, :])
    lo, hi = percentile_interval(r_b, CONFIDENCE)
    return BootstrapDependence(covariance=cz_b, sd=sd_b, lo=lo, hi=hi)


def dependence(
    z: np.ndarray, cz: np.ndarray, resamples: int, rng: np.random.Generator
) -> Dependence:
    """Correlations of the standardised errors z, their intervals, tests and budget bounds.

    Args:
        z: Standardised errors e_i / sigma_i, shape (n, k).
        cz: Their sample covariance (ddof = 1), shape (k, k).
        resamples: Bootstrap resamples (0: no bootstrap).
        rng: The bootstrap's generator.
    """
    n = z.shape[0]
    R = correlation_matrix(cz)
    fisher_lo, fisher_hi = fisher_interval(R, n, CONFIDENCE)
    p_pairs, p_indep, test = _independence_tests(R, n)
    boot = _bootstrap(z, resamples, rng) if resamples > 0 else None
    ends = [np.abs(fisher_lo), np.abs(fisher_hi)]
    if boot is not None:
        ends += [np.abs(boot.lo), np.abs(boot.hi)]
    bounds = np.minimum(1.0, np.nan_to_num(np.max(ends, axis=0), nan=1.0))
    np.fill_diagonal(bounds, 1.0)
    return Dependence(
        correlation=R,
        fisher_lo=fisher_lo,
        fisher_hi=fisher_hi,
        p_pairs=p_pairs,
        p_independence=p_indep,
        test=test,
        bootstrap=boot,
        bounds=bounds,
    )


def homogeneity(modules, labels: list, n: list[int], correlations: list) -> dict:
    """Equality of correlations across groups, per module pair, and the differing groups.

    Args:
        modules: The module names.
        labels: The audited groups' labels.
        n: Rows per group.
        correlations: Per group its correlation matrix (k, k).

    Returns:
        The document's "homogeneity" entry.
    """
    if len(labels) < 2:
        return {
            "test": "fisher-z chi-square",
            "p_value": None,
            "pairs": [],
            "groups_differing": [],
            "note": "fewer than two audited groups",
        }
    results, per_group = [], []
    for i, j in module_pairs(len(modules)):
        r = [c[i, j] for c in correlations]
        q, df, p = correlation_homogeneity(r, n)
        results.append(
            {
                "modules": [modules[i], modules[j]],
                "rho": [float(x) for x in r],
                "statistic": q,
                "df": df,
                "p_value": p,
            }
        )
        per_group.append(group_difference_p_values(r, n))
    p_pairs = holm([x["p_value"] for x in results])
    for x, p in zip(results, p_pairs, strict=True):
        x["p_value_holm"] = float(p)
    per_group = holm(np.array(per_group))  # (pairs, groups), one family
    group_p = per_group.min(axis=0)
    return {
        "test": "fisher-z chi-square",
        "p_value": float(np.min(p_pairs)),
        "pairs": results,
        "group_p_values": {lab: float(p) for lab, p in zip(labels, group_p, strict=True)},
        "groups_differing": [
            lab for lab, p in zip(labels, group_p, strict=True) if p < SIGNIFICANCE
        ],
    }
