"""Per-trial outcomes of the closed loop and their per-condition aggregates."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NO_COLLISION = -1  # first_collision_step of a trial that never collided


@dataclass(frozen=True)
class TrialOutcomes:
    """Outcomes of a set of trials under one condition (arrays of equal length).

    Attributes:
        collided: The boxes overlapped after some step's move (discrete test).
        swept_collided: The boxes overlapped at some instant (continuous-time test).
        first_collision_step: First step whose move ended in overlap, or -1.
        stop_steps: Steps the robot stayed put [steps].
        steps: Steps until the goal, or max_steps on a timeout [steps].
        timed_out: The robot had not reached the goal after max_steps.
    """

    collided: np.ndarray
    swept_collided: np.ndarray
    first_collision_step: np.ndarray
    stop_steps: np.ndarray
    steps: np.ndarray
    timed_out: np.ndarray

    def completion_time_s(self, dt: float) -> np.ndarray:
        """Time to the goal (the time at the timeout for timed-out trials) [s]."""
        return np.round(self.steps * dt, 9)

    def __len__(self) -> int:
        return int(self.collided.shape[0])

    def take(self, index) -> TrialOutcomes:
        """The outcomes of a subset of trials."""
        return TrialOutcomes(**{k: getattr(self, k)[index] for k in FIELDS})

    @staticmethod
    def concatenate(parts: list[TrialOutcomes]) -> TrialOutcomes:
        return TrialOutcomes(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in FIELDS})

    def equals(self, other: TrialOutcomes) -> bool:
        return all(np.array_equal(getattr(self, k), getattr(other, k)) for k in FIELDS)


FIELDS = (
    "collided",
    "swept_collided",
    "first_collision_step",
    "stop_steps",
    "steps",
    "timed_out",
)


def mean_and_se(values: np.ndarray) -> tuple[float, float]:
    """Sample mean and its Monte Carlo standard error (std / sqrt(n), ddof = 1)."""
    x = np.asarray(values, dtype=float)
    n = x.size
    if n == 0:
        return float("nan"), float("nan")
    se = float(np.std(x, ddof=1) / np.sqrt(n)) if n > 1 else 0.0
    return float(np.mean(x)), se


def aggregate(outcomes: TrialOutcomes, dt: float) -> dict[str, float | int]:
    """Per-condition statistics with Monte Carlo standard errors.

    Rates per 10,000 trials use the binomial standard error sqrt(p (1 - p) / n).
    """
    n = len(outcomes)
    out: dict[str, float | int] = {"trials": n}
    for key, flags in (
        ("collisions", outcomes.collided),
        ("swept_collisions", outcomes.swept_collided),
    ):
        count = int(np.count_nonzero(flags))
        p = count / n if n else float("nan")
        out[key] = count
        out[f"{key}_per_10k"] = 1e4 * p
        out[f"{key}_per_10k_se"] = 1e4 * float(np.sqrt(p * (1.0 - p) / n)) if n else float("nan")
    out["mean_stop_steps"], out["mean_stop_steps_se"] = mean_and_se(outcomes.stop_steps)
    out["mean_completion_time_s"], out["mean_completion_time_s_se"] = mean_and_se(
        outcomes.completion_time_s(dt)
    )
    out["timeouts"] = int(np.count_nonzero(outcomes.timed_out))
    return out
