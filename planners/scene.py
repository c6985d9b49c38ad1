"""The built-in planners over all obstacles of a scene (SPEC section 10).

For each obstacle i whose crossing the robot has not passed by `commit`, the horizon is
tau_i = max(0, c_i - u) / speed (u the robot's route coordinate, c_i the crossing's), and
the risk is q_i = P(|A| <= r) P(|B| <= r), A and B the along- and across-lane components of
the interface's predicted position at tau_i relative to the crossing (an exact axis is a
point mass at 0: its factor is 1 and is left out, so one exact axis changes no bit). The
combined risk over the obstacles not yet committed is `product` (1 - prod(1 - q_i),
obstacles independent), `union` (min(1, sum q_i), valid under any dependence) or `max`;
with one obstacle it is q_1 itself (`planners.base`).

- `go-stop` (`GoStopPlanner`): the robot goes at full speed when
  every crossing is committed or the combined risk is below alpha, else it stays put. With
  the crossing's numbers this is `CrossingController.plan` operation for operation.
- `speed` (`SpeedPlanner`): the fastest of a few speeds (`SPEED_FRACTIONS` of full speed)
  whose combined risk, each obstacle at tau_i = max(0, c_i - u) / s, is below alpha; full
  speed when every crossing is committed; else it stops.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planners.base import (
    COMBINE,
    ObstacleForecast,
    ObstaclePlan,
    Planner,
    RobotState,
    ScenePlan,
    combine_risks,
    register_planner,
)

# The speeds the `speed` planner tries, fastest first, as fractions of full speed: four
# levels keep the choice cheap (one risk evaluation per level and obstacle) and the slowest
# still moves (a quarter of full speed), so that the robot creeps rather than waits.
SPEED_FRACTIONS = (1.0, 0.75, 0.5, 0.25)


@register_planner
@dataclass(frozen=True)
class GoStopPlanner(Planner):
    """Go/stop rule over several crossings with risk threshold alpha: go at full speed when
    every crossing is committed or the combined risk at full speed is below alpha; else
    stay put for this step."""

    kind = "go-stop"

    def plan(self, robot: RobotState, forecasts: Sequence[ObstacleForecast]) -> ScenePlan:
        u = robot.u
        plans = []
        committed_all = np.ones(u.shape, dtype=bool)
        for f in forecasts:
            plans.append(f.at(self.time_to(f, u, self.speed)))
            committed_all &= f.committed
        combined = self.combined([p.risk for p in plans], [f.committed for f in forecasts])
        go = committed_all | (combined < self.alpha)
        return ScenePlan(tuple(plans), combined, go, committed_all)


@register_planner
@dataclass(frozen=True)
class SpeedPlanner(Planner):
    """The fastest of `SPEED_FRACTIONS` x full speed whose combined risk is below alpha.

    Per trial: full speed where every crossing is committed; else the fastest candidate s
    whose combined risk, each obstacle at tau_i = max(0, c_i - u) / s, is below alpha; else
    stop (speed 0). The plan's risk and obstacle plans are those at the speed chosen (at
    full speed where it stops); go = speed > 0.
    """

    kind = "speed"

    def plan(self, robot: RobotState, forecasts: Sequence[ObstacleForecast]) -> ScenePlan:
        u = robot.u
        committed = [f.committed for f in forecasts]
        committed_all = np.logical_and.reduce(committed) if committed else np.ones(u.shape, bool)
        chosen = np.where(committed_all, self.speed, 0.0)
        decided = committed_all.copy()
        for fraction in SPEED_FRACTIONS:
            if decided.all():
                break
            s = self.speed * fraction
            risks = [f.at(self.time_to(f, u, s)).risk for f in forecasts]
            admissible = ~decided & (self.combined(risks, committed) < self.alpha)
            chosen[admissible] = s
            decided |= admissible
        at = np.where(chosen > 0.0, chosen, self.speed)
        plans = tuple(f.at(self.time_to(f, u, at)) for f in forecasts)
        combined = self.combined([p.risk for p in plans], committed)
        return ScenePlan(plans, combined, chosen > 0.0, committed_all, chosen)


__all__ = [
    "COMBINE",
    "SPEED_FRACTIONS",
    "GoStopPlanner",
    "ObstaclePlan",
    "ScenePlan",
    "SpeedPlanner",
    "combine_risks",
]
