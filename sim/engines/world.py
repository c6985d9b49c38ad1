"""The pymunk crossing world: one trial at a time, the reference for the batch engine.

The robot and the obstacle are kinematic bodies with box shapes whose half-widths add up to
the collision half-width, so pymunk's contact callback fires exactly when the relative
position is inside the collision box. Gravity is zero and damping is one, so a kinematic
body moves by p + v dt as NumPy computes it. The world is only the physics of a trial:
the step rule that decides each move is `sim.engines.step`, as for the batch engine.
"""

from __future__ import annotations

import numpy as np
import pymunk

from sim.engines.step import StepRule, run_trials
from sim.model.collision import may_overlap_in_step, swept_overlap
from sim.model.outcomes import TrialOutcomes
from sim.model.randomness import TrialDraws
from sim.model.scenario import CrossingScenario

ROBOT, OBSTACLE = 1, 2  # pymunk collision types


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


class WorldPhysics:
    """The `Physics` of one trial in a `CrossingWorld`: pymunk moves the bodies and its
    contact callback reports discrete contact."""

    def __init__(self, scenario: CrossingScenario, obstacle_y0: float, obstacle_speed: float):
        self.world = CrossingWorld(scenario, obstacle_y0, obstacle_speed)
        self.half_width = scenario.collision_half_width

    def positions(self):
        return np.array([self.world.robot.position.x]), np.array([self.world.obstacle.position.y])

    def move(self, go):
        (x,), (y,) = self.positions()
        self.world.step(bool(go[0]))
        (x_after,), (y_after,) = after = self.positions()
        w = self.half_width
        swept = bool(
            may_overlap_in_step(x_after, y_after, x_after - x, y_after - y, w)
            and swept_overlap(x, x_after, y, y_after, w)
        )
        return *after, np.array([self.world.in_contact]), np.array([swept])

    def keep(self, running) -> None:
        pass  # one trial: when it ends, the loop ends


class OneTrial:
    """The draws of trial j of a `TrialDraws`, as a set of one trial."""

    n_trials = 1

    def __init__(self, draws: TrialDraws, j: int) -> None:
        self.draws, self.j = draws, j
        self.obstacle_y0 = draws.obstacle_y0[j : j + 1]
        self.obstacle_speed = draws.obstacle_speed[j : j + 1]

    def normals(self, step: int, trials=None) -> np.ndarray:
        # a set of one trial: `trials` can only be that trial
        return self.draws.normals(step, np.array([self.j]))


def run_world_trial(draws, rule: StepRule, scenario: CrossingScenario, on_step=None):
    """Run the one trial of `draws` (a set of one trial) in the pymunk world."""
    physics = WorldPhysics(scenario, float(draws.obstacle_y0[0]), float(draws.obstacle_speed[0]))
    return run_trials(draws, rule, physics, scenario, on_step)


def run_world_chunk(draws: TrialDraws, rule: StepRule, scenario: CrossingScenario):
    """Every trial of `draws`, one at a time in the pymunk world (the reference engine)."""
    return TrialOutcomes.concatenate(
        [run_world_trial(OneTrial(draws, j), rule, scenario) for j in range(draws.n_trials)]
    )
