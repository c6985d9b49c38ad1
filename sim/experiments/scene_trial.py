"""One scene trial (SPEC section 10) replayed by its index, under every interface.

`replay_scene_trial` runs trial `index` of a scene's batch in the pymunk world (one body
per obstacle) under each interface, on the same draws, and keeps every step as a record
of plain numbers in world coordinates: the robot, each obstacle's truth and estimate, and
per obstacle what the planner computed (its horizon, the predicted position at its
crossing time with its 2x2 covariance, q_i, whether it is committed) and the contact of the
move. The command line prints these records and viz draws them; nothing is computed again
to draw them.

A scene of SPEC section 11 (a pipeline, regimes or a common error) adds to each obstacle's
step a `PipelineStep`: the regime in force, the pipeline's detection in the world, the
published position region at the estimate, and per lane axis the published reports, the
true joint law of (e_p, e_v) (the pipeline's schedule), the Kalman filter's own P_k and
the (e_p, e_v) covariance the interface composes at its tau; the replay lists the regime
switches (`RegimeSwitch`). Section 10's scenes carry none of it.

Lane frame: an obstacle's along axis is its lane's direction l, its across axis the left
normal n = (-l_y, l_x) (counterclockwise from l); a lane-frame offset (A, B) is the world
point crossing_point + A l + B n, and a lane-frame covariance diag(var_A, var_B) the world
covariance R diag(var_A, var_B) R', R = [l n].
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, field

import numpy as np

from estimators import GaussianPrediction
from estimators.plane import ellipse_quantile, lane_covariance, lane_region, to_world
from planners.base import COMBINE, DEFAULT_PLANNER
from sim.engines.scene_run import SceneModel, scene_rule
from sim.engines.scene_step import SceneStep
from sim.engines.scene_world import run_scene_world_trial
from sim.experiments import parameters as p
from sim.experiments import trial
from sim.experiments.closedloop import outcome_dict
from sim.experiments.residuals import crossing_scene
from sim.experiments.trial import OPTIONS, TrialConfig
from sim.model.deployment import Condition
from sim.model.scene import REGIME_VALUES, Scene, crossing_point, lane_direction
from sim.model.scene_draws import OneSceneTrial, SceneDraws
from sim.model.scene_outcomes import NO_OBSTACLE, SceneOutcomes

Pair = tuple[float, float]
Cov = tuple[float, float, float]  # a 2x2 symmetric matrix as (00, 01, 11)
REGION_LEVEL = 0.95  # the predicted position's central region holds this much of its law
NO_COVARIANCE: Cov = (float("nan"),) * 3  # an empirical law composes none (conformal)
REGIME_UNITS = {"sigma_p": "m", "sigma_v": "m/s", "rho": "", "sigma_z": "m", "q": "m/s^2",
                "q_true": "m/s^2"}  # fmt: skip


@dataclass(frozen=True)
class SceneTrialConfig(TrialConfig):
    """A trial of a scene: `TrialConfig`'s fields, the scene and how its risks combine.

    `sigma_p`, `sigma_v` and `radius` keep their defaults: the scene file sets them.
    """

    scene: str = "crossing"  # a built-in scene's name or a scene file
    combine: str = "product"  # product | union | max
    planner: str = DEFAULT_PLANNER  # the registered planner (planners.base.PLANNERS)

    def __post_init__(self) -> None:
        super().__post_init__()
        p.check_planner("SceneTrialConfig.planner", self.planner)
        if not isinstance(self.scene, str) or (not self.scene and self.planner == DEFAULT_PLANNER):
            raise ValueError("SceneTrialConfig.scene: a scene's name or file is required")
        if self.combine not in COMBINE:
            raise ValueError(
                f"SceneTrialConfig.combine: '{self.combine}' is not one of product, union, max"
            )

    def scene_model(self) -> Scene:
        """The `Scene`, its step limit from --max-steps when that is not the default;
        without a scene (a planner other than go-stop), section 4's crossing of this config
        as a scene (`sim.experiments.residuals.crossing_scene`)."""
        if not self.scene:
            return crossing_scene(self)
        return p.config_scene(self, OPTIONS, self.max_steps)

    def as_dict(self) -> dict:
        """The config as plain values, the scene's whole description under `scene_model`
        (the planner only when it is not the default)."""
        from sim.model.scenefile import scene_description

        d = asdict(self)
        p.without_defaults_left_out(d)
        d["scene_model"] = scene_description(self.scene_model())
        return d


def config_from(values: dict) -> TrialConfig:
    """The config of checked option values of `trial`'s `OPTIONS`: a `SceneTrialConfig`
    with --scene, else the crossing's `TrialConfig` (`sim.experiments.trial.config_from`)."""
    if not values["scene"] and values.get("planner", DEFAULT_PLANNER) == DEFAULT_PLANNER:
        return trial.config_from(values)
    fields = trial.checked_fields(values)
    if values["scene"]:
        p.scene_of(values, OPTIONS)  # refused here, in one line, before any work
    else:  # the crossing through the scene engine, as closedloop runs it
        p.check_error_model(values)
    return SceneTrialConfig(**fields)


