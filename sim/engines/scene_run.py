"""Running a batch of conditions on a scene's matched trials, with either engine.

As `sim.engines.run` for the crossing: trials in chunks, every condition of a batch on the
chunk's draws. Engines: "batch" (NumPy, `sim.engines.scene_batch`; the compiled kernel
implements only the crossing) and "pymunk" (`sim.engines.scene_world`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache, partial

import numpy as np

from estimators import INTERFACES, Evidence, MarginalReport, make_interface
from estimators.laws import TemporalDependence, make_error_law
from estimators.pipelines import (
    AxisSchedule,
    cv_process_noise,
    cv_transition,
    difference_schedule,
    injected_schedule,
    kalman_schedule,
    kalman_steady_state,
)
from planners.base import DEFAULT_PLANNER, make_planner
from sim.engines.scene_batch import run_scene_chunk
from sim.engines.scene_step import AxisModel, SceneRule, SceneStep
from sim.model.deployment import Condition, calibration_errors, deploy_interface
from sim.model.randomness import TRIAL_BLOCK, Stream, generator
from sim.model.scene import AXES, Scene
from sim.model.scene_draws import SceneDraws
from sim.model.scene_outcomes import SceneOutcomes

SCENE_ENGINES = ("batch", "pymunk")
DEFAULT_SCENE_CHUNK = 8 * TRIAL_BLOCK  # trials per chunk [trials]


@dataclass(frozen=True)
class SceneModel:
    """What a scene's step rules need besides the scene and the condition.

    Attributes:
        seed: Root seed.
        n_cal: Calibration samples of the empirical and conformal interfaces.
        marginals, dependence: The error law family of every axis (section 2).
        temporal_phi: AR(1) coefficient of every axis's driving normals across steps.
        planner: The registered planner's name (`planners.base.PLANNERS`).
    """

    seed: int
    n_cal: int = 1000
    marginals: str = "gaussian"
    dependence: str = "gaussian"
    temporal_phi: float = 0.0
    planner: str = DEFAULT_PLANNER

    @classmethod
    def of(cls, model, planner: str = DEFAULT_PLANNER) -> SceneModel:
        """The scene's part of a crossing's `EngineModel` (a scene sets its own sigmas,
        radius and geometry), with the planner `planner`."""
        return cls(
            model.seed, model.n_cal, model.marginals, model.dependence, model.temporal_phi,
            planner,
        )  # fmt: skip


def axis_law(scene: Scene, i: int, axis: int, rho: float, model: SceneModel):
    """The error law of obstacle i's lane axis `axis` under the condition's rho (None:
    an exact axis)."""
    o = scene.obstacles[i]
    if o.exact(axis):
        return None
    rho_axis = o.rho_of(axis, rho)
    return make_error_law(
        o.sigma_p[axis], o.sigma_v[axis], rho_axis, model.marginals, model.dependence
    )


def scene_rule(
    condition: Condition, scene: Scene, model: SceneModel, combine: str = "product"
) -> SceneRule:
    """The step rule of one condition on a scene: every axis's law and interface, the planner
    (`model.planner`, built by `planners.base.make_planner`).

    Obstacle i's axis a is calibrated on its own stream (`calibration_normals`, key (i, a));
    obstacle 1's along-lane axis on section 4's, so that `crossing` is section 4. An axis
    of section 11 (a pipeline, regimes or a common error) is `pipeline_axis`'s.

    Raises:
        ValueError: an interface that the scene's pipelines cannot serve (tracker without
            a Kalman filter).
    """
    axes = []
    for i in range(scene.n_obstacles):
        pair = []
        for a in range(len(AXES)):
            o = scene.obstacles[i]
            if o.exact(a):
                pair.append(None)
                continue
            key = () if (i, a) == (0, 0) else (i, a)
            if o.pipeline != "injected" or o.regimes or scene.common is not None:
                pair.append(pipeline_axis(condition, scene, i, a, model, key))
                continue
            law = axis_law(scene, i, a, condition.rho, model)
            interface = deploy_interface(condition.interface, law, model.seed, model.n_cal, key)
            pair.append(AxisModel(law, interface))
        axes.append(tuple(pair))
    robot = scene.robot
    planner = make_planner(
        model.planner,
        alpha=condition.alpha,
        radius=robot.radius,
        speed=robot.speed,
        commit=robot.commit,
        crossings=tuple(scene.crossing(i) for i in range(scene.n_obstacles)),
        combine=combine,
    )
    return SceneRule(
        tuple(axes), planner, TemporalDependence(model.temporal_phi), scene.common, robot.dt
    )


def axis_schedule(scene: Scene, i: int, axis: int, rho: float) -> AxisSchedule:
    """Obstacle i's axis `axis` step by step: its reports, true law and filter (SPEC 11)."""
    o, steps, dt = scene.obstacles[i], scene.robot.max_steps, scene.robot.dt
    values = [o.values_at(k) for k in range(steps)]
    regime = np.array([v.regime for v in values])
    sc = 0.0 if scene.common is None else scene.common.sigma
    phi = 0.0 if scene.common is None else scene.common.phi
    if o.pipeline == "injected":
        rhos = [rho if v.rho is None else v.rho[axis] for v in values]
        return injected_schedule(
            np.array([v.sigma_p[axis] for v in values]),
            np.array([v.sigma_v[axis] for v in values]),
            np.array(rhos), regime, sc,
        )  # fmt: skip
    sigma_z = np.array([v.sigma_z[axis] for v in values])
    if o.pipeline == "difference":
        return difference_schedule(dt, o.window, sigma_z, regime, sc, phi)
    q = np.array([v.q[axis] for v in values])
    q_true = np.array([v.q_true[axis] for v in values])
    return kalman_schedule(dt, sigma_z, q, q_true, regime)


