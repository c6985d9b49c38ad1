"""The joint law of the two modules' errors: calibrated marginals, dependent errors.

Dependence is a value of its own, not state hidden on a module: the same marginals can be
coupled with any correlation, and that coupling is what the marginal reports leave out.
`make_error_law` builds the law named on the command line: the paper's bivariate normal
(`GaussianErrorLaw`) or other marginals coupled by a copula (`estimators.copulas`).
Errors may also be dependent across steps (`TemporalDependence`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtri

from estimators.composition import correlated_sum_variance
from estimators.copulas import CopulaErrorLaw, parse_copula, parse_marginal


@dataclass(frozen=True)
class GaussianErrorLaw:
    """Bivariate normal law of (e_p, e_v) built from two standard normals.

    e_p = sigma_p z1 and e_v = sigma_v (rho z1 + sqrt(1 - rho^2) z2). The form needs no
    Cholesky factorisation, so |rho| = 1 (a degenerate law) is valid.

    Attributes:
        sigma_p: Standard deviation of the position error [m].
        sigma_v: Standard deviation of the velocity error [m/s].
        rho: Correlation of the two errors, in [-1, 1].
    """

    sigma_p: float = 0.30
    sigma_v: float = 0.20
    rho: float = 0.0

    def __post_init__(self) -> None:
        if not (self.sigma_p > 0 and np.isfinite(self.sigma_p)):
            raise ValueError(f"sigma_p must be a positive finite number, got {self.sigma_p}")
        if not (self.sigma_v > 0 and np.isfinite(self.sigma_v)):
            raise ValueError(f"sigma_v must be a positive finite number, got {self.sigma_v}")
        if not (-1.0 <= self.rho <= 1.0):
            raise ValueError(f"rho must lie in [-1, 1], got {self.rho}")

    @property
    def covariance(self) -> np.ndarray:
        """The 2x2 covariance of (e_p, e_v) [m^2, m^2/s, m^2/s^2]."""
        cpv = self.rho * self.sigma_p * self.sigma_v
        return np.array([[self.sigma_p**2, cpv], [cpv, self.sigma_v**2]])

    def composed_variance(self, horizon: np.ndarray | float) -> np.ndarray:
        """True variance of e_h = e_p + h e_v at horizon h [s] (the paper's Eq. 3) [m^2]."""
        return correlated_sum_variance(self.sigma_p, self.sigma_v, self.rho, horizon)

    def from_standard_normals(
        self, z1: np.ndarray, z2: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Map standard normals (z1, z2) to errors (e_p, e_v), elementwise.

        The same (z1, z2) serve every rho: this is what makes trials matched.
        """
        e_p = self.sigma_p * z1
        e_v = self.sigma_v * (self.rho * z1 + np.sqrt(1.0 - self.rho * self.rho) * z2)
        return e_p, e_v

    def sample(self, rng: np.random.Generator, size: int) -> tuple[np.ndarray, np.ndarray]:
        """Draw `size` error pairs (e_p, e_v) from `rng`."""
        z = rng.standard_normal((2, size))
        return self.from_standard_normals(z[0], z[1])

    @property
    def description(self) -> str:
        return "gaussian marginals, gaussian copula"

    @property
    def is_gaussian(self) -> bool:
        return True

    def marginal_half_width(self, level: float) -> tuple[float, float]:
        """Half-widths of each module's own central interval at `level` [m, m/s]."""
        z = float(ndtri(0.5 * (1.0 + level)))
        return z * self.sigma_p, z * self.sigma_v


def make_error_law(
    sigma_p: float,
    sigma_v: float,
    rho: float,
    marginals: str = "gaussian",
    dependence: str = "gaussian",
):
    """The joint error law for marginal and copula names as the command line writes them.

    Gaussian marginals with the Gaussian copula give the paper's `GaussianErrorLaw`;
    anything else a `CopulaErrorLaw` whose copula parameter is solved for the Pearson rho.

    Raises:
        ValueError: an unknown name, a bad parameter, or a rho the copula cannot reach.
    """
    marginal, copula = parse_marginal(marginals), parse_copula(dependence)
    if marginal.kind == "gaussian" and copula.kind == "gaussian":
        return GaussianErrorLaw(sigma_p, sigma_v, rho)
    return CopulaErrorLaw(sigma_p, sigma_v, rho, marginal, copula)


@dataclass(frozen=True)
class TemporalDependence:
    """Errors correlated in time: each driving normal follows a stationary AR(1).

    x_0 = z_0 and x_k = phi x_{k-1} + sqrt(1 - phi^2) z_k for each of the two normals, so
    each x_k is standard normal (marginals unchanged) and the two stay independent of each
    other at every step (the within-step law, applied to (x1, x2), is unchanged). phi = 0
    returns the fresh normals themselves: the paper's protocol, bit for bit.

    Attributes:
        phi: Lag-1 autocorrelation of the driving normals, in [0, 1).
    """

    phi: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.phi < 1.0:
            raise ValueError(f"temporal phi must lie in [0, 1), got {self.phi}")

    def advance(self, previous, z):
        """Driving normals of this step from the previous ones (None at step 0) and fresh z."""
        if previous is None or self.phi == 0.0:
            return z
        return self.phi * previous + np.sqrt(1.0 - self.phi * self.phi) * z


INDEPENDENT_IN_TIME = TemporalDependence(0.0)  # the paper's protocol: fresh errors each step
