"""Error laws beyond the bivariate normal: other calibrated marginals, other copulas.

Each module's error keeps a fixed marginal law with standard deviation sigma (so the module
stays exactly calibrated to its own law), while a copula couples the two. Samples are a
deterministic map of the same two standard normals (z1, z2) that drive the Gaussian law, so
trials stay matched across every law. The copula parameter is solved so that the Pearson
correlation of the two errors, the quantity that enters the composed variance, is the
requested rho.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.special import log_ndtr, ndtr, ndtri, stdtr, stdtrit

from estimators.composition import correlated_sum_variance

_EPS = 1e-15  # keeps uniforms strictly inside (0, 1)


# ----------------------------------------------------------------------------- marginals


@dataclass(frozen=True)
class Marginal:
    """A symmetric, zero-mean, unit-variance marginal law, named as on the command line."""

    kind: str  # gaussian | laplace | t | uniform
    df: float | None = None  # degrees of freedom of t (> 4: finite fourth moment)

    @property
    def name(self) -> str:
        return f"t:{self.df:g}" if self.kind == "t" else self.kind

    def from_normal_score(self, x: np.ndarray) -> np.ndarray:
        """F^-1(Phi(x)) for the unit-variance law, computed stably in both tails."""
        x = np.asarray(x, dtype=float)
        if self.kind == "gaussian":
            return x
        if self.kind == "laplace":
            b = 1.0 / np.sqrt(2.0)
            # lower tail: b log(2 Phi(x)); upper tail by symmetry
            return -np.sign(x) * b * (np.log(2.0) + log_ndtr(-np.abs(x)))
        if self.kind == "t":
            scale = np.sqrt((self.df - 2.0) / self.df)
            return -np.sign(x) * scale * stdtrit(self.df, ndtr(-np.abs(x)))
        if self.kind == "uniform":
            return np.sqrt(3.0) * (2.0 * ndtr(x) - 1.0)
        raise AssertionError(self.kind)

    def from_uniform(self, u: np.ndarray) -> np.ndarray:
        """F^-1(u) for the unit-variance law."""
        u = np.clip(np.asarray(u, dtype=float), _EPS, 1.0 - _EPS)
        if self.kind == "uniform":
            return np.sqrt(3.0) * (2.0 * u - 1.0)
        if self.kind == "t":
            return np.sqrt((self.df - 2.0) / self.df) * stdtrit(self.df, u)
        if self.kind == "laplace":
            b = 1.0 / np.sqrt(2.0)
            return np.where(u < 0.5, b * np.log(2.0 * u), -b * np.log(2.0 * (1.0 - u)))
        return ndtri(u)

    def central_half_width(self, level: float) -> float:
        """Half-width of the central interval holding `level` of the unit-variance law."""
        return float(self.from_uniform(0.5 * (1.0 + level)))


def parse_marginal(text: str) -> Marginal:
    """Parse ``gaussian``, ``laplace``, ``uniform`` or ``t:DF`` (DF > 4)."""
    kind, sep, arg = text.strip().partition(":")
    if kind in ("gaussian", "laplace", "uniform"):
        if sep:
            raise ValueError(f"marginal '{kind}' takes no parameter")
        return Marginal(kind)
    if kind == "t":
        df = _parameter(text, arg)
        if not df > 4.0:
            raise ValueError(
                f"marginal '{text}': DF must exceed 4 (a finite fourth moment, so that the "
                "correlation of the errors can be estimated)"
            )
        return Marginal("t", df)
    raise ValueError(f"unknown marginal '{text}'; valid: gaussian, laplace, t:DF, uniform")


def _parameter(text: str, arg: str) -> float:
    try:
        value = float(arg)
    except ValueError:
        raise ValueError(f"'{text}': parameter '{arg}' is not a number") from None
    if not np.isfinite(value):
        raise ValueError(f"'{text}': parameter must be finite")
    return value


# ----------------------------------------------------------------------------- copulas


@dataclass(frozen=True)
class Copula:
    """A one-parameter bivariate copula, sampled as a map of two standard normals.

    `theta` is the copula's own parameter: the normal or t correlation for those
    copulas, Clayton's theta > 0, Gumbel's theta >= 1, Frank's theta != 0.
    """

    kind: str  # gaussian | t | clayton | gumbel | frank
    df: float | None = None  # t copula degrees of freedom

    @property
    def name(self) -> str:
        return f"t:{self.df:g}" if self.kind == "t" else self.kind

    @property
    def parameter_range(self) -> tuple[float, float]:
        """Range of theta searched when solving for a Pearson correlation."""
        return {
            "gaussian": (-1.0, 1.0),
            "t": (-1.0, 1.0),
            "clayton": (1e-6, 40.0),
            "gumbel": (1.0, 25.0),
            "frank": (-50.0, 50.0),
        }[self.kind]

    def sample(self, theta: float, z1: np.ndarray, z2: np.ndarray):
        """Map standard normals to the copula: returns the two margins.

        The Gaussian copula returns normal scores (x1, x2) (a marginal then applies
        `from_normal_score`); the others return uniforms (u1, u2).
        """
        if self.kind == "gaussian":
            return z1, theta * z1 + np.sqrt(max(1.0 - theta * theta, 0.0)) * z2
        u, t = _uniforms(z1), _uniforms(z2)
        if self.kind == "t":
            return u, self.t_conditional(theta, *self.t_quantiles(u, t))
        if self.kind == "clayton":
            v = (u ** (-theta) * (t ** (-theta / (1.0 + theta)) - 1.0) + 1.0) ** (-1.0 / theta)
            return u, v
        if self.kind == "frank":
            if abs(theta) < 1e-9:
                return u, t
            # conditional inverse in log space (stable for large |theta|):
            # v = [log(t + (1-t) e^{-theta u}) - log((1-t) e^{-theta u} + t e^{-theta})] / theta
            log_t, log_1mt = np.log(t), np.log1p(-t)
            a = np.logaddexp(log_t, log_1mt - theta * u)
            b = np.logaddexp(log_1mt - theta * u, log_t - theta)
            return u, np.clip((a - b) / theta, 0.0, 1.0)
        if self.kind == "gumbel":
            return _gumbel_pair(theta, u, t)
        raise AssertionError(self.kind)

    def t_quantiles(self, u: np.ndarray, t: np.ndarray):
        """The t copula's terms that do not depend on theta: (t_nu^-1(u), t_{nu+1}^-1(t))."""
        return stdtrit(self.df, u), stdtrit(self.df + 1.0, t)

    def t_conditional(self, theta: float, y1: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The t copula's second uniform from `t_quantiles`: its conditional inverse
        (Demarta & McNeil 2005)."""
        nu = self.df
        scale = np.sqrt((nu + y1 * y1) * max(1.0 - theta * theta, 0.0) / (nu + 1.0))
        return stdtr(nu, theta * y1 + scale * q)

    def cdf(self, theta: float, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """C(u, v) of the Archimedean copulas (Clayton, Gumbel, Frank)."""
        if self.kind == "clayton":
            return (u ** (-theta) + v ** (-theta) - 1.0) ** (-1.0 / theta)
        if self.kind == "gumbel":
            return np.exp(-(((-np.log(u)) ** theta + (-np.log(v)) ** theta) ** (1.0 / theta)))
        if self.kind == "frank":
            if abs(theta) < 1e-9:
                return u * v
            if theta < 0:  # C_theta(u, v) = u - C_{-theta}(u, 1 - v)
                return u - self.cdf(-theta, u, 1.0 - v)
            # theta > 0, in log space: with m = theta min(u, v), M = theta max(u, v),
            # C = [m - log(1 + e^{m-M} - e^{-M} - e^{m-theta}) + log1p(-e^{-theta})] / theta
            m, big = theta * np.minimum(u, v), theta * np.maximum(u, v)
            inner = 1.0 + np.exp(m - big) - np.exp(-big) - np.exp(m - theta)
            return (m - np.log(inner) + np.log1p(-np.exp(-theta))) / theta
        raise AssertionError(self.kind)

    def cdf_grid(self, theta: float, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """C(u_i, v_j) of the Archimedean copulas on the grid u x v, shape (len(u), len(v)).

        Bit for bit `cdf(theta, U, V)` of the meshgrid (U, V). Each term that depends on one
        axis only (Clayton's u^-theta, Gumbel's (-ln u)^theta, Frank's e^{-theta u} and
        e^{theta u - theta}) is computed once per grid line and broadcast: the same operation
        on the same operand as cell by cell, so one or two transcendental functions per cell
        instead of three or four.
        """
        u = np.asarray(u, dtype=float)
        v = np.asarray(v, dtype=float)
        if self.kind == "clayton":
            return ((u ** (-theta))[:, None] + (v ** (-theta))[None, :] - 1.0) ** (-1.0 / theta)
        if self.kind == "gumbel":
            a, b = (-np.log(u)) ** theta, (-np.log(v)) ** theta
            return np.exp(-((a[:, None] + b[None, :]) ** (1.0 / theta)))
        if self.kind == "frank":
            if abs(theta) < 1e-9:
                return np.multiply.outer(u, v)
            if theta < 0:
                return u[:, None] - self.cdf_grid(-theta, u, 1.0 - v)
            # theta min(u, v) is min(theta u, theta v) exactly (theta > 0), so the cell's m
            # and M are the grid lines' theta u and theta v, and so are e^{-M} and e^{m-theta}
            tu, tv = (theta * u)[:, None], (theta * v)[None, :]
            u_is_min = tu <= tv
            m, big = np.where(u_is_min, tu, tv), np.where(u_is_min, tv, tu)
            exp_neg_big = np.where(u_is_min, np.exp(-tv), np.exp(-tu))
            exp_m_theta = np.where(u_is_min, np.exp(tu - theta), np.exp(tv - theta))
            inner = 1.0 + np.exp(m - big) - exp_neg_big - exp_m_theta
            return (m - np.log(inner) + np.log1p(-np.exp(-theta))) / theta
        raise AssertionError(self.kind)


def _uniforms(z: np.ndarray) -> np.ndarray:
    """Phi(z), kept strictly inside (0, 1)."""
    return np.clip(ndtr(z), _EPS, 1.0 - _EPS)


def _gumbel_pair(theta: float, s: np.ndarray, t: np.ndarray):
    """Gumbel pair by the Kendall-distribution method (Genest & Rivest 1993).

    W = K^-1(t) with K(w) = w (1 - ln w / theta); then U1 = phi^-1(s phi(W)),
    U2 = phi^-1((1 - s) phi(W)) with generator phi(w) = (-ln w)^theta.
    """
    if theta <= 1.0 + 1e-12:
        return s, t
    y = np.log(t)  # y = ln w <= ln t, since K(w) >= w
    for _ in range(60):  # Newton on f(y) = e^y (1 - y/theta) - t, increasing in y <= 0
        f = np.exp(y) * (1.0 - y / theta) - t
        df = np.exp(y) * (theta - 1.0 - y) / theta
        step = f / df
        y = np.minimum(y - step, 0.0)
        if np.max(np.abs(step)) < 1e-13:
            break
    phi_w = (-y) ** theta
    u1 = np.exp(-((s * phi_w) ** (1.0 / theta)))
    u2 = np.exp(-(((1.0 - s) * phi_w) ** (1.0 / theta)))
    return u1, u2


def parse_copula(text: str) -> Copula:
    """Parse ``gaussian``, ``clayton``, ``gumbel``, ``frank`` or ``t:DF`` (DF >= 2)."""
    kind, sep, arg = text.strip().partition(":")
    if kind in ("gaussian", "clayton", "gumbel", "frank"):
        if sep:
            raise ValueError(f"dependence '{kind}' takes no parameter")
        return Copula(kind)
    if kind == "t":
        df = _parameter(text, arg)
        if not df >= 2.0:
            raise ValueError(
                f"dependence '{text}': DF must be at least 2 (below it the solve for the "
                "Pearson rho by quadrature is not accurate)"
            )
        return Copula("t", df)
    raise ValueError(f"unknown dependence '{text}'; valid: gaussian, t:DF, clayton, gumbel, frank")


# ----------------------------------------------------------------------------- the law

_GH_NODES = 96


@functools.cache
def _gauss_hermite() -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights for E[f(Z1, Z2)] with Z1, Z2 independent standard normals."""
    x, w = np.polynomial.hermite_e.hermegauss(_GH_NODES)
    w = w / w.sum()
    z1, z2 = np.meshgrid(x, x, indexing="ij")
    return np.stack([z1.ravel(), z2.ravel()]), np.outer(w, w).ravel()


@dataclass(frozen=True)
class CopulaErrorLaw:
    """Errors with the given marginals (std sigma_p, sigma_v), coupled by a copula.

    The copula parameter `theta` is solved at construction so that the Pearson
    correlation of (e_p, e_v) equals `rho` (by quadrature: see `pearson_rho`; checked
    against 4-million-sample Monte Carlo to within its error, about 3e-4).

    Raises:
        ValueError: the copula cannot reach `rho` with these marginals (the message
            names the reachable range).
    """

    sigma_p: float
    sigma_v: float
    rho: float
    marginal: Marginal = field(default_factory=lambda: Marginal("gaussian"))
    copula: Copula = field(default_factory=lambda: Copula("gaussian"))
    theta: float = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "theta", solve_theta(self.marginal, self.copula, self.rho))

    @property
    def description(self) -> str:
        return f"{self.marginal.name} marginals, {self.copula.name} copula"

    @property
    def is_gaussian(self) -> bool:
        return False

    @property
    def covariance(self) -> np.ndarray:
        cpv = self.rho * self.sigma_p * self.sigma_v
        return np.array([[self.sigma_p**2, cpv], [cpv, self.sigma_v**2]])

    def composed_variance(self, horizon):
        return correlated_sum_variance(self.sigma_p, self.sigma_v, self.rho, horizon)

    def standardised(self, z1, z2):
        """Unit-variance errors (before scaling by sigma) from standard normals."""
        return _standardised(self.marginal, self.copula, self.theta, z1, z2)

    def from_standard_normals(self, z1, z2):
        a, b = self.standardised(z1, z2)
        return self.sigma_p * a, self.sigma_v * b

    def sample(self, rng: np.random.Generator, size: int):
        z = rng.standard_normal((2, size))
        return self.from_standard_normals(z[0], z[1])

    def marginal_half_width(self, level: float) -> tuple[float, float]:
        """Half-widths of each module's own central interval at `level` [m, m/s]."""
        c = self.marginal.central_half_width(level)
        return self.sigma_p * c, self.sigma_v * c