def check_pipelines(scene: Scene) -> None:
    """Refuse a pipeline whose exact reports float64 cannot compute (a Kalman filter whose
    covariance is numerically degenerate, e.g. a detection noise far below the motion a
    step adds), before any trial runs.

    Raises:
        ValueError: naming the obstacle (from 1), the axis and the values.
    """
    for i, o in enumerate(scene.obstacles):
        if o.pipeline != "kalman":
            continue
        for axis in (0, 1):
            if o.exact(axis):
                continue
            try:
                with np.errstate(all="ignore"):
                    good = _sound_filter(scene, i, axis)
            except (ValueError, ArithmeticError, np.linalg.LinAlgError):
                good = False
            if not good:
                v = o.regime_values
                raise ValueError(
                    f"obstacle[{i + 1}]: the Kalman filter of its {AXES[axis]} axis is "
                    "numerically degenerate in float64 (sigma_z "
                    f"{', '.join(f'{x.sigma_z[axis]:g}' for x in v)} m, q "
                    f"{', '.join(f'{x.q[axis]:g}' for x in v)} m/s^2 at dt "
                    f"{scene.robot.dt:g} s): give a detection noise nearer the motion of a "
                    "step, q dt^2"
                )


def _sound_filter(scene: Scene, i: int, axis: int) -> bool:
    """Whether obstacle i's Kalman filter on `axis` is computed soundly: each regime's steady
    state solves its Riccati and Lyapunov equations (1e-6 relative), and every covariance of
    the schedule is positive definite (its Cholesky factor exists)."""
    o, dt = scene.obstacles[i], scene.robot.dt
    f = cv_transition(dt)
    for v in o.regime_values:
        ss = kalman_steady_state(dt, v.q[axis], v.sigma_z[axis] ** 2, v.q_true[axis])
        for prior, posterior, q in (
            (ss.prior, ss.posterior, v.q[axis]),
            (ss.true_prior, ss.true_posterior, v.q_true[axis]),
        ):
            again = f @ posterior @ f.T + cv_process_noise(dt, q)
            if not np.allclose(again, prior, rtol=1e-6, atol=0.0):
                return False
    schedule = _shared_schedule(scene, i, axis, 0.0)
    for c in (*schedule.covariance, *schedule.filter_covariance, schedule.initial_prior):
        if not np.all(np.isfinite(c)):
            return False
        np.linalg.cholesky(c)  # raises unless positive definite
    return True


