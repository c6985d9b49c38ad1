"""`composim pipelines --out DIR` with its defaults: wall time against the issue's demand.

    .venv/bin/python benchmarks/bench_pipelines_study.py [--repeat N] [--workers W] [-- ARGS]

Each run is a fresh process (start-up, every file, figure and recording included) into a
temporary run directory. Prints each run's wall time, the CPU time of the process and its
workers (what the machine's other work cannot move much), the stage timings of its
manifest and the load average before and after; then the median wall time against the
demand (under 3 minutes on the 2-core machine). ARGS after `--` go to the command (e.g.
`-- --trials 2000` for a quick look).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEMAND_S = 180.0  # [s] the bound on the 2-core machine
ROOT = Path(__file__).resolve().parents[1]


def run_once(workers: int, extra: list[str]) -> tuple[float, float, dict]:
    """(wall [s], CPU of the command and its workers [s], the manifest's timings)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "sim.cli", "pipelines", "--out", str(out),
             "--workers", str(workers), *extra],
            cwd=ROOT, capture_output=True, text=True,
        )  # fmt: skip
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0:
            sys.exit(f"composim pipelines failed:\n{proc.stderr[-2000:]}")
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        manifest = json.loads((out / "manifest.json").read_text())
        return wall, cpu, manifest["timings_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=1, help="runs (default 1)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("extra", nargs="*", help="further arguments of the command (after --)")
    args = parser.parse_args()
    print(f"cores: {os.cpu_count()}; load average before: {os.getloadavg()}")
    walls = []
    for i in range(args.repeat):
        wall, cpu, timings = run_once(args.workers, args.extra)
        walls.append(wall)
        print(f"run {i + 1}: wall {wall:.1f} s, CPU {cpu:.1f} s (command and workers), "
              f"stages {timings}")  # fmt: skip
    median = statistics.median(walls)
    verdict = "meets" if median < DEMAND_S else "MISSES"
    print(f"load average after: {os.getloadavg()}")
    print(f"median wall time {median:.1f} s: {verdict} the demand of < {DEMAND_S:.0f} s")


if __name__ == "__main__":
    main()
