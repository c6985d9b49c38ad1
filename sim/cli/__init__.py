"""The `composim` command line: the one module of sim that may import viz.

Every command parses and checks its options first (bad input: one line on stderr, exit 2,
nothing written), runs, then renders rows as a table, JSON or CSV on stdout. Progress and
timings go to stderr.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

from estimators.interfaces import (
    INTERFACES,
    PAPER_INTERFACES,
    canonical_interface_name,
)
from sim import options as opt
from sim.errors import UsageError
from sim.io.formats import Column, fixed, percent, to_csv, to_json, to_table
from sim.model.randomness import DEFAULT_SEED
from sim.model.scenario import PAPER_SCENARIO

PAPER_RHO = "-0.9,-0.6,-0.3,0,0.3,0.6,0.9"

# Upper bounds of sizes and scales: beyond them a run cannot fit in memory or float64
# arithmetic overflows (a variance sigma^2 + h^2 sigma_v^2 must stay finite), so such a
# value is refused as bad input instead of failing, or returning NaN, after the work.
MAX_TRIALS = 10**9  # trials per condition [trials]; outcomes are held in memory
MAX_SAMPLES = 10**9  # held-out or test samples [samples]
MAX_REPS = 10**6  # repetitions of the calibration study
MAX_N_CAL = 10**8  # calibration samples
SIGMA_RANGE = (1e-12, 1e12)  # error standard deviations [m, m/s]
MAX_HORIZON = 1e6  # |h| [s]
MAX_RADIUS = 1e12  # conflict radius [m]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, no usage dump
        raise UsageError(message)


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- options


def _add_common(p: argparse.ArgumentParser, *, out: bool = True) -> None:
    p.add_argument("--seed", default=str(DEFAULT_SEED), help="root seed (default %(default)s)")
    p.add_argument("--format", default="table", help="table | json | csv (default table)")
    if out:
        p.add_argument("--out", help="write a run directory here")
        p.add_argument("--force", action="store_true", help="replace an existing output")


def _add_model(p: argparse.ArgumentParser, temporal: bool = False) -> None:
    p.add_argument("--sigma-p", default="0.30", help="position error std [m] (default 0.30)")
    p.add_argument("--sigma-v", default="0.20", help="velocity error std [m/s] (default 0.20)")
    p.add_argument(
        "--marginals", default="gaussian", help="error marginals: gaussian|laplace|t:DF|uniform"
    )
    p.add_argument(
        "--dependence",
        default="gaussian",
        help="copula: gaussian|t:DF|clayton|gumbel|frank (its parameter is solved for --rho)",
    )
    if temporal:
        p.add_argument(
            "--temporal-phi", default="0", help="AR(1) coefficient of the errors in [0, 1)"
        )


def _error_model(args, rho_values, sigma_p, sigma_v) -> tuple[str, str]:
    """Check --marginals/--dependence and that the copula reaches every rho."""
    from estimators.copulas import parse_copula, parse_marginal
    from estimators.dependence import make_error_law

    for option, text, parse in (
        ("--marginals", args.marginals, parse_marginal),
        ("--dependence", args.dependence, parse_copula),
    ):
        try:
            parse(text)
        except ValueError as exc:
            raise UsageError(f"{option}: {exc}") from None
    for rho in rho_values:
        try:
            make_error_law(sigma_p, sigma_v, rho, args.marginals, args.dependence)
        except ValueError as exc:
            raise UsageError(f"--rho: {exc}") from None
    return args.marginals.strip(), args.dependence.strip()


def _temporal_phi(args) -> float:
    return opt.number("--temporal-phi", args.temporal_phi, lo=0.0, hi=1.0, hi_open=True)


def _format(args) -> str:
    if args.format not in ("table", "json", "csv"):
        raise UsageError(f"--format: '{args.format}' is not one of table, json, csv")
    return args.format


def _seed(args) -> int:
    return opt.number("--seed", args.seed, lo=0, hi=2**63 - 1, kind=int)


def _rho(text: str) -> tuple[float, ...]:
    return opt.number_list("--rho", text, lo=-1.0, hi=1.0)[0]


def _interfaces(text: str, allow_all: bool = False) -> tuple[str, ...]:
    if allow_all and text.strip() == "all":
        return (*PAPER_INTERFACES,)
    return opt.name_list("--interface", text, canonical_interface_name)


def _sigma(option: str, text: str) -> float:
    return opt.number(option, text, lo=SIGMA_RANGE[0], hi=SIGMA_RANGE[1])


def _radius(args) -> float:
    return opt.number("--radius", args.radius, lo=0.0, hi=MAX_RADIUS, lo_open=True)


def _n_cal(text: str) -> int:
    return opt.number("--n-cal", text, lo=3, hi=MAX_N_CAL, kind=int)


def _emit(args, document: dict, columns: list[Column]) -> None:
    fmt = args.format
    if fmt == "json":
        sys.stdout.write(to_json(document))
    elif fmt == "csv":
        sys.stdout.write(to_csv(document["rows"]))
    else:
        sys.stdout.write(to_table(document["rows"], columns))


def _rrd_path(args) -> Path | None:
    if getattr(args, "rrd", None) is None:
        return None
    from sim.io.rundir import check_new_output

    path = Path(args.rrd)
    if path.is_dir():
        raise UsageError(f"--rrd: '{path}' is a directory, not a file")
    check_new_output(path, args.force, "recording")
    _check_writable_place("--rrd", path)
    return path


def _check_writable_place(option: str, path: Path) -> None:
    """Refuse, before any work, a file whose directory cannot be created or written."""
    import os

    parent = path.absolute().parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"{option}: cannot write '{path}': '{parent}' is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"{option}: cannot write '{path}': '{parent}' is not writable")


# ----------------------------------------------------------------------------- openloop


def openloop_config(args):
    from sim.experiments.openloop import OpenLoopConfig

    _, level_texts = opt.number_list(
        "--levels", args.levels, lo=0.0, hi=1.0, lo_open=True, hi_open=True
    )
    rho = _rho(args.rho)
    sigma_p, sigma_v = _sigma("--sigma-p", args.sigma_p), _sigma("--sigma-v", args.sigma_v)
    marginals, dependence = _error_model(args, rho, sigma_p, sigma_v)
    return OpenLoopConfig(
        rho=rho,
        interfaces=_interfaces(args.interface),
        sigma_p=sigma_p,
        sigma_v=sigma_v,
        marginals=marginals,
        dependence=dependence,
        horizon=opt.number_list("--horizon", args.horizon, lo=-MAX_HORIZON, hi=MAX_HORIZON)[0],
        # two samples at least: the achieved correlation of one sample is undefined
        samples=opt.number("--samples", args.samples, lo=2, hi=MAX_SAMPLES, kind=int),
        n_cal=_n_cal(args.n_cal),
        levels=level_texts,
        seed=_seed(args),
        radius=_radius(args),
    )


def openloop_columns(config) -> list[Column]:
    cols: list[Column] = [("rho", lambda r: f"{r['rho']:+.2f}")]
    if len(config.horizon) > 1:
        cols.append(("h [s]", lambda r: f"{r['horizon']:g}"))
    cols += [
        ("interface", lambda r: r["interface"]),
        ("pos cov95", lambda r: percent(r["component_coverage"]["position"])),
        ("vel cov95", lambda r: percent(r["component_coverage"]["velocity"])),
    ]
    for lv in config.levels:
        cols.append((f"cov@{lv}", lambda r, lv=lv: percent(r["coverage"][lv])))
    cols.append(
        (
            f"analytic@{config.levels[-1]}",
            lambda r: _maybe(percent, r["analytic_coverage"][config.levels[-1]]),
        )
    )
    cols += [
        ("NLL", lambda r: _maybe(fixed(3), r["nll"])),
        ("Brier", lambda r: fixed(3)(r["brier"])),
        ("ECE", lambda r: fixed(3)(r["ece"])),
    ]
    return cols


def _maybe(render, value) -> str:
    """Render a value that may be undefined (None or NaN) as 'n/a'."""
    if value is None or value != value:
        return "n/a"
    return render(value)


def cmd_openloop(args) -> int:
    from dataclasses import asdict

    from sim.experiments.openloop import run_openloop

    _format(args)
    config = openloop_config(args)
    rrd = _rrd_path(args)
    run = _open_run(args, "openloop", asdict(config))
    t0 = time.perf_counter()
    rows = run_openloop(config)
    log(f"openloop: {len(rows)} rows in {time.perf_counter() - t0:.2f} s")
    document = {"config": asdict(config), "rows": rows}
    _emit(args, document, openloop_columns(config))
    if rrd is not None:
        from viz.recordings.batch import record_openloop

        record_openloop(rrd, config, rows)
    if run is not None:
        _write_summaries(run, rows, openloop_columns(config))
        run.timing("openloop", time.perf_counter() - t0)
        run.finish()
    return 0


# ----------------------------------------------------------------------------- calibration


def calibration_config(args):
    from sim.experiments.calibration import CalibrationStudyConfig

    rho = _rho(args.rho)
    marginals, dependence = _error_model(
        args, rho, _sigma("--sigma-p", args.sigma_p), _sigma("--sigma-v", args.sigma_v)
    )
    return CalibrationStudyConfig(
        rho=rho,
        marginals=marginals,
        dependence=dependence,
        n_cal=opt.number_list("--n-cal", args.n_cal, lo=3, hi=MAX_N_CAL, kind=int)[0],
        reps=opt.number("--reps", args.reps, lo=1, hi=MAX_REPS, kind=int),
        tolerance=opt.number("--tolerance", args.tolerance, lo=0.0, hi=1.0, lo_open=True),
        sigma_p=_sigma("--sigma-p", args.sigma_p),
        sigma_v=_sigma("--sigma-v", args.sigma_v),
        horizon=opt.number("--horizon", args.horizon, lo=-MAX_HORIZON, hi=MAX_HORIZON),
        test_samples=opt.number(
            "--test-samples", args.test_samples, lo=1, hi=MAX_SAMPLES, kind=int
        ),
        seed=_seed(args),
    )


CALIBRATION_COLUMNS: list[Column] = [
    ("rho", lambda r: f"{r['rho']:+.2f}"),
    ("n_cal", lambda r: r["n_cal"]),
    ("reps", lambda r: r["reps"]),
    ("within tol", lambda r: percent(r["fraction_within_tolerance"])),
    # null for a non-Gaussian law, where Eq. 5 does not hold
    ("analytic 5%", lambda r: _maybe(percent, r["analytic_coverage_quantiles"]["0.05"])),
    ("analytic 50%", lambda r: _maybe(percent, r["analytic_coverage_quantiles"]["0.5"])),
    ("analytic 95%", lambda r: _maybe(percent, r["analytic_coverage_quantiles"]["0.95"])),
    ("test 5%", lambda r: percent(r["test_coverage_quantiles"]["0.05"])),
    ("test 50%", lambda r: percent(r["test_coverage_quantiles"]["0.5"])),
    ("test 95%", lambda r: percent(r["test_coverage_quantiles"]["0.95"])),
]


def cmd_calibration(args) -> int:
    from dataclasses import asdict

    from sim.experiments.calibration import run_calibration_study

    _format(args)
    config = calibration_config(args)
    run = _open_run(args, "calibration", asdict(config))
    t0 = time.perf_counter()
    rows = run_calibration_study(config)
    log(f"calibration: {len(rows)} rows in {time.perf_counter() - t0:.2f} s")
    _emit(args, {"config": asdict(config), "rows": rows}, CALIBRATION_COLUMNS)
    if run is not None:
        _write_summaries(run, rows, CALIBRATION_COLUMNS)
        run.timing("calibration", time.perf_counter() - t0)
        run.finish()
    return 0


# ----------------------------------------------------------------------------- closed loop


def _scenario(args):
    from dataclasses import replace

    max_steps = opt.number("--max-steps", args.max_steps, lo=1, hi=100_000, kind=int)
    return replace(PAPER_SCENARIO, max_steps=max_steps)


def closedloop_config(args):
    from sim.experiments.closedloop import ClosedLoopConfig

    engine = args.engine
    if engine not in ("batch", "pymunk"):
        raise UsageError(f"--engine: '{engine}' is not one of batch, pymunk")
    rho = _rho(args.rho)
    marginals, dependence = _error_model(
        args, rho, _sigma("--sigma-p", args.sigma_p), _sigma("--sigma-v", args.sigma_v)
    )
    return ClosedLoopConfig(
        rho=rho,
        marginals=marginals,
        dependence=dependence,
        temporal_phi=_temporal_phi(args),
        interfaces=_interfaces(args.interface),
        alpha=opt.number_list("--alpha", args.alpha, lo=0.0, hi=1.0, lo_open=True, hi_open=True)[0],
        trials=opt.number("--trials", args.trials, lo=1, hi=MAX_TRIALS, kind=int),
        seed=_seed(args),
        radius=_radius(args),
        sigma_p=_sigma("--sigma-p", args.sigma_p),
        sigma_v=_sigma("--sigma-v", args.sigma_v),
        n_cal=_n_cal(args.n_cal),
        engine=engine,
        chunk_trials=opt.number("--chunk-trials", args.chunk_trials, lo=1, hi=MAX_TRIALS, kind=int),
        scenario=_scenario(args),
    )


CLOSEDLOOP_COLUMNS: list[Column] = [
    ("rho", lambda r: f"{r['rho']:+.2f}"),
    ("interface", lambda r: r["interface"]),
    ("alpha", lambda r: f"{r['alpha']:g}"),
    ("trials", lambda r: r["trials"]),
    ("coll/10k", lambda r: fixed(1)(r["collisions_per_10k"])),
    ("±se", lambda r: fixed(1)(r["collisions_per_10k_se"])),
    ("swept/10k", lambda r: fixed(1)(r["swept_collisions_per_10k"])),
    ("stop steps", lambda r: fixed(2)(r["mean_stop_steps"])),
    ("±se ", lambda r: fixed(2)(r["mean_stop_steps_se"])),
    ("time [s]", lambda r: fixed(2)(r["mean_completion_time_s"])),
    ("timeouts", lambda r: r["timeouts"]),
]


def cmd_closedloop(args) -> int:
    from sim.experiments.closedloop import closedloop_document, run_closedloop, trials_table

    _format(args)
    config = closedloop_config(args)
    n_record = opt.number("--record-collisions", args.record_collisions, lo=0, kind=int)
    if n_record and not args.out:
        raise UsageError("--record-collisions needs --out DIR (recordings go to DIR/recordings/)")
    rrd = _rrd_path(args)
    run = _open_run(args, "closedloop", config.as_dict())
    t0 = time.perf_counter()
    result = run_closedloop(config, progress=_progress("closedloop", config.trials))
    elapsed = time.perf_counter() - t0
    n_runs = config.trials * len(result.conditions)
    log(f"closedloop: {n_runs} trial-conditions in {elapsed:.2f} s ({config.engine} engine)")
    document = closedloop_document(config, result)
    _emit(args, document, CLOSEDLOOP_COLUMNS)
    if rrd is not None:
        from viz.recordings.batch import record_closedloop

        record_closedloop(rrd, config, document["rows"])
    if run is not None:
        run.write_parquet("trials.parquet", trials_table(config, result))
        run.timing("closedloop", elapsed)
        extra = ""
        if n_record:
            from viz.recordings.trial import record_failures

            listed = record_failures(run, config, result, n_record)
            extra = "\n## Recorded collisions\n\n" + (
                "\n".join(f"- trial {k}: `{p}`" for k, p in listed) if listed else "none\n"
            )
        _write_summaries(run, document["rows"], CLOSEDLOOP_COLUMNS, extra)
        run.finish()
    return 0


def _progress(stage: str, total: int):
    state = {"done": 0, "t0": time.perf_counter()}

    def tick(n: int) -> None:
        state["done"] += n
        if sys.stderr.isatty():
            rate = state["done"] / max(time.perf_counter() - state["t0"], 1e-9)
            print(
                f"\r{stage}: {state['done']}/{total} trials ({rate:,.0f}/s)",
                end="",
                file=sys.stderr,
            )
            if state["done"] >= total:
                print(file=sys.stderr)

    return tick


# ----------------------------------------------------------------------------- trial


STEP_KEYS = (
    "step",
    "t",
    "robot_x",
    "obstacle_y",
    "y_hat",
    "v_hat",
    "tau",
    "pred_mean",
    "pred_std",
    "risk",
    "go",
)


def cmd_trial(args) -> int:
    from dataclasses import replace

    from sim.experiments.closedloop import outcome_dict
    from sim.experiments.trial import replay_trial

    _format(args)
    rho_values = _rho(args.rho)
    if len(rho_values) != 1:
        raise UsageError("--rho: trial takes a single value")
    trials = opt.number("--trials", args.trials, lo=1, hi=MAX_TRIALS, kind=int)
    index = opt.number("--index", args.index, kind=int)
    if not 0 <= index < trials:
        raise UsageError(f"--index: {index} is outside [0, {trials}) (the batch's trials)")
    interfaces = _interfaces(args.interface, allow_all=True)
    alpha = opt.number("--alpha", args.alpha, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    radius = _radius(args)
    seed = _seed(args)
    sigma_p, sigma_v = _sigma("--sigma-p", args.sigma_p), _sigma("--sigma-v", args.sigma_v)
    n_cal = _n_cal(args.n_cal)
    scenario = _scenario(args)
    rrd = _rrd_path(args)
    marginals, dependence = _error_model(args, rho_values, sigma_p, sigma_v)
    temporal_phi = _temporal_phi(args)
    replay = replay_trial(
        index,
        rho=rho_values[0],
        interfaces=list(interfaces),
        alpha=alpha,
        seed=seed,
        radius=radius,
        sigma_p=sigma_p,
        sigma_v=sigma_v,
        n_cal=n_cal,
        scenario=scenario,
        marginals=marginals,
        dependence=dependence,
        temporal_phi=temporal_phi,
    )
    config = {
        "rho": rho_values[0],
        "interfaces": list(interfaces),
        "alpha": alpha,
        "index": index,
        "trials": trials,
        "seed": seed,
        "radius": radius,
        "sigma_p": sigma_p,
        "sigma_v": sigma_v,
        "n_cal": n_cal,
        "max_steps": scenario.max_steps,
        "marginals": marginals,
        "dependence": dependence,
        "temporal_phi": temporal_phi,
    }
    document = {
        "config": config,
        "trial": {
            "index": index,
            "obstacle_y0": replay.obstacle_y0,
            "obstacle_speed": replay.obstacle_speed,
        },
        "interfaces": {
            name: {
                "outcome": outcome_dict(run.outcome, 0, scenario.dt),
                "steps": [{k: getattr(s, k) for k in STEP_KEYS} for s in run.steps],
            }
            for name, run in replay.runs.items()
        },
    }
    if args.format == "json":
        sys.stdout.write(to_json(document))
    else:
        for name, entry in document["interfaces"].items():
            rows = entry["steps"]
            if args.format == "csv":
                sys.stdout.write(to_csv([{"interface": name, **r} for r in rows]))
                continue
            print(f"# trial {index}, interface {name}, rho {rho_values[0]:+g}, alpha {alpha:g}")
            sys.stdout.write(to_table(rows, TRIAL_COLUMNS))
            o = entry["outcome"]
            print(
                f"outcome: collided={o['collided']} swept_collided={o['swept_collided']} "
                f"first_collision_step={o['first_collision_step']} stop_steps={o['stop_steps']} "
                f"completion_time_s={o['completion_time_s']:g} timed_out={o['timed_out']}\n"
            )
    if rrd is not None:
        from viz.recordings.trial import record_trial

        record_trial(rrd, replace(replay))
        log(f"trial: recording written to {rrd}")
    return 0


TRIAL_COLUMNS: list[Column] = [
    ("step", lambda r: r["step"]),
    ("t [s]", lambda r: f"{r['t']:.1f}"),
    ("robot x", lambda r: f"{r['robot_x']:+.2f}"),
    ("obst y", lambda r: f"{r['obstacle_y']:+.3f}"),
    ("y_hat", lambda r: f"{r['y_hat']:+.3f}"),
    ("v_hat", lambda r: f"{r['v_hat']:+.3f}"),
    ("tau [s]", lambda r: f"{r['tau']:.2f}"),
    ("pred mean", lambda r: f"{r['pred_mean']:+.3f}"),
    ("pred std", lambda r: f"{r['pred_std']:.3f}"),
    ("risk", lambda r: f"{r['risk']:.4f}"),
    ("decision", lambda r: "go" if r["go"] else "STOP"),
]


# ----------------------------------------------------------------------------- paper


def cmd_paper(args) -> int:
    import importlib

    from sim.experiments.paper import Drawing, PaperConfig, StageLog, run_paper
    from sim.io.rundir import RunDirectory

    workers = opt.number("--workers", args.workers, lo=1, hi=64, kind=int)
    config = PaperConfig.protocol(quick=args.quick, seed=_seed(args))
    stages = StageLog(quiet=args.quiet)
    run = RunDirectory(Path(args.out), command="paper", config=config.as_dict(), force=args.force)
    callbacks = {}
    for module, names in (
        ("viz.figures.paper", ("render_figures",)),
        ("viz.figures.extensions", ("render_extension_figures",)),
        ("viz.recordings.trial", ("record_trial",)),
        ("viz.recordings.batch", ("record_closedloop", "record_openloop")),
    ):
        try:
            found = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            stages.warn(f"{module} does not exist yet: skipping {', '.join(names)}")
            continue
        for name in names:
            if hasattr(found, name):
                callbacks[name] = getattr(found, name)
            else:
                stages.warn(f"{module} has no {name} yet: skipping it")
    t0 = time.perf_counter()
    run_paper(config, run, workers=workers, log=stages, drawing=Drawing(**callbacks))
    run.timing("total", time.perf_counter() - t0)
    run.finish()
    stages.note(
        f"wrote {len(run.files) + 1} files to {run.path} in {time.perf_counter() - t0:.1f} s: "
        + ", ".join(["manifest.json", *run.files])
    )
    return 0


# ----------------------------------------------------------------------------- sweep


def _sweep_executor(args):
    import re

    from sim.parallel.sweep import Executor, default_workers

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


def _sweep_columns(sweep) -> list[Column]:
    """The experiment's table columns, after a column for each other varying parameter."""
    if sweep.experiment == "closedloop":
        columns, shown = CLOSEDLOOP_COLUMNS, {"rho", "interface", "alpha", "trials"}
    elif sweep.experiment == "openloop":
        columns, shown = openloop_columns(sweep.points[0].config), {"rho", "interface"}
    else:
        columns, shown = CALIBRATION_COLUMNS, {"rho", "n_cal", "reps"}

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
    from sim.parallel.sweep import default_out, load_sweep, run_sweep

    _format(args)
    executor = _sweep_executor(args)
    chunk = None
    if args.chunk_trials is not None:
        chunk = opt.number("--chunk-trials", args.chunk_trials, lo=1, hi=MAX_TRIALS, kind=int)
    sweep = load_sweep(Path(args.file))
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
    _emit(args, {"config": sweep.resolved, "rows": result.rows}, _sweep_columns(sweep))
    return 0


