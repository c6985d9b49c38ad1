"""Open-loop evaluation of the interfaces (paper, Sec. IV-A, "Matched uncertainty interfaces").

Per (rho, horizon, interface): the modules' own coverage, the composed coverage at each
level, the analytic coverage, the Gaussian NLL, and the Brier score and ECE of the conflict
risk. The same held-out normals and query means serve every rho, horizon and interface
(matched samples).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import ClassVar

import numpy as np
from scipy.special import ndtr

from estimators.composition import composed_error
from estimators.plane import lane_region
from estimators.predictions import GaussianPrediction
from sim.errors import UsageError
from sim.experiments import parameters as p
from sim.experiments.rows import is_count, is_fraction, is_number, is_share, row_problem
from sim.model.deployment import deploy_interface
from sim.model.randomness import Stream, generator
from sim.model.scene import MAX_OBSTACLES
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
    p.SCENE,
)
_DEFAULT = {o.key: o.value for o in OPTIONS}


@dataclass(frozen=True)
class OpenLoopConfig(p.ErrorModel):
    """Parameters of the open-loop evaluation (defaults: `OPTIONS`)."""

    scene: ClassVar[str] = ""  # none: section 2's one module pair (`SceneOpenLoopConfig`)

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

    def as_dict(self) -> dict:
        """The config as plain values."""
        return asdict(self)


def config_from(values: dict) -> OpenLoopConfig:
    """The config of checked option values (`sim.options.read_all(OPTIONS, ...)`): a
    `SceneOpenLoopConfig` with --scene, else an `OpenLoopConfig` (no scene key at all)."""
    fields = config_fields(OPTIONS, values)
    if not fields.pop("scene"):
        p.check_error_model(values)
        return OpenLoopConfig(**fields)
    scene = p.scene_of(values, OPTIONS)  # refused here, in one line, before any work
    if scene.has_pipelines:
        raise UsageError(
            f"--scene: scene '{scene.name}' has section 11 pipelines (or regimes, or a common "
            "error), whose open loop is `composim pipelines` (its openloop.csv); openloop "
            "--scene measures section 10's injected errors"
        )
    return SceneOpenLoopConfig(**fields, scene=values["scene"])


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
    evaluated = evaluate_law(config, config.error_law(rho), rho, horizon, samples, details)
    return evaluated.rows, evaluated.details


@dataclass(frozen=True)
class LawEvaluation:
    """The rows of one error law at one horizon, with what they were computed from."""

    rows: list[dict]
    details: dict | None
    data: ComposedSamples  # the held-out composed errors
    interfaces: list  # the deployed interfaces, in the rows' order


def evaluate_law(
    config: OpenLoopConfig,
    law,
    rho: float,
    horizon: float,
    samples,
    details: bool = False,
    key: tuple[int, ...] = (),
) -> LawEvaluation:
    """The open-loop rows of every interface of `config` under the error law `law` (the
    rows' "rho" is `rho`), on the matched draws `samples`, the empirical and conformal
    interfaces calibrated on the stream of `key` (`deploy_interface`)."""
    data = composed_samples(law, horizon, samples, config.radius)
    abs_e_h = np.abs(data.e_h)
    true_std = float(np.sqrt(max(float(law.composed_variance(horizon)), 0.0)))
    half_p, half_v = law.marginal_half_width(config.component_level)
    component = {
        "position": float(np.mean(np.abs(data.e_p) <= half_p)),
        "velocity": float(np.mean(np.abs(data.e_v) <= half_v)),
    }
    exact_rho = law.rho in (-1, 1)
    achieved_rho = law.rho if exact_rho else float(np.corrcoef(data.e_p, data.e_v)[0, 1])
    rows, extras, interfaces = [], {}, []
    for name in config.interfaces:
        interface = deploy_interface(name, law, config.seed, config.n_cal, key)
        interfaces.append(interface)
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
        return LawEvaluation(rows, None, data, interfaces)
    components = {"position": {}, "velocity": {}}
    for lv in config.levels:
        half_p, half_v = law.marginal_half_width(float(lv))
        components["position"][lv] = float(np.mean(np.abs(data.e_p) <= half_p))
        components["velocity"][lv] = float(np.mean(np.abs(data.e_v) <= half_v))
    found = {"components": components, "interfaces": extras}
    return LawEvaluation(rows, found, data, interfaces)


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
    """Rows of the open-loop evaluation: rho-major, then horizon, then interface (with a
    scene, then obstacle before interface: `run_scene_openloop`)."""
    if isinstance(config, SceneOpenLoopConfig):
        return run_scene_openloop(config)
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


def check_row(config: OpenLoopConfig, row: dict) -> str | None:
    """Why `row` cannot be an open-loop row of `config`, or None: its coverages are shares
    of `samples` held-out samples, its probabilities, scores and correlation in their
    ranges (`evaluate_with_details`; with a scene, `scene_rows` as well)."""
    n = config.samples
    share = (lambda v: is_share(v, n), f"a share of the {n} samples")
    prob = (is_fraction, "a number in [0, 1]")
    number = (is_number, "a number", None)
    correlation = (lambda v: is_number(v) and not abs(v) > 1.0, "a correlation in [-1, 1]")
    expected = {
        "rho": number,
        "horizon": number,
        "interface": (lambda v: isinstance(v, str), "a name", None),
        "variance": (lambda v: is_number(v) and not v < 0, "a number >= 0", None),
        "coverage": (*share, config.levels),
        "analytic_coverage": (lambda v: v is None or prob[0](v), prob[1], config.levels),
        "nll": number,
        "brier": (*prob, None),
        "ece": (*prob, None),
        "component_coverage": (*share, ("position", "velocity")),
        "achieved_rho": (*correlation, None),
    }
    if isinstance(config, SceneOpenLoopConfig):
        rhos = (
            lambda v: isinstance(v, list) and len(v) == 2 and correlation[0](v[0])
            and (v[1] is None or correlation[0](v[1])),
            "[along, across] correlations (across: null when exact)",
        )  # fmt: skip
        expected |= {
            "obstacle": (lambda v: is_count(v) and v < MAX_OBSTACLES, "an obstacle index", None),
            "axis_rho": (*rhos, None),
            "region": (lambda v: v in ("ellipse", "rectangle"), "ellipse or rectangle", None),
            "region_rank": (lambda v: v in (0, 1, 2), "a rank 0, 1 or 2", None),
            "ellipse_coverage": (*share, None),
            "ellipse_analytic": (lambda v: v is None or prob[0](v), prob[1], None),
        }
    return row_problem(row, expected)


# ----------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class SceneOpenLoopConfig(OpenLoopConfig):
    """The open loop on the obstacles of a scene (`--scene`, SPEC section 10).

    The scene sets every axis's sigmas and the conflict radius: `sigma_p`, `sigma_v` and
    `radius` keep their defaults. `ellipse_level` is the nominal coverage of the 2D regions.
    """

    scene: str = ""  # a built-in scene's name or a scene file
    ellipse_level: float = 0.95

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.scene, str) or not self.scene:
            raise ValueError(f"SceneOpenLoopConfig.scene: {self.scene!r} is not a scene")
        unit = dict(lo=0.0, hi=1.0, lo_open=True, hi_open=True)
        check_value("SceneOpenLoopConfig.ellipse_level", self.ellipse_level, **unit)

    def scene_model(self):
        """The `Scene` of `scene` (checked as the command line checks it)."""
        return p.config_scene(self, OPTIONS)

    def as_dict(self) -> dict:
        """The config as plain values, with the scene's whole description."""
        from sim.model.scenefile import scene_description

        return asdict(self) | {"scene": scene_description(self.scene_model())}


def scene_axis_normals(config: OpenLoopConfig, i: int, axis: int) -> np.ndarray:
    """The (2, samples) held-out standard normals of obstacle i's lane axis `axis`: obstacle
    0's along axis from section 3's stream (Stream.OPENLOOP_ERRORS), every other axis from
    Stream.SCENE_OPENLOOP keyed (i, axis)."""
    if (i, axis) == (0, 0):
        rng = generator(config.seed, Stream.OPENLOOP_ERRORS)
    else:
        rng = generator(config.seed, Stream.SCENE_OPENLOOP, i, axis)
    return rng.standard_normal((2, config.samples))


def run_scene_openloop(config: SceneOpenLoopConfig) -> list[dict]:
    """The rows of a scene: rho-major, then horizon, then obstacle, then interface.

    Each row holds the along-lane numbers of `evaluate_law` for the obstacle's along axis
    (obstacle 0's equal a crossing's rows without a scene), and the coverage of the
    interface's `ellipse_level` region of the composed 2D error (`scene_rows`). Every
    axis has its own held-out draws (`scene_axis_normals`); the query means are shared.
    """
    from sim.engines.scene_run import SceneModel, axis_law

    scene = config.scene_model()
    base = replace(config, radius=scene.robot.radius)
    model = SceneModel(config.seed, config.n_cal, config.marginals, config.dependence)
    shared = OpenLoopSamples.draw(base)
    parts = []
    for i, obstacle in enumerate(scene.obstacles):
        z = [scene_axis_normals(base, i, a) if not obstacle.exact(a) else None for a in (0, 1)]
        for r, rho in enumerate(config.rho):
            laws = tuple(axis_law(scene, i, a, rho, model) for a in (0, 1))
            for k, h in enumerate(config.horizon):
                rows = scene_rows(base, i, laws, rho, h, z, shared.means)
                parts.append(((r, k, i), rows))
    parts.sort(key=lambda part: part[0])
    return [row for _, rows in parts for row in rows]


def scene_rows(config, i: int, laws, rho: float, h: float, z, means) -> list[dict]:
    """Obstacle i's rows at (rho, h) under its axes' laws (along, across or None).

    The composed 2D error is (e_pa + h e_va, e_pc + h e_vc) in the lane frame. An
    interface's region is its Gaussian ellipse with the quantile of its rank, or for a
    non-Gaussian prediction (conformal) the rectangle of its per-axis intervals
    (`estimators.plane.lane_region`). The analytic value is the region's probability under
    the true N(0, diag(true variances)); None when a law is not Gaussian.
    """
    along, across = laws
    key = () if i == 0 else (i, 0)
    evaluated = evaluate_law(config, along, rho, h, OpenLoopSamples(z[0], means), key=key)
    e_c = np.zeros_like(evaluated.data.e_h)
    across_interfaces = [None] * len(evaluated.interfaces)
    true_var = [float(along.composed_variance(h)), 0.0]
    if across is not None:
        e_c = composed_error(*across.from_standard_normals(z[1][0], z[1][1]), h)
        across_interfaces = [
            deploy_interface(name, across, config.seed, config.n_cal, (i, 1))
            for name in config.interfaces
        ]
        true_var[1] = float(across.composed_variance(h))
    errors = np.stack([evaluated.data.e_h, e_c], axis=-1)
    gaussian = along.is_gaussian and (across is None or across.is_gaussian)
    zero = np.zeros(1)
    out = []
    pairs = zip(evaluated.rows, evaluated.interfaces, across_interfaces, strict=True)
    for row, on_lane, off_lane in pairs:
        region = lane_region(
            on_lane.predict(zero, zero, h),
            None if off_lane is None else off_lane.predict(zero, zero, h),
            config.ellipse_level,
        )
        out.append(
            {"obstacle": i, **row,
             "axis_rho": [along.rho, None if across is None else across.rho],
             "region": region.kind, "region_rank": region.rank,
             "ellipse_coverage": float(np.mean(region.contains(errors))),
             "ellipse_analytic": region.probability(true_var) if gaussian else None}
        )  # fmt: skip
    return out
