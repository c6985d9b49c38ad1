"""The randomness contract: one root seed, one stream per purpose, matched draws.

Every draw comes from a Generator built here from (root seed, stream, key). Trials are
grouped into fixed blocks of `TRIAL_BLOCK` indices; each block has its own stream, which
first gives the block's worlds and then, step by step, its standard normals. A trial is
therefore a pure function of (seed, trial index): it does not depend on how many trials run,
on the chunk size, or on the executor. The draws do not depend on rho, the interface or
alpha, so every condition sees the same worlds and the same normals (matched trials).
"""

from __future__ import annotations

import threading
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
    SCENE_OBSTACLES = 8  # a scene's obstacles after the first: worlds, along-lane normals
    SCENE_ACROSS = 9  # a scene's across-lane normals, keyed by block and obstacle
    SCENE_CALIBRATION = 10  # calibration sets of a scene's other obstacle axes
    SCENE_OPENLOOP = 11  # a scene's held-out open-loop normals, keyed by (obstacle, axis)
    PIPELINE_DETECTIONS = 12  # a pipeline's detection noise (along, across), block, obstacle
    PIPELINE_MOTION = 13  # a Kalman obstacle's accelerations (along, across), block, obstacle
    PIPELINE_START = 14  # a pipeline's state before step 0 (initial errors, earlier detections)
    COMMON_ERROR = 15  # the robot's localisation error (route frame), keyed by block
    COMMON_PAST = 16  # that error before step 0 (a difference window's), keyed by block
    PIPELINE_CALIBRATION = 17  # extra calibration normals, keyed by (obstacle, axis, regime)
    PIPELINE_OPENLOOP = 18  # a pipeline's open-loop runs, keyed by (obstacle, axis, purpose)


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


def calibration_normals(seed: int, n_cal: int, key: tuple[int, ...] = ()) -> np.ndarray:
    """The (n_cal, 2) standard normals behind every empirical calibration set.

    The same normals serve every rho (matched across conditions); the errors are obtained
    by mapping them through the error law of the condition. `key` () is section 4's set
    (a scene's first obstacle, along its lane); (obstacle, axis) any other axis of a scene,
    from a stream of its own.
    """
    if key in ((), (0, 0)):
        return standard_normal_pairs(generator(seed, Stream.CALIBRATION), n_cal)
    return standard_normal_pairs(generator(seed, Stream.SCENE_CALIBRATION, *key), n_cal)


class BlockNormals:
    """The per-step standard normals of one block of trials, drawn lazily in step order.

    The block's stream gives its worlds first, then step after step the (2, TRIAL_BLOCK)
    normals (z1 of every trial, then z2). A Generator's normals do not depend on how a
    run of them is split into calls, so drawing steps [a, b) then [b, c) gives what one
    draw of [a, c) gives: only the steps some trial of the block still needs are drawn,
    straight into one buffer (no per-step copies). Buffers of `BUFFER_STEPS` steps are
    reused by later blocks once `release`d (`_BUFFERS`), since fresh memory costs a page
    fault per 4 KiB on first use. A buffer's steps beyond `steps` are never read.
    """

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.steps = 0  # steps drawn so far
        self._z: np.ndarray | None = None

    def upto(self, steps: int, fill=None) -> np.ndarray:
        """The normals of steps [0, steps) at least, shape (>= steps, 2, TRIAL_BLOCK).

        `fill(rng, out)`, when given, draws them in place of `rng.standard_normal(out=out)`:
        it must give the same numbers and leave `rng` in the same state (the compiled
        engine's `sim.engines.normals.fill_standard_normal`).
        """
        if self.rng is None:
            raise RuntimeError("the normals of this block were released")
        if steps > self.steps:
            if self._z is None or steps > self._z.shape[0]:
                self._z = _grown(self._z, self.steps, steps)
            out = self._z[self.steps : steps]
            if fill is None:
                self.rng.standard_normal(out=out)
            else:
                fill(self.rng, out)
            self.steps = steps
        return self._z

    def release(self) -> None:
        """Hand the buffer on to later blocks; this block draws no more."""
        _BUFFERS.give(self._z)
        self._z, self.rng = None, None


BUFFER_STEPS = 128  # steps of a recycled block buffer (2 MiB) [steps]


class _BufferPool:
    """Recycled (BUFFER_STEPS, 2, TRIAL_BLOCK) buffers, at most `limit` of them."""

    def __init__(self, limit: int) -> None:
        self.limit, self.free, self.lock = limit, [], threading.Lock()

    def take(self) -> np.ndarray:
        with self.lock:
            if self.free:
                return self.free.pop()
        return np.empty((BUFFER_STEPS, 2, TRIAL_BLOCK))

    def give(self, z: np.ndarray | None) -> None:
        if z is not None and z.shape[0] == BUFFER_STEPS:
            with self.lock:
                if len(self.free) < self.limit:
                    self.free.append(z)


