"""The composed error e_h = e_p + h e_v and its variance (the paper's Eq. 3), and the
composed variance each interface assigns to a composition of k modules.

Every error law and the oracle interface compute the composed variance with
`correlated_sum_variance`, so a degenerate law is handled the same way everywhere. The
interfaces' variances of a k-module composition e_c = sum_i a_i z_i (loadings a = w sigma,
z the standardised errors) are stated once here, for the scalar interfaces (the two-module
case) and the audit (`sim.audit.coverage`) alike: `independent_sum_variance`,
`worst_case_sum_variance`, `budget_sum_variance` and `covariance_sum_variance` (a' C a).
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


def covariance_sum_variance(covariance: np.ndarray, horizon=None, *, loadings=None):
    """Var(e_c) from a covariance C: a' C a [m^2] (the truth, and the interfaces told C).

    Exactly one of `horizon` and `loadings` is given:

    - `horizon` h: the two-module case e_p + h e_v of the errors' own covariance,
      C_pp + h^2 C_vv + 2 h C_pv; `covariance` is (..., 2, 2) (a batch of fitted
      covariances), and a negative rounding is clipped to 0.
    - `loadings` a (..., k) with one k x k matrix C: sum_i C_ii a_i^2 + 2 sum_{i<j} C_ij
      a_i a_j, accumulated term by term in that order. With a batch of matrices C (B, k, k)
      and rows a (S, k): every matrix against every row, shape (B, S), as one matrix
      product over the upper triangle. Neither clips a negative rounding.
    """
    c = np.asarray(covariance, dtype=float)
    if (horizon is None) == (loadings is None):
        raise ValueError("covariance_sum_variance takes exactly one of horizon and loadings")
    if loadings is not None:
        a = np.asarray(loadings, dtype=float)
        return _quadratic_batched(a, c) if c.ndim == 3 else _quadratic(a, c)
    h = np.asarray(horizon, dtype=float)
    return np.maximum(c[..., 0, 0] + h * h * c[..., 1, 1] + 2.0 * h * c[..., 0, 1], 0.0)


def _quadratic(a: np.ndarray, c: np.ndarray) -> np.ndarray:
    """a' C a over the last axis of a, for one symmetric k x k matrix C."""
    k = a.shape[-1]
    out = np.zeros(a.shape[:-1])
    for i in range(k):
        out = out + c[i, i] * a[..., i] * a[..., i]
        for j in range(i + 1, k):
            out = out + 2.0 * c[i, j] * a[..., i] * a[..., j]
    return out


def _quadratic_batched(a: np.ndarray, c: np.ndarray) -> np.ndarray:
    """a_s' C_b a_s for rows a (S, k) and matrices c (B, k, k): shape (B, S)."""
    i, j = np.triu_indices(a.shape[1])
    products = a[:, i] * a[:, j] * np.where(i == j, 1.0, 2.0)  # (S, m)
    return c[:, i, j] @ products.T


# The composed variance each interface assigns to a linear composition e_c = sum_i a_i z_i
# of k modules, z_i their standardised errors and a_i = w_i sigma_i the loadings (..., k).
# The scalar interfaces are the two-module case e_p + h e_v: loadings (sigma_p, h sigma_v),
# passed as the two sigmas with `horizon`. That case keeps the scalar model's operations
# (h * h * sv * sv is not (h * sv) ** 2 to the last bit), so each function has two paths
# that agree to rounding: loadings a, or sigmas (sigma_p, sigma_v) with a horizon h.


def independent_sum_variance(a, horizon=None) -> np.ndarray:
    """Independent modules: sum_i a_i^2 [m^2] (the paper's Eq. 4 for two).

    Args:
        a: Loadings (..., k); with `horizon`, the two sigmas (sigma_p, sigma_v).
        horizon: h [s]: the two-module case sigma_p^2 + h^2 sigma_v^2, evaluated as
            sp * sp + h * h * sv * sv.
    """
    if horizon is not None:
        h = np.asarray(horizon, dtype=float)
        sp, sv = a
        return sp * sp + h * h * sv * sv
    a = np.asarray(a, dtype=float)
    return np.sum(a * a, axis=-1)


def worst_case_sum_variance(a, horizon=None) -> np.ndarray:
    """Any dependence (Cauchy-Schwarz): (sum_i |a_i|)^2 [m^2] (the paper's Eq. 7 for two).

    Args:
        a: Loadings (..., k); with `horizon`, the two sigmas (sigma_p, sigma_v).
        horizon: h [s]: the two-module case (sigma_p + |h| sigma_v)^2, which is also the
            loadings (sigma_p, h sigma_v) to the last bit (|h sigma_v| is |h| sigma_v).
    """
    if horizon is not None:
        h = np.asarray(horizon, dtype=float)
        sp, sv = a
        s = sp + np.abs(h) * sv
    else:
        s = np.sum(np.abs(np.asarray(a, dtype=float)), axis=-1)
    return s * s


def budget_sum_variance(a, bound, horizon=None) -> np.ndarray:
    """Declared bounds |rho_ij| <= RB_ij: sum_i a_i^2 + 2 sum_{i<j} RB_ij |a_i a_j| [m^2].

    RB = 0 is independence, RB = 1 the worst case (the upper end of the paper's Eq. 6).

    Args:
        a: Loadings (..., k); with `horizon`, the two sigmas (sigma_p, sigma_v).
        bound: The k x k matrix RB (its diagonal unused) or one RB for every pair; with
            `horizon`, the scalar RB.
        horizon: h [s]: the two-module case sigma_p^2 + h^2 sigma_v^2 + 2 |h| RB sigma_p
            sigma_v, evaluated in that order.
    """
    if horizon is not None:
        h = np.asarray(horizon, dtype=float)
        sp, sv = a
        return sp * sp + h * h * sv * sv + 2.0 * np.abs(h) * bound * sp * sv
    a = np.asarray(a, dtype=float)
    k = a.shape[-1]
    rb = np.broadcast_to(np.asarray(bound, dtype=float), (k, k))
    absolute = np.abs(a)
    cross = np.zeros(a.shape[:-1])
    for i in range(k):
        for j in range(i + 1, k):
            cross = cross + 2.0 * rb[i, j] * absolute[..., i] * absolute[..., j]
    return independent_sum_variance(a) + cross
