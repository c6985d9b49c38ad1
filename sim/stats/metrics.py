"""Calibration and scoring metrics as pure functions of arrays.

Each takes arrays and returns a float (or the curve behind it); none draws, prints or
mutates its input.
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr, ndtri

LOG_2PI = float(np.log(2.0 * np.pi))


def central_quantile(level: float) -> float:
    """z_c = Phi^-1((1 + c) / 2): half-width of the central interval of a standard normal."""
    return float(ndtri(0.5 * (1.0 + level)))


def coverage(errors: np.ndarray, std: np.ndarray | float, level: float) -> float:
    """Fraction of errors inside the nominal central Gaussian interval at `level`.

    Args:
        errors: Prediction errors (truth minus mean, or the reverse).
        std: Predicted standard deviations (broadcast against `errors`).
        level: Nominal coverage c in (0, 1).
    """
    return float(np.mean(np.abs(errors) <= central_quantile(level) * np.asarray(std)))


def analytic_coverage(std_interface, std_true, level: float):
    """C(c) = 2 Phi(z_c s_I / s_true) - 1: coverage of the interface's interval under the truth.

    A zero true spread (a degenerate law) is covered with certainty.
    """
    s_i = np.asarray(std_interface, dtype=float)
    s_t = np.asarray(std_true, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(s_t > 0, s_i / np.where(s_t > 0, s_t, 1.0), np.inf)
    return 2.0 * ndtr(central_quantile(level) * ratio) - 1.0


def gaussian_nll(errors: np.ndarray, variance: np.ndarray | float) -> float:
    """Mean Gaussian negative log-likelihood 0.5 [log(2 pi s^2) + e^2 / s^2] [nats]."""
    s2 = np.asarray(variance, dtype=float)
    e = np.asarray(errors, dtype=float)
    return float(np.mean(0.5 * (LOG_2PI + np.log(s2) + e * e / s2)))


def expected_gaussian_nll(variance, true_variance):
    """Closed form of `gaussian_nll` when errors ~ N(0, true_variance) [nats]."""
    s2 = np.asarray(variance, dtype=float)
    return 0.5 * (LOG_2PI + np.log(s2) + np.asarray(true_variance, dtype=float) / s2)


def brier_score(risk: np.ndarray, event: np.ndarray) -> float:
    """Mean squared difference between predicted probabilities and binary outcomes."""
    q = np.asarray(risk, dtype=float)
    c = np.asarray(event, dtype=float)
    return float(np.mean((q - c) ** 2))


def reliability_curve(risk: np.ndarray, event: np.ndarray, bins: int = 15):
    """Per-bin occupancy, mean risk and event rate over equal-width bins on [0, 1].

    A risk of exactly 1 goes to the last bin. Empty bins have count 0 and NaN means.

    Returns:
        (counts, mean_risk, event_rate), each of length `bins`.
    """
    q = np.asarray(risk, dtype=float)
    c = np.asarray(event, dtype=float)
    index = np.minimum((q * bins).astype(np.intp), bins - 1)
    counts = np.bincount(index, minlength=bins).astype(float)
    sum_q = np.bincount(index, weights=q, minlength=bins)
    sum_c = np.bincount(index, weights=c, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        return counts, sum_q / counts, sum_c / counts


def expected_calibration_error(risk: np.ndarray, event: np.ndarray, bins: int = 15) -> float:
    """Occupancy-weighted mean |mean risk - event rate| over equal-width bins on [0, 1]."""
    counts, mean_q, rate = reliability_curve(risk, event, bins)
    full = counts > 0
    return float(np.sum(counts[full] * np.abs(mean_q[full] - rate[full])) / np.sum(counts))


def binomial_se(p: float, n: int) -> float:
    """Standard error sqrt(p (1 - p) / n) of an observed fraction."""
    return float(np.sqrt(max(p * (1.0 - p), 0.0) / n)) if n > 0 else float("nan")


def mean_standard_error(values: np.ndarray) -> float:
    """Standard error of a sample mean: sd (ddof = 1) / sqrt(n)."""
    values = np.asarray(values)
    return float(np.std(values, ddof=1) / np.sqrt(values.size))
