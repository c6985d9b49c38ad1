"""Open-loop evaluation of the interfaces (paper, Sec. IV-A, "Matched uncertainty interfaces").

Per (rho, interface): the modules' own coverage, the composed coverage at each level, the
analytic coverage, the Gaussian NLL, and the Brier score and ECE of the conflict risk. The
same held-out normals and query means serve every rho and interface (matched samples).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators import GaussianErrorLaw, GaussianPrediction
from sim import metrics
from sim.composition import deploy_interface
from sim.randomness import Stream, generator


@dataclass(frozen=True)
class OpenLoopConfig:
    """Parameters of the open-loop evaluation."""

    rho: tuple[float, ...] = (-0.9, -0.6, -0.3, 0.0, 0.3, 0.6, 0.9)
    interfaces: tuple[str, ...] = ("independence", "empirical", "oracle", "robust")
    sigma_p: float = 0.30  # [m]
    sigma_v: float = 0.20  # [m/s]
    horizon: float = 3.0  # [s]
    samples: int = 300_000  # held-out samples per condition
    n_cal: int = 1000  # calibration samples of the empirical interface
    levels: tuple[str, ...] = ("0.5", "0.8", "0.9", "0.95")  # nominal levels, as written
    seed: int = 20260719
    radius: float = 0.50  # conflict radius [m]
    query_half_range: float = 3.0  # predicted means m ~ U[-r, r] [m]
    ece_bins: int = 15
    component_level: float = 0.95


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


def evaluate_rho(config: OpenLoopConfig, rho: float, samples: OpenLoopSamples) -> list[dict]:
    """Result rows of every interface at one rho."""
    law = GaussianErrorLaw(config.sigma_p, config.sigma_v, rho)
    e_p, e_v = law.from_standard_normals(samples.z[0], samples.z[1])
    h = config.horizon
    e_h = e_p + h * e_v
    abs_e_h = np.abs(e_h)
    true_std = float(np.sqrt(max(float(law.composed_variance(h)), 0.0)))
    z95 = metrics.central_quantile(config.component_level)
    component = {
        "position": float(np.mean(np.abs(e_p) <= z95 * config.sigma_p)),
        "velocity": float(np.mean(np.abs(e_v) <= z95 * config.sigma_v)),
    }
    # Conflict events: the true future is p_h = m - e_h for a predicted mean m.
    truth = samples.means - e_h
    event = np.abs(truth) <= config.radius
    rows = []
    for name in config.interfaces:
        interface = deploy_interface(name, law, config.seed, config.n_cal)
        variance = float(interface.composed_variance(h))
        std = float(np.sqrt(variance))
        coverage = {
            lv: float(np.mean(abs_e_h <= metrics.central_quantile(float(lv)) * std))
            for lv in config.levels
        }
        analytic = {
            lv: float(metrics.analytic_coverage(std, true_std, float(lv))) for lv in config.levels
        }
        # The interface's law of the future position around each predicted mean m.
        law_at_query = GaussianPrediction(mean=samples.means, variance=variance)
        risk = law_at_query.probability_within(config.radius)
        rows.append(
            {
                "rho": rho,
                "interface": interface.name,
                "variance": variance,
                "coverage": coverage,
                "analytic_coverage": analytic,
                "nll": metrics.gaussian_nll(e_h, variance),
                "brier": metrics.brier_score(risk, event),
                "ece": metrics.expected_calibration_error(risk, event, config.ece_bins),
                "component_coverage": component,
            }
        )
    return rows


def run_openloop(config: OpenLoopConfig) -> list[dict]:
    """Rows of the open-loop evaluation, rho-major in the order given."""
    samples = OpenLoopSamples.draw(config)
    return [row for rho in config.rho for row in evaluate_rho(config, rho, samples)]
