"""Bootstrap of sample covariances from resampled second-moment sums, and its intervals.

Each resample of the rows of u needs only the sums of the moment features (k means,
k(k+1)/2 cross products and the row count), so a resample is a vector of multinomial counts
times a fixed feature matrix.
"""

from __future__ import annotations

import numpy as np

BOOTSTRAP_UNITS = 8_192  # resampling units: rows, or random blocks of rows above this
BOOTSTRAP_CELLS = 1 << 22  # resample-count cells drawn at once (memory bound)


def _moment_features(u: np.ndarray) -> np.ndarray:
    """Per row: u_i, the products u_i u_j (i <= j) and a 1 (the row count)."""
    i, j = np.triu_indices(u.shape[1])
    return np.concatenate([u, u[:, i] * u[:, j], np.ones((u.shape[0], 1))], axis=1)


def _covariance_from_sums(sums: np.ndarray, k: int) -> np.ndarray:
    """Sample covariances (ddof = 1) from sums of `_moment_features`, shape (..., k, k)."""
    count = sums[..., -1:]
    mean = sums[..., :k] / count
    i, j = np.triu_indices(k)
    flat = (sums[..., k:-1] / count - mean[..., i] * mean[..., j]) * (count / (count - 1.0))
    out = np.empty((*sums.shape[:-1], k, k))
    out[..., i, j] = flat
    out[..., j, i] = flat
    return out


def bootstrap_covariances(
    u: np.ndarray, resamples: int, rng: np.random.Generator, units: int = BOOTSTRAP_UNITS
) -> np.ndarray:
    """Bootstrap sample covariances (ddof = 1) of the rows of u, shape (resamples, k, k).

    Up to `units` rows the moment sums are taken over resampled rows (multinomial counts);
    above, the rows are dealt at random into `units` blocks and the block sums are
    resampled, which keeps the mean and covariance of the row bootstrap's sums (a sum of L
    iid rows has L times a row's mean and covariance).

    Args:
        u: Rows, shape (n, k).
        resamples: Bootstrap resamples B.
        rng: The generator of the block deal and the resamples.
        units: Most resampling units (rows, else blocks of rows).
    """
    n, k = u.shape
    features = _moment_features(u - u.mean(axis=0))
    if n > units:
        starts = (np.arange(units, dtype=np.int64) * n) // units
        features = np.add.reduceat(features[rng.permutation(n)], starts, axis=0)
    g = features.shape[0]
    out = np.empty((resamples, k, k))
    per = max(1, BOOTSTRAP_CELLS // g)
    for start in range(0, resamples, per):
        b = min(per, resamples - start)
        draws = rng.integers(0, g, size=(b, g)) + (np.arange(b) * g)[:, None]
        counts = np.bincount(draws.ravel(), minlength=b * g).reshape(b, g)
        out[start : start + b] = _covariance_from_sums(counts.astype(float) @ features, k)
    return out


def percentile_interval(values: np.ndarray, confidence: float, axis: int = 0) -> np.ndarray:
    """Central percentile interval of bootstrap values along `axis`, NaNs skipped.

    Returns:
        [lo, hi] stacked on a new first axis; NaN where every value is NaN.
    """
    lo = 0.5 * (1.0 - confidence)
    with np.errstate(invalid="ignore"):
        return np.nanquantile(values, [lo, 1.0 - lo], axis=axis)
