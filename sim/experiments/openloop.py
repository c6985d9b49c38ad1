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

from estimators.composition import composed_error
from estimators.predictions import GaussianPrediction
from sim.experiments import parameters as p
from sim.model.deployment import deploy_interface
from sim.model.randomness import Stream, generator
from sim.options import Option, check_fields, check_value, config_fields
from sim.stats import metrics

OPTIONS: tuple[Option, ...] = (
    p.RHO,
    p.INTERFACE,
    p.SIGMA_P,
    p.SIGMA_V,
    p.HORIZON,
    Option("samples", "300000", "held-out samples", kind=int, lo=2, hi=p.MAX_SAMPLES),
    p.N_CAL,
    Option(
        "levels",
        "0.5,0.8,0.9,0.95",
        "nominal coverage levels",
        many=True,
        levels=True,
        lo=0.0,
        hi=1.0,
        lo_open=True,
        hi_open=True,
    ),
    p.SEED,
    p.RADIUS,
    p.MARGINALS,
    p.DEPENDENCE,
)
_DEFAULT = {o.key: o.value for o in OPTIONS}


@dataclass(frozen=True)
class OpenLoopConfig(p.ErrorModel):
    """Parameters of the open-loop evaluation (defaults: `OPTIONS`)."""

    rho: tuple[float, ...] = _DEFAULT["rho"]
    interfaces: tuple[str, ...] = _DEFAULT["interface"]
    sigma_p: float = _DEFAULT["sigma_p"]  # [m]
    sigma_v: float = _DEFAULT["sigma_v"]  # [m/s]
    horizon: tuple[float, ...] = _DEFAULT["horizon"]  # prediction horizons h [s]
    samples: int = _DEFAULT["samples"]  # held-out samples per condition
    n_cal: int = _DEFAULT["n_cal"]  # calibration samples of the empirical and conformal
    levels: tuple[str, ...] = _DEFAULT["levels"]  # nominal levels, as written
    seed: int = _DEFAULT["seed"]
    radius: float = _DEFAULT["radius"]  # conflict radius [m]
    marginals: str = _DEFAULT["marginals"]  # marginal law of each module's error
    dependence: str = _DEFAULT["dependence"]  # copula coupling the two errors
    query_half_range: float = 3.0  # predicted means m ~ U[-r, r] [m]
    ece_bins: int = 15
    component_level: float = 0.95

    def __post_init__(self) -> None:
        """A single horizon becomes a tuple; then a value the options would refuse is
        refused (ValueError naming the field and its valid range)."""
        if isinstance(self.horizon, int | float):
            object.__setattr__(self, "horizon", (float(self.horizon),))
        check_fields(self, OPTIONS)
        check_value("OpenLoopConfig.query_half_range", self.query_half_range, lo=0.0, lo_open=True)
        check_value("OpenLoopConfig.ece_bins", self.ece_bins, kind=int, lo=1)
        level = self.component_level
        check_value(
            "OpenLoopConfig.component_level", level, lo=0.0, hi=1.0, lo_open=True, hi_open=True
        )


def config_from(values: dict) -> OpenLoopConfig:
    """The config of checked option values (`sim.options.read_all(OPTIONS, ...)`)."""
    p.check_error_model(values)
    return OpenLoopConfig(**config_fields(OPTIONS, values))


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
    e_h = composed_error(e_p, e_v, horizon)
    # the true future is p_h = m - e_h for a predicted mean m
    event = np.abs(samples.means - e_h) <= radius
    return ComposedSamples(e_p, e_v, e_h, samples.means, event)


def conflict_risk_at_queries(interface, horizon: float, means: np.ndarray, radius: float):
    """Each interface's conflict risk for predicted means m at horizon h."""
    prediction = interface.predict(means, np.zeros_like(means), horizon)
    return prediction.probability_within(radius)


def evaluate_condition(config: OpenLoopConfig, rho: float, horizon: float, samples) -> list[dict]:
    """Result rows of every interface at one (rho, horizon)."""
    return evaluate_with_details(config, rho, horizon, samples, details=False)[0]


