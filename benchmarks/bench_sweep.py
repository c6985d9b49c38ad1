"""Sweep executors: wall time of serial, processes and a Dask LocalCluster, and peak memory.

    .venv/bin/python benchmarks/bench_sweep.py                 # speed, 28 x 100,000 trials
    .venv/bin/python benchmarks/bench_sweep.py --memory        # one condition of 10^7 trials

Speed: the paper's 28 closed-loop conditions (7 rho x 4 interfaces) with 100,000 trials each
run through `composim sweep` once per executor per round, the executors interleaved (in an
order that rotates each round) so that other load on a shared machine hits them alike; the
best and the median of the rounds are reported with the ratios serial / processes
(speed-up) and dask / processes (overhead).
Every run's results.csv must be byte-identical. Times are end to end (process start, pool
or cluster start, parts and results written).

Memory: one condition of 10^7 trials; the resident memory of the driver and of the whole
process tree (driver + workers) is sampled every 0.1 s and its peak reported.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

PAPER_GRID = """\
experiment = "closedloop"

[params]
trials = {trials}
seed = 20260719
alpha = 0.05

[grid]
rho = [-0.9, -0.6, -0.3, 0.0, 0.3, 0.6, 0.9]
interface = ["independence", "empirical", "oracle", "robust"]
"""

ONE_CONDITION = """\
experiment = "closedloop"

[params]
trials = {trials}
seed = 20260719
rho = 0.9
interface = "oracle"
alpha = 0.05
"""


def executor_args(executor: str, workers: int) -> list[str]:
    if executor == "serial":
        return []
    return ["--executor", executor, "--workers", str(workers)]


def run_sweep(sweep: Path, out: Path, executor: str, workers: int, sample: bool = False):
    """Run one sweep; returns (wall seconds, peak driver RSS, peak tree RSS) [s, B, B]."""
    command = [sys.executable, "-m", "sim.cli", "sweep", str(sweep), "--out", str(out)]
    command += ["--force", "--format", "json", *executor_args(executor, workers)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    driver_peak = tree_peak = 0
    if sample:
        root = psutil.Process(proc.pid)
        while proc.poll() is None:
            try:
                tree = [root, *root.children(recursive=True)]
                rss = [p.memory_info().rss for p in tree]
            except psutil.Error:
                continue
            driver_peak = max(driver_peak, rss[0])
            tree_peak = max(tree_peak, sum(rss))
            time.sleep(0.1)
    _, err = proc.communicate()
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{executor} failed:\n{err.decode()}")
    return seconds, driver_peak, tree_peak


def speed(args) -> None:
    executors = ["serial", "processes"] + ([] if args.skip_dask else ["dask"])
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        sweep = Path(tmp) / "paper-100k.toml"
        sweep.write_text(PAPER_GRID.format(trials=args.trials))
        times: dict[str, list[float]] = {e: [] for e in executors}
        reference = None
        for r in range(args.rounds):
            for executor in executors[r % len(executors) :] + executors[: r % len(executors)]:
                out = Path(tmp) / executor
                seconds, _, _ = run_sweep(sweep, out, executor, args.workers)
                times[executor].append(seconds)
                csv = (out / "results.csv").read_bytes()
                reference = reference or csv
                if csv != reference:
                    raise SystemExit(f"{executor}: results.csv differs from the first run")
                print(
                    f"round {r + 1}: {executor:9s} {seconds:7.2f} s "
                    f"(1-minute load average {os.getloadavg()[0]:.1f})",
                    flush=True,
                )
    n = 28 * args.trials
    print(f"\n28 conditions x {args.trials:,} trials ({n:,} trial-conditions)", end="")
    print(f", {args.workers} workers")
    print(f"{'executor':10s} {'best [s]':>9s} {'median [s]':>11s} {'trials/s (best)':>16s}")
    for e in executors:
        best = min(times[e])
        print(f"{e:10s} {best:9.2f} {statistics.median(times[e]):11.2f} {n / best:16,.0f}")
    best = {e: min(t) for e, t in times.items()}
    median = {e: statistics.median(t) for e, t in times.items()}
    print(
        f"\nspeed-up processes vs serial: {best['serial'] / best['processes']:.2f}x best, "
        f"{median['serial'] / median['processes']:.2f}x median (target >= 1.6x)"
    )
    if "dask" in best:
        print(
            f"dask overhead vs processes: {100 * (best['dask'] / best['processes'] - 1):+.1f}% "
            f"best, {100 * (median['dask'] / median['processes'] - 1):+.1f}% median "
            "(target < 20%)"
        )
    print("results.csv byte-identical across all runs: yes")


def memory(args) -> None:
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        sweep = Path(tmp) / "one-condition.toml"
        sweep.write_text(ONE_CONDITION.format(trials=args.memory_trials))
        for executor in args.memory_executors.split(","):
            seconds, driver, tree = run_sweep(
                sweep, Path(tmp) / executor, executor, args.workers, sample=True
            )
            parts = len(list((Path(tmp) / executor / "trials").glob("part-*.parquet")))
            print(
                f"{executor:9s} {args.memory_trials:,} trials in {seconds:6.1f} s "
                f"({args.memory_trials / seconds:,.0f} trials/s), {parts} parts; peak RSS: "
                f"driver {driver / 2**20:6.0f} MiB, driver + workers {tree / 2**20:6.0f} MiB",
                flush=True,
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100_000, help="trials per condition")
    parser.add_argument("--rounds", type=int, default=4, help="runs of each executor")
    parser.add_argument("--workers", type=int, default=2, help="workers of processes and dask")
    parser.add_argument("--skip-dask", action="store_true")
    parser.add_argument("--memory", action="store_true", help="peak memory, 10^7 trials")
    parser.add_argument("--memory-trials", type=int, default=10_000_000)
    parser.add_argument("--memory-executors", default="processes,dask,serial")
    args = parser.parse_args()
    if args.memory:
        memory(args)
    else:
        speed(args)


if __name__ == "__main__":
    main()
