"""`make paper` wall time of two checkouts, measured in one run, interleaved.

    .venv/bin/python benchmarks/bench_paper.py BASE_CHECKOUT NEW_CHECKOUT [--repeat N]

Also, in both checkouts: the engine in process, net of start-up (a: one condition of
30,000 trials, rho = +0.9, oracle; b: the 28 conditions of `composim closedloop`; each
checkout's fastest batch path, its kernel loaded before timing), and `composim closedloop`
with its defaults (start-up and numba's kernel load included), checking that the JSON rows
are equal.

Each checkout must have its venv installed (`make install`). The runs alternate between
the two checkouts (the order flips every round, so that neither always runs first on a
warm or a cold machine); the wall time of `make paper` includes start-up, numba's kernel
load and every file written. Prints every run, the median of each checkout, the ratio of
the medians, the load average before and after, and the median time of each stage from
the runs' manifests. The machine's other work moves absolute times; compare the ratio.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path


def make_paper(checkout: Path) -> tuple[float, dict]:
    """One `make paper` in `checkout`: (wall time [s], the manifest's stage timings)."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        ["make", "-s", "-C", str(checkout), "paper"], capture_output=True, text=True
    )
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"make paper failed in {checkout}:\n{proc.stderr[-2000:]}")
    manifest = json.loads((checkout / "runs" / "paper" / "manifest.json").read_text())
    return seconds, manifest["timings_s"]


ENGINE = """
import json, time
import sim.engines.run as run
from sim.engines import run_batch
from sim.model.deployment import Condition
from sim.model.scenario import PAPER_SCENARIO
MODEL = dict(seed=20260719, sigma_p=0.3, sigma_v=0.2, radius=0.5, n_cal=1000)
MODEL.update(scenario=PAPER_SCENARIO)
try:  # a checkout whose engines take one EngineModel, else one that takes its fields
    from sim.engines import EngineModel
    KW = dict(model=EngineModel(**MODEL))
except ImportError:
    KW = MODEL
engine = "compiled" if "compiled" in getattr(run, "BATCH_PATHS", ()) else "batch"
rho = (-0.9, -0.6, -0.3, 0.0, 0.3, 0.6, 0.9)
names = ("independence", "empirical", "oracle", "robust")
table = [Condition(r, i, 0.05) for r in rho for i in names]
cases = {"a": [Condition(0.9, "oracle", 0.05)], "b": table}
run_batch(cases["a"], 2000, engine=engine, **KW)  # loads the kernel where there is one
seconds = {}
for key, conditions in cases.items():
    t0 = time.perf_counter()
    run_batch(conditions, 30000, engine=engine, **KW)
    seconds[key] = time.perf_counter() - t0
print(json.dumps(seconds))
"""


def engine(checkout: Path) -> dict[str, float]:
    """(a) and (b) in process in `checkout`: {"a": seconds, "b": seconds}."""
    python = checkout / ".venv" / "bin" / "python"
    proc = subprocess.run([str(python), "-c", ENGINE], capture_output=True, text=True, cwd=checkout)
    if proc.returncode != 0:
        sys.exit(f"the engine benchmark failed in {checkout}:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout)


def closedloop(checkout: Path) -> tuple[float, list]:
    """`composim closedloop --format json` in `checkout`: (wall time [s], its rows)."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        [str(checkout / ".venv" / "bin" / "composim"), "closedloop", "--format", "json"],
        capture_output=True,
        text=True,
        cwd=checkout,
    )
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"composim closedloop failed in {checkout}:\n{proc.stderr[-2000:]}")
    return seconds, json.loads(proc.stdout)["rows"]


def load() -> str:
    return Path("/proc/loadavg").read_text().split(" ")[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("base", type=Path, help="checkout of the reference (e.g. main)")
    parser.add_argument("new", type=Path, help="checkout to compare")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each checkout")
    args = parser.parse_args()
    checkouts = {"base": args.base.resolve(), "new": args.new.resolve()}
    times: dict[str, list[float]] = {k: [] for k in checkouts}
    stages: dict[str, list[dict]] = {k: [] for k in checkouts}
    print(f"load average before: {load()}")
    for round_ in range(args.repeat):
        order = ["base", "new"] if round_ % 2 == 0 else ["new", "base"]
        for key in order:
            seconds, timings = make_paper(checkouts[key])
            times[key].append(seconds)
            stages[key].append(timings)
            print(f"round {round_ + 1}: {key:4s} {seconds:6.1f} s  (load {load()})", flush=True)
    engines: dict[str, list[dict]] = {k: [] for k in checkouts}
    for round_ in range(args.repeat):
        for key in ["base", "new"] if round_ % 2 == 0 else ["new", "base"]:
            engines[key].append(engine(checkouts[key]))
            print(f"round {round_ + 1}: {key:4s} engine {engines[key][-1]}  (load {load()})")
    for case, label in (("a", "1 condition x 30,000 trials"), ("b", "28 conditions x 30,000")):
        e = {k: statistics.median(r[case] for r in engines[k]) for k in checkouts}
        print(
            f"({case}) engine, {label}, net of start-up: base {1e3 * e['base']:.0f} ms, "
            f"new {1e3 * e['new']:.0f} ms, {e['base'] / e['new']:.2f}x"
        )
    cl_times: dict[str, list[float]] = {k: [] for k in checkouts}
    rows = {}
    for round_ in range(args.repeat):
        for key in ["base", "new"] if round_ % 2 == 0 else ["new", "base"]:
            seconds, rows[key] = closedloop(checkouts[key])
            cl_times[key].append(seconds)
            print(f"round {round_ + 1}: {key:4s} closedloop {seconds:6.2f} s  (load {load()})")
    cl = {k: statistics.median(v) for k, v in cl_times.items()}
    print(
        f"composim closedloop (28 conditions, with start-up): base {cl['base']:.2f} s, "
        f"new {cl['new']:.2f} s, {cl['base'] / cl['new']:.2f}x; "
        f"rows identical: {rows['base'] == rows['new']}"
    )
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"load average after: {load()}")
    print(f"median make paper: base {med['base']:.1f} s, new {med['new']:.1f} s")
    print(f"ratio new / base: {med['new'] / med['base']:.3f} ({med['base'] / med['new']:.2f}x)")
    names = list(dict.fromkeys([*stages["base"][0], *stages["new"][0]]))
    print(f"\n{'stage (median of manifests) [s]':<34s} {'base':>7s} {'new':>7s}")
    for name in names:
        row = [statistics.median(s.get(name, float("nan")) for s in stages[k]) for k in checkouts]
        print(f"{name:<34s} {row[0]:7.2f} {row[1]:7.2f}")


if __name__ == "__main__":
    main()