@lru_cache(maxsize=64)
def _shared_schedule(scene: Scene, i: int, axis: int, rho: float) -> AxisSchedule:
    """`axis_schedule`, computed once for every condition of a batch (a schedule is
    read-only: frozen arrays)."""
    return axis_schedule(scene, i, axis, rho)


def pipeline_axis(
    condition: Condition, scene: Scene, i: int, axis: int, model: SceneModel, key
) -> AxisModel:
    """The `AxisModel` of a section 11 axis: its schedule and an interface per step.

    The reports at step k are the exact standard deviations of the axis's errors there
    (`axis_schedule`); the oracle is told the step's true correlation, the tracker the
    filter's own covariance; empirical and conformal are calibrated on n_cal independent
    draws of the stationary error law of the step's regime (their own stream per regime:
    key (i, axis) for the first, (i, axis, j) for regime j), never on a run's consecutive
    steps. Steps with the same reports and evidence share one interface.
    """
    o, dt = scene.obstacles[i], scene.robot.dt
    name = condition.interface
    if name.partition(":")[0] == "tracker" and o.pipeline != "kalman":
        raise ValueError(
            f"interface 'tracker' needs a Kalman pipeline: obstacle {i + 1} has '{o.pipeline}'"
        )
    law_rho = condition.rho if o.pipeline == "injected" else 0.0  # a pipeline makes its own
    schedule = _shared_schedule(scene, i, axis, law_rho)
    values = [o.values_at(k) for k in range(scene.robot.max_steps)]
    moving = o.moving_axes()[axis]
    laws = None
    if o.pipeline == "injected":
        by_regime = [
            make_error_law(
                v.sigma_p[axis], v.sigma_v[axis],
                condition.rho if v.rho is None else v.rho[axis],
                model.marginals, model.dependence,
            )
            for v in o.regime_values
        ]  # fmt: skip
        laws = tuple(by_regime[j] for j in schedule.regime)
    calibration = {}
    interfaces, shared = [], {}
    cls = INTERFACES[name.partition(":")[0]]
    sigma_p, sigma_v, rho = schedule.sigma_p, schedule.sigma_v, schedule.rho  # once, not per step
    for k in range(scene.robot.max_steps):
        j = int(schedule.regime[k])
        if j not in calibration:
            calibration[j] = _calibration(o, schedule, laws, k, j, scene, model, key, i, axis)
        errors, motion_normals = calibration[j]
        p = None if schedule.filter_covariance is None else schedule.filter_covariance[k]
        reports = MarginalReport(float(sigma_p[k]), float(sigma_v[k]))
        rho_k = float(rho[k])
        # what the interface reads: steps that give it the same share one interface
        ident = (
            reports if cls.reads_reports else None,
            rho_k if "rho" in cls.needs else None,
            j if cls.needs & {"calibration_errors"} else None,
            tuple(p.ravel()) if "filter_covariance" in cls.needs and p is not None else None,
        )
        interface = shared.get(ident)
        if interface is None:
            evidence = Evidence(
                rho=rho_k,
                calibration_errors=errors,
                filter_covariance=p,
                motion_normals=motion_normals if moving else None,
            )
            interface = make_interface(name, reports, evidence)
            shared[ident] = interface
        interfaces.append(interface)
    window = o.window if o.pipeline == "difference" else 0
    return AxisModel(
        law=None if laws is None else laws[0],
        interface=interfaces[0],
        pipeline=o.pipeline,
        schedule=schedule,
        interfaces=tuple(interfaces),
        laws=laws,
        window=window,
        dt=dt,
        direction=o.direction,
        moving=moving,
        sigma_z=np.array([v.sigma_z[axis] for v in values]),
    )


