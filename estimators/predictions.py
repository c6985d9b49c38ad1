"""Predictive laws: what an interface hands the planner for a future position.

A Gaussian law N(mean, variance) for the Gaussian interfaces, or an empirical law of composed
calibration errors for the distribution-free conformal interface. Both answer the planner's
one question, the probability that the obstacle is inside the conflict zone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr, ndtri

LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class GaussianPrediction:
    """A Gaussian predictive law N(mean, variance) of a future position.

    Attributes:
        mean: Predicted mean [m] (array or scalar).
        variance: Predicted variance [m^2], broadcastable against `mean`.
    """

    mean: np.ndarray
    variance: np.ndarray

    @property
    def std(self) -> np.ndarray:
        """Predicted standard deviation [m]."""
        return np.sqrt(self.variance)

    def central_interval(self, level: float) -> tuple[np.ndarray, np.ndarray]:
        """The central interval holding probability `level` [m]."""
        half = ndtri(0.5 * (1.0 + level)) * self.std
        return self.mean - half, self.mean + half

    def half_width(self, level: float) -> np.ndarray:
        """Half-width of the central interval holding probability `level` [m]."""
        return ndtri(0.5 * (1.0 + level)) * self.std

    def probability_within(self, radius: float) -> np.ndarray:
        """P(|Y| <= radius) under this law: the conflict risk for a zone at 0.

        A degenerate law (zero variance) is a point mass: the risk is 1 inside, 0 outside.
        """
        s = self.std
        if np.all(s > 0):
            return ndtr((radius - self.mean) / s) - ndtr((-radius - self.mean) / s)
        safe = np.where(s > 0, s, 1.0)
        smooth = ndtr((radius - self.mean) / safe) - ndtr((-radius - self.mean) / safe)
        return np.where(s > 0, smooth, (np.abs(self.mean) <= radius).astype(float))

    def nll(self, truth: np.ndarray) -> np.ndarray:
        """Negative log density of the truth under this law, per sample [nats].

        A degenerate law has density +inf at its mean (NLL -inf) and 0 elsewhere (+inf).
        """
        e = np.asarray(truth) - self.mean
        v = np.asarray(self.variance, dtype=float)
        if np.all(v > 0):
            return 0.5 * (LOG_2PI + np.log(v) + e * e / v)
        safe = np.where(v > 0, v, 1.0)
        regular = 0.5 * (LOG_2PI + np.log(safe) + e * e / safe)
        return np.where(v > 0, regular, np.where(e == 0, -np.inf, np.inf))


@dataclass(frozen=True)
class EmpiricalPrediction:
    """A predictive law Y = mean - E, E drawn from an empirical law of composed errors.

    Attributes:
        mean: Predicted means [m], shape (n,) or scalar.
        errors: Sorted composed calibration errors e_h = e_p + h e_v [m]: shape (m,) when
            every mean shares one horizon, or a callable horizon -> sorted errors.
        horizon: Horizon of each mean [s] (used with a callable `errors`).
    """

    mean: np.ndarray
    errors: object
    horizon: np.ndarray | float = 0.0

    def _groups(self):
        """(mask, sorted errors) per distinct horizon (one group when errors is an array)."""
        mean = np.asarray(self.mean, dtype=float)
        if not callable(self.errors):
            yield np.ones(mean.shape, dtype=bool), self.errors
            return
        h = np.broadcast_to(np.asarray(self.horizon, dtype=float), mean.shape)
        for value in np.unique(h):
            yield h == value, self.errors(float(value))

    @property
    def variance(self) -> np.ndarray:
        out = np.empty(np.shape(self.mean))
        for mask, e in self._groups():
            out[mask] = np.var(e)
        return out

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.variance)

    def half_width(self, level: float) -> np.ndarray:
        """Split-conformal half-width: the ceil((m + 1) level)-th smallest |e| (inf if > m).

        Under exchangeability, the interval mean +- half_width covers with probability
        in [level, level + 1 / (m + 1)).
        """
        out = np.empty(np.shape(self.mean))
        for mask, e in self._groups():
            out[mask] = conformal_quantile(np.abs(e), level)
        return out

    def central_interval(self, level: float):
        half = self.half_width(level)
        return self.mean - half, self.mean + half

    def probability_within(self, radius: float) -> np.ndarray:
        """P(|Y| <= radius) = fraction of errors e with mean - radius <= e <= mean + radius."""
        mean = np.asarray(self.mean, dtype=float)
        out = np.empty(mean.shape)
        for mask, e in self._groups():
            m = mean[mask]
            inside = np.searchsorted(e, m + radius, "right") - np.searchsorted(
                e, m - radius, "left"
            )
            out[mask] = inside / e.size
        return out

    def nll(self, truth):
        """An empirical law has no density: the NLL is undefined (NaN)."""
        return np.full(np.shape(truth), np.nan)


def conformal_rank(m: int, level: float) -> int:
    """ceil((m + 1) level), robust to the rounding of the product (0.55 * 100 = 55.00...01)."""
    return int(np.ceil((m + 1) * level - 1e-9))


def conformal_quantile(scores: np.ndarray, level: float) -> float:
    """The ceil((m + 1) level)-th smallest of m scores, or inf when that exceeds m."""
    m = scores.size
    k = conformal_rank(m, level)
    if k > m:
        return float("inf")
    return float(np.partition(scores, k - 1)[k - 1])