# ----------------------------------------------------------------------------- audit


def cmd_audit(args) -> int:
    from sim import audit
    from sim.io.rundir import sha256

    _format(args)
    if args.example is not None:
        if args.file is not None:
            raise UsageError("--example: writes a log to PATH; give it without FILE")
        path = audit.write_example_log(Path(args.example), seed=_seed(args), force=args.force)
        log(
            f"audit: wrote the example log {path}; audit it with:\n"
            f"  composim audit {path} --sigmas sigma_p,sigma_v --group-by regime"
        )
        return 0
    if args.file is None:
        raise UsageError("audit needs FILE, a residual log (or --example PATH to write one)")
    config = audit.audit_config(
        file=args.file,
        errors=args.errors,
        estimate=args.estimate,
        truth=args.truth,
        sigmas=args.sigmas,
        horizon=args.horizon,
        weights=args.weights,
        group_by=args.group_by,
        levels=args.levels,
        tolerance=args.tolerance,
        bootstrap=args.bootstrap,
        seed=args.seed,
        drop_missing=args.drop_missing,
    )
    if args.out and audit.file_inside(Path(args.out), Path(args.file)):
        raise UsageError(f"--out: '{args.out}' holds FILE; replacing it would delete the log")
    t0 = time.perf_counter()
    data = audit.load_log(config)
    run = _open_run(args, "audit", config.as_dict())
    result = audit.run_audit(config, data, curves=run is not None)
    elapsed = time.perf_counter() - t0
    log(f"audit: {data.n} rows audited in {elapsed:.2f} s ({config.bootstrap} bootstrap resamples)")
    document = audit.audit_document(config, data, result)
    if args.format == "table":
        sys.stdout.write(audit.audit_table(document))
    else:
        _emit(args, document, [])
    if run is not None:
        from viz.figures.audit import write_audit_figures

        figures = write_audit_figures(run, result, document)
        run.write_text("audit.json", to_json(document))
        run.write_text("audit.csv", to_csv(document["rows"]))
        run.write_text("audit.md", audit.audit_markdown(document, figures))
        run.manifest["input"] = {"file": data.path, "sha256": sha256(Path(data.path))}
        run.timing("audit", elapsed)
        run.finish()
    return 0


