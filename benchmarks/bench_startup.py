"""Start-up time of the command line: this checkout against another (e.g. one without
plug-in support), interleaved, in fresh processes.

    python benchmarks/bench_startup.py OTHER_CHECKOUT [--runs 21]

Each run is a whole `python -m sim.cli ...` process in the checkout's folder (so its own
`sim` is imported), for two commands: `--help` of closedloop (the parser and every
registry) and a tiny closedloop. Prints the median CPU time of each and the difference
this checkout makes [ms]; then, in fresh processes of this checkout, the median time of the
first lookup in every plug-in registry (reading the installed entry points once, for the
four groups), which is all that plug-in support adds to a start-up without plug-ins. The
machines are shared: compare the difference, not the absolute times.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
COMMANDS = {
    "closedloop --help": ["closedloop", "--help"],
    "closedloop (100 trials)": [
        "closedloop",
        "--trials",
        "100",
        "--rho",
        "0",
        "--interface",
        "oracle",
    ],
}


def cpu(folder: Path, argv: list[str]) -> float:
    """The CPU time (user + system) of one `python -m sim.cli ARGV` process [s]: less
    sensitive than wall time to the other loads of a shared machine."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run([sys.executable, "-m", "sim.cli", *argv], cwd=folder, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


FIRST_LOOKUP = """
import time
import estimators.interfaces as i, planners.base as p, sim.model.scenefile as s
t = time.perf_counter()
for r in (i.INTERFACES, p.PLANNERS, s.SCENES, s.PIPELINE_SCENES):
    list(r)
print(time.perf_counter() - t)
"""


def first_lookup() -> float:
    out = subprocess.run([sys.executable, "-c", FIRST_LOOKUP], cwd=HERE, check=True,
                         capture_output=True, text=True).stdout  # fmt: skip
    return float(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("other", type=Path, help="the checkout to compare with")
    parser.add_argument("--runs", type=int, default=21)
    args = parser.parse_args()
    for label, argv in COMMANDS.items():
        cpu(HERE, argv), cpu(args.other, argv)  # warm the file cache
        here, other = [], []
        for _ in range(args.runs):
            here.append(cpu(HERE, argv))
            other.append(cpu(args.other, argv))
        a, b = statistics.median(here), statistics.median(other)
        print(f"{label:26s} this {1e3 * a:7.1f} ms  other {1e3 * b:7.1f} ms  "
              f"difference {1e3 * (a - b):+6.1f} ms")  # fmt: skip
    lookups = [first_lookup() for _ in range(args.runs)]
    print(f"{'first registry lookups':26s} this {1e3 * statistics.median(lookups):7.1f} ms "
          f"(max {1e3 * max(lookups):.1f} ms)")  # fmt: skip


if __name__ == "__main__":
    main()