def _standardised(marginal: Marginal, copula: Copula, theta: float, z1, z2):
    a, b = copula.sample(theta, np.asarray(z1, dtype=float), np.asarray(z2, dtype=float))
    if copula.kind == "gaussian":
        return marginal.from_normal_score(a), marginal.from_normal_score(b)
    return marginal.from_uniform(a), marginal.from_uniform(b)


@functools.cache
def _quadrature_terms(marginal: Marginal, copula: Copula):
    """What `_standardised` computes at the Gauss-Hermite nodes whatever theta is: the first
    error, and for the t copula its `t_quantiles` (a brentq solve evaluates the
    correlation at a dozen thetas; these terms are computed once, from the same operands)."""
    z1, z2 = _gauss_hermite()[0]
    if copula.kind == "gaussian":
        first, theta_free = marginal.from_normal_score(z1), ()
    else:
        u = _uniforms(z1)
        first, theta_free = marginal.from_uniform(u), copula.t_quantiles(u, _uniforms(z2))
    for a in (first, *theta_free):
        a.flags.writeable = False  # shared by every call
    return first, theta_free


@functools.cache
def _hoeffding_grid(marginal: Marginal, cells: int = 600, reach: float = 9.0):
    """Midpoint uniforms u, quantile increments and the independence copula u_i u_j of a
    grid in normal-score space (shared: read only)."""
    edges = np.linspace(-reach, reach, cells + 1)
    x = marginal.from_normal_score(edges)
    u = ndtr(0.5 * (edges[1:] + edges[:-1]))
    grid = (u, np.diff(x), np.multiply.outer(u, u))
    for a in grid:
        a.flags.writeable = False
    return grid


