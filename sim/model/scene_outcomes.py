"""Per-trial outcomes of a scene: section 4's, per obstacle, and the risk the robot went on."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from sim.model.outcomes import NO_COLLISION, PerTrialArrays, TrialOutcomes

NO_OBSTACLE = -1  # first_obstacle of a trial that never collided


@dataclass(frozen=True)
class SceneOutcomes(PerTrialArrays):
    """Outcomes of a set of scene trials under one condition (arrays over the trials).

    Attributes:
        collided, swept_collided, first_collision_step, stop_steps, steps, timed_out:
            section 4's (`TrialOutcomes`), a collision being one with any obstacle.
        first_obstacle: The obstacle of the first collision (0-based, the lowest index on a
            tie), or -1.
        obstacle_collided: (n, N) discrete collision with each obstacle at some step.
        obstacle_swept: (n, N) swept collision with each obstacle.
        go_risk_sum: Sum of the combined risk over the steps where the robot went on a
            risk decision (some crossing not yet committed).
        go_decisions: The number of those steps.
    """

    collided: np.ndarray
    swept_collided: np.ndarray
    first_collision_step: np.ndarray
    stop_steps: np.ndarray
    steps: np.ndarray
    timed_out: np.ndarray
    first_obstacle: np.ndarray
    obstacle_collided: np.ndarray
    obstacle_swept: np.ndarray
    go_risk_sum: np.ndarray
    go_decisions: np.ndarray

    @classmethod
    def empty(cls, n: int, n_obstacles: int, max_steps: int) -> SceneOutcomes:
        """Outcomes of n trials before their first step (each a timeout until it ends)."""
        return cls(
            collided=np.zeros(n, dtype=bool),
            swept_collided=np.zeros(n, dtype=bool),
            first_collision_step=np.full(n, NO_COLLISION, dtype=np.int32),
            stop_steps=np.zeros(n, dtype=np.int32),
            steps=np.full(n, max_steps, dtype=np.int32),
            timed_out=np.ones(n, dtype=bool),
            first_obstacle=np.full(n, NO_OBSTACLE, dtype=np.int32),
            obstacle_collided=np.zeros((n, n_obstacles), dtype=bool),
            obstacle_swept=np.zeros((n, n_obstacles), dtype=bool),
            go_risk_sum=np.zeros(n),
            go_decisions=np.zeros(n, dtype=np.int32),
        )

    def record_contact(self, k: int, idx: np.ndarray, hit: np.ndarray, swept: np.ndarray):
        """Book step k's (n, N) contact flags of the running trials `idx`."""
        rows = np.flatnonzero(hit.any(axis=1))  # only the trials in contact are touched
        if rows.size:
            first = rows[~self.collided[idx[rows]]]
            self.first_collision_step[idx[first]] = k
            self.first_obstacle[idx[first]] = np.argmax(hit[first], axis=1)
            self.collided[idx[rows]] = True
            self.obstacle_collided[idx[rows]] |= hit[rows]
        rows = np.flatnonzero(swept.any(axis=1))
        if rows.size:
            self.swept_collided[idx[rows]] = True
            self.obstacle_swept[idx[rows]] |= swept[rows]

    def finish(self, trials: np.ndarray, steps: int, stop_steps: np.ndarray) -> None:
        """Trials `trials` reached the goal after `steps` steps."""
        self.steps[trials] = steps
        self.timed_out[trials] = False
        self.stop_steps[trials] = stop_steps

    def crossing(self) -> TrialOutcomes:
        """Section 4's outcomes (any obstacle), as the crossing's rows take them."""
        return TrialOutcomes(
            self.collided,
            self.swept_collided,
            self.first_collision_step,
            self.stop_steps,
            self.steps,
            self.timed_out,
        )


SCENE_FIELDS = tuple(f.name for f in fields(SceneOutcomes))


def obstacle_statistics(outcomes: SceneOutcomes) -> dict:
    """The scene's own statistics of one condition: per-obstacle collisions and first hits,
    and the mean combined risk of the go decisions beside the realised collision rate.

    Sums of floats are taken with `math.fsum` (correctly rounded, so independent of how the
    trials were split and ordered).
    """
    n = len(outcomes)
    n_obs = outcomes.obstacle_collided.shape[1]
    decisions = int(outcomes.go_decisions.sum())
    risk = math.fsum(outcomes.go_risk_sum.tolist())
    collisions = int(np.count_nonzero(outcomes.collided))
    return {
        "obstacle_collisions": [int(c) for c in outcomes.obstacle_collided.sum(axis=0)],
        "obstacle_swept_collisions": [int(c) for c in outcomes.obstacle_swept.sum(axis=0)],
        "first_obstacle_hit": [
            int(np.count_nonzero(outcomes.first_obstacle == i)) for i in range(n_obs)
        ],
        "go_decisions": decisions,
        "mean_go_risk": risk / decisions if decisions else float("nan"),
        "collision_rate": collisions / n if n else float("nan"),
    }
