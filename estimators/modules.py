"""The two estimator modules: each observes one quantity and reports a calibrated marginal."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MarginalReport:
    """What the module interfaces expose: one standard deviation per module.

    Attributes:
        sigma_p: Reported standard deviation of the position error [m].
        sigma_v: Reported standard deviation of the velocity error [m/s].
    """

    sigma_p: float
    sigma_v: float


@dataclass(frozen=True)
class PositionEstimator:
    """Position module: publishes p_hat = p + e_p with e_p ~ N(0, sigma^2).

    Attributes:
        sigma: Standard deviation of its error [m].
    """

    sigma: float = 0.30

    def estimate(self, position: np.ndarray, error: np.ndarray) -> np.ndarray:
        """Return the published position given the truth and this step's error [m]."""
        return np.asarray(position) + error


@dataclass(frozen=True)
class VelocityEstimator:
    """Velocity module: publishes v_hat = v + e_v with e_v ~ N(0, sigma^2).

    Attributes:
        sigma: Standard deviation of its error [m/s].
    """

    sigma: float = 0.20

    def estimate(self, velocity: np.ndarray, error: np.ndarray) -> np.ndarray:
        """Return the published velocity given the truth and this step's error [m/s]."""
        return np.asarray(velocity) + error
