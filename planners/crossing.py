"""The crossing planner: conflict risk from a predictive law, and the go/stop rule.

These functions are the single statement of steps 2-5 of the closed-loop protocol; the
pymunk world and the batch engine both call them, on one trial or on many at once. An
engine that tabulates the rule to decide many steps at once keeps `CrossingController.plan`
as its reference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators.interfaces import Interface
from estimators.predictions import GaussianPrediction


def time_to_crossing(robot_x: np.ndarray, speed: float) -> np.ndarray:
    """tau = max(0, -x) / speed: time until the robot reaches the obstacle's path [s]."""
    return np.maximum(0.0, -np.asarray(robot_x, dtype=float)) / speed


def conflict_risk(prediction: GaussianPrediction, radius: float) -> np.ndarray:
    """q = P(|Y| <= radius): probability the obstacle is in the conflict zone at the crossing."""
    return prediction.probability_within(radius)


@dataclass(frozen=True)
class CrossingController:
    """Go/stop rule with risk threshold alpha.

    The robot goes when it is already past the commit line (x > commit_x) or when the
    predicted conflict risk is below alpha; otherwise it stays put for this step.

    Attributes:
        alpha: Risk threshold, in (0, 1).
        radius: Conflict radius around the crossing point [m].
        speed: Robot speed when it goes [m/s].
        commit_x: Beyond this x the robot no longer stops [m].
    """

    alpha: float = 0.05
    radius: float = 0.50
    speed: float = 1.0
    commit_x: float = 0.30

    def plan(
        self,
        interface: Interface,
        robot_x: np.ndarray,
        y_hat: np.ndarray,
        v_hat: np.ndarray,
    ) -> tuple[np.ndarray, GaussianPrediction, np.ndarray, np.ndarray]:
        """One decision for each trial given this step's estimates.

        Args:
            interface: The uncertainty interface composing the two estimates.
            robot_x: Robot positions along its path [m].
            y_hat: Published obstacle positions [m].
            v_hat: Published obstacle velocities [m/s].

        Returns:
            (tau [s], predictive law at the crossing, risk q, go flags).
        """
        tau = time_to_crossing(robot_x, self.speed)
        prediction = interface.predict(y_hat, v_hat, tau)
        risk = conflict_risk(prediction, self.radius)
        go = (np.asarray(robot_x) > self.commit_x) | (risk < self.alpha)
        return tau, prediction, risk, go
