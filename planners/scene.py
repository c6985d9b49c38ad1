"""The planner over all obstacles of a scene (SPEC section 10): per-obstacle risks, combined.

For each obstacle i whose crossing the robot has not passed by `commit`, the horizon is
tau_i = max(0, c_i - u) / speed (u the robot's route coordinate, c_i the crossing's), and
the risk is q_i = P(|A| <= r) P(|B| <= r), A and B the along- and across-lane components of
the interface's predicted position at tau_i relative to the crossing (an exact axis is a
point mass at 0: its factor is 1 and is left out, so one exact axis changes no bit). The
combined risk over the obstacles not yet committed is `product` (1 - prod(1 - q_i),
obstacles independent), `union` (min(1, sum q_i), valid under any dependence) or `max`;
with one obstacle it is q_1 itself. The robot goes when every crossing is committed or the
combined risk is below alpha. With the crossing's numbers this is `CrossingController.plan`
operation for operation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from estimators import Interface

COMBINE = ("product", "union", "max")  # how per-obstacle risks combine


def combine_risks(q: Sequence[np.ndarray], combine: str) -> np.ndarray:
    """The combined risk of per-obstacle risks `q` (0 for a committed crossing)."""
    if len(q) == 1:
        return q[0]
    if combine == "product":
        clear = 1.0 - q[0]
        for qi in q[1:]:
            clear = clear * (1.0 - qi)
        return 1.0 - clear
    if combine == "union":
        total = q[0]
        for qi in q[1:]:
            total = total + qi
        return np.minimum(1.0, total)
    if combine == "max":
        top = q[0]
        for qi in q[1:]:
            top = np.maximum(top, qi)
        return top
    raise ValueError(f"unknown combine '{combine}'; valid: {', '.join(COMBINE)}")


@dataclass(frozen=True)
class ObstaclePlan:
    """What the planner computed for one obstacle (arrays over the trials)."""

    tau: np.ndarray  # time to its crossing [s]
    along: object  # predictive law of the along-lane offset at the crossing
    across: object | None  # of the across-lane offset (None: exact axis)
    risk: np.ndarray  # q_i
    committed: np.ndarray  # past its crossing by `commit`: no longer stopped for


@dataclass(frozen=True)
class ScenePlan:
    obstacles: tuple[ObstaclePlan, ...]
    risk: np.ndarray  # the combined risk
    go: np.ndarray
    committed: np.ndarray  # every crossing committed: the robot goes whatever the risk


@dataclass(frozen=True)
class ScenePlanner:
    """Go/stop rule over several crossings with risk threshold alpha.

    Attributes:
        alpha: Risk threshold, in (0, 1).
        radius: Conflict radius r [m].
        speed: Robot speed when it goes [m/s].
        commit: Past a crossing by this, the robot no longer stops for it [m].
        crossings: Route coordinate c_i of each crossing [m].
        combine: "product", "union" or "max".
    """

    alpha: float
    radius: float
    speed: float
    commit: float
    crossings: tuple[float, ...]
    combine: str = "product"

    def __post_init__(self) -> None:
        if self.combine not in COMBINE:
            raise ValueError(f"unknown combine '{self.combine}'; valid: {', '.join(COMBINE)}")

    def plan(
        self,
        interfaces: Sequence[tuple[Interface, Interface | None]],
        u: np.ndarray,
        estimates: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]],
        motions: Sequence[tuple] | None = None,
    ) -> ScenePlan:
        """One decision per trial from this step's estimates.

        Args:
            interfaces: Per obstacle, the (along, across) interfaces (across None: exact).
            u: The robot's route coordinate [m].
            estimates: Per obstacle, (along offset, along velocity, across offset, across
                velocity) as published (across None: exact) [m, m/s].
            motions: Per obstacle, (along, across) functions h -> the variance the truth's
                own motion adds by horizon h (None: constant velocity), or None for all.
        """
        u = np.asarray(u, dtype=float)
        plans, open_risks = [], []
        committed_all = np.ones(u.shape, dtype=bool)
        if motions is None:
            motions = ((None, None),) * len(self.crossings)
        for c, (along, across), (pa, va, pc, vc), (m_a, m_c) in zip(
            self.crossings, interfaces, estimates, motions, strict=True
        ):
            tau = np.maximum(0.0, c - u) / self.speed
            law_a = along.predict(pa, va, tau, m_a)
            risk = law_a.probability_within(self.radius)
            law_c = None
            if across is not None:
                law_c = across.predict(pc, vc, tau, m_c)
                risk = risk * law_c.probability_within(self.radius)
            committed = u > c + self.commit
            committed_all &= committed
            plans.append(ObstaclePlan(tau, law_a, law_c, risk, committed))
            open_risks.append(np.where(committed, 0.0, risk) if len(self.crossings) > 1 else risk)
        combined = combine_risks(open_risks, self.combine)
        go = committed_all | (combined < self.alpha)
        return ScenePlan(tuple(plans), combined, go, committed_all)