def _calibration(o, schedule, laws, k, j, scene, model, key, i, axis):
    """Regime j's calibration errors (n_cal, 2) and motion normals (n_cal,)."""
    ckey = key if j == 0 else (i, axis, j)
    extra = generator(model.seed, Stream.PIPELINE_CALIBRATION, i, axis, j).standard_normal(
        (2, model.n_cal)
    )
    if o.pipeline == "injected":
        errors = calibration_errors(laws[k], model.seed, model.n_cal, ckey)
        if scene.common is not None:  # the localisation error on the position
            errors[:, 0] = errors[:, 0] + scene.common.sigma * extra[0]
    else:
        cov = schedule.stationary[j]
        sp, sv = float(np.sqrt(cov[0, 0])), float(np.sqrt(cov[1, 1]))
        law = make_error_law(sp, sv, float(np.clip(cov[0, 1] / (sp * sv), -1.0, 1.0)))
        errors = calibration_errors(law, model.seed, model.n_cal, ckey)
    return errors, extra[1]


# Called with a `SceneStep`, the global index of its chunk's first trial and the rule.
SceneObserver = Callable[[SceneStep, int, SceneRule], None]


def _observed(observe: SceneObserver, first: int, rule: SceneRule, step: SceneStep) -> None:
    observe(step, first, rule)


def scene_chunk_engine(engine: str) -> Callable[..., SceneOutcomes]:
    """The chunk runner of an engine: (draws, rule, scene, on_step=None) -> outcomes."""
    if engine in ("batch", "numpy"):
        return run_scene_chunk
    if engine == "pymunk":
        from sim.engines.scene_world import run_scene_world_chunk

        return run_scene_world_chunk
    raise ValueError(f"unknown engine '{engine}'; valid: {', '.join(SCENE_ENGINES)}")


def run_scene_batch(
    conditions: Sequence[tuple[Condition, str]],
    trials: int,
    scene: Scene,
    model: SceneModel,
    *,
    engine: str = "batch",
    chunk_trials: int = DEFAULT_SCENE_CHUNK,
    first_trial: int = 0,
    on_chunk: Callable[[int], None] | None = None,
    observers: Mapping[int, SceneObserver] | None = None,
) -> list[SceneOutcomes]:
    """Run trials [first_trial, first_trial + trials) of `scene` under every
    (condition, combine); one `SceneOutcomes` per condition, in order. The result depends
    neither on `chunk_trials` nor on the engine.

    Args:
        observers: Condition index -> called with each `SceneStep` of that condition, the
            global index of its chunk's first trial (a step's trial i is trial
            first + step.trials[i]) and the condition's `SceneRule` (residual logs). They
            only read: the outcomes are the same with or without them.
    """
    if chunk_trials < 1:
        raise ValueError("chunk_trials must be at least 1")
    run_one = scene_chunk_engine(engine)
    rules = [scene_rule(c, scene, model, combine) for c, combine in conditions]
    parts: list[list[SceneOutcomes]] = [[] for _ in rules]
    observers = observers or {}
    stop = first_trial + trials
    for start in range(first_trial, stop, chunk_trials):
        draws = SceneDraws(model.seed, start, min(start + chunk_trials, stop), scene)
        for i, rule in enumerate(rules):
            observe = observers.get(i)
            if observe is None:
                parts[i].append(run_one(draws, rule, scene))
            else:
                on_step = partial(_observed, observe, start, rule)
                parts[i].append(run_one(draws, rule, scene, on_step))
        draws.release()
        if on_chunk is not None:
            on_chunk(draws.n_trials)
    return [SceneOutcomes.concatenate(p) for p in parts]
