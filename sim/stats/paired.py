"""Paired statistics on matched trials: is one interface's outcome different from another's?

Matched trials share the world and the error draws, so differences between two interfaces
are tested on the same trials: McNemar's exact test on collisions, and a paired bootstrap
of the mean difference in stop steps.
"""

from __future__ import annotations

import numpy as np
from scipy.special import bdtr


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts.

    Under the null, only_a ~ Binomial(only_a + only_b, 1/2); the p-value is
    min(1, 2 P(X <= min(only_a, only_b))), as scipy.stats.binomtest gives.
    """
    n = only_a + only_b
    if n == 0:
        return 1.0
    return float(min(1.0, 2.0 * bdtr(min(only_a, only_b), n, 0.5)))


def paired_bootstrap_ci(
    differences: np.ndarray, rng: np.random.Generator, resamples: int = 2000, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of paired differences.

    Resampling n trials with replacement only changes how often each distinct difference
    value occurs, so each resample is one multinomial draw of those counts: the same
    bootstrap law as resampling indices, at a cost independent of n.
    """
    d = np.asarray(differences)
    n = d.size
    if n == 0:
        return float("nan"), float("nan")
    values, counts = np.unique(d, return_counts=True)
    draws = rng.multinomial(n, counts / n, size=resamples)
    means = draws @ values.astype(float) / n
    tail = 0.5 * (1.0 - level)
    lo, hi = np.quantile(means, [tail, 1.0 - tail])
    return float(lo), float(hi)
