"""Open-loop evaluation of the interfaces (paper, Sec. IV-A, "Matched uncertainty interfaces").

Per (rho, horizon, interface): the modules' own coverage, the composed coverage at each
level, the analytic coverage, the Gaussian NLL, and the Brier score and ECE of the conflict
risk. The same held-out normals and query means serve every rho, horizon and interface
(matched samples).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from estimators.dependence import make_error_law
from sim.model.deployment import deploy_interface
from sim.model.randomness import Stream, generator
from sim.stats import metrics


@dataclass(frozen=True)
class OpenLoopConfig:
    """Parameters of the open-loop evaluation."""

    rho: tuple[float, ...] = (-0.9, -0.6, -0.3, 0.0, 0.3, 0.6, 0.9)
    interfaces: tuple[str, ...] = ("independence", "empirical", "oracle", "robust")
    sigma_p: float = 0.30  # [m]
    sigma_v: float = 0.20  # [m/s]
    horizon: tuple[float, ...] = (3.0,)  # prediction horizons h [s]
    samples: int = 300_000  # held-out samples per condition
    n_cal: int = 1000  # calibration samples of the empirical and conformal interfaces
    levels: tuple[str, ...] = ("0.5", "0.8", "0.9", "0.95")  # nominal levels, as written
    seed: int = 20260719
    radius: float = 0.50  # conflict radius [m]
    marginals: str = "gaussian"  # marginal law of each module's error
    dependence: str = "gaussian"  # copula coupling the two errors
    query_half_range: float = 3.0  # predicted means m ~ U[-r, r] [m]
    ece_bins: int = 15
    component_level: float = 0.95

    def __post_init__(self) -> None:
        if isinstance(self.horizon, int | float):
            object.__setattr__(self, "horizon", (float(self.horizon),))


@dataclass(frozen=True)
class OpenLoopSamples:
    """The matched draws of an open-loop evaluation: normals and query means."""

    z: np.ndarray  # (2, samples) standard normals
    means: np.ndarray  # (samples,) predicted future means [m]

    @classmethod
    def draw(cls, config: OpenLoopConfig) -> OpenLoopSamples:
        z = generator(config.seed, Stream.OPENLOOP_ERRORS).standard_normal((2, config.samples))
        r = config.query_half_range
        means = generator(config.seed, Stream.OPENLOOP_QUERIES).uniform(-r, r, config.samples)
        return cls(z=z, means=means)


@dataclass(frozen=True)
class ComposedSamples:
    """Held-out errors of one condition and the conflict events they imply."""

    e_p: np.ndarray  # position errors [m]
    e_v: np.ndarray  # velocity errors [m/s]
    e_h: np.ndarray  # composed errors e_p + h e_v [m]
    means: np.ndarray  # predicted future means [m]
    event: np.ndarray  # conflict: |m - e_h| <= radius


def composed_samples(law, horizon: float, samples: OpenLoopSamples, radius: float):
    """The composed errors and conflict events of `law` at `horizon` on the matched draws."""
    e_p, e_v = law.from_standard_normals(samples.z[0], samples.z[1])
    e_h = e_p + horizon * e_v
    # A degenerate law (|rho| = 1 at h = -rho sigma_p / sigma_v) has e_h = 0 exactly; the
    # sum above leaves rounding noise of a few ulps of its terms, which is set back to 0.
    rounding = 8.0 * np.finfo(float).eps * (np.abs(e_p) + np.abs(horizon * e_v))
    e_h = np.where(np.abs(e_h) <= rounding, 0.0, e_h)
    # the true future is p_h = m - e_h for a predicted mean m
    event = np.abs(samples.means - e_h) <= radius
    return ComposedSamples(e_p, e_v, e_h, samples.means, event)


def conflict_risk_at_queries(interface, horizon: float, means: np.ndarray, radius: float):
    """Each interface's conflict risk for predicted means m at horizon h."""
    prediction = interface.predict(means, np.zeros_like(means), horizon)
    return prediction.probability_within(radius)


def evaluate_condition(config: OpenLoopConfig, rho: float, horizon: float, samples) -> list[dict]:
    """Result rows of every interface at one (rho, horizon)."""
    law = make_error_law(config.sigma_p, config.sigma_v, rho, config.marginals, config.dependence)
    data = composed_samples(law, horizon, samples, config.radius)
    abs_e_h = np.abs(data.e_h)
    true_std = float(np.sqrt(max(float(law.composed_variance(horizon)), 0.0)))
    half_p, half_v = law.marginal_half_width(config.component_level)
    component = {
        "position": float(np.mean(np.abs(data.e_p) <= half_p)),
        "velocity": float(np.mean(np.abs(data.e_v) <= half_v)),
    }
    achieved_rho = float(np.corrcoef(data.e_p, data.e_v)[0, 1]) if rho not in (-1, 1) else rho
    rows = []
    for name in config.interfaces:
        interface = deploy_interface(name, law, config.seed, config.n_cal)
        at_zero = interface.predict(np.zeros(1), np.zeros(1), horizon)
        half = {lv: _scalar(at_zero.half_width(float(lv))) for lv in config.levels}
        coverage = {lv: float(np.mean(abs_e_h <= half[lv])) for lv in config.levels}
        analytic = {lv: _analytic(half[lv], true_std, law.is_gaussian) for lv in config.levels}
        # the predictive law centred on 0 scores the composed error directly
        nll = float(np.mean(at_zero.nll(data.e_h)))
        risk = conflict_risk_at_queries(interface, horizon, data.means, config.radius)
        rows.append(
            {
                "rho": rho,
                "horizon": horizon,
                "interface": interface.name,
                "variance": _scalar(at_zero.variance),
                "coverage": coverage,
                "analytic_coverage": analytic,
                "nll": nll,
                "brier": metrics.brier_score(risk, data.event),
                "ece": metrics.expected_calibration_error(risk, data.event, config.ece_bins),
                "component_coverage": component,
                "achieved_rho": achieved_rho,
            }
        )
    return rows


def _scalar(x) -> float:
    return float(np.ravel(x)[0])


def _analytic(half_width: float, true_std: float, gaussian_truth: bool) -> float | None:
    """P(|e_h| <= half_width) under a Gaussian truth: 2 Phi(half / s_true) - 1.

    This is the paper's Eq. 5 with half = z_c s_I. Undefined (None) for non-Gaussian laws.
    """
    if not gaussian_truth:
        return None
    if true_std == 0.0:
        return 1.0
    return float(2.0 * ndtr(half_width / true_std) - 1.0)


def run_openloop(config: OpenLoopConfig) -> list[dict]:
    """Rows of the open-loop evaluation: rho-major, then horizon, then interface."""
    samples = OpenLoopSamples.draw(config)
    return [
        row
        for rho in config.rho
        for h in config.horizon
        for row in evaluate_condition(config, rho, h, samples)
    ]