@dataclass(frozen=True)
class ObstacleStep:
    """One obstacle at one step of one interface's run, in world coordinates [m, m/s].

    `predicted` and `cov` are the interface's predictive law of the obstacle's position at
    the time the robot reaches its crossing (`tau`): mean and 2x2 covariance (rank: the
    lane axes with errors, 1 or 2; with an exact across axis the law is a segment along
    the lane). `region` is its central region holding REGION_LEVEL
    (`estimators.plane.lane_region`): the ellipse of `cov` with the chi-square quantile of
    `rank` degrees of freedom for a Gaussian law, or, for an empirical law (conformal),
    the lane-frame rectangle of half-widths `half_widths` (along, across) round
    `predicted`, the law's own per-axis central intervals.
    """

    position: Pair  # true centre at the start of the step
    velocity: Pair  # true velocity
    position_after: Pair  # after the move
    estimate: Pair  # published position
    estimate_velocity: Pair  # published velocity
    offset: float  # true offset along the lane from its crossing (negative: before)
    errors: tuple[float, float, float, float]  # e_pa, e_va, e_pc, e_vc (NaN: exact axis)
    tau: float  # time to the robot's arrival at its crossing [s]
    along: Pair  # predicted along-lane offset at tau: mean, variance
    across: Pair  # predicted across-lane offset at tau: mean, variance (0, 0: exact)
    predicted: Pair  # the predicted mean in the world
    cov: tuple[float, float, float]  # its world covariance (xx, xy, yy) [m^2]
    rank: int  # axes with errors: the ellipse's degrees of freedom
    region: str  # "ellipse" or "rectangle"
    half_widths: Pair  # the region's half-widths along and across the lane [m]
    risk: float  # q_i
    committed: bool  # the robot is past its crossing by `commit`: no longer stops for it
    collided: bool  # overlap after the move
    swept_collided: bool  # overlap at some instant of the step
    pipeline: PipelineStep | None = None  # section 11's numbers (None: a section 10 scene)


def correlation(cov: Cov) -> float:
    """The correlation of a 2x2 covariance (0 where a variance is 0)."""
    scale = np.sqrt(cov[0] * cov[2])
    return float(cov[1] / scale) if scale > 0 else 0.0


@dataclass(frozen=True)
class AxisLawStep:
    """One lane axis of a section 11 obstacle at one step: what is published, what is true,
    what the filter believes and what the interface composes, for (e_p, e_v) in the lane
    frame [m, m/s]. The reports are exact (SPEC section 11): `sigma_p`, `sigma_v` are the
    square roots of `true_cov`'s diagonal; the dependence is in its off-diagonal term."""

    true_cov: Cov  # the true joint law of (e_p, e_v) after this step's detection
    filter_cov: Cov | None  # a Kalman filter's own P_k (None: no filter)
    assumed_cov: Cov  # the interface's (e_p, e_v) covariance at its tau (NaN: empirical law)

    @property
    def sigma_p(self) -> float:
        """The position module's report [m]."""
        return float(np.sqrt(self.true_cov[0]))

    @property
    def sigma_v(self) -> float:
        """The velocity module's report [m/s]."""
        return float(np.sqrt(self.true_cov[2]))

    @property
    def rho(self) -> float:
        """The true correlation of (e_p, e_v)."""
        return correlation(self.true_cov)

    @property
    def filter_rho(self) -> float | None:
        """The correlation in the filter's P_k (None: no filter)."""
        return None if self.filter_cov is None else correlation(self.filter_cov)


