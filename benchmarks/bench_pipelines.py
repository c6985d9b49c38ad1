"""The cost of section 11's pipelines in the batch engine, in one run, interleaved.

    .venv/bin/python benchmarks/bench_pipelines.py [--repeat N] [--trials T] [--profile]

Each pipeline scene against the same scene with injected errors (the issue demands a
`kalman` scene cost at most 3x per trial):

- kalman-crossing, mismatched-crossing and regimes-crossing against crossing;
- difference-crossing against crossing;
- common-two-lanes (difference pipelines and a common error) against two-lanes.

The same trials and conditions on both sides (rho = 0 and 0.9 x the paper's four
interfaces and conformal, `run_scene_batch` at its default chunk, the rules built inside the
timed run as a user's run builds them). Runs alternate between the scenes; each figure is
the median of N, in CPU time of the process (the engine uses one thread). Besides the cost
per trial, the cost per trial-step: a robot that waits longer for a pipeline's obstacle
takes more steps, and each costs the same. `--profile` prints where a kalman-crossing run
spends its time (cProfile, cumulative).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time
from pathlib import Path

import numpy as np

from sim.engines.scene_run import SceneModel, run_scene_batch
from sim.model.deployment import Condition
from sim.model.scenefile import load_scene

SEED = 20260719
INTERFACES = ("independence", "empirical", "oracle", "robust", "conformal")
CONDITIONS = [(Condition(r, i, 0.05), "product") for r in (0.0, 0.9) for i in INTERFACES]
PAIRS = (  # (pipeline scene, the same scene with injected errors)
    ("kalman-crossing", "crossing"),
    ("mismatched-crossing", "crossing"),
    ("regimes-crossing", "crossing"),
    ("difference-crossing", "crossing"),
    ("common-two-lanes", "two-lanes"),
)
KALMAN_DEMAND = 3.0  # per trial, kalman scene / injected scene


def timed(fn):
    """(CPU seconds of this process, value)."""
    t0 = time.process_time()
    value = fn()
    return time.process_time() - t0, value


def run(name: str, trials: int, model: SceneModel):
    return run_scene_batch(CONDITIONS, trials, load_scene(name), model)


def measure(trials: int, repeat: int) -> dict[str, tuple[float, float]]:
    """Scene -> (median CPU seconds per trial, mean steps per trial)."""
    model = SceneModel(seed=SEED)
    names = list(dict.fromkeys(n for pair in PAIRS for n in pair))
    times: dict[str, list[float]] = {n: [] for n in names}
    steps: dict[str, float] = {}
    for r in range(repeat):
        for name in names if r % 2 == 0 else names[::-1]:
            seconds, outcomes = timed(lambda name=name: run(name, trials, model))
            times[name].append(seconds)
            steps[name] = float(np.mean([o.steps.mean() for o in outcomes]))
    count = trials * len(CONDITIONS)
    return {n: (statistics.median(times[n]) / count, steps[n]) for n in names}


def profile(trials: int) -> None:
    model = SceneModel(seed=SEED)
    profiler = cProfile.Profile()
    profiler.enable()
    run("kalman-crossing", trials, model)
    profiler.disable()
    print("\nkalman-crossing, where the time goes (cumulative):")
    pstats.Stats(profiler).sort_stats("cumulative").print_stats(30)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs of each scene (median)")
    parser.add_argument("--trials", type=int, default=8192, help="trials per condition")
    parser.add_argument("--profile", action="store_true", help="profile a kalman-crossing run")
    args = parser.parse_args()
    print(f"load average: {Path('/proc/loadavg').read_text().split()[0]}")
    model = SceneModel(seed=SEED)
    for name in ("crossing", "kalman-crossing", "common-two-lanes"):  # warm up imports
        run_scene_batch(CONDITIONS[:1], 256, load_scene(name), model)
    costs = measure(args.trials, args.repeat)
    print(f"\n{len(CONDITIONS)} conditions x {args.trials:,} trials, median of {args.repeat}")
    header = f"  {'scene':<22s} {'us/trial':>9s} {'steps':>6s} {'us/step':>8s}"
    print(f"{header} {'vs':<10s} {'per trial':>9s} {'per step':>9s}")
    worst = 0.0
    for pipeline, injected in PAIRS:
        (a, sa), (b, sb) = costs[pipeline], costs[injected]
        ratio, per_step = a / b, (a / sa) / (b / sb)
        if "kalman" in load_scene(pipeline).obstacles[0].pipeline:
            worst = max(worst, ratio)
        print(
            f"  {pipeline:<22s} {1e6 * a:9.1f} {sa:6.1f} {1e6 * a / sa:8.2f} {injected:<10s} "
            f"{ratio:8.2f}x {per_step:8.2f}x"
        )
    for name in dict.fromkeys(injected for _, injected in PAIRS):
        c, s = costs[name]
        print(f"  {name:<22s} {1e6 * c:9.1f} {s:6.1f} {1e6 * c / s:8.2f}")
    print(f"\nload average after: {Path('/proc/loadavg').read_text().split()[0]}")
    verdict = "holds" if worst <= KALMAN_DEMAND else "FAILS"
    print(f"kalman scenes / crossing per trial: at most {worst:.2f}x "
          f"(demanded <= {KALMAN_DEMAND:g}): {verdict}")  # fmt: skip
    if args.profile:
        profile(min(args.trials, 4096))


if __name__ == "__main__":
    main()
