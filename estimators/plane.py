"""An obstacle's errors and predictions in the plane (SPEC section 10).

Each obstacle's errors are held in its lane frame, axis 0 along the lane and axis 1 across
it. The joint law of its (position, velocity) errors is the 4x4 covariance of the state
error vector

    x = (e_pa, e_va, e_pc, e_vc)   (position along, velocity along, position across,
                                    velocity across),

block diagonal, since the two lane axes are independent:

    J = [[B_a, 0], [0, B_c]],   B = [[sp^2, rho sp sv], [rho sp sv, sv^2]] per axis

(`joint_covariance`). The position error at horizon h is A x with A = [[1, h, 0, 0],
[0, 0, 1, h]], so its lane-frame covariance is A J A^T = diag(s_a^2, s_c^2) with
s^2 = sp^2 + h^2 sv^2 + 2 h rho sp sv per axis (`position_covariance`): the scalar model of
section 2 on each axis. An interface's predictive law of each axis gives the same diagonal
2x2 with its own variances (`lane_covariance`); `to_world` turns it into the world frame.

The level set of a 2x2 covariance C holding probability `level` is the ellipse
{x : x^T C^+ x <= k} on the range of C, with k the chi-square quantile of as many degrees of
freedom as C has rank (`ellipse_quantile`). An exact axis (variance 0) makes C rank 1: the
region is then the segment along the range, |x . u|^2 <= k_1 lambda_1 with k_1 the 1-dof
quantile, and nothing across it. A covariance whose smaller eigenvalue is below
`RANK_RTOL` of the larger counts as rank 1 (an exact axis to rounding).

An interface's central region of the composed 2D error (`lane_region`) is that ellipse for
a Gaussian predictive law. A non-Gaussian one (the conformal interface's empirical law)
has no ellipse: its region is the rectangle of its own per-axis central intervals, each at
level ** (1 / rank), which holds `level` when the axes are independent, as they are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import gammaincinv, ndtr

from estimators.predictions import GaussianPrediction

RANK_RTOL = 64.0 * np.finfo(float).eps  # eigenvalue ratio below which a 2x2 is rank 1
ACROSS_RTOL = 1e-7  # rank 1: |component across the range| <= this * sqrt(lambda_1) is 0


def ellipse_quantile(rank: int, level: float) -> float:
    """k: the squared Mahalanobis radius of the central region holding `level` for a
    Gaussian whose covariance has rank `rank` (chi-square quantile with `rank` degrees of
    freedom; rank 0 is a point mass, k = 0).

    Raises:
        ValueError: a rank that is not 0, 1 or 2, or a level outside (0, 1).
    """
    if rank not in (0, 1, 2):
        raise ValueError(f"rank must be 0, 1 or 2, got {rank!r}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level!r}")
    # scipy.stats.chi2.ppf's own formula (without scipy.stats' second of import time)
    return 0.0 if rank == 0 else float(2.0 * gammaincinv(0.5 * rank, level))


def lane_covariance(var_along, var_across) -> np.ndarray:
    """diag(var_along, var_across), elementwise over arrays: shape (..., 2, 2) [m^2]."""
    a, c = np.broadcast_arrays(np.asarray(var_along, float), np.asarray(var_across, float))
    out = np.zeros((*a.shape, 2, 2))
    out[..., 0, 0] = a
    out[..., 1, 1] = c
    return out


def to_world(cov_lane, lane_direction) -> np.ndarray:
    """R C R^T: a lane-frame covariance in the world, R = [[c, -s], [s, c]] for the lane's
    unit vector (c, s) in the world (shape (2,) or (..., 2), broadcast against C)."""
    d = np.asarray(lane_direction, dtype=float)
    c, s = d[..., 0], d[..., 1]
    rotation = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    cov = np.asarray(cov_lane, dtype=float)
    return rotation @ cov @ np.swapaxes(rotation, -1, -2)


def joint_covariance(sp, sv, rho) -> np.ndarray:
    """The 4x4 covariance of (e_pa, e_va, e_pc, e_vc) for sp = (along, across) position and
    sv = (along, across) velocity standard deviations and rho = (along, across)
    correlations (a scalar: both axes): block diagonal, the axes independent."""
    rho = (rho, rho) if np.ndim(rho) == 0 else rho
    out = np.zeros((4, 4))
    for axis in (0, 1):
        p, v, r = float(sp[axis]), float(sv[axis]), float(rho[axis])
        block = slice(2 * axis, 2 * axis + 2)
        out[block, block] = [[p * p, r * p * v], [r * p * v, v * v]]
    return out


def position_covariance(joint, horizon: float) -> np.ndarray:
    """A J A^T: the lane-frame 2x2 covariance of the position error at horizon h of a 4x4
    joint covariance J (`joint_covariance`'s ordering)."""
    h = float(horizon)
    a = np.array([[1.0, h, 0.0, 0.0], [0.0, 0.0, 1.0, h]])
    return a @ np.asarray(joint, dtype=float) @ a.T


def principal_axes(cov) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lambda_1 >= lambda_2, u_1): the eigenvalues of symmetric (..., 2, 2) covariances
    and the unit eigenvector of the larger, in closed form; exact for a diagonal C."""
    c = np.asarray(cov, dtype=float)
    a, b, d = c[..., 0, 0], 0.5 * (c[..., 0, 1] + c[..., 1, 0]), c[..., 1, 1]
    mid, half = 0.5 * (a + d), np.hypot(0.5 * (a - d), b)
    theta = 0.5 * np.arctan2(2.0 * b, a - d)
    diagonal = b == 0.0
    ux = np.where(diagonal, np.where(a >= d, 1.0, 0.0), np.cos(theta))
    uy = np.where(diagonal, np.where(a >= d, 0.0, 1.0), np.sin(theta))
    high = np.where(diagonal, np.maximum(a, d), mid + half)
    low = np.where(diagonal, np.minimum(a, d), np.maximum(mid - half, 0.0))
    return high, low, np.stack([ux, uy], -1)


def covariance_rank(cov) -> np.ndarray:
    """The rank of each (..., 2, 2) covariance: 0, 1 or 2 (`RANK_RTOL`)."""
    high, low, _ = principal_axes(cov)
    return np.where(high > 0.0, np.where(low > RANK_RTOL * high, 2, 1), 0)


def _quantiles(rank: np.ndarray, level: float) -> np.ndarray:
    table = np.array([ellipse_quantile(r, level) for r in (0, 1, 2)])
    return table[rank]


def ellipse_points(mean_xy, cov, level: float, n: int = 48) -> np.ndarray:
    """The closed polyline (..., n + 1, 2) of the level-`level` ellipse of N(mean, cov): its
    last point is its first. A rank-1 covariance gives the segment along its range (run
    there and back), a rank-0 one the mean."""
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n!r}")
    high, low, u = principal_axes(cov)
    rank = covariance_rank(cov)
    k = _quantiles(rank, level)
    low = np.where(rank == 2, low, 0.0)
    t = np.linspace(0.0, 2.0 * np.pi, n + 1)
    r1 = np.sqrt(k * high)[..., None, None]
    r2 = np.sqrt(k * low)[..., None, None]
    u1 = u[..., None, :]
    u2 = np.stack([-u[..., 1], u[..., 0]], -1)[..., None, :]
    points = np.asarray(mean_xy, float)[..., None, :] + (
        r1 * np.cos(t)[:, None] * u1 + r2 * np.sin(t)[:, None] * u2
    )
    points[..., -1, :] = points[..., 0, :]
    return points


def inside_ellipse(error_xy, cov, level: float) -> np.ndarray:
    """Whether each error (..., 2) lies in the level-`level` region of N(0, cov): the
    Mahalanobis test on the covariance's range with the quantile of its rank; for rank 1
    the component along the range within the 1-dof quantile and the component across it
    0 (to `ACROSS_RTOL`); for rank 0 the error 0."""
    high, low, u = principal_axes(cov)
    rank = covariance_rank(cov)
    k = _quantiles(rank, level)
    e = np.asarray(error_xy, dtype=float)
    along = e[..., 0] * u[..., 0] + e[..., 1] * u[..., 1]
    across = e[..., 1] * u[..., 0] - e[..., 0] * u[..., 1]
    safe_high = np.where(high > 0.0, high, 1.0)
    safe_low = np.where(rank == 2, low, 1.0)
    full = along * along / safe_high + across * across / safe_low <= k
    thin = (along * along <= k * high) & (np.abs(across) <= ACROSS_RTOL * np.sqrt(high))
    point = (along == 0.0) & (across == 0.0)
    return np.where(rank == 2, full, np.where(rank == 1, thin, point))


def ellipse_probability(var_interface, var_true, level: float) -> float:
    """P(X in the interface's level region) for X ~ N(0, diag(var_true)), the region being
    the level ellipse of diag(var_interface) (both lane-frame pairs (along, across) [m^2]).

    Rank 2: the integral over the along axis of the across axis's normal-CDF difference,
    P = int phi(u) (2 Phi(w(u)) - 1) du over |u| <= sqrt(k) s_a / t_a, w(u) = (s_c / t_c)
    sqrt(k - u^2 t_a^2 / s_a^2). An axis the interface makes exact (variance 0) must be 0:
    probability 1 when the truth is exact there too, else 0 (the 1-dof interval case).
    """
    s2 = [float(v) for v in var_interface]
    t2 = [float(v) for v in var_true]
    exact = [v <= RANK_RTOL * max(s2) for v in s2]
    rank = 2 - sum(exact)
    if any(e and t > 0.0 for e, t in zip(exact, t2, strict=True)):
        return 0.0
    k = ellipse_quantile(rank, level)
    live = [axis for axis in (0, 1) if not exact[axis]]
    ratios = [np.sqrt(s2[a] / t2[a]) if t2[a] > 0.0 else np.inf for a in live]
    if rank == 0:
        return 1.0
    if rank == 1:
        return float(2.0 * ndtr(np.sqrt(k) * ratios[0]) - 1.0)
    ra, rc = ratios
    if not np.isfinite(ra):  # the truth is exact along: only the across interval counts
        return float(2.0 * ndtr(np.sqrt(k) * rc) - 1.0)
    if not np.isfinite(rc):
        return float(2.0 * ndtr(np.sqrt(k) * ra) - 1.0)
    bound = np.sqrt(k) * ra

    def inner(u: float) -> float:
        w = rc * np.sqrt(max(k - (u / ra) ** 2, 0.0))
        return np.exp(-0.5 * u * u) / np.sqrt(2.0 * np.pi) * (2.0 * ndtr(w) - 1.0)

    from scipy import integrate  # its import costs a fifth of a second: only when used

    value, _ = integrate.quad(inner, 0.0, bound, epsabs=1e-13, epsrel=1e-11, limit=200)
    return float(min(max(2.0 * value, 0.0), 1.0))


@dataclass(frozen=True)
class LaneRegion:
    """An interface's central region of level `level` for an obstacle's composed 2D error,
    in the lane frame (along, across).

    Attributes:
        kind: "ellipse" (a Gaussian predictive law) or "rectangle" (any other).
        rank: Axes the region spreads over (an exact axis is 0 in it).
        variances: The predictive variances per axis (0 on an exact axis) [m^2].
        half_widths: The rectangle's per-axis half-widths (the ellipse's: its extent) [m].
        level: Its nominal coverage.
    """

    kind: str
    rank: int
    variances: tuple[float, float]
    half_widths: tuple[float, float]
    level: float

    def contains(self, error_lane) -> np.ndarray:
        """Whether each lane-frame error (..., 2) lies in the region."""
        e = np.asarray(error_lane, dtype=float)
        if self.kind == "ellipse":
            return inside_ellipse(e, lane_covariance(*self.variances), self.level)
        (ha, hc) = self.half_widths
        return (np.abs(e[..., 0]) <= ha) & (np.abs(e[..., 1]) <= hc)

    def probability(self, var_true) -> float:
        """The region's probability under N(0, diag(var_true)) (lane frame) [m^2]."""
        if self.kind == "ellipse":
            return ellipse_probability(self.variances, var_true, self.level)
        out = 1.0
        for half, t2 in zip(self.half_widths, var_true, strict=True):
            t = float(np.sqrt(max(float(t2), 0.0)))
            out *= float(2.0 * ndtr(half / t) - 1.0) if t > 0.0 else float(half >= 0.0)
        return out


def lane_region(along, across, level: float) -> LaneRegion:
    """The level region of the predictive laws at mean 0 of an obstacle's two axes
    (`GaussianPrediction` or `EmpiricalPrediction`; `across` None: an exact axis).

    Raises:
        ValueError: a level outside (0, 1).
    """
    ellipse_quantile(1, level)  # checks the level
    laws = (along, across)
    variances = tuple(0.0 if law is None else _first(law.variance) for law in laws)
    if all(law is None or isinstance(law, GaussianPrediction) for law in laws):
        rank = int(covariance_rank(lane_covariance(*variances)))
        k = ellipse_quantile(rank, level)
        extent = tuple(float(np.sqrt(k * v)) for v in variances)
        return LaneRegion("ellipse", rank, variances, extent, level)
    rank = sum(law is not None for law in laws)
    axis_level = level ** (1.0 / rank)
    halves = tuple(0.0 if law is None else _first(law.half_width(axis_level)) for law in laws)
    return LaneRegion("rectangle", rank, variances, halves, level)


def _first(x) -> float:
    return float(np.ravel(x)[0])
