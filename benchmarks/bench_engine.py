"""The compiled batch engine against the NumPy path, in one run, interleaved.

    .venv/bin/python benchmarks/bench_engine.py [--repeat N]

(a) one condition of 30,000 trials (rho = +0.9, oracle, alpha = 0.05) and (b) the 28
conditions of `composim closedloop`'s defaults (7 rho x 4 interfaces), each timed with
`run_batch(engine="numpy")` (the NumPy statement of the step rule, today's engine) and
`run_batch(engine="compiled")`, net of start-up: the kernel is loaded before the first
timing (its load and compile time are printed apart). Runs alternate between the two paths;
each figure is the median of N. The compiled engine runs with 1 thread and with the
default number (`COMPOSIM_THREADS`, else the CPUs); the time of drawing the normals alone
(shared by every condition of a batch), with NumPy and compiled (`sim.engines.normals`, the
same numbers), is printed too, since it bounds (a). Every timed run is also checked trial
by trial against the NumPy path.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np

from sim.engines import EngineModel, run_batch
from sim.engines.compiled import available_threads
from sim.model.deployment import Condition
from sim.model.randomness import TRIAL_BLOCK, TrialDraws
from sim.model.scenario import PAPER_SCENARIO

MODEL = EngineModel(
    seed=20260719, sigma_p=0.3, sigma_v=0.2, radius=0.5, n_cal=1000, scenario=PAPER_SCENARIO
)
RHO = (-0.9, -0.6, -0.3, 0.0, 0.3, 0.6, 0.9)
PAPER = ("independence", "empirical", "oracle", "robust")
TABLE = [Condition(r, i, 0.05) for r in RHO for i in PAPER]
ONE = [Condition(0.9, "oracle", 0.05)]


def timed(fn):
    t0 = time.perf_counter()
    value = fn()
    return time.perf_counter() - t0, value


def run(conditions, engine: str, threads: int):
    os.environ["COMPOSIM_THREADS"] = str(threads)
    return run_batch(conditions, 30_000, model=MODEL, engine=engine)


def draws_only(steps: list[int], fill=None) -> None:
    """Draw each block's normals up to the steps its trials needed (what any path draws),
    with NumPy's Generator or with `fill`."""
    draws = TrialDraws(MODEL.seed, 0, 30_000, PAPER_SCENARIO)
    for block, needed in zip(draws.blocks, steps, strict=True):
        block.upto(needed, fill)
    draws.release()


def compare(label: str, conditions, repeat: int, threads: int) -> None:
    times: dict[str, list[float]] = {"numpy": [], "compiled, 1 thread": [], "compiled": []}
    reference = None
    for r in range(repeat):
        paths = [("numpy", "numpy", 1), ("compiled, 1 thread", "compiled", 1)]
        paths.append(("compiled", "compiled", threads))
        for name, engine, n in paths if r % 2 == 0 else paths[::-1]:
            seconds, outcomes = timed(lambda e=engine, n=n: run(conditions, e, n))
            times[name].append(seconds)
            if engine == "numpy":
                reference = outcomes
            elif reference is not None:
                assert all(a.equals(b) for a, b in zip(reference, outcomes, strict=True))
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"\n{label}")
    for name, seconds in med.items():
        print(f"  {name:<36s} {1e3 * seconds:8.1f} ms   {med['numpy'] / seconds:6.1f}x")
    longest = np.max([o.steps for o in reference], axis=0)  # per trial, over conditions
    per_block = [int(longest[i : i + TRIAL_BLOCK].max()) for i in range(0, 30_000, TRIAL_BLOCK)]
    from sim.engines.normals import fill_standard_normal

    for name, fill in (("NumPy", None), ("compiled", fill_standard_normal)):
        seconds = statistics.median(
            timed(lambda f=fill: draws_only(per_block, f))[0] for _ in range(repeat)
        )
        print(f"  {'normals alone, ' + name + ' (1 thread)':<36s} {1e3 * seconds:8.1f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs of each path (median)")
    args = parser.parse_args()
    threads = available_threads()
    t0 = time.perf_counter()
    from sim.engines import kernel  # noqa: F401  (numba import + kernel load or compile)

    load = time.perf_counter() - t0
    run(ONE, "compiled", 1)  # first call: page in the kernel and the tables' code
    print(f"load average: {Path('/proc/loadavg').read_text().split()[0]}, threads: {threads}")
    print(f"numba import and kernel load (compile when not cached): {load:.2f} s")
    compare("(a) 1 condition x 30,000 trials (rho = +0.9, oracle)", ONE, args.repeat, threads)
    compare("(b) 28 conditions x 30,000 trials (composim closedloop)", TABLE, args.repeat, threads)
    print(f"\nload average after: {Path('/proc/loadavg').read_text().split()[0]}")


if __name__ == "__main__":
    main()