_BUFFERS = _BufferPool(limit=32)


def _grown(z: np.ndarray | None, kept: int, steps: int) -> np.ndarray:
    """A buffer of at least `steps` steps holding the first `kept` steps of `z`."""
    if z is None and steps <= BUFFER_STEPS:
        return _BUFFERS.take()
    size = max(steps, 2 * (0 if z is None else z.shape[0]))
    grown = np.empty((size, 2, TRIAL_BLOCK))
    if kept:
        grown[:kept] = z[:kept]
    _BUFFERS.give(z)
    return grown


class TrialDraws:
    """The worlds and per-step standard normals of trials [start, stop).

    Each block's stream is consumed in the same order whatever range of trials is asked
    for, and whichever steps are asked for first, so trial i always sees the same numbers.
    Normals are drawn lazily per block (`BlockNormals`): a block whose trials have all
    ended draws no further steps.

    Attributes:
        start, stop: Trial index range.
        obstacle_y0: Obstacle start positions y0 ~ U[y_min, y_max] [m], shape (n,).
        obstacle_speed: Obstacle speeds v ~ U[v_min, v_max] [m/s], shape (n,).
        blocks: The normals of each block the range touches, in block order.
        offset: Position of trial `start` within the first block.
    """

    ahead = 8  # steps drawn at a time when a whole range asks for one step [steps]

    def __init__(
        self,
        seed: int,
        start: int,
        stop: int,
        scenario,
        stream: Stream = Stream.TRIALS,
        key: tuple[int, ...] = (),
    ) -> None:
        """`scenario` gives the ranges of the worlds (obstacle_y_min/max,
        obstacle_speed_min/max), or None for a stream of normals only; block b's stream is
        `generator(seed, stream, b, *key)` (section 4: Stream.TRIALS, no key)."""
        if not 0 <= start <= stop:
            raise ValueError(f"bad trial range [{start}, {stop})")
        self.start, self.stop = start, stop
        first, last = start // TRIAL_BLOCK, -(-stop // TRIAL_BLOCK)
        self.offset = start - first * TRIAL_BLOCK
        rngs = [generator(seed, stream, b, *key) for b in range(first, last)]
        y0, v = [], []
        for rng in rngs if scenario is not None else ():
            y0.append(rng.uniform(scenario.obstacle_y_min, scenario.obstacle_y_max, TRIAL_BLOCK))
            v.append(
                rng.uniform(scenario.obstacle_speed_min, scenario.obstacle_speed_max, TRIAL_BLOCK)
            )
        n = stop - start
        sl = slice(self.offset, self.offset + n)
        self.obstacle_y0 = np.concatenate(y0)[sl] if y0 else np.empty(0)
        self.obstacle_speed = np.concatenate(v)[sl] if v else np.empty(0)
        self.blocks = [BlockNormals(rng) for rng in rngs]

    @property
    def n_trials(self) -> int:
        return self.stop - self.start

    def block_range(self, b: int) -> tuple[int, int]:
        """Trials of block b in this range: [i0, i1) as indices into the range."""
        i0 = max(b * TRIAL_BLOCK - self.offset, 0)
        i1 = min((b + 1) * TRIAL_BLOCK - self.offset, self.n_trials)
        return i0, i1

    def wanted_blocks(self, trials: np.ndarray) -> list[int]:
        """The blocks (indices into `blocks`) that trials `trials` of the range lie in."""
        return np.unique((np.asarray(trials) + self.offset) // TRIAL_BLOCK).tolist()

    def release(self) -> None:
        """Hand the blocks' buffers on to later draws; these draws give no more normals."""
        for block in self.blocks:
            block.release()

    def normals(self, step: int, trials: np.ndarray | None = None, wanted=None) -> np.ndarray:
        """Standard normals (z1, z2) at `step` of every trial, or of `trials` (sorted indices
        into the range): shape (2, n) or (2, len(trials)). `wanted`, when given, is
        `wanted_blocks(trials)` (for streams of the same range asked for the same trials)."""
        if trials is None:
            wanted = range(len(self.blocks))
        elif wanted is None:
            wanted = self.wanted_blocks(trials)
        parts = [_UNUSED] * len(self.blocks)
        for b in wanted:
            block = self.blocks[b]
            if block.steps <= step:
                block.upto(step + self.ahead)
            parts[b] = block.upto(step + 1)[step]
        z = np.concatenate(parts, axis=1)[:, self.offset : self.offset + self.n_trials]
        return z if trials is None else z[:, trials]


_UNUSED = np.zeros((2, TRIAL_BLOCK))  # stands for a block none of the asked trials is in
