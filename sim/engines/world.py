"""The pymunk crossing world: one trial at a time, the reference for the batch engine.

The robot and the obstacle are kinematic bodies with box shapes whose half-widths add up to
the collision half-width, so pymunk's contact callback fires exactly when the relative
position is inside the collision box. Gravity is zero and damping is one, so a kinematic
body moves by p + v dt as NumPy computes it; the decision of each step comes from the same
planner as the batch engine.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pymunk

from estimators import Interface
from estimators.dependence import INDEPENDENT_IN_TIME, TemporalDependence
from planners import CrossingController
from sim.model.collision import may_overlap_in_step, swept_overlap
from sim.model.outcomes import NO_COLLISION, TrialOutcomes
from sim.model.scenario import CrossingScenario

ROBOT, OBSTACLE = 1, 2  # pymunk collision types


@dataclass(frozen=True)
class StepRecord:
    """Everything one step of one trial computed, for tables and recordings.

    Positions are at the start of the step (before the move) unless named `_after`.
    """

    step: int
    t: float  # time at the start of the step [s]
    robot_x: float  # [m]
    obstacle_y: float  # [m]
    e_p: float  # position error this step [m]
    e_v: float  # velocity error this step [m/s]
    y_hat: float  # published obstacle position [m]
    v_hat: float  # published obstacle velocity [m/s]
    tau: float  # time to crossing, the prediction horizon [s]
    pred_mean: float  # predicted obstacle position at the crossing [m]
    pred_std: float  # its standard deviation under the interface [m]
    risk: float  # conflict risk q
    go: bool
    robot_x_after: float  # [m]
    obstacle_y_after: float  # [m]
    collided: bool  # overlap after the move (discrete)
    swept_collided: bool  # overlap at some instant of the step


@dataclass
class TrialRun:
    """One trial under one interface: its steps and its outcome."""

    interface: str
    steps: list[StepRecord] = field(default_factory=list)
    outcome: TrialOutcomes | None = None


class CrossingWorld:
    """A pymunk space with the robot and the obstacle of one trial."""

    def __init__(self, scenario: CrossingScenario, obstacle_y0: float, obstacle_speed: float):
        self.scenario = scenario
        self.space = pymunk.Space()
        self.space.threads = 1  # determinism
        self.space.gravity = (0.0, 0.0)
        self.space.damping = 1.0
        side = scenario.collision_half_width  # each box is half the collision box wide
        self.robot = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.robot.position = (scenario.robot_start_x, 0.0)
        self.obstacle = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.obstacle.position = (0.0, float(obstacle_y0))
        self.obstacle.velocity = (0.0, float(obstacle_speed))
        robot_box = pymunk.Poly.create_box(self.robot, (side, side))
        obstacle_box = pymunk.Poly.create_box(self.obstacle, (side, side))
        robot_box.collision_type, obstacle_box.collision_type = ROBOT, OBSTACLE
        self.space.add(self.robot, robot_box, self.obstacle, obstacle_box)
        self._touching = False
        self.space.on_collision(ROBOT, OBSTACLE, begin=self._begin, separate=self._separate)

    def _begin(self, arbiter, space, data) -> None:
        self._touching = True

    def _separate(self, arbiter, space, data) -> None:
        self._touching = False

    @property
    def in_contact(self) -> bool:
        """Whether the boxes touch after the last step (pymunk's contact callbacks)."""
        return self._touching

    def step(self, go: bool) -> None:
        """Advance one control step; the robot drives at its speed if `go`, else stays put."""
        self.robot.velocity = (self.scenario.speed if go else 0.0, 0.0)
        self.space.step(self.scenario.dt)


def run_trial(
    obstacle_y0: float,
    obstacle_speed: float,
    normals,
    law,
    interface: Interface,
    controller: CrossingController,
    scenario: CrossingScenario,
    temporal: TemporalDependence = INDEPENDENT_IN_TIME,
) -> TrialRun:
    """Run one trial in the pymunk world and record every step.

    Args:
        obstacle_y0: Obstacle start position [m].
        obstacle_speed: Obstacle speed [m/s].
        normals: Callable step -> (z1, z2), this trial's standard normals.
        law: Joint law of the estimator errors.
        interface: The uncertainty interface the planner consumes.
        controller: The go/stop planner.
        scenario: Geometry and limits.
        temporal: Dependence of the errors across steps.
    """
    world = CrossingWorld(scenario, obstacle_y0, obstacle_speed)
    run = TrialRun(interface=interface.name)
    first, collided, swept, stops = NO_COLLISION, False, False, 0
    steps, timed_out = scenario.max_steps, True
    w = scenario.collision_half_width
    latent = None
    for k in range(scenario.max_steps):
        x, y = world.robot.position.x, world.obstacle.position.y
        latent = temporal.advance(latent, np.array(normals(k)))
        e_p, e_v = law.from_standard_normals(latent[0], latent[1])
        y_hat, v_hat = y + e_p, obstacle_speed + e_v
        tau, prediction, risk, go = controller.plan(
            interface, np.array([x]), np.array([y_hat]), np.array([v_hat])
        )
        go = bool(go[0])
        world.step(go)
        x_after, y_after = world.robot.position.x, world.obstacle.position.y
        hit = world.in_contact
        hit_swept = bool(
            may_overlap_in_step(x_after, y_after, x_after - x, y_after - y, w)
            and swept_overlap(x, x_after, y, y_after, w)
        )
        if hit and not collided:
            first = k
        collided |= hit
        swept |= hit_swept
        stops += not go
        run.steps.append(
            StepRecord(
                step=k,
                t=round(k * scenario.dt, 9),
                robot_x=x,
                obstacle_y=y,
                e_p=float(e_p),
                e_v=float(e_v),
                y_hat=float(y_hat),
                v_hat=float(v_hat),
                tau=float(tau[0]),
                pred_mean=float(prediction.mean[0]),
                pred_std=float(prediction.std[0]),
                risk=float(risk[0]),
                go=go,
                robot_x_after=x_after,
                obstacle_y_after=y_after,
                collided=hit,
                swept_collided=hit_swept,
            )
        )
        if scenario.reached_goal(x_after):
            steps, timed_out = k + 1, False
            break
    run.outcome = TrialOutcomes(
        collided=np.array([collided]),
        swept_collided=np.array([swept]),
        first_collision_step=np.array([first], dtype=np.int32),
        stop_steps=np.array([stops], dtype=np.int32),
        steps=np.array([steps], dtype=np.int32),
        timed_out=np.array([timed_out]),
    )
    return run