@dataclass(frozen=True)
class PipelineStep:
    """A section 11 obstacle at one step, beside its `ObstacleStep`, in world coordinates.

    `estimate_cov` is the world covariance of the published position reports round the
    estimate (the lane-frame diag(sigma_p along^2, sigma_p across^2) turned; rank 1, a
    segment along the lane, when the across axis is exact). The reports are the true
    marginals, so it is the true position law too: what they leave out is in `axes`.
    """

    pipeline: str  # injected | difference | kalman
    regime: str  # the name of the regime in force
    detection: Pair | None  # this step's detection in the world (None: injected errors)
    estimate_cov: Cov  # (xx, xy, yy) [m^2]
    axes: tuple[AxisLawStep | None, AxisLawStep | None]  # along, across (None: exact)

    @property
    def estimate_rank(self) -> int:
        """The lane axes with errors: the region's degrees of freedom."""
        return sum(a is not None for a in self.axes)


@dataclass(frozen=True)
class RegimeSwitch:
    """Obstacle `obstacle` (0-based) enters regime `name` at step `step`."""

    step: int
    obstacle: int
    previous: str
    name: str
    changes: tuple[str, ...]  # "sigma_z along 0.3 -> 0.6 m", one per changed value

    @property
    def text(self) -> str:
        what = f" ({', '.join(self.changes)})" if self.changes else ""
        return f"obstacle {self.obstacle + 1}: regime {self.previous} -> {self.name}{what}"


def regime_switches(scene: Scene) -> tuple[RegimeSwitch, ...]:
    """Every obstacle's regime switches, by step then obstacle, with what each changes."""
    out = []
    for i, o in enumerate(scene.obstacles):
        for r in o.regimes:
            before, after = o.values_at(r.from_step - 1), o.values_at(r.from_step)
            changes = []
            for key in REGIME_VALUES:
                old, new = getattr(before, key), getattr(after, key)
                if old is None or new is None:
                    continue
                for a, axis in enumerate(("along", "across")):
                    if old[a] != new[a]:
                        unit = f" {REGIME_UNITS[key]}" if REGIME_UNITS[key] else ""
                        changes.append(f"{key} {axis} {old[a]:g} -> {new[a]:g}{unit}")
            out.append(RegimeSwitch(r.from_step, i, before.name, after.name, tuple(changes)))
    return tuple(sorted(out, key=lambda x: (x.step, x.obstacle)))


@dataclass(frozen=True)
class SceneStepRecord:
    """One step of one interface's run: the robot, the obstacles, the decision."""

    step: int
    t: float  # time at the start of the step [s]
    u: float  # robot route coordinate [m]
    u_after: float
    robot: Pair  # robot centre in the world [m]
    robot_after: Pair
    obstacles: tuple[ObstacleStep, ...]
    risk: float  # the combined risk
    go: bool
    committed: bool  # every crossing committed: it goes whatever the risks

    @property
    def collided(self) -> bool:
        return any(o.collided for o in self.obstacles)

    @property
    def hit(self) -> list[int]:
        """Obstacles (0-based) the move collided with."""
        return [i for i, o in enumerate(self.obstacles) if o.collided]

    @property
    def state(self) -> str:
        return "committed" if self.committed else "go" if self.go else "stop"


@dataclass
class SceneTrialRun:
    """One scene trial under one interface: its steps and its outcomes."""

    interface: str
    steps: list[SceneStepRecord] = field(default_factory=list)
    outcome: SceneOutcomes | None = None