def pearson_rho(marginal: Marginal, copula: Copula, theta: float) -> float:
    """Pearson correlation of the unit-variance errors under copula parameter theta.

    Gaussian and t copulas: Gauss-Hermite quadrature over the two driving normals (the
    sampling map is smooth). Archimedean copulas: Hoeffding's covariance identity,
    Cov = int int [C(F(x), F(y)) - F(x) F(y)] dx dy, on a grid in normal-score space,
    which stays accurate where the sampling map is steep (strong dependence).
    """
    if copula.kind in ("gaussian", "t"):
        z, w = _gauss_hermite()
        a, theta_free = _quadrature_terms(marginal, copula)
        if copula.kind == "gaussian":  # as `_standardised`, from the terms kept
            b = marginal.from_normal_score(copula.sample(theta, z[0], z[1])[1])
        else:
            b = marginal.from_uniform(copula.t_conditional(theta, *theta_free))
        return float(np.sum(w * a * b) - np.sum(w * a) * np.sum(w * b))
    u, dx, independent = _hoeffding_grid(marginal)
    with np.errstate(over="ignore", under="ignore", divide="ignore", invalid="ignore"):
        excess = _cdf_on_square(copula, theta, u) - independent
    if not np.isfinite(excess).all():  # (an overflow at the grid's edge)
        excess = np.nan_to_num(excess)
    return float(dx @ excess @ dx)