def evaluate_with_details(
    config: OpenLoopConfig, rho: float, horizon: float, samples, details: bool = True
) -> tuple[list[dict], dict | None]:
    """The rows of one (rho, horizon) and, from the same risks, what the rows leave out.

    Each interface's composed errors, NLL terms and conflict risks are computed once; the
    rows and the details are read from them (`openloop_details` describes the details).

    Returns:
        (rows, details or None).
    """
    law = config.error_law(rho)
    data = composed_samples(law, horizon, samples, config.radius)
    abs_e_h = np.abs(data.e_h)
    true_std = float(np.sqrt(max(float(law.composed_variance(horizon)), 0.0)))
    half_p, half_v = law.marginal_half_width(config.component_level)
    component = {
        "position": float(np.mean(np.abs(data.e_p) <= half_p)),
        "velocity": float(np.mean(np.abs(data.e_v) <= half_v)),
    }
    achieved_rho = float(np.corrcoef(data.e_p, data.e_v)[0, 1]) if rho not in (-1, 1) else rho
    rows, extras = [], {}
    for name in config.interfaces:
        interface = deploy_interface(name, law, config.seed, config.n_cal)
        at_zero = interface.predict(np.zeros(1), np.zeros(1), horizon)
        half = {lv: _scalar(at_zero.half_width(float(lv))) for lv in config.levels}
        coverage = {lv: float(np.mean(abs_e_h <= half[lv])) for lv in config.levels}
        analytic = {lv: _analytic(half[lv], true_std, law.is_gaussian) for lv in config.levels}
        # the predictive law centred on 0 scores the composed error directly
        nll_terms = np.asarray(at_zero.nll(data.e_h), dtype=float)
        risk = conflict_risk_at_queries(interface, horizon, data.means, config.radius)
        brier = metrics.brier_score(risk, data.event)
        ece = metrics.expected_calibration_error(risk, data.event, config.ece_bins)
        rows.append(
            {
                "rho": rho,
                "horizon": horizon,
                "interface": interface.name,
                "variance": _scalar(at_zero.variance),
                "coverage": coverage,
                "analytic_coverage": analytic,
                "nll": float(np.mean(nll_terms)),
                "brier": brier,
                "ece": ece,
                "component_coverage": component,
                "achieved_rho": achieved_rho,
            }
        )
        if details:
            extras[interface.name] = _interface_details(config, data, nll_terms, risk, brier, ece)
    if not details:
        return rows, None
    components = {"position": {}, "velocity": {}}
    for lv in config.levels:
        half_p, half_v = law.marginal_half_width(float(lv))
        components["position"][lv] = float(np.mean(np.abs(data.e_p) <= half_p))
        components["velocity"][lv] = float(np.mean(np.abs(data.e_v) <= half_v))
    return rows, {"components": components, "interfaces": extras}


def _interface_details(config, data, nll_terms, risk, brier: float, ece: float) -> dict:
    """Standard errors and the reliability curve of one interface's scores."""
    squared = (risk - data.event) ** 2
    counts, mean_risk, event_rate = metrics.reliability_curve(risk, data.event, config.ece_bins)
    return {
        "nll_se": metrics.mean_standard_error(nll_terms),
        "brier": brier,
        "brier_se": metrics.mean_standard_error(squared),
        "ece": ece,
        "ece_se": _ece_se(risk, data.event, config.ece_bins),
        "reliability": {
            "counts": counts.astype(int).tolist(),
            "mean_risk": mean_risk.tolist(),
            "event_rate": event_rate.tolist(),
        },
        "samples": int(data.e_h.size),
    }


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


# ----------------------------------------------------------------------------- details


def openloop_details(config: OpenLoopConfig, rho: float, samples: OpenLoopSamples) -> dict:
    """What the open-loop rows leave out, from the same draws as `run_openloop`.

    Per interface: the Monte Carlo standard errors of NLL, Brier score and ECE, and the
    reliability curve of the conflict risk; per module: the component coverage at every
    level. They are computed with the rows (`evaluate_with_details`), from the same composed
    errors, conflict events and risks, so the Brier score and ECE here equal the rows' bit for
    bit (a test checks this).

    Returns:
        {"components": {module: {level: coverage}}, "interfaces": {name: {...}}}.
    """
    return evaluate_with_details(config, rho, config.horizon[0], samples)[1]


def variance_response(
    config: OpenLoopConfig, rho: float, samples: OpenLoopSamples, ratios: tuple[float, ...]
) -> list[dict]:
    """Open-loop metrics of N(m, r s_true^2) for each variance ratio r, on the same draws.

    Returns:
        Rows {rho, ratio, coverage (at component_level), nll, brier, ece}.
    """
    law = config.error_law(rho)
    h = config.horizon[0]
    data = composed_samples(law, h, samples, config.radius)
    true_var = float(law.composed_variance(h))
    z = metrics.central_quantile(config.component_level)
    rows = []
    for ratio in ratios:
        var = ratio * true_var
        risk = GaussianPrediction(mean=data.means, variance=var).probability_within(config.radius)
        rows.append(
            {
                "rho": rho,
                "ratio": ratio,
                "coverage": float(np.mean(np.abs(data.e_h) <= z * np.sqrt(var))),
                "nll": metrics.gaussian_nll(data.e_h, var),
                "brier": metrics.brier_score(risk, data.event),
                "ece": metrics.expected_calibration_error(risk, data.event, config.ece_bins),
            }
        )
    return rows


def _ece_se(risk: np.ndarray, event: np.ndarray, bins: int) -> float:
    """Plug-in standard error of the ECE: sqrt(sum_b n_b var_b(c - q)) / N.

    Treats each bin's mean gap as an independent sample mean and ignores the bias of
    |.| near zero, so it describes the spread of a calibrated model's ECE only roughly.
    """
    q = np.asarray(risk, dtype=float)
    d = np.asarray(event, dtype=float) - q
    index = np.minimum((q * bins).astype(np.intp), bins - 1)
    n_b = np.bincount(index, minlength=bins).astype(float)
    s1 = np.bincount(index, weights=d, minlength=bins)
    s2 = np.bincount(index, weights=d * d, minlength=bins)
    full = n_b > 0
    within = s2[full] - s1[full] ** 2 / n_b[full]  # n_b var_b
    return float(np.sqrt(np.sum(np.maximum(within, 0.0))) / q.size)