@dataclass
class SceneTrialReplay:
    """One scene trial's draws and its run under each interface.

    Attributes:
        start_offset, speed: Each obstacle's start offset along its lane [m] and speed
            [m/s], the trial's draws (an accelerating obstacle's initial speed).
        crossings, lanes: Each obstacle's crossing point and lane direction in the world.
        pipelines: Whether the scene is section 11's (its steps carry `PipelineStep`s).
        switches: The regime switches of every obstacle, by step.
    """

    config: SceneTrialConfig
    scene: Scene
    start_offset: tuple[float, ...]
    speed: tuple[float, ...]
    crossings: tuple[Pair, ...]
    lanes: tuple[Pair, ...]
    runs: dict[str, SceneTrialRun] = field(default_factory=dict)
    pipelines: bool = False
    switches: tuple[RegimeSwitch, ...] = ()

    index = property(lambda self: self.config.index)
    seed = property(lambda self: self.config.seed)
    alpha = property(lambda self: self.config.alpha)
    rho = property(lambda self: self.config.rho)
    combine = property(lambda self: self.config.combine)
    dt = property(lambda self: self.scene.robot.dt)

    def outcomes(self) -> dict[str, dict]:
        """Each interface's outcome as plain values (`scene_outcome_dict`)."""
        return {name: scene_outcome_dict(run.outcome, self.dt) for name, run in self.runs.items()}


def scene_outcome_dict(outcomes: SceneOutcomes, dt: float) -> dict:
    """The outcome of a one-trial `SceneOutcomes`: section 4's, the first obstacle hit
    (counted from 1; None without a collision) and the obstacles hit (from 1)."""
    first = int(outcomes.first_obstacle[0])
    hit = np.flatnonzero(outcomes.obstacle_collided[0])
    swept = np.flatnonzero(outcomes.obstacle_swept[0])
    return {
        **outcome_dict(outcomes.crossing(), 0, dt),
        "first_obstacle_hit": None if first == NO_OBSTACLE else first + 1,
        "obstacles_hit": [int(i) + 1 for i in hit],
        "obstacles_swept": [int(i) + 1 for i in swept],
    }


def _first(x) -> float:
    return float(np.asarray(x, dtype=float).reshape(-1)[0])


def _law(law, shape) -> Pair:
    """(mean, variance) of one trial's predictive law (None: an exact axis, (0, 0))."""
    if law is None:
        return 0.0, 0.0
    variance = np.broadcast_to(np.asarray(law.variance, dtype=float), shape)
    return _first(law.mean), _first(variance)


def _world(point: Pair, lane: Pair, a: float, b: float) -> Pair:
    """The world point at lane-frame offset (a along, b across) from `point`."""
    return (point[0] + a * lane[0] - b * lane[1], point[1] + a * lane[1] + b * lane[0])


@functools.cache
def _quantile(rank: int) -> float:
    return ellipse_quantile(rank, REGION_LEVEL)


def _region(along, across, var_along: float, var_across: float) -> tuple[int, str, Pair]:
    """(rank, kind, half-widths) of the REGION_LEVEL region of a trial's two predictive
    laws (`estimators.plane.lane_region`; a Gaussian pair's quantile taken once)."""
    if isinstance(along, GaussianPrediction) and (
        across is None or isinstance(across, GaussianPrediction)
    ):
        rank = 1 if across is None else 2
        k = _quantile(rank)
        return rank, "ellipse", (float(np.sqrt(k * var_along)), float(np.sqrt(k * var_across)))
    region = lane_region(along, across, REGION_LEVEL)
    return region.rank, region.kind, region.half_widths


def world_covariance(lane: Pair, var_along: float, var_across: float):
    """R diag(var_along, var_across) R', R = [lane, left normal]: (xx, xy, yy) [m^2]."""
    c = to_world(lane_covariance(var_along, var_across), lane)
    return float(c[0, 0]), float(c[0, 1]), float(c[1, 1])


def _cov(c) -> Cov:
    c = np.asarray(c, dtype=float)
    return float(c[0, 0]), float(c[0, 1]), float(c[1, 1])


def _axis_law(model, k: int, tau: float, law) -> AxisLawStep:
    """One axis's reports, true law, filter P and assumed covariance at step k (an axis of
    section 10's injected errors beside a pipeline: its one law at every step)."""
    if isinstance(law, GaussianPrediction):
        assumed = _cov(model.interface_at(k).assumed_covariance(tau))
    else:
        assumed = NO_COVARIANCE
    schedule = model.schedule
    if schedule is None:
        e = model.law
        cpv = e.rho * e.sigma_p * e.sigma_v
        return AxisLawStep((e.sigma_p**2, cpv, e.sigma_v**2), None, assumed)
    p = None if schedule.filter_covariance is None else _cov(schedule.filter_covariance[k])
    return AxisLawStep(true_cov=_cov(schedule.covariance[k]), filter_cov=p, assumed_cov=assumed)


