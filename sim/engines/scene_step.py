"""The step rule of a scene (SPEC section 10), written once for both engines.

`run_scene_trials` plays a scene's trials to their end: at each step every obstacle's
estimators observe with this step's errors (per lane axis), the planner decides go or stop
over all obstacles (a registered `planners.base.Planner`, given the robot's state and each
obstacle's forecast), the physics moves the bodies at the speeds it chose and reports each
obstacle's discrete and swept contact, and a trial at the goal ends. A plug-in planner's
plan is checked (`planners.base.check_plan`) before it is used. An engine supplies
only the `ScenePhysics`: arrays of trials in NumPy (`sim.engines.scene_batch`) or one
trial's pymunk bodies, one per obstacle (`sim.engines.scene_world`). With the scene
`crossing` every operation is section 4's (`sim.engines.step`), in the same order on the
same values, so the outcomes are the crossing's bit for bit (the tests check it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from estimators import INTERFACES, Interface
from estimators.interfaces import check_prediction
from estimators.laws import INDEPENDENT_IN_TIME, TemporalDependence
from planners.base import PLANNERS, Planner, RobotState, ScenePlan, check_plan, forecasts_of
from sim.engines.scene_pipelines import CommonState, ObstacleMotion, axis_estimators
from sim.model.outcomes import NO_COLLISION
from sim.model.scene import Scene
from sim.model.scene_outcomes import SceneOutcomes


@dataclass(frozen=True, eq=False)
class AxisModel:
    """One lane axis of one obstacle: its estimator pipeline and the interfaces deployed on it.

    Attributes:
        law: The error law of injected errors (of the first regime; None for a pipeline).
        interface: The interface of step 0.
        pipeline: "injected", "difference" or "kalman" (SPEC section 11).
        schedule: The pipeline's `estimators.pipelines.AxisSchedule` (reports, true law,
            filter) per step, or None for section 10's injected errors.
        interfaces: The interface of each step, where it changes over the steps (regimes).
        laws: The injected law of each step, where regimes change it.
        window: A difference pipeline's window m [steps].
        dt: The control step [s].
        direction: The lane's unit vector in the route frame (the localisation error's
            projection).
        moving: Whether the truth accelerates on this axis (a Kalman pipeline's).
        sigma_z: A pipeline's detection noise at each step [m].
    """

    law: object
    interface: Interface
    pipeline: str = "injected"
    schedule: object = None
    interfaces: tuple[Interface, ...] | None = None
    laws: tuple | None = None
    window: int = 0
    dt: float = 0.0
    direction: tuple[float, float] = (0.0, 1.0)
    moving: bool = False
    sigma_z: np.ndarray | None = None

    def law_at(self, k: int):
        return self.law if self.laws is None else self.laws[k]

    def interface_at(self, k: int) -> Interface:
        return self.interface if self.interfaces is None else self.interfaces[k]

    def motion_at(self, k: int):
        """h -> the variance the truth's acceleration adds by horizon h, or None."""
        if not self.moving:
            return None
        motions = self.__dict__.get("_motions")
        if motions is None:
            motions = {}
            object.__setattr__(self, "_motions", motions)  # a cache, not a field
        motion = motions.get(k)
        if motion is None:
            motion = motions[k] = _Motion(self.schedule, k)
        return motion


class _Motion:
    """h -> `schedule.motion_variance(k, h)`, a scalar h's value remembered.

    Conformal asks for it once per distinct horizon and step: the same few horizons at
    every step. Steps within the constant tail of q_true share their values (the variance
    is then the same expression of h, bit for bit, whatever the step).
    """

    def __init__(self, schedule, k: int) -> None:
        self.schedule, self.k = schedule, k
        q = schedule.q_true
        changes = np.flatnonzero(q[1:] != q[:-1])
        tail = int(changes[-1]) + 1 if changes.size else 0  # q_true[tail:] is constant
        self.values = _Motion.values_of(schedule, min(k, len(q) - 1) if k < tail else tail)

    @staticmethod
    def values_of(schedule, key: int) -> dict:
        cache = schedule.__dict__.get("_motion_values")
        if cache is None:
            cache = {}
            object.__setattr__(schedule, "_motion_values", cache)
        return cache.setdefault(key, {})

    def __call__(self, h):
        if np.ndim(h):
            return self.schedule.motion_variance(self.k, h)
        x = float(h)
        value = self.values.get(x)
        if value is None:
            value = self.values[x] = self.schedule.motion_variance(self.k, x)
        return value


@dataclass(frozen=True, eq=False)
class SceneRule:
    """Everything that decides a scene's step besides the world.

    Attributes:
        axes: Per obstacle, the (along, across) `AxisModel` (across None: exact axis).
        planner: The planner over all obstacles (`planners.base.Planner`).
        temporal: Dependence of injected errors across steps (each axis's driving normals).
        common: The robot's localisation error (`sim.model.scene.Common`), or None.
        dt: The control step [s].
    """

    axes: tuple[tuple[AxisModel, AxisModel | None], ...]
    planner: Planner
    temporal: TemporalDependence = INDEPENDENT_IN_TIME
    common: object = None
    dt: float = 0.0

    @property
    def interfaces(self) -> tuple[tuple[Interface, Interface | None], ...]:
        return tuple((a.interface, None if c is None else c.interface) for a, c in self.axes)

    @property
    def has_pipelines(self) -> bool:
        """Whether any axis is section 11's (a pipeline, regimes or a common error)."""
        return self.common is not None or any(
            m is not None and m.schedule is not None for axes in self.axes for m in axes
        )

    def interfaces_at(self, k: int):
        return tuple(
            (a.interface_at(k), None if c is None else c.interface_at(k)) for a, c in self.axes
        )

    def motions_at(self, k: int):
        return tuple((a.motion_at(k), None if c is None else c.motion_at(k)) for a, c in self.axes)


@dataclass(frozen=True)
class SceneStep:
    """What one step computed for the trials still running.

    Arrays over the running trials; per-obstacle ones have shape (n, N) or are tuples of N.
    Positions are at the start of the step unless named `_after`.
    """

    k: int
    trials: np.ndarray  # indices of the running trials in the set
    u: np.ndarray  # robot route coordinate [m]
    offset: np.ndarray  # (n, N) obstacle offsets along their lanes [m]
    errors: tuple  # per obstacle (e_pa, e_va, e_pc, e_vc); across None when exact
    estimates: tuple  # per obstacle (along, along velocity, across, across velocity)
    plan: ScenePlan  # per-obstacle tau, predictions, risks, commits; combined risk; go
    u_after: np.ndarray
    offset_after: np.ndarray
    collided: np.ndarray  # (n, N) discrete overlap after the move
    swept_collided: np.ndarray  # (n, N) overlap at some instant of the step
    truth: tuple = ()  # per obstacle (along, along velocity, across, across velocity)
    detections: tuple = ()  # per obstacle (along, across) detections of a pipeline, or None

    @property
    def go(self) -> np.ndarray:
        return self.plan.go


class ScenePhysics(Protocol):
    """Who moves a scene's bodies and reports contact, for the trials still running."""

    def positions(self) -> tuple[np.ndarray, np.ndarray]:
        """Robot route coordinate u (n,) and obstacle lane offsets (n, N) [m]."""

    def across_offsets(self, obstacles) -> dict[int, np.ndarray]:
        """The across-lane offsets (n,) of the given obstacles (those that can leave their
        lane) [m]."""

    def move(
        self, go: np.ndarray, moving: dict, speed: np.ndarray | None = None
    ) -> tuple[np.ndarray, ...]:
        """Advance one step; (u, offsets) after it and the (n, N) discrete and swept
        contact flags. `moving`: per accelerating obstacle, its (along, across) mean
        velocity over the step (2, n) and acceleration (2, n); the others keep their
        speed along their lanes. `speed`: the robot's speed per trial this step [m/s]
        (None: full speed where go, 0 elsewhere)."""

    def keep(self, running: np.ndarray) -> None:
        """Drop the trials whose flag is False."""


def run_scene_trials(draws, rule: SceneRule, physics: ScenePhysics, scene: Scene, on_step=None):
    """Run every trial of `draws` (a `SceneDraws`) to its end; returns `SceneOutcomes`.

    Args:
        on_step: Called with each `SceneStep` (replays that record every step).
    """
    n, n_obs = draws.n_trials, scene.n_obstacles
    robot = scene.robot
    out = SceneOutcomes.empty(n, n_obs, robot.max_steps)
    idx = np.arange(n)
    speed = draws.speed
    motion = ObstacleMotion(rule, draws, speed)
    common = None if rule.common is None else CommonState(rule.common, draws, None)
    u, offset = physics.positions()
    across = physics.across_offsets(motion.across) if motion.across else {}
    first_truth = [_truth(i, offset, speed, across, motion, None) for i in range(n_obs)]
    estimators = axis_estimators(rule, draws, first_truth, common)
    stops = np.zeros(n, dtype=np.int32)
    risk_sum, decisions = np.zeros(n), np.zeros(n, dtype=np.int32)
    plain = not rule.has_pipelines
    interfaces, motions = rule.interfaces, None
    planner = rule.planner
    foreign = PLANNERS.is_foreign(type(planner))  # its plans are checked at every step
    checked = _foreign_interfaces(rule)  # and their laws
    crossings, commit, radius = planner.crossings, planner.commit, planner.radius
    for k in range(robot.max_steps):
        if idx.size == 0:
            break
        if k:
            u, offset = physics.positions()
            across = physics.across_offsets(motion.across) if motion.across else {}
        some = None if idx.size == n else idx
        speed_now = speed if some is None else speed[idx]
        c = None if common is None else common.at(k, some)
        truth, errors, estimates, detections = [], [], [], []
        for i in range(n_obs):
            t = _truth(i, offset, speed_now, across, motion, some)
            along, across_axis = estimators[i]
            pa, va, e_pa, e_va, za = along.observe(k, some, t[0], t[1], c)
            if across_axis is None:
                errors.append((e_pa, e_va, None, None))
                estimates.append((pa, va, None, None))
                detections.append((za, None))
            else:
                pc, vc, e_pc, e_vc, zc = across_axis.observe(k, some, t[2], t[3], c)
                errors.append((e_pa, e_va, e_pc, e_vc))
                estimates.append((pa, va, pc, vc))
                detections.append((za, zc))
            truth.append(t)
        if not plain:
            interfaces, motions = rule.interfaces_at(k), rule.motions_at(k)
        forecasts = forecasts_of(crossings, commit, radius, interfaces, u, estimates, motions)
        state = RobotState(u, robot.speed, robot.dt)
        if foreign:
            first = _first_index(draws) + int(idx[0])
            with (
                np.errstate(all="ignore"),
                PLANNERS.guard(type(planner), f"at step {k} of trial {first}"),
            ):
                plan = planner.plan(state, forecasts)
                check_plan(plan, idx.size, state.speed, n_obs)
        elif checked:  # its bad values are reported once, as the plug-in's, not warned of
            with (
                np.errstate(all="ignore"),
                INTERFACES.guard(_first_foreign(interfaces), f"at step {k}"),
            ):
                plan = planner.plan(state, forecasts)
        else:
            plan = planner.plan(state, forecasts)
        if checked:
            _check_interfaces(interfaces, plan, k)
        go = plan.go if plan.speed is None else plan.go & (np.asarray(plan.speed) > 0.0)
        motion.draw(k, some)
        if plan.speed is None:
            u_after, offset_after, hit, hit_swept = physics.move(go, motion.step_velocity())
        else:
            u_after, offset_after, hit, hit_swept = physics.move(
                go, motion.step_velocity(), np.asarray(plan.speed, dtype=float)
            )
        motion.advance()
        stops += ~go
        deciding = go & ~plan.committed
        risk_sum[idx[deciding]] += plan.risk[deciding]
        decisions[idx[deciding]] += 1
        out.record_contact(k, idx, hit, hit_swept)
        if on_step is not None:
            on_step(
                SceneStep(
                    k, idx, u, offset, tuple(errors), tuple(estimates), plan,
                    u_after, offset_after, hit, hit_swept, tuple(truth), tuple(detections),
                )
            )  # fmt: skip
        done = u_after >= robot.u_goal - robot.goal_tolerance
        if done.any():
            finished = idx[done]
            out.finish(finished, k + 1, stops[done])
            running = ~done
            idx, stops = idx[running], stops[running]
            for pair in estimators:
                for e in pair:
                    if e is not None:
                        e.keep(running)
            motion.keep(running)
            if common is not None:
                common.keep(running)
            physics.keep(running)
    out.stop_steps[idx] = stops  # the trials that timed out
    out.go_risk_sum[:], out.go_decisions[:] = risk_sum, decisions
    return out


def _first_index(draws) -> int:
    """The batch index of the first trial of a set of draws (`SceneDraws` or
    `OneSceneTrial`)."""
    if hasattr(draws, "draws"):
        return int(draws.draws.start) + int(draws.j)
    return int(getattr(draws, "start", 0))


def _foreign_interfaces(rule: SceneRule) -> bool:
    """Whether any axis deploys a foreign interface (a plug-in's) at some step."""
    return any(
        INTERFACES.is_foreign(type(x))
        for pair in rule.axes
        for m in pair
        if m is not None
        for x in (m.interfaces or (m.interface,))
    )


def _check_interfaces(interfaces, plan: ScenePlan, k: int) -> None:
    """Check the laws of the foreign interfaces of this step's plan (one line naming the
    interface, its package and the step)."""
    for (along, across), o in zip(interfaces, plan.obstacles, strict=True):
        for interface, law in ((along, o.along), (across, o.across)):
            if interface is not None and INTERFACES.is_foreign(type(interface)):
                with INTERFACES.guard(type(interface), f"at step {k}"):
                    check_prediction(law, o.tau, o.risk)


def _first_foreign(interfaces) -> type:
    """The class of the first foreign interface of a step's (along, across) pairs."""
    return next(
        type(x) for pair in interfaces for x in pair
        if x is not None and INTERFACES.is_foreign(type(x))
    )  # fmt: skip


def _truth(i, offset, speed, across, motion, some):
    """Obstacle i's truth (along offset, along velocity, across offset, across velocity) of
    the running trials; the across pair None for an obstacle held on its lane [m, m/s]."""
    if i in motion.velocity:
        v = motion.velocity[i]
        return offset[:, i], v[0], across.get(i), v[1] if i in across else None
    return offset[:, i], speed[:, i], None, None


__all__ = ["NO_COLLISION", "AxisModel", "SceneRule", "SceneStep", "run_scene_trials"]
