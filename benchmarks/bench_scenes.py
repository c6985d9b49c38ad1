"""The scene engine's cost, in one run, interleaved (the issue's speed demands).

    .venv/bin/python benchmarks/bench_scenes.py [--repeat N] [--trials T]

(a) The one-obstacle scene `crossing` through the scene path (`run_scene_batch`, the
batch engine, at its default chunk and at the crossing's) against today's NumPy engine
(`run_batch(engine="numpy")`) on the same trials and conditions (rho = -0.9 and +0.9 x
the paper's four interfaces): per-trial cost and its ratio, demanded <= 2.
(b) Scenes of N = 1, 2, 4, 8 obstacles on the same lane parameters (the crossing's),
crossing the route at different arc lengths: cost(N) / (N cost(1)) per trial, demanded
<= 1.2, and per trial-step (a robot waiting for more crossings takes more steps).
Runs alternate between the paths; each figure is the median of N, in CPU time of the
process (the NumPy engines use one thread). Every scene-path run of
(a) is checked trial by trial against the NumPy engine.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from sim.engines import EngineModel, run_batch
from sim.engines.run import DEFAULT_CHUNK_TRIALS
from sim.engines.scene_run import DEFAULT_SCENE_CHUNK, SceneModel, run_scene_batch
from sim.model.deployment import Condition
from sim.model.scenario import PAPER_SCENARIO
from sim.model.scene import CROSSING_SCENE, Obstacle, Robot, Scene

SEED = 20260719
MODEL = EngineModel(
    seed=SEED, sigma_p=0.3, sigma_v=0.2, radius=0.5, n_cal=1000, scenario=PAPER_SCENARIO
)
PAPER = ("independence", "empirical", "oracle", "robust")
CONDITIONS = [Condition(r, i, 0.05) for r in (-0.9, 0.9) for i in PAPER]
N_OBSTACLES = (1, 2, 4, 8)
DEMANDS = {"a": 2.0, "b": 1.2}


def timed(fn):
    """(CPU seconds of this process, value): CPU time, not wall time, so that other work
    on the machine moves the figures less (the engines run on one thread)."""
    t0 = time.process_time()
    value = fn()
    return time.process_time() - t0, value


def scene_of(n: int) -> Scene:
    """n obstacles on the crossing's lane parameters, crossing the route between 1 and 5 m
    from the start (n = 1: at 3 m, the crossing), under a step limit none of them reaches."""
    ats = [3.0] if n == 1 else np.linspace(1.0, 5.0, n).tolist()
    obstacles = tuple(Obstacle(at=at) for at in ats)
    return Scene(name=f"lanes-{n}", robot=Robot(max_steps=600), obstacles=obstacles)


def crossing_paths(trials: int):
    """(a): name -> a run of the conditions on trials [0, trials)."""
    scene_model = SceneModel(seed=SEED)
    pairs = [(c, "product") for c in CONDITIONS]
    return {
        "NumPy engine (run_batch numpy)": lambda: run_batch(
            CONDITIONS, trials, model=MODEL, engine="numpy"
        ),
        f"scene path, chunks of {DEFAULT_SCENE_CHUNK}": lambda: run_scene_batch(
            pairs, trials, CROSSING_SCENE, scene_model
        ),
        f"scene path, chunks of {DEFAULT_CHUNK_TRIALS}": lambda: run_scene_batch(
            pairs, trials, CROSSING_SCENE, scene_model, chunk_trials=DEFAULT_CHUNK_TRIALS
        ),
    }


def compare_crossing(trials: int, repeat: int) -> float:
    paths = crossing_paths(trials)
    times: dict[str, list[float]] = {name: [] for name in paths}
    names = list(paths)
    reference = None
    for r in range(repeat):
        for name in names if r % 2 == 0 else names[::-1]:
            seconds, outcomes = timed(paths[name])
            times[name].append(seconds)
            if name == names[0]:
                reference = outcomes
            elif reference is not None:
                crossing = [o.crossing() for o in outcomes]
                assert all(a.equals(b) for a, b in zip(reference, crossing, strict=True))
    n = trials * len(CONDITIONS)
    base = statistics.median(times[names[0]])
    print(f"\n(a) crossing: {len(CONDITIONS)} conditions x {trials:,} trials")
    worst = 0.0
    for name in names:
        seconds = statistics.median(times[name])
        ratio = seconds / base
        worst = max(worst, ratio) if name != names[0] else worst
        print(f"  {name:<40s} {1e6 * seconds / n:7.2f} us/trial   {ratio:5.2f}x")
    return worst


def compare_obstacles(trials: int, repeat: int) -> float:
    scenes = {n: scene_of(n) for n in N_OBSTACLES}
    pairs = [(c, "product") for c in CONDITIONS[:2]]  # rho = -0.9: independence, empirical
    model = SceneModel(seed=SEED)
    times: dict[int, list[float]] = {n: [] for n in N_OBSTACLES}
    steps: dict[int, float] = {}
    for r in range(repeat):
        for n in N_OBSTACLES if r % 2 == 0 else N_OBSTACLES[::-1]:
            seconds, outcomes = timed(lambda n=n: run_scene_batch(pairs, trials, scenes[n], model))
            times[n].append(seconds)
            steps[n] = float(np.mean([o.steps.mean() for o in outcomes]))
            assert not any(o.timed_out.any() for o in outcomes)
    count = trials * len(pairs)
    one = statistics.median(times[1]) / count
    print(f"\n(b) N obstacles: {len(pairs)} conditions x {trials:,} trials")
    print(
        f"  {'N':>3s} {'us/trial':>10s} {'steps':>7s} {'cost(N)/(N cost(1))':>21s} {'per step':>9s}"
    )
    worst = 0.0
    for n in N_OBSTACLES:
        per_trial = statistics.median(times[n]) / count
        ratio = per_trial / (n * one)
        per_step = ratio * steps[1] / steps[n]
        worst = max(worst, ratio)
        print(f"  {n:3d} {1e6 * per_trial:10.2f} {steps[n]:7.1f} {ratio:21.2f} {per_step:9.2f}")
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs of each path (median)")
    parser.add_argument("--trials", type=int, default=16_384, help="trials per condition")
    args = parser.parse_args()
    print(f"load average: {Path('/proc/loadavg').read_text().split()[0]}")
    run_batch(CONDITIONS[:1], 1024, model=MODEL, engine="numpy")  # warm up imports and caches
    run_scene_batch([(CONDITIONS[0], "product")], 1024, CROSSING_SCENE, SceneModel(seed=SEED))
    a = compare_crossing(args.trials, args.repeat)
    b = compare_obstacles(args.trials, args.repeat)
    print(f"\nload average after: {Path('/proc/loadavg').read_text().split()[0]}")
    print(f"(a) scene path / NumPy engine: {a:.2f}x (demanded <= {DEMANDS['a']:g}): "
          f"{'holds' if a <= DEMANDS['a'] else 'FAILS'}")  # fmt: skip
    print(f"(b) max cost(N) / (N cost(1)): {b:.2f} (demanded <= {DEMANDS['b']:g}): "
          f"{'holds' if b <= DEMANDS['b'] else 'FAILS'}")  # fmt: skip


if __name__ == "__main__":
    main()