class _Recorder:
    """The `on_step` of one interface's run: a `SceneStepRecord` per step (with its rule's
    section 11 numbers, `PipelineStep`, when the scene has pipelines)."""

    def __init__(self, replay: SceneTrialReplay, run: SceneTrialRun, rule=None) -> None:
        self.replay, self.run = replay, run
        self.rule = rule if rule is not None and rule.has_pipelines else None
        robot = replay.scene.robot
        self.d = robot.direction
        # the route's offset to the left of the origin: the route is u d + v0 n
        self.v0 = robot.start[1] * self.d[0] - robot.start[0] * self.d[1]

    def robot_at(self, u) -> Pair:
        """The world point of route coordinate u (exact for a route along an axis)."""
        u, (d0, d1), v0 = _first(u), self.d, self.v0
        return (u * d0 - v0 * d1, u * d1 + v0 * d0)

    def pipeline_step(self, step: SceneStep, i: int, plan, tau: float) -> PipelineStep:
        """Obstacle i's section 11 numbers at this step."""
        r, k = self.replay, step.k
        point, lane = r.crossings[i], r.lanes[i]
        models = self.rule.axes[i]
        laws = (plan.along, plan.across)
        axes = tuple(
            None if m is None else _axis_law(m, k, tau, law)
            for m, law in zip(models, laws, strict=True)
        )
        detection = None
        if step.detections and step.detections[i][0] is not None:
            za, zc = (0.0 if z is None else _first(z) for z in step.detections[i])
            detection = _world(point, lane, za, zc)
        var = [0.0 if a is None else a.true_cov[0] for a in axes]  # the reports' squares
        return PipelineStep(
            pipeline=r.scene.obstacles[i].pipeline,
            regime=r.scene.obstacles[i].values_at(k).name,
            detection=detection,
            estimate_cov=world_covariance(lane, var[0], var[1]),
            axes=axes,
        )

    def __call__(self, step: SceneStep) -> None:
        r = self.replay
        obstacles = []
        for i, plan in enumerate(step.plan.obstacles):
            point, lane = r.crossings[i], r.lanes[i]
            # the truth's velocity (an accelerating obstacle's changes) and across offset
            truth = step.truth[i] if step.truth else (None, r.speed[i], None, None)
            v = _first(truth[1])
            velocity = (v * lane[0], v * lane[1])
            if truth[3] is not None:  # it leaves its lane
                vc_true = _first(truth[3])
                velocity = (velocity[0] - vc_true * lane[1], velocity[1] + vc_true * lane[0])
            across_true = 0.0 if truth[2] is None else _first(truth[2])
            e_pa, e_va, e_pc, e_vc = (np.nan if e is None else _first(e) for e in step.errors[i])
            pa, va, pc, vc = (0.0 if e is None else _first(e) for e in step.estimates[i])
            along = _law(plan.along, np.shape(plan.along.mean))
            across = _law(plan.across, np.shape(plan.along.mean))
            offset = float(step.offset[0, i])
            region = _region(plan.along, plan.across, along[1], across[1])
            tau = _first(plan.tau)
            pipeline = None if self.rule is None else self.pipeline_step(step, i, plan, tau)
            obstacles.append(
                ObstacleStep(
                    position=_world(point, lane, offset, across_true),
                    velocity=velocity,
                    position_after=_world(point, lane, float(step.offset_after[0, i]), 0.0),
                    estimate=_world(point, lane, pa, pc),
                    estimate_velocity=(va * lane[0] - vc * lane[1], va * lane[1] + vc * lane[0]),
                    offset=offset,
                    errors=(e_pa, e_va, e_pc, e_vc),
                    tau=tau,
                    along=along,
                    across=across,
                    predicted=_world(point, lane, along[0], across[0]),
                    cov=world_covariance(lane, along[1], across[1]),
                    rank=region[0],
                    region=region[1],
                    half_widths=region[2],
                    risk=_first(plan.risk),
                    committed=bool(plan.committed[0]),
                    collided=bool(step.collided[0, i]),
                    swept_collided=bool(step.swept_collided[0, i]),
                    pipeline=pipeline,
                )
            )
        self.run.steps.append(
            SceneStepRecord(
                step=step.k,
                t=round(step.k * r.dt, 9),
                u=_first(step.u),
                u_after=_first(step.u_after),
                robot=self.robot_at(step.u),
                robot_after=self.robot_at(step.u_after),
                obstacles=tuple(obstacles),
                risk=_first(step.plan.risk),
                go=bool(step.go[0]),
                committed=all(o.committed for o in obstacles),
            )
        )


