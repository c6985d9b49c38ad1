"""The closed loop's step rule (SPEC section 4), written once for both engines.

`run_trials` plays trials to their end, one control step at a time, for any set of trials:
sense (the estimators observe with this step's errors), plan (the planner's go/stop), move
and contact. The rule and the bookkeeping of outcomes are here; an engine supplies only the
`Physics`: who moves the bodies and who reports contact. The batch engine moves arrays of
trials with NumPy (`sim.engines.batch`), the reference engine one trial's pymunk bodies
(`sim.engines.world`). For the batch engine's common conditions, `sim.engines.compiled`
runs this same rule as compiled code, equal to it trial by trial (its docstring says when
and why); this function stays the statement of the rule and the reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from estimators import INTERFACES, Interface
from estimators.interfaces import check_prediction
from estimators.laws import INDEPENDENT_IN_TIME, TemporalDependence
from planners import CrossingController
from sim.model.outcomes import NO_COLLISION, TrialOutcomes
from sim.model.scenario import CrossingScenario


@dataclass(frozen=True)
class StepRule:
    """Everything that decides a step besides the world: errors, interface and planner.

    Attributes:
        law: Joint law of the two estimators' errors (maps standard normals to errors).
        interface: The uncertainty interface the planner consumes.
        controller: The go/stop planner.
        temporal: Dependence of the errors across steps.
    """

    law: object
    interface: Interface
    controller: CrossingController
    temporal: TemporalDependence = INDEPENDENT_IN_TIME


@dataclass(frozen=True)
class Step:
    """What one step computed for the trials still running (arrays of equal length).

    Positions are at the start of the step unless named `_after`.
    """

    k: int  # step index
    trials: np.ndarray  # indices of the running trials in the set
    robot_x: np.ndarray  # [m]
    obstacle_y: np.ndarray  # [m]
    e_p: np.ndarray  # position error this step [m]
    e_v: np.ndarray  # velocity error this step [m/s]
    y_hat: np.ndarray  # published obstacle position [m]
    v_hat: np.ndarray  # published obstacle velocity [m/s]
    tau: np.ndarray  # time to crossing, the prediction horizon [s]
    prediction: object  # the interface's predictive law at the crossing
    risk: np.ndarray  # conflict risk q
    go: np.ndarray
    robot_x_after: np.ndarray  # [m]
    obstacle_y_after: np.ndarray  # [m]
    collided: np.ndarray  # overlap after the move (discrete)
    swept_collided: np.ndarray  # overlap at some instant of the step


class Physics(Protocol):
    """Who moves the bodies and who reports contact, for the trials still running."""

    def positions(self) -> tuple[np.ndarray, np.ndarray]:
        """Robot x and obstacle y of each running trial [m]."""

    def move(self, go: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Advance one step (the robot drives where `go`); returns (x, y) after the move
        and the discrete and swept contact flags of the step."""

    def keep(self, running: np.ndarray) -> None:
        """Drop the trials whose flag is False (they reached the goal)."""


class Draws(Protocol):
    """The randomness of a set of trials (`sim.model.randomness.TrialDraws`)."""

    n_trials: int
    obstacle_speed: np.ndarray

    def normals(self, step: int, trials: np.ndarray | None = None) -> np.ndarray:
        """Standard normals (z1, z2) at `step` of every trial of the set, shape (2, n), or
        of `trials` (sorted indices into the set), shape (2, len(trials))."""


def run_trials(
    draws: Draws,
    rule: StepRule,
    physics: Physics,
    scenario: CrossingScenario,
    on_step=None,
) -> TrialOutcomes:
    """Run every trial of `draws` to its end under `rule`; returns their outcomes.

    At each step k, for the trials still running (SPEC section 4, in this order):
    1. the estimators observe y_hat = y + e_p, v_hat = v + e_v with this step's errors;
    2-5. the planner decides go or stop from the interface's prediction at the crossing;
    6. the physics moves the bodies and reports discrete and swept contact;
    7. a trial that reached the goal ends; the others go on until max_steps (a timeout).

    Args:
        on_step: Called with each `Step` (for replays that record every step).
    """
    n = draws.n_trials
    collided = np.zeros(n, dtype=bool)
    swept = np.zeros(n, dtype=bool)
    first = np.full(n, NO_COLLISION, dtype=np.int32)
    stop_steps = np.zeros(n, dtype=np.int32)
    steps = np.full(n, scenario.max_steps, dtype=np.int32)
    timed_out = np.ones(n, dtype=bool)

    idx = np.arange(n)
    v = draws.obstacle_speed
    stops = np.zeros(n, dtype=np.int32)  # of the running trials
    latent = None  # driving normals of the previous step, for errors correlated in time
    checked = INTERFACES.is_foreign(type(rule.interface))  # its laws checked at every step
    for k in range(scenario.max_steps):
        if idx.size == 0:
            break
        x, y = physics.positions()
        z = draws.normals(k, None if idx.size == n else idx)
        latent = rule.temporal.advance(latent, z)
        e_p, e_v = rule.law.from_standard_normals(latent[0], latent[1])
        y_hat, v_hat = y + e_p, v[idx] + e_v
        if checked:  # its bad values are reported once, as the plug-in's, not warned of
            with np.errstate(all="ignore"), INTERFACES.guard(type(rule.interface), f"at step {k}"):
                tau, prediction, risk, go = rule.controller.plan(rule.interface, x, y_hat, v_hat)
                check_prediction(prediction, tau, risk)
        else:
            tau, prediction, risk, go = rule.controller.plan(rule.interface, x, y_hat, v_hat)
        x_after, y_after, hit, hit_swept = physics.move(go)
        stops += ~go
        if hit.any():
            first[idx[hit & ~collided[idx]]] = k
            collided[idx[hit]] = True
        if hit_swept.any():
            swept[idx[hit_swept]] = True
        if on_step is not None:
            step = (k, idx, x, y, e_p, e_v, y_hat, v_hat, tau, prediction, risk, go)
            on_step(Step(*step, x_after, y_after, hit, hit_swept))
        done = scenario.reached_goal(x_after)
        if done.any():
            finished = idx[done]
            steps[finished] = k + 1
            timed_out[finished] = False
            stop_steps[finished] = stops[done]
            running = ~done
            idx, stops, latent = idx[running], stops[running], latent[:, running]
            physics.keep(running)
    stop_steps[idx] = stops  # the trials that timed out
    return TrialOutcomes(collided, swept, first, stop_steps, steps, timed_out)
