"""The randomness contract: one root seed, one stream per purpose, matched draws.

Every draw comes from a Generator built here from (root seed, stream, key). Trials are
grouped into fixed blocks of `TRIAL_BLOCK` indices; each block has its own stream, which
first gives the block's worlds and then, step by step, its standard normals. A trial is
therefore a pure function of (seed, trial index): it does not depend on how many trials run,
on the chunk size, or on the executor. The draws do not depend on rho, the interface or
alpha, so every condition sees the same worlds and the same normals (matched trials).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

DEFAULT_SEED = 20260719
TRIAL_BLOCK = 1024  # trials per randomness block [trials]


class Stream(IntEnum):
    """Independent purposes that draw randomness; the value is part of the seed key."""

    TRIALS = 1  # closed-loop worlds and per-step normals, keyed by block
    CALIBRATION = 2  # the calibration set of the empirical interface
    OPENLOOP_ERRORS = 3  # held-out open-loop error normals
    OPENLOOP_QUERIES = 4  # open-loop predicted future means m ~ U[-3, 3]
    CALIBRATION_STUDY = 5  # finite joint calibration: calibration and test sets
    BOOTSTRAP = 6  # resampling for confidence intervals
    AUDIT_EXAMPLE = 7  # the synthetic residual log of `composim audit --example`


def generator(seed: int, stream: Stream, *key: int) -> np.random.Generator:
    """The Generator of `stream` (and sub-key) under the root seed."""
    if seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    return np.random.Generator(
        np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(int(stream), *key)))
    )


def standard_normal_pairs(rng: np.random.Generator, n: int) -> np.ndarray:
    """Draw an (n, 2) array of independent standard normals (z1, z2) from `rng`."""
    return rng.standard_normal((n, 2))


def calibration_normals(seed: int, n_cal: int) -> np.ndarray:
    """The (n_cal, 2) standard normals behind every empirical calibration set.

    The same normals serve every rho (matched across conditions); the errors are obtained
    by mapping them through the error law of the condition.
    """
    return standard_normal_pairs(generator(seed, Stream.CALIBRATION), n_cal)


class TrialDraws:
    """The worlds and per-step standard normals of trials [start, stop).

    Normals are drawn lazily, in slabs of `slab_steps` steps per block, so a batch only
    pays for the steps its longest trial needs. Each block's stream is consumed in the same
    order whatever range of trials is asked for, so trial i always sees the same numbers.

    Attributes:
        start, stop: Trial index range.
        obstacle_y0: Obstacle start positions y0 ~ U[y_min, y_max] [m], shape (n,).
        obstacle_speed: Obstacle speeds v ~ U[v_min, v_max] [m/s], shape (n,).
    """

    slab_steps = 16

    def __init__(self, seed: int, start: int, stop: int, scenario) -> None:
        if not 0 <= start <= stop:
            raise ValueError(f"bad trial range [{start}, {stop})")
        self.start, self.stop = start, stop
        first, last = start // TRIAL_BLOCK, -(-stop // TRIAL_BLOCK)
        self._offset = start - first * TRIAL_BLOCK
        self._rngs = [generator(seed, Stream.TRIALS, b) for b in range(first, last)]
        y0, v = [], []
        for rng in self._rngs:
            y0.append(rng.uniform(scenario.obstacle_y_min, scenario.obstacle_y_max, TRIAL_BLOCK))
            v.append(
                rng.uniform(scenario.obstacle_speed_min, scenario.obstacle_speed_max, TRIAL_BLOCK)
            )
        n = stop - start
        sl = slice(self._offset, self._offset + n)
        self.obstacle_y0 = np.concatenate(y0)[sl] if y0 else np.empty(0)
        self.obstacle_speed = np.concatenate(v)[sl] if v else np.empty(0)
        self._slabs: list[np.ndarray] = []  # (slab_steps, 2, n) each, in step order

    @property
    def n_trials(self) -> int:
        return self.stop - self.start

    def normals(self, step: int) -> np.ndarray:
        """Standard normals (z1, z2) of every trial at `step`, shape (2, n)."""
        slab, within = divmod(step, self.slab_steps)
        while slab >= len(self._slabs):
            self._slabs.append(
                np.concatenate(
                    [rng.standard_normal((self.slab_steps, 2, TRIAL_BLOCK)) for rng in self._rngs],
                    axis=2,
                )[:, :, self._offset : self._offset + self.n_trials]
            )
        return self._slabs[slab][within]
