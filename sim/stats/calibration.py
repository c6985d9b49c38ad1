"""The chance that a covariance fitted on n samples gives an analytic coverage near nominal.

A covariance fitted on n samples gives the composed variance s^2 X / d with X ~ chi2_d:
d = n - 1 for Gaussian errors (exact; the paper's finite joint calibration study in closed
form) and d = 2 / (2 / (n - 1) + kappa / n) for an excess kurtosis kappa of the composed
error (the chi-square law with the variance of the sample variance matched).
"""

from __future__ import annotations

import math

# scipy.special, not scipy.stats: the distribution functions without its import time
from scipy.special import chdtr

from sim.stats.metrics import central_quantile

TOLERANCE_PROBABILITY = 0.90  # default target P(within tolerance) of rows_needed


def probability_within_tolerance(
    n: int, level: float, tolerance: float, kurtosis: float | None = None
) -> float:
    """P(|analytic coverage - level| <= tolerance) for a covariance fitted on n samples.

    The coverage 2 Phi(z_c sqrt(X / d)) - 1 is monotone in X ~ chi2_d, so the event is an
    interval of X.

    Args:
        n: Samples the covariance is fitted on (at least 2).
        level: Nominal coverage c in (0, 1).
        tolerance: Half-width of the accepted band around c [fraction].
        kurtosis: Excess kurtosis kappa of the composed error (negative values count as 0),
            or None for Gaussian errors (d = n - 1).
    """
    z = central_quantile(level)
    if kurtosis is None:
        d = float(n - 1)
    else:
        kappa = max(float(kurtosis), 0.0)
        # not simplified to n - 1 at kappa = 0: 2 / (2 / (n - 1)) rounds differently
        d = 2.0 / (2.0 / (n - 1) + kappa / n)
    lo_level, hi_level = level - tolerance, level + tolerance
    x_lo = 0.0 if lo_level <= 0 else d * (central_quantile(lo_level) / z) ** 2
    x_hi = math.inf if hi_level >= 1 else d * (central_quantile(hi_level) / z) ** 2
    return float(chdtr(d, x_hi) - chdtr(d, x_lo))


def rows_needed(
    level: float,
    tolerance: float,
    kurtosis: float | None = None,
    probability: float = TOLERANCE_PROBABILITY,
) -> int:
    """Fewest samples n for which probability_within_tolerance(n, ...) >= probability.

    Args:
        level, tolerance, kurtosis: As for `probability_within_tolerance`.
        probability: Target probability of landing within the tolerance.

    Returns:
        n, found by doubling then bisection; a value above 10^12 when none is that small.
    """
    lo, hi = 3, 4
    while probability_within_tolerance(hi, level, tolerance, kurtosis) < probability:
        lo, hi = hi, hi * 2
        if hi > 10**12:
            return hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if probability_within_tolerance(mid, level, tolerance, kurtosis) >= probability:
            hi = mid
        else:
            lo = mid
    return hi
