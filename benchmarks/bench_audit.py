"""Speed of `composim audit` on a large residual log (target: 10^6 rows, 1,000 resamples, < 10 s).

Writes a synthetic log of --rows rows (e_p, e_v with rho = 0.6, reported sigmas, two
regimes) to a temporary directory as CSV and Parquet, then times, best of --repeat:

- reading and checking the log (sim.audit.load_log), CSV and Parquet;
- the audit itself (sim.audit.run_audit) with fitted sigmas, with reported sigmas, and with
  reported sigmas and --group-by (pooled + 2 groups: three bootstraps);
- the whole command line (`python -m sim.cli audit FILE ...`, JSON to /dev/null).

Run: .venv/bin/python benchmarks/bench_audit.py [--rows 1000000] [--bootstrap 1000]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from sim import audit
from sim.model.randomness import Stream, generator


def synthetic_log(rows: int, seed: int = 1) -> pa.Table:
    rng = generator(seed, Stream.BOOTSTRAP, 999)
    rain = rng.random(rows) < 0.3
    rho = np.where(rain, 0.8, 0.6)
    sigma_p = rng.uniform(0.2, 0.4, rows)
    sigma_v = rng.uniform(0.15, 0.25, rows)
    z = rng.standard_normal((2, rows))
    return pa.table(
        {
            "regime": np.where(rain, "rain", "clear"),
            "e_p": sigma_p * z[0],
            "e_v": sigma_v * (rho * z[0] + np.sqrt(1 - rho * rho) * z[1]),
            "sigma_p": sigma_p,
            "sigma_v": sigma_v,
        }
    )


def best_of(repeat: int, fn) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--bootstrap", type=int, default=1000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        table = synthetic_log(args.rows)
        csv_path, parquet_path = Path(tmp) / "log.csv", Path(tmp) / "log.parquet"
        pacsv.write_csv(table, csv_path)
        pq.write_table(table, parquet_path)
        size = csv_path.stat().st_size / 1e6
        print(f"log: {args.rows} rows, CSV {size:.0f} MB; bootstrap {args.bootstrap} resamples")

        def config(path, **extra):
            return audit.audit_config(file=str(path), bootstrap=str(args.bootstrap), **extra)

        results = []
        for name, path in (("CSV", csv_path), ("Parquet", parquet_path)):
            cfg = config(path, sigmas="sigma_p,sigma_v", group_by="regime")
            results.append(
                (f"load_log, {name}", best_of(args.repeat, lambda c=cfg: audit.load_log(c)))
            )
        cases = (
            ("run_audit, fitted sigmas", config(csv_path)),
            ("run_audit, reported sigmas", config(csv_path, sigmas="sigma_p,sigma_v")),
            (
                "run_audit, reported sigmas, --group-by",
                config(csv_path, sigmas="sigma_p,sigma_v", group_by="regime"),
            ),
            ("run_audit, fitted, 3 horizons", config(csv_path, horizon="1,3,5")),
        )
        for name, cfg in cases:
            log = audit.load_log(cfg)
            results.append((name, best_of(args.repeat, lambda c=cfg, g=log: audit.run_audit(c, g))))
        for name, extra in (
            ("CLI end to end, fitted", []),
            (
                "CLI end to end, reported + --group-by",
                ["--sigmas", "sigma_p,sigma_v", "--group-by", "regime"],
            ),
        ):
            cmd = [sys.executable, "-m", "sim.cli", "audit", str(csv_path), "--format", "json"]
            cmd += ["--bootstrap", str(args.bootstrap), *extra]

            def run(cmd=cmd):
                subprocess.run(
                    cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
                )

            results.append((name, best_of(args.repeat, run)))
    width = max(len(n) for n, _ in results)
    for name, seconds in results:
        print(f"{name:<{width}}  {seconds:7.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
