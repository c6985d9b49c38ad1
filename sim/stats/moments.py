"""Shape and serial dependence of a sample: excess kurtosis and lag-1 autocorrelation."""

from __future__ import annotations

import numpy as np


def excess_kurtosis(x: np.ndarray) -> float:
    """Sample excess kurtosis m4 / m2^2 - 3 (0 for Gaussian data).

    Returns:
        The kurtosis, or 0.0 when x holds non-finite values or has no spread (no evidence
        of heavy tails).
    """
    if not np.all(np.isfinite(x)):
        return 0.0
    x = x - x.mean()
    m2 = float(np.mean(x * x))
    return float(np.mean(x**4) / (m2 * m2) - 3.0) if m2 > 0 else 0.0


def lag1_autocorrelation(x: np.ndarray) -> float:
    """Sample autocorrelation at lag 1 of a series (0.0 when it has no spread)."""
    x = x - x.mean()
    denom = float(np.dot(x, x))
    return float(np.dot(x[:-1], x[1:]) / denom) if denom > 0 else 0.0
