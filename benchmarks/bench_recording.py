"""How long Rerun recordings take to write (targets: issues 8 and 14).

    .venv/bin/python benchmarks/bench_recording.py [--repeats 5]

Measures, on this machine:
  1. `composim trial --rho 0.9 --interface paper --index 40` with and without --rrd, end to
     end in fresh processes (median of interleaved runs); target: --rrd adds < 0.3 s;
  2. the parts of that difference: importing viz.recordings.trial (i.e. rerun) in a
     process that already imported sim, and record_trial itself (in-process median);
     target: record_trial < 0.1 s (recording a trial, beyond importing rerun);
  3. record_collisions for 30 collided trials of a closed-loop batch (rho 0.9, the paper's
     interfaces); target: < 10 s;
  4. threads and resident memory after writing 200 recordings in one process.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
TRIAL = ["trial", "--rho", "0.9", "--interface", "paper", "--index", "40", "--format", "json"]


def _run_cli(args: list[str]) -> tuple[float, float]:
    """(wall, CPU) seconds of one `composim` process (CPU: user + system)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "sim.cli", *args],
        cwd=ROOT,
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime


def bench_cli(repeats: int, tmp: Path) -> None:
    plain, recorded = [], []
    for i in range(repeats):
        plain.append(_run_cli(TRIAL))
        recorded.append(_run_cli([*TRIAL, "--rrd", str(tmp / f"cli{i}.rrd")]))
    for k, what in ((0, "wall"), (1, "CPU")):
        a = statistics.median(t[k] for t in plain)
        b = statistics.median(t[k] for t in recorded)
        print(f"composim trial --interface paper ({what}): {a:.3f} s; with --rrd: {b:.3f} s; "
              f"adds {b - a:.3f} s")  # fmt: skip


def bench_import(repeats: int) -> None:
    code = (
        "import time, sim.cli, sim.experiments.trial, sim.experiments.closedloop; "
        "t = time.perf_counter(); "
        "import viz.recordings.trial; print(time.perf_counter() - t)"
    )
    times = [
        float(subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout)
        for _ in range(repeats)
    ]  # fmt: skip
    print(f"import viz.recordings.trial (rerun) after sim: {statistics.median(times):.3f} s")
    print(f"load average: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")


def _replay(interfaces, index=40):
    from sim.experiments.trial import TrialConfig, replay_trial

    return replay_trial(TrialConfig(index=index, rho=0.9, interfaces=tuple(interfaces)))


def bench_record_trial(repeats: int, tmp: Path) -> None:
    from estimators.interfaces import PAPER_INTERFACES
    from viz.recordings.trial import record_trial

    replay = _replay(PAPER_INTERFACES)
    record_trial(tmp / "warm.rrd", replay)
    times = []
    for i in range(max(repeats, 9)):
        t0 = time.perf_counter()
        record_trial(tmp / f"t{i}.rrd", replay)
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    verdict = "within" if median < 0.1 else "OVER"
    print(f"record_trial, {len(replay.runs)} interfaces: {median:.3f} s "
          f"(min {min(times):.3f} s; {verdict} the 0.1 s target)")  # fmt: skip


def bench_failures(tmp: Path, n: int = 30) -> None:
    from sim.cli.experiments import record_collisions
    from sim.experiments.closedloop import ClosedLoopConfig, run_closedloop
    from sim.io.rundir import RunDirectory

    config = ClosedLoopConfig(rho=(0.9,), trials=30_000)
    result = run_closedloop(config)
    run = RunDirectory(tmp / "failures", command="bench", config={"seed": config.seed})
    t0 = time.perf_counter()
    listed = record_collisions(run, config, result, n)
    elapsed = time.perf_counter() - t0
    print(f"record_collisions: {len(listed)} trials x {len(config.interfaces)} interfaces "
          f"in {elapsed:.2f} s ({elapsed / max(len(listed), 1):.3f} s per trial)")  # fmt: skip


def _status(key: str) -> int:
    text = Path("/proc/self/status").read_text()
    return int(re.search(rf"^{key}:\s+(\d+)", text, re.M).group(1))


def bench_many(tmp: Path, count: int = 200) -> None:
    from viz.recordings.trial import record_trial

    replay = _replay(["independence"])
    record_trial(tmp / "m.rrd", replay)
    before = (_status("Threads"), _status("VmRSS"))
    t0 = time.perf_counter()
    for i in range(count):
        record_trial(tmp / f"m{i % 4}.rrd", replay)
    elapsed = time.perf_counter() - t0
    after = (_status("Threads"), _status("VmRSS"))
    print(f"{count} recordings in {elapsed:.2f} s: threads {before[0]} -> {after[0]}, "
          f"VmRSS {before[1] / 1024:.0f} -> {after[1] / 1024:.0f} MiB")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        bench_cli(args.repeats, tmp)
        bench_import(args.repeats)
        bench_record_trial(args.repeats, tmp)
        bench_failures(tmp)
        bench_many(tmp)


if __name__ == "__main__":
    main()