_SQUARE_BLOCKS = 8  # row blocks of a square grid; each is computed from the diagonal rightwards


def _cdf_on_square(copula: Copula, theta: float, u: np.ndarray) -> np.ndarray:
    """`copula.cdf_grid(theta, u, u)`, computing each cell of a symmetric grid once.

    Clayton, Gumbel and Frank with theta >= 0 compute C(u_i, u_j) and C(u_j, u_i) from the
    same operands in the same order (a sum of the two axes' terms, or their min and max),
    so the grid is symmetric bit for bit and each block below the diagonal is the transpose
    of one above it. Frank with theta < 0 (u - C(u, 1 - v)) is not: it is computed whole.
    """
    if copula.kind == "frank" and theta <= -1e-9:
        return copula.cdf_grid(theta, u, u)
    n = u.size
    out = np.empty((n, n))
    edges = np.linspace(0, n, _SQUARE_BLOCKS + 1).astype(int)
    for a, b in itertools.pairwise(edges.tolist()):
        out[a:b, a:] = copula.cdf_grid(theta, u[a:b], u[a:])
        out[b:, a:b] = out[a:b, b:].T
    return out


@functools.cache
def reachable_rho(marginal: Marginal, copula: Copula) -> tuple[float, float]:
    """Pearson correlations the copula reaches with these marginals."""
    lo, hi = copula.parameter_range
    return pearson_rho(marginal, copula, lo), pearson_rho(marginal, copula, hi)


