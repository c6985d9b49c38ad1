"""The crossing scenario: every constant of the closed-loop protocol, with units."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.options import check_value

MAX_STEPS = 100_000  # steps before a timeout, at most [steps] (also the option's bound)


@dataclass(frozen=True)
class CrossingScenario:
    """Geometry, kinematics and limits of one crossing trial (paper, Sec. IV-B).

    The robot drives along +x on y = 0, the obstacle along +y on x = 0. A collision is a
    relative position within `collision_half_width` on both axes.

    Raises:
        ValueError: at construction, a field that is not a finite number (max_steps: an
            integer) or outside its valid range, naming the field and the range: a positive
            speed, dt and box; a goal ahead of the start; obstacle ranges with min <= max.
    """

    robot_start_x: float = -3.0  # [m]
    goal_x: float = 3.0  # [m]
    speed: float = 1.0  # robot speed when it goes [m/s]
    dt: float = 0.2  # control step [s]
    collision_half_width: float = 0.30  # |dx| <= w and |dy| <= w is a collision [m]
    commit_x: float = 0.30  # past this x the robot no longer stops [m]
    obstacle_y_min: float = -4.0  # obstacle start y ~ U[min, max] [m]
    obstacle_y_max: float = -0.5  # [m]
    obstacle_speed_min: float = 0.5  # obstacle speed ~ U[min, max] [m/s]
    obstacle_speed_max: float = 1.0  # [m/s]
    max_steps: int = 150  # steps before a timeout [steps]
    goal_tolerance: float = 1e-9  # the goal counts as reached within this [m]

    def __post_init__(self) -> None:
        def check(name: str, **rng) -> None:
            check_value(f"CrossingScenario.{name}", getattr(self, name), **rng)

        positive = dict(lo=0.0, lo_open=True)
        for name in ("robot_start_x", "goal_x", "commit_x", "obstacle_y_min"):
            check(name)
        check("goal_tolerance", lo=0.0)
        # the robot starts short of the goal (by more than the tolerance)
        start = self.robot_start_x + self.goal_tolerance
        check("goal_x", lo=start, lo_open=True, why=" (beyond robot_start_x + goal_tolerance)")
        for name in ("speed", "dt", "collision_half_width"):
            check(name, **positive)
        check("obstacle_y_max", lo=self.obstacle_y_min, why=" (from obstacle_y_min)")
        check("obstacle_speed_min", lo=0.0)
        check("obstacle_speed_max", lo=self.obstacle_speed_min, why=" (from obstacle_speed_min)")
        check("max_steps", kind=int, lo=1, hi=MAX_STEPS)
        if not math.isfinite(self.speed * self.dt):
            raise ValueError(
                f"CrossingScenario.speed * dt: {self.speed!r} * {self.dt!r} is not a finite "
                "step length"
            )

    @property
    def step_length(self) -> float:
        """Distance the robot covers in one step when it goes [m]."""
        return self.speed * self.dt

    def reached_goal(self, robot_x):
        """True where the robot is at the goal (within the tolerance)."""
        return robot_x >= self.goal_x - self.goal_tolerance

    def overlaps(self, robot_x, obstacle_y):
        """Discrete collision test of the boxes at one instant (robot on y=0, obstacle on x=0)."""
        w = self.collision_half_width
        return (np.abs(robot_x) <= w) & (np.abs(obstacle_y) <= w)


PAPER_SCENARIO = CrossingScenario()
