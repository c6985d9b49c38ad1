"""The step rule of a scene (SPEC section 10), written once for both engines.

`run_scene_trials` plays a scene's trials to their end: at each step every obstacle's
estimators observe with this step's errors (per lane axis), the planner decides go or stop
over all obstacles (`planners.scene.ScenePlanner`), the physics moves the bodies and reports
each obstacle's discrete and swept contact, and a trial at the goal ends. An engine supplies
only the `ScenePhysics`: arrays of trials in NumPy (`sim.engines.scene_batch`) or one
trial's pymunk bodies, one per obstacle (`sim.engines.scene_world`). With the scene
`crossing` every operation is section 4's (`sim.engines.step`), in the same order on the
same values, so the outcomes are the crossing's bit for bit (the tests check it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from estimators import Interface
from estimators.laws import INDEPENDENT_IN_TIME, TemporalDependence
from planners.scene import ScenePlan, ScenePlanner
from sim.model.outcomes import NO_COLLISION
from sim.model.scene import Scene
from sim.model.scene_outcomes import SceneOutcomes


@dataclass(frozen=True)
class AxisModel:
    """One lane axis of one obstacle: its error law and the interface deployed on it."""

    law: object
    interface: Interface


@dataclass(frozen=True)
class SceneRule:
    """Everything that decides a scene's step besides the world.

    Attributes:
        axes: Per obstacle, the (along, across) `AxisModel` (across None: exact axis).
        planner: The go/stop planner over all obstacles.
        temporal: Dependence of the errors across steps (each axis's driving normals).
    """

    axes: tuple[tuple[AxisModel, AxisModel | None], ...]
    planner: ScenePlanner
    temporal: TemporalDependence = INDEPENDENT_IN_TIME

    @property
    def interfaces(self) -> tuple[tuple[Interface, Interface | None], ...]:
        return tuple((a.interface, None if c is None else c.interface) for a, c in self.axes)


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

    @property
    def go(self) -> np.ndarray:
        return self.plan.go


class ScenePhysics(Protocol):
    """Who moves a scene's bodies and reports contact, for the trials still running."""

    def positions(self) -> tuple[np.ndarray, np.ndarray]:
        """Robot route coordinate u (n,) and obstacle lane offsets (n, N) [m]."""

    def move(self, go: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Advance one step; (u, offsets) after it and the (n, N) discrete and swept
        contact flags."""

    def keep(self, running: np.ndarray) -> None:
        """Drop the trials whose flag is False."""


class _Errors:
    """The errors of one lane axis of one obstacle, step by step (its AR(1) state too)."""

    def __init__(self, model: AxisModel, normals, temporal: TemporalDependence) -> None:
        self.model, self.normals, self.temporal = model, normals, temporal
        self.latent = None

    def draw(self, k: int, idx: np.ndarray | None):
        self.latent = self.temporal.advance(self.latent, self.normals(k, idx))
        return self.model.law.from_standard_normals(self.latent[0], self.latent[1])

    def keep(self, running: np.ndarray) -> None:
        if self.latent is not None and self.temporal.phi != 0.0:  # fresh errors keep nothing
            self.latent = self.latent[:, running]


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
    along = [
        _Errors(a, lambda k, t, i=i: draws.along(i, k, t), rule.temporal)
        for i, (a, _) in enumerate(rule.axes)
    ]
    across = [
        None if c is None else _Errors(c, lambda k, t, i=i: draws.across(i, k, t), rule.temporal)
        for i, (_, c) in enumerate(rule.axes)
    ]
    stops = np.zeros(n, dtype=np.int32)
    risk_sum, decisions = np.zeros(n), np.zeros(n, dtype=np.int32)
    interfaces = rule.interfaces
    for k in range(robot.max_steps):
        if idx.size == 0:
            break
        u, offset = physics.positions()
        some = None if idx.size == n else idx
        errors, estimates = [], []
        speed_now = speed if some is None else speed[idx]
        for i in range(n_obs):
            e_pa, e_va = along[i].draw(k, some)
            ea = (offset[:, i] + e_pa, speed_now[:, i] + e_va)
            if across[i] is None:
                errors.append((e_pa, e_va, None, None))
                estimates.append((*ea, None, None))
            else:
                e_pc, e_vc = across[i].draw(k, some)
                errors.append((e_pa, e_va, e_pc, e_vc))
                estimates.append((*ea, e_pc, e_vc))  # the lane's across offset is 0
        plan = rule.planner.plan(interfaces, u, estimates)
        go = plan.go
        u_after, offset_after, hit, hit_swept = physics.move(go)
        stops += ~go
        deciding = go & ~plan.committed
        risk_sum[idx[deciding]] += plan.risk[deciding]
        decisions[idx[deciding]] += 1
        out.record_contact(k, idx, hit, hit_swept)
        if on_step is not None:
            on_step(
                SceneStep(
                    k, idx, u, offset, tuple(errors), tuple(estimates), plan,
                    u_after, offset_after, hit, hit_swept,
                )
            )  # fmt: skip
        done = u_after >= robot.u_goal - robot.goal_tolerance
        if done.any():
            finished = idx[done]
            out.finish(finished, k + 1, stops[done])
            running = ~done
            idx, stops = idx[running], stops[running]
            for e in (*along, *across):
                if e is not None:
                    e.keep(running)
            physics.keep(running)
    out.stop_steps[idx] = stops  # the trials that timed out
    out.go_risk_sum[:], out.go_decisions[:] = risk_sum, decisions
    return out


__all__ = ["NO_COLLISION", "AxisModel", "SceneRule", "SceneStep", "run_scene_trials"]
