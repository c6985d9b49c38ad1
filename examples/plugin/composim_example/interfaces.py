"""The ``inflated`` interface: independence with a hand-added safety margin."""

from __future__ import annotations

import numpy as np

from estimators.composition import independent_sum_variance
from estimators.interfaces import Interface

INFLATION = 1.2  # variance factor: a 20% safety margin a team might add by hand


class Inflated(Interface):
    """Assumes independent errors and inflates the variance by `INFLATION`.

    s^2 = INFLATION (sigma_p^2 + h^2 sigma_v^2) [m^2]. Its law is the base Gaussian one,
    so the compiled engine may run it (`compiles`).
    """

    kind = "inflated"
    compiles = True

    def composed_variance(self, horizon: np.ndarray | float) -> np.ndarray:
        """Variance of e_p + h e_v at horizon h [s] [m^2]."""
        sigmas = (self.reports.sigma_p, self.reports.sigma_v)
        return INFLATION * independent_sum_variance(sigmas, horizon)

    def assumed_covariance(self, horizon: float) -> np.ndarray:
        """The (e_p, e_v) covariance it assumes: diagonal, inflated [m^2, m^2/s, m^2/s^2]."""
        sp, sv = self.reports.sigma_p, self.reports.sigma_v
        return INFLATION * np.diag([sp * sp, sv * sv])
