"""The ``margin`` planner: go/stop that also allows for arriving a step late."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from planners.base import ObstacleForecast, Planner, RobotState, ScenePlan


@dataclass(frozen=True)
class Margin(Planner):
    """Go/stop like ``go-stop``, with each obstacle's risk taken at two arrival times.

    Obstacle i's risk is max(q_i(tau_i), q_i(tau_i + dt)), tau_i = max(0, c_i - u) / speed
    [s]: the robot arriving on time or one control step late. The risks combine by the
    planner's `combine` rule; the robot goes at full speed when every crossing is
    committed or the combined risk is below `alpha`, else it stays put for this step.
    """

    kind = "margin"

    def plan(self, robot: RobotState, forecasts: Sequence[ObstacleForecast]) -> ScenePlan:
        """One go/stop decision per running trial.

        Args:
            robot: Route coordinates u (n,) [m], full speed [m/s] and step dt [s].
            forecasts: Per obstacle, what the robot knows of it.
        """
        plans = []
        for f in forecasts:
            tau = self.time_to(f, robot.u, self.speed)
            on_time, late = f.at(tau), f.at(tau + robot.dt)
            plans.append(replace(on_time, risk=np.maximum(on_time.risk, late.risk)))
        committed = [f.committed for f in forecasts]
        committed_all = np.logical_and.reduce(committed)
        risk = self.combined([p.risk for p in plans], committed)
        go = committed_all | (risk < self.alpha)
        return ScenePlan(tuple(plans), risk, go, committed_all)
