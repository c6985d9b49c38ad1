"""Speed of the core experiments, as ratios and times measured in one run.

    .venv/bin/python benchmarks/bench_core.py [--quick]

Prints: open-loop paper grid; calibration study; one closed-loop condition of 30,000
trials; the 28 conditions of the paper's table; batch vs pymunk world per trial on the
same trials (outcomes compared); conformal vs Gaussian interface cost in the closed loop;
copula sampling; peak memory of 10^6 trials of one condition (in a subprocess); wall time
of `composim trial` (one trial, all interfaces, with start-up).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np

from estimators.laws import make_error_law
from sim.engines import EngineModel, run_batch, run_world_batch
from sim.experiments.calibration import CalibrationStudyConfig, run_calibration_study
from sim.experiments.openloop import OpenLoopConfig, run_openloop
from sim.model.deployment import Condition
from sim.model.scenario import PAPER_SCENARIO

KW = dict(
    model=EngineModel(
        seed=20260719, sigma_p=0.3, sigma_v=0.2, radius=0.5, n_cal=1000, scenario=PAPER_SCENARIO
    )
)
RHO = (-0.9, -0.6, -0.3, 0.0, 0.3, 0.6, 0.9)
PAPER = ("independence", "empirical", "oracle", "robust")


def best_of(fn, repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def peak_memory_mb(trials: int) -> float:
    code = (
        "import resource\n"
        "from sim.engines import EngineModel, run_batch\n"
        "from sim.model.deployment import Condition\n"
        "from sim.model.scenario import PAPER_SCENARIO\n"
        f"run_batch([Condition(0.9, 'oracle', 0.05)], {trials}, model=EngineModel(seed=1,"
        " sigma_p=0.3, sigma_v=0.2, radius=0.5, n_cal=1000, scenario=PAPER_SCENARIO))\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip())


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="skip the slow measurements")
    args = parser.parse_args()
    rows = []
    rows.append(
        ("openloop, 7 rho x 4 interfaces x 300k", best_of(lambda: run_openloop(OpenLoopConfig())))
    )
    rows.append(
        (
            "calibration study, paper defaults",
            best_of(lambda: run_calibration_study(CalibrationStudyConfig())),
        )
    )
    one = [Condition(0.9, "oracle", 0.05)]
    rows.append(
        ("closed loop, 1 condition x 30k trials", best_of(lambda: run_batch(one, 30_000, **KW)))
    )
    table = [Condition(r, i, 0.05) for r in RHO for i in PAPER]
    rows.append(
        (
            "closed loop, 28 conditions x 30k trials",
            best_of(lambda: run_batch(table, 30_000, **KW), 1),
        )
    )
    gauss = [Condition(r, "oracle", 0.05) for r in (-0.9, 0.0, 0.9)]
    conf = [Condition(r, "conformal", 0.05) for r in (-0.9, 0.0, 0.9)]
    t_g = best_of(lambda: run_batch(gauss, 30_000, **KW))
    t_c = best_of(lambda: run_batch(conf, 30_000, **KW))
    rows.append(("closed loop, 3 conditions oracle", t_g))
    rows.append(("closed loop, 3 conditions conformal", t_c))
    z = np.random.default_rng(0).standard_normal((2, 300_000))
    for m, d in (
        ("t:5", "t:4"),
        ("laplace", "gumbel"),
        ("uniform", "frank"),
        ("gaussian", "clayton"),
    ):
        law = make_error_law(0.3, 0.2, 0.6, m, d)
        rows.append(
            (
                f"copula sampling 300k, {m} x {d}",
                best_of(lambda law=law: law.from_standard_normals(z[0], z[1])),
            )
        )
    for name, seconds in rows:
        print(f"{name:<48s} {seconds:8.3f} s")
    print(f"{'conformal / Gaussian closed-loop cost':<48s} {t_c / t_g:8.2f} x")

    n = 1024 if args.quick else 3072
    conditions = [Condition(0.9, "independence", 0.05), Condition(-0.9, "oracle", 0.05)]
    t = time.perf_counter()
    batch = run_batch(conditions, n, **KW)
    t_batch = time.perf_counter() - t
    t = time.perf_counter()
    world = run_world_batch(conditions, n, **KW)
    t_world = time.perf_counter() - t
    same = all(a.equals(b) for a, b in zip(batch, world, strict=True))
    label = f"batch vs pymunk world, same {n} trials x 2"
    print(f"{label:<48s} {t_world / t_batch:8.0f} x faster, identical outcomes: {same}")

    if not args.quick:
        print(
            f"{'peak RSS, 10^6 trials of one condition':<48s} {peak_memory_mb(1_000_000):8.0f} MB"
        )
    t = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "sim.cli",
            "trial",
            "--rho",
            "0.9",
            "--interface",
            "all",
            "--index",
            "7",
        ],
        capture_output=True,
        check=True,
    )
    print(
        f"{'composim trial, all interfaces, with start-up':<48s} {time.perf_counter() - t:8.3f} s"
    )


if __name__ == "__main__":
    main()
