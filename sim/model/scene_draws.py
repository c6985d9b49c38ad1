"""The randomness of a scene's trials (SPEC sections 6 and 10): matched, stream by stream.

Obstacle 1 takes section 6's block streams exactly (its start, speed and along-lane
normals), so the scene `crossing` is section 4 bit for bit. Every further quantity has a
stream of its own, keyed by (seed, purpose, block, obstacle): obstacle i > 1's worlds and
along-lane normals (`Stream.SCENE_OBSTACLES`), and each obstacle's across-lane normals
(`Stream.SCENE_ACROSS`, drawn only for an axis with errors). Section 11's pipelines draw
from streams of their own, made when first asked for: per obstacle, its detection noise
(`Stream.PIPELINE_DETECTIONS`), its accelerations (`Stream.PIPELINE_MOTION`) and its state
before step 0 (`Stream.PIPELINE_START`), each a pair (along, across) per step; per scene,
the robot's localisation error (`Stream.COMMON_ERROR`, and `Stream.COMMON_PAST` before
step 0). A pipeline obstacle keeps obstacle i's worlds, so every pipeline meets the same
starts and speeds. Adding an obstacle, an axis or a pipeline therefore changes no other
draw, and a trial stays a pure function of (seed, index).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.model.randomness import Stream, TrialDraws
from sim.model.scene import Scene


@dataclass(frozen=True)
class LaneRanges:
    """The ranges of one obstacle's world, as `TrialDraws` reads them [m, m/s]."""

    obstacle_y_min: float
    obstacle_y_max: float
    obstacle_speed_min: float
    obstacle_speed_max: float


class SceneDraws:
    """The worlds and per-step standard normals of trials [start, stop) of a scene.

    Attributes:
        start_offset: Each obstacle's start offset along its lane, shape (n, N) [m].
        speed: Each obstacle's speed, shape (n, N) [m/s].
    """

    def __init__(self, seed: int, start: int, stop: int, scene: Scene) -> None:
        self.start, self.stop = start, stop
        self.along_draws: list[TrialDraws] = []
        self.across_draws: list[TrialDraws | None] = []
        for i, o in enumerate(scene.obstacles):
            ranges = LaneRanges(*o.start, *o.speed)
            if i == 0:
                self.along_draws.append(TrialDraws(seed, start, stop, ranges))
            else:
                key = (i,)
                draws = TrialDraws(seed, start, stop, ranges, Stream.SCENE_OBSTACLES, key)
                self.along_draws.append(draws)
            across = None
            if not o.exact(1):
                across = TrialDraws(seed, start, stop, None, Stream.SCENE_ACROSS, (i,))
            self.across_draws.append(across)
        self.start_offset = np.column_stack([d.obstacle_y0 for d in self.along_draws])
        self.speed = np.column_stack([d.obstacle_speed for d in self.along_draws])
        self._asked, self._blocks = None, None
        self._seed, self._extra = seed, {}

    @property
    def n_trials(self) -> int:
        return self.stop - self.start

    def along(self, i: int, step: int, trials: np.ndarray | None = None) -> np.ndarray:
        """Obstacle i's along-lane normals (z1, z2) at `step`, shape (2, n) (or of `trials`)."""
        return self.along_draws[i].normals(step, trials, self._wanted(trials))

    def across(self, i: int, step: int, trials: np.ndarray | None = None) -> np.ndarray:
        """Obstacle i's across-lane normals at `step` (an axis with errors only)."""
        return self.across_draws[i].normals(step, trials, self._wanted(trials))

    def pipeline(self, stream: Stream, i: int | None, step: int, trials=None) -> np.ndarray:
        """Normals (along, across) at `step` of a section 11 stream: obstacle i's
        (`PIPELINE_DETECTIONS`, `PIPELINE_MOTION`, `PIPELINE_START`: its j-th pair before
        step 0) or the scene's (i None: `COMMON_ERROR`, `COMMON_PAST`), shape (2, n)."""
        key = (stream, i)
        draws = self._extra.get(key)
        if draws is None:
            keys = () if i is None else (i,)
            draws = TrialDraws(self._seed, self.start, self.stop, None, stream, keys)
            self._extra[key] = draws
        return draws.normals(step, trials, self._wanted(trials))

    def _wanted(self, trials):
        """The blocks of `trials`, found once for every stream asked for the same trials."""
        if trials is None:
            return None
        if self._asked is not trials:
            self._asked, self._blocks = trials, self.along_draws[0].wanted_blocks(trials)
        return self._blocks

    def release(self) -> None:
        for d in (*self.along_draws, *self.across_draws, *self._extra.values()):
            if d is not None:
                d.release()


class OneSceneTrial:
    """The draws of trial j of a `SceneDraws`, as a set of one trial."""

    n_trials = 1

    def __init__(self, draws: SceneDraws, j: int) -> None:
        self.draws, self.j = draws, j
        self.start_offset = draws.start_offset[j : j + 1]
        self.speed = draws.speed[j : j + 1]
        self._one = np.array([j])

    def along(self, i: int, step: int, trials=None) -> np.ndarray:
        return self.draws.along(i, step, self._one)

    def across(self, i: int, step: int, trials=None) -> np.ndarray:
        return self.draws.across(i, step, self._one)

    def pipeline(self, stream, i, step: int, trials=None) -> np.ndarray:
        return self.draws.pipeline(stream, i, step, self._one)
