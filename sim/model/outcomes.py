"""Per-trial outcomes of the closed loop and their per-condition aggregates."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

NO_COLLISION = -1  # first_collision_step of a trial that never collided


class PerTrialArrays:
    """Outcomes held as arrays over the trials, one per dataclass field (the first field's
    length is the number of trials): subsets, concatenation and equality, field by field."""

    def __len__(self) -> int:
        return int(getattr(self, fields(self)[0].name).shape[0])

    def take(self, index):
        """The outcomes of a subset of trials."""
        return type(self)(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @classmethod
    def concatenate(cls, parts: list):
        return cls(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)}
        )

    def equals(self, other) -> bool:
        return all(
            np.array_equal(getattr(self, f.name), getattr(other, f.name)) for f in fields(self)
        )


@dataclass(frozen=True)
class TrialOutcomes(PerTrialArrays):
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

    def columns(self, dt: float) -> dict[str, np.ndarray]:
        """The per-trial outcome columns of a trials table, in order (`OUTCOME_COLUMNS`)."""
        return {
            k: self.completion_time_s(dt) if k == "completion_time_s" else getattr(self, k)
            for k in OUTCOME_COLUMNS
        }


FIELDS = tuple(f.name for f in fields(TrialOutcomes))
# The outcome columns of a per-trial table (trials.parquet, a sweep's parts), in order: the
# fields, with the steps given as the completion time.
OUTCOME_COLUMNS = tuple("completion_time_s" if k == "steps" else k for k in FIELDS)


@dataclass(frozen=True)
class ConditionTotals:
    """Integer sufficient statistics of a set of trials under one condition.

    Totals of disjoint sets of trials add exactly (integers), so statistics computed
    from them do not depend on how the trials were split into chunks or tasks.
    """

    trials: int = 0
    collisions: int = 0
    swept_collisions: int = 0
    timeouts: int = 0
    stop_steps_sum: int = 0
    stop_steps_sq_sum: int = 0
    steps_sum: int = 0
    steps_sq_sum: int = 0

    @classmethod
    def of(cls, outcomes: TrialOutcomes) -> ConditionTotals:
        stops = outcomes.stop_steps.astype(np.int64)
        steps = outcomes.steps.astype(np.int64)
        return cls(
            trials=len(outcomes),
            collisions=int(np.count_nonzero(outcomes.collided)),
            swept_collisions=int(np.count_nonzero(outcomes.swept_collided)),
            timeouts=int(np.count_nonzero(outcomes.timed_out)),
            stop_steps_sum=int(stops.sum()),
            stop_steps_sq_sum=int((stops * stops).sum()),
            steps_sum=int(steps.sum()),
            steps_sq_sum=int((steps * steps).sum()),
        )

    def __add__(self, other: ConditionTotals) -> ConditionTotals:
        return ConditionTotals(
            *(getattr(self, f) + getattr(other, f) for f in self.__dataclass_fields__)
        )

    def statistics(self, dt: float) -> dict[str, float | int]:
        """Per-condition statistics with Monte Carlo standard errors.

        Rates per 10,000 trials use the binomial standard error sqrt(p (1 - p) / n); means
        use the sample standard deviation (ddof = 1) over sqrt(n).
        """
        n = self.trials
        out: dict[str, float | int] = {"trials": n}
        for key in ("collisions", "swept_collisions"):
            count = getattr(self, key)
            p = count / n if n else float("nan")
            out[key] = count
            out[f"{key}_per_10k"] = 1e4 * p
            out[f"{key}_per_10k_se"] = 1e4 * float(np.sqrt(p * (1.0 - p) / n)) if n else p
        stop_mean, stop_se = _mean_and_se(n, self.stop_steps_sum, self.stop_steps_sq_sum)
        step_mean, step_se = _mean_and_se(n, self.steps_sum, self.steps_sq_sum)
        out["mean_stop_steps"], out["mean_stop_steps_se"] = stop_mean, stop_se
        out["mean_completion_time_s"] = step_mean * dt
        out["mean_completion_time_s_se"] = step_se * dt
        out["timeouts"] = self.timeouts
        return out


def _mean_and_se(n: int, total: int, sq_total: int) -> tuple[float, float]:
    """Mean and standard error from exact integer sums (ddof = 1)."""
    if n == 0:
        return float("nan"), float("nan")
    mean = total / n
    if n == 1:
        return mean, 0.0
    # n * sum(x^2) - (sum x)^2 is an exact integer: no cancellation error
    var = (n * sq_total - total * total) / (n * (n - 1))
    return mean, float(np.sqrt(max(var, 0.0) / n))


def aggregate(outcomes: TrialOutcomes, dt: float) -> dict[str, float | int]:
    """Per-condition statistics of a set of trials (see `ConditionTotals.statistics`)."""
    return ConditionTotals.of(outcomes).statistics(dt)