def replay_scene_trial(config: SceneTrialConfig) -> SceneTrialReplay:
    """Run trial `config.index` of the scene in the pymunk world under each interface."""
    scene = config.scene_model()
    draws = OneSceneTrial(SceneDraws(config.seed, config.index, config.index + 1, scene), 0)
    n = scene.n_obstacles
    replay = SceneTrialReplay(
        config=config,
        scene=scene,
        start_offset=tuple(float(x) for x in draws.start_offset[0]),
        speed=tuple(float(x) for x in draws.speed[0]),
        crossings=tuple(crossing_point(scene, i) for i in range(n)),
        lanes=tuple(lane_direction(scene, i) for i in range(n)),
        switches=regime_switches(scene),
    )
    model = SceneModel.of(config.engine_model(), config.planner)
    for name in config.interfaces:
        condition = Condition(config.rho, name, config.alpha)
        rule = scene_rule(condition, scene, model, config.combine)
        replay.pipelines = rule.has_pipelines
        run = SceneTrialRun(interface=rule.axes[0][0].interface.name)
        on_step = _Recorder(replay, run, rule)
        run.outcome = run_scene_world_trial(draws, rule, scene, on_step=on_step)
        replay.runs[run.interface] = run
    return replay


def step_row(s: SceneStepRecord) -> dict:
    """A step as the command line's table and JSON write it (obstacles in order)."""
    return {
        "step": s.step,
        "t": s.t,
        "u": s.u,
        "robot_x": s.robot[0],
        "robot_y": s.robot[1],
        "risk": s.risk,
        "go": s.go,
        "committed": s.committed,
        "obstacles": [
            {
                "x": o.position[0],
                "y": o.position[1],
                "x_hat": o.estimate[0],
                "y_hat": o.estimate[1],
                "vx_hat": o.estimate_velocity[0],
                "vy_hat": o.estimate_velocity[1],
                "tau": o.tau,
                "along_mean": o.along[0],
                "along_std": float(np.sqrt(o.along[1])),
                "across_mean": o.across[0],
                "across_std": float(np.sqrt(o.across[1])),
                "predicted_x": o.predicted[0],
                "predicted_y": o.predicted[1],
                "cov": list(o.cov),
                "region": o.region,
                "half_widths": list(o.half_widths),
                "q": o.risk,
                "committed": o.committed,
                "collided": o.collided,
                "swept_collided": o.swept_collided,
                **({} if o.pipeline is None else {"pipeline": pipeline_row(o.pipeline)}),
            }
            for o in s.obstacles
        ],
    }


def pipeline_row(p: PipelineStep) -> dict:
    """A section 11 obstacle's step as the JSON writes it: regime, detection, per axis the
    reports, the true and the filter's correlation (None: no filter; an exact axis None)."""
    return {
        "pipeline": p.pipeline,
        "regime": p.regime,
        "detection": None if p.detection is None else list(p.detection),
        "axes": [
            None
            if a is None
            else {
                "sigma_p": a.sigma_p,
                "sigma_v": a.sigma_v,
                "rho": a.rho,
                "filter_rho": a.filter_rho,
            }
            for a in p.axes
        ],
    }


def scene_trial_document(replay: SceneTrialReplay) -> dict:
    """The replay as `composim trial --scene ... --format json` writes it."""
    outcomes = replay.outcomes()
    return {
        "config": replay.config.as_dict(),
        "trial": {
            "index": replay.index,
            "start_offset": list(replay.start_offset),
            "speed": list(replay.speed),
        },
        "interfaces": {
            name: {"outcome": outcomes[name], "steps": [step_row(s) for s in run.steps]}
            for name, run in replay.runs.items()
        },
    }