# ----------------------------------------------------------------------------- run dirs


def _open_run(args, command: str, config: dict):
    if not getattr(args, "out", None):
        return None
    from sim.io.rundir import RunDirectory

    return RunDirectory(Path(args.out), command=command, config=config, force=args.force)


def _write_summaries(run, rows, columns, extra: str = "") -> None:
    run.write_text("summary.csv", to_csv(rows))
    table = to_table(rows, columns)
    run.write_text(
        "summary.md", f"# composim {run.manifest['command']}\n\n```\n{table}```\n{extra}"
    )


# ----------------------------------------------------------------------------- parser


def _add_interfaces(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--interface",
        default=",".join(PAPER_INTERFACES),
        help="interfaces: " + ", ".join(INTERFACES),
    )


def _add_n_cal(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--n-cal", default="1000", help="calibration samples of empirical (default 1000)"
    )


def _add_max_steps(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--max-steps", default=str(PAPER_SCENARIO.max_steps), help="steps before a timeout"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="composim", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"composim {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("openloop", help="open-loop calibration of the interfaces (paper Sec. IV-A)")
    p.add_argument("--rho", default=PAPER_RHO, help="error correlations (default %(default)s)")
    _add_interfaces(p)
    _add_model(p)
    p.add_argument("--horizon", default="3.0", help="prediction horizons h [s] (default 3.0)")
    p.add_argument("--samples", default="300000", help="held-out samples (default 300000)")
    _add_n_cal(p)
    p.add_argument("--levels", default="0.5,0.8,0.9,0.95", help="nominal coverage levels")
    p.add_argument("--radius", default="0.50", help="conflict radius [m] (default 0.50)")
    p.add_argument("--rrd", help="write the statistics as a Rerun recording")
    _add_common(p)
    p.set_defaults(func=cmd_openloop)

    p = sub.add_parser("calibration", help="finite joint calibration study (paper Sec. IV-C)")
    p.add_argument("--rho", default="-0.9,0.9", help="error correlations (default %(default)s)")
    p.add_argument("--n-cal", default="25,50,100,250,500,1000", help="calibration set sizes")
    p.add_argument("--reps", default="400", help="repetitions (default 400)")
    p.add_argument("--tolerance", default="0.02", help="coverage tolerance (default 0.02)")
    p.add_argument("--test-samples", default="10000", help="test samples per repetition")
    _add_model(p)
    p.add_argument("--horizon", default="3.0", help="prediction horizon h [s] (default 3.0)")
    _add_common(p)
    p.set_defaults(func=cmd_calibration)

    p = sub.add_parser("closedloop", help="closed-loop crossing trials (paper Sec. IV-B)")
    p.add_argument("--rho", default=PAPER_RHO, help="error correlations (default %(default)s)")
    _add_interfaces(p)
    p.add_argument("--alpha", default="0.05", help="risk thresholds (default 0.05)")
    p.add_argument("--trials", default="30000", help="matched trials per condition (default 30000)")
    p.add_argument("--radius", default="0.50", help="conflict radius [m] (default 0.50)")
    p.add_argument("--engine", default="batch", help="batch | pymunk (default batch)")
    _add_max_steps(p)
    _add_n_cal(p)
    p.add_argument("--chunk-trials", default="32768", help="trials per chunk (memory bound)")
    p.add_argument("--rrd", help="write the batch statistics as a Rerun recording")
    p.add_argument("--record-collisions", default="0", help="record the first N collided trials")
    _add_model(p, temporal=True)
    _add_common(p)
    p.set_defaults(func=cmd_closedloop)

    p = sub.add_parser("trial", help="replay one trial by its index, step by step")
    p.add_argument("--rho", default="0.9", help="error correlation (default 0.9)")
    p.add_argument("--interface", default="all", help="an interface, a list, or all")
    p.add_argument("--index", default="0", help="trial index in the batch (default 0)")
    p.add_argument("--trials", default="30000", help="batch size the index belongs to")
    p.add_argument("--alpha", default="0.05", help="risk threshold (default 0.05)")
    p.add_argument("--radius", default="0.50", help="conflict radius [m] (default 0.50)")
    _add_max_steps(p)
    _add_n_cal(p)
    p.add_argument("--rrd", help="write the trial as a Rerun recording")
    p.add_argument("--force", action="store_true", help="replace an existing recording")
    _add_model(p, temporal=True)
    _add_common(p, out=False)
    p.set_defaults(func=cmd_trial)

    p = sub.add_parser("paper", help="everything the paper reports, into --out (run directory)")
    p.add_argument("--out", default="runs/paper", help="run directory (default runs/paper)")
    p.add_argument("--quick", action="store_true", help="10x fewer samples, trials and reps")
    p.add_argument("--force", action="store_true", help="replace an existing run directory")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--seed", default=str(DEFAULT_SEED), help="root seed (default %(default)s)")
    p.add_argument("--workers", default="2", help="worker processes (results do not depend on it)")
    p.set_defaults(func=cmd_paper)

    p = sub.add_parser("sweep", help="a parameter sweep from a sweep file (runs/*.toml)")
    p.add_argument("file", help="sweep file: experiment, [params], [grid], [[zip]]")
    p.add_argument("--executor", default="serial", help="serial | processes | dask; default serial")
    p.add_argument("--scheduler", help="address of a running Dask scheduler, tcp://HOST:PORT")
    p.add_argument("--workers", help="worker processes (default: the usable cores)")
    p.add_argument("--out", help="run directory (default: FILE without .toml, plus -sweep)")
    p.add_argument("--resume", action="store_true", help="finish an interrupted run in --out")
    p.add_argument("--force", action="store_true", help="replace an existing run directory")
    p.add_argument(
        "--chunk-trials", help="closed-loop trials per task (default 32768, or the run's)"
    )
    p.add_argument("--no-trials", action="store_true", help="write no per-trial Parquet parts")
    p.add_argument("--format", default="table", help="table | json | csv (default table)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("audit", help="audit a residual log: does marginal calibration compose?")
    p.add_argument("file", nargs="?", metavar="FILE", help="CSV or Parquet log, a row per sample")
    p.add_argument("--errors", help="error columns (estimate - truth) (default e_p,e_v)")
    p.add_argument("--estimate", help="estimate columns, one per module (with --truth)")
    p.add_argument("--truth", help="truth columns, paired with --estimate")
    p.add_argument("--sigmas", help="per module: a column of reported sigmas, a number, or fit")
    p.add_argument("--horizon", help="two modules: horizons h [s] of e1 + h e2 (default 3.0)")
    p.add_argument(
        "--weights", action="append", help="weights W,W,... of sum w_i e_i; more: ';' or repeat"
    )
    p.add_argument("--group-by", help="audit each value of this column apart (regimes)")
    p.add_argument("--levels", default="0.5,0.8,0.9,0.95", help="nominal coverage levels")
    p.add_argument("--tolerance", default="0.02", help="coverage tolerance (default 0.02)")
    p.add_argument("--bootstrap", default="1000", help="bootstrap resamples (default 1000, 0: off)")
    p.add_argument("--drop-missing", action="store_true", help="drop rows with invalid values")
    p.add_argument("--example", metavar="PATH", help="write a synthetic example log and exit")
    _add_common(p)
    p.set_defaults(func=cmd_audit)

    return parser


def _version() -> str:
    from sim import __version__

    return __version__


PATH_OPTIONS = {"out": "--out", "rrd": "--rrd", "example": "--example", "file": "FILE"}


def _check_paths(args) -> None:
    """Refuse a path that is not UTF-8 (undecodable bytes in argv): Arrow and Rerun cannot
    open it, and it would fail after the work instead of before it."""
    for key, option in PATH_OPTIONS.items():
        value = getattr(args, key, None)
        if value is None:
            continue
        try:
            str(value).encode("utf-8")
        except UnicodeEncodeError:
            shown = str(value).encode("utf-8", "backslashreplace").decode("ascii", "replace")
            raise UsageError(f"{option}: '{shown}' is not a UTF-8 path") from None


def _one_line(message: str) -> str:
    """The message with line breaks and other control characters escaped (a value quoted in
    it may hold them: `--rho=$'1\\n2'`, a name in a sweep file), so it stays one line."""
    import re

    return re.sub(
        r"[\x00-\x1f\x7f-\x9f\u2028\u2029]",
        lambda m: m.group().encode("unicode_escape").decode("ascii"),
        message,
    )


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that the same clean-up runs (exit status 143).

    Temporary files are removed, worker processes are ended, and the run directory's
    manifest keeps "status": "incomplete".
    """


def _on_sigterm(signum, frame):
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `composim` console script; returns the exit status.

    0 on success, 2 on bad input (one line on stderr), 130 on SIGINT, 143 on SIGTERM,
    1 on an internal failure (a bug: with its traceback).
    """
    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread (composim embedded in a program): leave signals
        previous = None
    try:
        return _main(argv)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help(sys.stderr)
            return 2
        _check_paths(args)
        return args.func(args)
    except UsageError as exc:
        print(f"composim: error: {_one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        if isinstance(exc, Terminated):
            print("composim: terminated", file=sys.stderr)
            return 143
        print("composim: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except MemoryError:  # a size the machine cannot hold: say so in one line
        print(
            "composim: error: out of memory; use smaller sizes (--samples, --trials, --reps, "
            "--test-samples, --chunk-trials)",
            file=sys.stderr,
        )
        return 2
    except Exception:  # an internal failure: say so, with the traceback for a bug report
        import traceback

        traceback.print_exc()
        print("composim: internal error (this is a bug; the traceback is above)", file=sys.stderr)
        return 1
