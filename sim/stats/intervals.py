"""Confidence intervals and tests of proportions and correlations, as pure functions.

Wilson intervals of a binomial proportion, Fisher-z intervals and t tests of a correlation,
Bartlett's test of sphericity, Holm's step-down adjustment, and the Fisher-z tests of equal
correlations across groups. Arrays broadcast where the docstring says so.
"""

from __future__ import annotations

import math

import numpy as np

# scipy.special, not scipy.stats: the distribution functions without its import time
from scipy.special import chdtrc, ndtr, stdtr

from sim.stats.metrics import central_quantile

CONFIDENCE = 0.95  # default confidence of the intervals


def wilson_interval(successes, n, confidence: float = CONFIDENCE):
    """Wilson score interval of a binomial proportion (arrays broadcast).

    Args:
        successes: Counts k of successes.
        n: Trials.
        confidence: Confidence of the interval, in (0, 1).

    Returns:
        (lo, hi), each clipped to [0, 1].
    """
    k = np.asarray(successes, dtype=float)
    n = np.asarray(n, dtype=float)
    z = central_quantile(confidence)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denom
    half = z * np.sqrt(np.maximum(p * (1.0 - p), 0.0) / n + z * z / (4.0 * n * n)) / denom
    return np.clip(centre - half, 0.0, 1.0), np.clip(centre + half, 0.0, 1.0)


def fisher_interval(r, n: int, confidence: float = CONFIDENCE):
    """Fisher-z interval tanh(atanh(r) -+ z_c / sqrt(n - 3)) of a correlation.

    Args:
        r: Sample correlations (any shape).
        n: Rows each correlation was computed from.
        confidence: Confidence of the interval, in (0, 1).

    Returns:
        (lo, hi), the shape of r.
    """
    z = central_quantile(confidence)
    with np.errstate(divide="ignore"):
        centre = np.arctanh(np.clip(np.asarray(r, dtype=float), -1.0, 1.0))
    half = z / math.sqrt(n - 3)
    return np.tanh(centre - half), np.tanh(centre + half)


def correlation_p_value(r, n: int):
    """Two-sided p-value of rho = 0 from t = r sqrt((n - 2) / (1 - r^2)), t_{n-2}."""
    r = np.asarray(r, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = r * np.sqrt((n - 2) / np.maximum(1.0 - r * r, 0.0))
    return 2.0 * stdtr(n - 2, -np.abs(t))


def bartlett_sphericity(correlation: np.ndarray, n: int) -> tuple[float, int, float]:
    """Bartlett's test that a k x k correlation matrix is the identity: (chi2, df, p).

    A singular (or not positive definite) matrix rejects with certainty: (inf, df, 0).
    """
    k = correlation.shape[0]
    df = k * (k - 1) // 2
    sign, logdet = np.linalg.slogdet(correlation)
    if sign <= 0:
        return math.inf, df, 0.0
    statistic = -(n - 1 - (2 * k + 5) / 6.0) * logdet
    return float(statistic), df, float(chdtrc(df, statistic))


def holm(p_values) -> np.ndarray:
    """Holm's step-down adjustment of a family of p-values (same order and shape as given)."""
    p = np.asarray(p_values, dtype=float).ravel()
    m = p.size
    order = np.argsort(p, kind="stable")
    adjusted = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adjusted
    return out.reshape(np.shape(p_values))


def _fisher_z_and_weights(r, n) -> tuple[np.ndarray, np.ndarray]:
    """atanh(r) (kept finite at |r| = 1) and its inverse variance n - 3, per group."""
    z = np.arctanh(np.clip(np.asarray(r, dtype=float), -1 + 1e-15, 1 - 1e-15))
    return z, np.asarray(n, dtype=float) - 3.0


def correlation_homogeneity(r, n) -> tuple[float, int, float]:
    """Fisher z chi-square test that groups share one correlation: (Q, df, p).

    Args:
        r: One sample correlation per group.
        n: Rows per group.
    """
    z, w = _fisher_z_and_weights(r, n)
    pooled = np.sum(w * z) / np.sum(w)
    q = float(np.sum(w * (z - pooled) ** 2))
    df = len(z) - 1
    return q, df, float(chdtrc(df, q))


def group_difference_p_values(r, n) -> np.ndarray:
    """Per group: two-sided p-value of its Fisher z against the pooled rest (unadjusted).

    Args:
        r: One sample correlation per group.
        n: Rows per group.
    """
    z, w = _fisher_z_and_weights(r, n)
    out = np.empty(len(z))
    for g in range(len(z)):
        rest = np.arange(len(z)) != g
        z_rest = np.sum(w[rest] * z[rest]) / np.sum(w[rest])
        se = math.sqrt(1.0 / w[g] + 1.0 / np.sum(w[rest]))
        out[g] = 2.0 * ndtr(-abs(z[g] - z_rest) / se)
    return out
