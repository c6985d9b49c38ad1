"""The vectorised batch engine: many matched trials at once, under the one step rule.

Its physics moves arrays of trials with NumPy, finds discrete contact by the box overlap
after the move and swept contact by the exact continuous-time test, and keeps only the
trials still running.
"""

from __future__ import annotations

import numpy as np

from sim.engines.step import StepRule, run_trials
from sim.model.collision import may_overlap_in_step, swept_overlap
from sim.model.outcomes import TrialOutcomes
from sim.model.randomness import TrialDraws
from sim.model.scenario import CrossingScenario


class ArrayPhysics:
    """Kinematics and contact of many trials as arrays (robot on y = 0, obstacle on x = 0).

    The robot moves by speed dt when it goes, the obstacle by v dt every step, as a
    kinematic body does; only the trials still running are kept.
    """

    def __init__(self, scenario: CrossingScenario, obstacle_y0, obstacle_speed) -> None:
        self.scenario = scenario
        self.x = np.full(np.shape(obstacle_y0), scenario.robot_start_x)  # [m]
        self.y = np.array(obstacle_y0, dtype=float)  # [m]
        self.dy = obstacle_speed * scenario.dt  # the obstacle's displacement per step [m]
        self.step_length = scenario.step_length  # [m]

    def positions(self):
        return self.x, self.y

    def move(self, go):
        x, y, w = self.x, self.y, self.scenario.collision_half_width
        x_after = np.where(go, x + self.step_length, x)
        y_after = y + self.dy
        hit = self.scenario.overlaps(x_after, y_after)
        swept = np.zeros(x.shape, dtype=bool)
        near = may_overlap_in_step(x_after, y_after, self.step_length, self.dy, w)
        if near.any():
            j = np.flatnonzero(near)
            swept[j] = swept_overlap(x[j], x_after[j], y[j], y_after[j], w)
        self.x, self.y = x_after, y_after
        return x_after, y_after, hit, swept

    def keep(self, running) -> None:
        self.x, self.y, self.dy = self.x[running], self.y[running], self.dy[running]


def run_chunk(draws: TrialDraws, rule: StepRule, scenario: CrossingScenario) -> TrialOutcomes:
    """Run every trial of `draws` to its end under one condition, all at once."""
    physics = ArrayPhysics(scenario, draws.obstacle_y0, draws.obstacle_speed)
    return run_trials(draws, rule, physics, scenario)