@functools.cache
def solve_theta(marginal: Marginal, copula: Copula, rho: float) -> float:
    """The copula parameter whose Pearson correlation is `rho`."""
    if copula.kind == "gaussian" and marginal.kind == "gaussian":
        return float(rho)
    lo, hi = copula.parameter_range
    r_lo, r_hi = reachable_rho(marginal, copula)
    if copula.kind in ("gaussian", "t") and abs(rho) == 1.0:
        return float(rho)  # comonotone / countermonotone: identical marginals give |rho| = 1
    if rho == 0.0 and copula.kind in ("clayton", "gumbel"):
        return lo  # the independence end of the parameter range
    if not min(r_lo, r_hi) - 1e-9 <= rho <= max(r_lo, r_hi) + 1e-9:
        raise ValueError(
            f"the {copula.name} copula with {marginal.name} marginals reaches rho in "
            f"[{min(r_lo, r_hi):.3f}, {max(r_lo, r_hi):.3f}], not {rho:g}"
        )
    if rho <= min(r_lo, r_hi):
        return lo if r_lo <= r_hi else hi
    if rho >= max(r_lo, r_hi):
        return hi if r_hi >= r_lo else lo
    from scipy import optimize  # only a copula other than the Gaussian one needs the solver

    return float(
        optimize.brentq(lambda th: pearson_rho(marginal, copula, th) - rho, lo, hi, xtol=1e-12)
    )
