"""`composim sweep`: a parameter grid from a sweep file, on serial, process or Dask executors."""

from __future__ import annotations

import re
from pathlib import Path

from sim import options as opt
from sim.cli.common import check_format, emit, log
from sim.errors import UsageError
from sim.experiments.parameters import MAX_TRIALS
from sim.experiments.registry import EXPERIMENTS, resolve
from sim.io.formats import Column


def sweep_executor(args):
    from sim.parallel.executors import Executor, default_workers

    kind = args.executor
    if kind not in ("serial", "processes", "dask"):
        raise UsageError(f"--executor: '{kind}' is not one of serial, processes, dask")
    if args.scheduler is not None:
        if kind != "dask":
            raise UsageError("--scheduler: needs --executor dask")
        if args.workers is not None:
            raise UsageError("--workers: the cluster at --scheduler brings its own workers")
        m = re.fullmatch(r"(tcp|tls)://(\[[0-9A-Fa-f:]+\]|[A-Za-z0-9.-]+):(\d+)", args.scheduler)
        if m is None or not 0 < int(m.group(3)) < 65536:
            raise UsageError(f"--scheduler: '{args.scheduler}' is not an address tcp://HOST:PORT")
        return Executor("dask", 0, args.scheduler)
    if kind == "serial":
        if args.workers is not None:
            raise UsageError("--workers: needs --executor processes or dask")
        return Executor("serial", 1)
    if args.workers is None:
        return Executor(kind, default_workers())
    return Executor(kind, opt.number("--workers", args.workers, lo=1, hi=4096, kind=int))


def sweep_columns(sweep) -> list[Column]:
    """The experiment's table columns (its registry entry's), after a column for each other
    varying parameter."""
    rule = EXPERIMENTS[sweep.experiment].sweep
    columns, shown = resolve(rule.columns), set(rule.shown)
    if callable(columns):  # columns that depend on the config (the levels, the horizons)
        columns = columns(sweep.points[0].config)

    def cell(value) -> str:
        return f"{value:g}" if isinstance(value, float) else str(value)

    def or_na(render):
        def safe(row):
            try:
                return render(row)
            except (KeyError, TypeError):  # a level that this grid point does not have
                return "n/a"

        return safe

    varying: list[Column] = [
        (key, lambda r, key=key: cell(r[key])) for key in sweep.varying if key not in shown
    ]
    return varying + [(header, or_na(render)) for header, render in columns]


def cmd_sweep(args) -> int:
    from sim.parallel.sweep import default_out, run_sweep
    from sim.parallel.sweepfile import MAX_POINTS, load_sweep

    check_format(args)
    executor = sweep_executor(args)
    chunk = None
    if args.chunk_trials is not None:
        chunk = opt.number("--chunk-trials", args.chunk_trials, lo=1, hi=MAX_TRIALS, kind=int)
    max_points = MAX_POINTS
    if args.max_points is not None:
        max_points = opt.number("--max-points", args.max_points, lo=1, hi=10**9, kind=int)
    sweep = load_sweep(Path(args.file), max_points=max_points, log=log)
    out = Path(args.out) if args.out else default_out(Path(args.file))
    result = run_sweep(
        sweep,
        out,
        executor,
        resume=args.resume,
        force=args.force,
        chunk_trials=chunk,
        no_trials=args.no_trials,
        log=log,
    )
    log(
        f"sweep: {result.tasks - result.reused} of {result.tasks} tasks run in "
        f"{result.seconds:.2f} s; results in {result.path / 'results.csv'}"
    )
    emit(args, {"config": sweep.resolved, "rows": result.rows}, sweep_columns(sweep))
    return 0
