"""The pymunk crossing world: one trial at a time, the reference for the batch engine.

The robot and the obstacle are kinematic bodies with box shapes whose half-widths add up to
the collision half-width, so pymunk's contact callback fires exactly when the relative
position is inside the collision box. Gravity is zero and damping is one, so a kinematic
body moves by p + v dt as NumPy computes it. The world is only the physics of a trial:
the step rule that decides each move is `sim.engines.step`, as for the batch engine.

Both contact flags come from pymunk, so that the batch engine's NumPy tests are checked
by an independent computation: discrete contact from the collision callbacks of the two
boxes, swept contact from pymunk's collision test of the robot's box against the obstacle's
box swept along the step (see `CrossingWorld.swept_contact`). The two engines agree except
on ties that rounding decides: a path that touches the box's boundary without entering it,
or passes within about 1e-15 m of it (tests/sim/engines/test_world.py shows such ties);
the batch engine, which counts a touch as contact, gives the results.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import pymunk

from sim.engines.step import StepRule, run_trials
from sim.model.outcomes import TrialOutcomes
from sim.model.randomness import TrialDraws
from sim.model.scenario import CrossingScenario

ROBOT, OBSTACLE = 1, 2  # pymunk collision types


class CrossingWorld:
    """A pymunk space with the robot and the obstacle of one trial.

    Attributes:
        robot, obstacle: The kinematic bodies (robot on y = 0, obstacle on x = 0).
        frame: A space of its own holding the robot's box in the robot's frame (at the
            origin), against which `swept_contact` tests the obstacle's swept box.
    """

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
        # A separate space: a static box there must not meet the world's bodies.
        self.frame = pymunk.Space()
        self.frame.add(pymunk.Poly(self.frame.static_body, robot_box.get_vertices()))
        self._obstacle_vertices = obstacle_box.get_vertices()
        self._swept_body = pymunk.Body(body_type=pymunk.Body.STATIC)  # at the origin

    def _begin(self, arbiter, space, data) -> None:
        self._touching = True

    def _separate(self, arbiter, space, data) -> None:
        self._touching = False

    @property
    def in_contact(self) -> bool:
        """Whether the boxes touch after the last step (pymunk's contact callbacks)."""
        return self._touching

    def relative_position(self) -> pymunk.Vec2d:
        """The obstacle's centre in the robot's frame [m]."""
        return self.obstacle.position - self.robot.position

    def swept_contact(self, start: pymunk.Vec2d, end: pymunk.Vec2d) -> bool:
        """Whether the boxes overlap at some instant while the relative position (obstacle
        minus robot) moves linearly from `start` to `end` [m].

        Both bodies move at constant velocity during a step, so in the robot's frame the
        obstacle's box sweeps the convex hull of its boxes at `start` and `end`; pymunk's
        collision test of that hull against the robot's box (a shape query) decides.
        """
        vertices = [p + v for p in (start, end) for v in self._obstacle_vertices]
        return bool(self.frame.shape_query(pymunk.Poly(self._swept_body, vertices)))

    def step(self, go: bool) -> None:
        """Advance one control step; the robot drives at its speed if `go`, else stays put."""
        self.robot.velocity = (self.scenario.speed if go else 0.0, 0.0)
        self.space.step(self.scenario.dt)


class WorldPhysics:
    """The `Physics` of one trial in a `CrossingWorld`: pymunk moves the bodies, its contact
    callbacks report discrete contact and its shape query swept contact."""

    def __init__(self, scenario: CrossingScenario, obstacle_y0: float, obstacle_speed: float):
        self.world = CrossingWorld(scenario, obstacle_y0, obstacle_speed)

    def positions(self):
        return np.array([self.world.robot.position.x]), np.array([self.world.obstacle.position.y])

    def move(self, go):
        start = self.world.relative_position()
        self.world.step(bool(go[0]))
        touching = self.world.in_contact
        # the step's end is one of its instants: a contact there is a swept contact too
        swept = touching or self.world.swept_contact(start, self.world.relative_position())
        return *self.positions(), np.array([touching]), np.array([swept])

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


def run_world_trials(
    draws: TrialDraws, rule: StepRule, scenario: CrossingScenario, trials: Iterable[int]
) -> TrialOutcomes:
    """Trials `trials` (indices into `draws`), one at a time in the pymunk world, in order."""
    return TrialOutcomes.concatenate(
        [run_world_trial(OneTrial(draws, j), rule, scenario) for j in trials]
    )


def run_world_chunk(draws: TrialDraws, rule: StepRule, scenario: CrossingScenario):
    """Every trial of `draws`, one at a time in the pymunk world (the reference engine)."""
    return run_world_trials(draws, rule, scenario, range(draws.n_trials))
