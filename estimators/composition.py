"""The composed error e_h = e_p + h e_v and its variance (the paper's Eq. 3).

Every error law and the oracle interface compute the composed variance with
`correlated_sum_variance`, so a degenerate law is handled the same way everywhere.
"""

from __future__ import annotations

import numpy as np

# Relative rounding of e_p + h e_v (two products and a sum, a few ulps each) [fraction]
ROUNDING = 8.0 * np.finfo(float).eps


def correlated_sum_variance(sigma_p, sigma_v, rho, horizon) -> np.ndarray:
    """Var(e_p + h e_v) = sigma_p^2 + h^2 sigma_v^2 + 2 h rho sigma_p sigma_v [m^2].

    At |rho| = 1 the law is degenerate at h = -rho sigma_p / sigma_v, where the sum cancels:
    its rounding (a few ulps of sigma_p^2, of either sign) is set to exactly 0 whenever the
    composed error e_h = (sigma_p + h rho sigma_v) z1 is itself within rounding of 0, as the
    samples of such a law are (`sim.experiments.openloop.composed_samples`). A zero variance
    is what makes the coverage of a degenerate law 1 and its NLL -inf, not a level set by
    noise.
    """
    h = np.asarray(horizon, dtype=float)
    sp, sv = sigma_p, sigma_v
    variance = np.maximum(sp * sp + h * h * sv * sv + 2.0 * h * rho * sp * sv, 0.0)
    if abs(rho) == 1.0:
        residual = np.abs(sp + h * rho * sv)
        variance = np.where(residual <= ROUNDING * (sp + np.abs(h) * sv), 0.0, variance)
    return variance


def composed_error(e_p: np.ndarray, e_v: np.ndarray, horizon: float) -> np.ndarray:
    """e_h = e_p + h e_v, elementwise [m].

    A degenerate law (|rho| = 1 at h = -rho sigma_p / sigma_v) has e_h = 0 exactly; the sum
    leaves rounding noise of a few ulps of its terms, which is set back to 0 here (else the
    coverage of such a law would be a coin flip).
    """
    e_h = e_p + horizon * e_v
    rounding = ROUNDING * (np.abs(e_p) + np.abs(horizon * e_v))
    return np.where(np.abs(e_h) <= rounding, 0.0, e_h)


def covariance_sum_variance(covariance: np.ndarray, horizon) -> np.ndarray:
    """Var(e_p + h e_v) = C_pp + h^2 C_vv + 2 h C_pv from a covariance C [m^2].

    `covariance` is (..., 2, 2) (a batch of fitted covariances); a negative rounding is
    clipped to 0.
    """
    c = np.asarray(covariance, dtype=float)
    h = np.asarray(horizon, dtype=float)
    return np.maximum(c[..., 0, 0] + h * h * c[..., 1, 1] + 2.0 * h * c[..., 0, 1], 0.0)
