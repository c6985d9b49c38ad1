"""Parameter sweeps: a sweep file's grid, its tasks, the executors that run them, resume.

A sweep file (`runs/*.toml`) names an experiment, fixed `[params]`, a `[grid]` of lists and
optional `[[zip]]` groups of lists that vary together. Grid points are the product of the
axes in order: the `[grid]` keys as written, then any list-valued CLI default that the file
leaves unset (e.g. closed-loop `rho`), then the zip groups; the first axis varies slowest.
Every value is checked by the command line's own parsing (`sim.cli`), so a sweep accepts
exactly what `composim <experiment>` accepts, one value per grid point.

A closed-loop grid point is one condition; its trials are split into tasks of at most
`chunk_trials` trials. An open-loop or calibration grid point is one task. A task is a small
frozen dataclass (grid point config, trial range); its result is small: the exact integer
totals of its trials (`ConditionTotals`) or the point's rows, plus the per-trial outcomes
when they are written as a Parquet part. Trials are a pure function of (seed, trial index),
and totals add exactly, so every row is bit-identical across executors, worker counts and
chunk sizes, and equal to the `composim closedloop` row of the same parameters.

Each finished task is persisted atomically (`tasks/<id>.json`, after its part
`trials/part-<id>.parquet`), so `--resume` after a crash recomputes only the missing tasks.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import math
import os
import re
import sys
import threading
import time
import tomllib
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sim.errors import UsageError
from sim.io.rundir import MANIFEST, RunDirectory, atomic_write_bytes, atomic_write_text, to_toml
from sim.model.outcomes import ConditionTotals, TrialOutcomes

EXPERIMENTS = ("openloop", "closedloop", "calibration")
TOP_LEVEL_KEYS = ("experiment", "params", "grid", "zip")
DEFAULT_CHUNK_TRIALS = 32_768  # trials per closed-loop task [trials]
IN_FLIGHT_PER_WORKER = 2  # tasks submitted ahead per worker (bounds driver memory)
MAX_POOL_RESTARTS = 3  # worker-process deaths survived by the processes executor
WORKER_MODULES = (
    "sim.parallel.sweep",
    "sim.engines.batch",
    "sim.experiments.openloop",
    "sim.experiments.calibration",
)  # preloaded

# Parameter kinds: how a TOML value is checked and spelt for the command line's parser.
NUMBER, INTEGER, NAME, LEVELS = "number", "integer", "name", "levels"

# Parameters of each experiment (the CLI options, with underscores), in column order.
PARAMETERS: dict[str, dict[str, str]] = {
    "closedloop": {
        "rho": NUMBER,
        "interface": NAME,
        "alpha": NUMBER,
        "trials": INTEGER,
        "seed": INTEGER,
        "radius": NUMBER,
        "sigma_p": NUMBER,
        "sigma_v": NUMBER,
        "n_cal": INTEGER,
        "max_steps": INTEGER,
        "marginals": NAME,
        "dependence": NAME,
        "temporal_phi": NUMBER,
    },
    "openloop": {
        "rho": NUMBER,
        "interface": NAME,
        "sigma_p": NUMBER,
        "sigma_v": NUMBER,
        "horizon": NUMBER,
        "samples": INTEGER,
        "n_cal": INTEGER,
        "levels": LEVELS,
        "seed": INTEGER,
        "radius": NUMBER,
        "marginals": NAME,
        "dependence": NAME,
    },
    "calibration": {
        "rho": NUMBER,
        "n_cal": INTEGER,
        "reps": INTEGER,
        "tolerance": NUMBER,
        "sigma_p": NUMBER,
        "sigma_v": NUMBER,
        "horizon": NUMBER,
        "test_samples": INTEGER,
        "seed": INTEGER,
        "marginals": NAME,
        "dependence": NAME,
    },
}

# Options the CLI takes as lists: a sweep gives them one value per grid point.
CONDITION_PARAMETERS = {
    "closedloop": ("rho", "interface", "alpha"),
    "openloop": ("rho", "interface", "horizon"),
    "calibration": ("rho", "n_cal"),
}

# Leading columns of a closed-loop trial part (as `composim closedloop`'s trials.parquet).
TRIAL_COLUMNS = (
    "rho",
    "interface",
    "alpha",
    "trial",
    "collided",
    "swept_collided",
    "first_collision_step",
    "stop_steps",
    "completion_time_s",
    "timed_out",
)


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- sweep file


@dataclass(frozen=True)
class GridPoint:
    """One point of the grid: every parameter resolved, and the experiment's config.

    Attributes:
        index: Position in grid order.
        params: Resolved value of every parameter of the experiment, in column order.
        config: The single-condition ClosedLoopConfig, OpenLoopConfig or
            CalibrationStudyConfig that `composim <experiment>` builds from these values.
    """

    index: int
    params: dict
    config: object


@dataclass(frozen=True)
class Sweep:
    """A checked sweep file.

    Attributes:
        path: The sweep file.
        experiment: openloop | closedloop | calibration.
        resolved: The canonical resolved sweep (every default written): experiment, params,
            grid and zip, as a sweep file would state them.
        axes: Keys of each axis, in grid order (a zip group is one axis of several keys).
        points: The grid points, in grid order.
    """

    path: Path
    experiment: str
    resolved: dict
    axes: tuple[tuple[str, ...], ...]
    points: tuple[GridPoint, ...]

    @property
    def varying(self) -> tuple[str, ...]:
        """Keys of every axis with more than one value, in grid order."""
        return tuple(k for keys in self.axes for k in keys)

    def config_hash(self) -> str:
        """sha256 of the resolved sweep and the composim version (what results depend on)."""
        from sim import __version__

        text = json.dumps({"composim": __version__, "sweep": self.resolved}, sort_keys=False)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    def config_toml(self) -> str:
        """The resolved sweep as a sweep file (re-loading it gives the same sweep)."""
        head = {k: self.resolved[k] for k in ("experiment", "params", "grid")}
        text = to_toml(head)
        for group in self.resolved["zip"]:
            text += "\n[[zip]]\n" + to_toml(group)
        return text


@dataclass(frozen=True)
class _Axis:
    keys: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]  # command-line spellings, one tuple per value
    label: str  # where the file sets it, for messages


def load_sweep(path: Path | str) -> Sweep:
    """Read and check a sweep file.

    Raises:
        UsageError: a missing or malformed file, an unknown key, a wrong type, an empty list,
            zip lists of unequal length, a duplicated value, or a value the command line
            would refuse; the message names the file and the key.
    """
    path = Path(path)
    doc = _read_toml(path)
    name = str(path)

    def fail(message: str):
        raise UsageError(f"{name}: {message}")

    unknown = [k for k in doc if k not in TOP_LEVEL_KEYS]
    if unknown:
        fail(f"unknown key '{unknown[0]}'; valid: {', '.join(TOP_LEVEL_KEYS)}")
    experiment = doc.get("experiment")
    if experiment is None:
        fail(f"'experiment' is missing; one of {', '.join(EXPERIMENTS)}")
    if experiment not in EXPERIMENTS:
        fail(f"experiment: {_show(experiment)} is not one of {', '.join(EXPERIMENTS)}")
    kinds = PARAMETERS[experiment]
    params = doc.get("params", {})
    grid = doc.get("grid", {})
    zips = doc.get("zip", [])
    if not isinstance(params, dict):
        fail("params: expected a table [params]")
    if not isinstance(grid, dict):
        fail("grid: expected a table [grid]")
    if not isinstance(zips, list) or not all(isinstance(g, dict) for g in zips):
        fail("zip: expected [[zip]] tables")

    where: dict[str, str] = {}

    def claim(key: str, label: str) -> None:
        if key not in kinds:
            fail(f"unknown key '{label}' for experiment '{experiment}'; valid: {', '.join(kinds)}")
        if key in where:
            fail(f"'{key}' is set twice ({where[key]} and {label})")
        where[key] = label

    fixed: dict[str, str] = {}
    for key, value in params.items():
        claim(key, f"params.{key}")
        fixed[key] = _cli_text(name, f"params.{key}", kinds[key], value)

    axes: list[_Axis] = []
    for key, values in grid.items():
        label = f"grid.{key}"
        claim(key, label)
        texts = [_cli_text(name, label, kinds[key], v) for v in _values(name, label, values)]
        axes.append(_Axis((key,), tuple((t,) for t in texts), label))

    zipped: list[_Axis] = []
    for number, group in enumerate(zips, start=1):
        label = f"zip#{number}"
        if not group:
            fail(f"{label}: the group is empty")
        columns = []
        for key, values in group.items():
            claim(key, f"{label}.{key}")
            columns.append(
                [
                    _cli_text(name, f"{label}.{key}", kinds[key], v)
                    for v in _values(name, f"{label}.{key}", values)
                ]
            )
        lengths = {len(c) for c in columns}
        if len(lengths) > 1:
            sizes = ", ".join(f"{k}: {len(c)}" for k, c in zip(group, columns, strict=True))
            fail(f"{label}: the lists have unequal lengths ({sizes})")
        rows = tuple(zip(*columns, strict=True))
        zipped.append(_Axis(tuple(group), rows, label))

    defaults = _cli_defaults(experiment)
    for key in CONDITION_PARAMETERS[experiment]:
        if key not in where:
            texts = [t.strip() for t in str(defaults[key]).split(",")]
            where[key] = f"{key} (the command line's default)"
            if len(texts) == 1:
                fixed[key] = texts[0]
            else:
                axes.append(_Axis((key,), tuple((t,) for t in texts), where[key]))
    axes += zipped  # zip groups come after the [grid] keys and the defaults

    points = _points(name, experiment, fixed, axes, where)
    resolved = _resolve(experiment, points, axes, name)
    return Sweep(
        path=path,
        experiment=experiment,
        resolved=resolved,
        axes=tuple(a.keys for a in axes if len(a.rows) > 1),
        points=tuple(points),
    )


def _read_toml(path: Path) -> dict:
    if not path.exists():
        raise UsageError(f"sweep file '{path}' does not exist")
    if not path.is_file():
        raise UsageError(f"sweep file '{path}' is not a file")
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{path}: malformed TOML: {exc}") from None
    except UnicodeDecodeError:
        raise UsageError(f"{path}: malformed TOML: the file is not UTF-8 text") from None
    except OSError as exc:
        raise UsageError(f"sweep file '{path}': cannot read it ({exc.strerror})") from None


def _show(value) -> str:
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, bool | int | float):
        return json.dumps(value) if not isinstance(value, float) else repr(value)
    return f"a {type(value).__name__}"


def _values(name: str, label: str, values) -> list:
    if not isinstance(values, list):
        raise UsageError(f"{name}: {label}: expected a list of values, got {_show(values)}")
    if not values:
        raise UsageError(f"{name}: {label}: the list is empty")
    return values


def _cli_text(name: str, label: str, kind: str, value) -> str:
    """Check a TOML value's type and spell it as the command line would read it."""

    def wrong(expected: str):
        hint = " (values that vary go in [grid])" if isinstance(value, list) else ""
        raise UsageError(f"{name}: {label}: expected {expected}, got {_show(value)}{hint}")

    if kind == NUMBER:
        if isinstance(value, bool) or not isinstance(value, int | float):
            wrong("a number")
        return repr(value) if isinstance(value, float) else str(value)
    if kind == INTEGER:
        if isinstance(value, bool) or not isinstance(value, int):
            wrong("an integer")
        return str(value)
    if kind == NAME:
        if not isinstance(value, str):
            wrong("a string")
        if "," in value:
            raise UsageError(
                f"{name}: {label}: '{value}' names more than one value (list them in [grid])"
            )
        return value
    # LEVELS: a list of levels, one level, or the command line's comma-separated spelling
    if isinstance(value, str):
        return value
    if isinstance(value, int | float) and not isinstance(value, bool):
        value = [value]
    ok = isinstance(value, list) and all(
        isinstance(v, str) or (isinstance(v, int | float) and not isinstance(v, bool))
        for v in value
    )
    if not ok:
        raise UsageError(
            f"{name}: {label}: expected a list of levels such as [0.5, 0.95], got {_show(value)}"
        )
    return ",".join(repr(v) if isinstance(v, float) else str(v) for v in value)


_DEFAULTS: dict[str, dict] = {}


def _cli_defaults(experiment: str) -> dict:
    """The command line's default option values (strings) of `experiment`."""
    if experiment not in _DEFAULTS:
        from sim import cli  # the command line's parser is the one source of defaults

        _DEFAULTS[experiment] = vars(cli.build_parser().parse_args([experiment]))
    return _DEFAULTS[experiment]


_OPTION = re.compile(r"^--([a-z0-9-]+): (.*)$", re.DOTALL)


def _configure(name: str, experiment: str, texts: dict[str, str], where: dict[str, str]):
    """Build the experiment's config with the command line's own parsing and checks."""
    from argparse import Namespace

    from sim import cli

    args = Namespace(**{**_cli_defaults(experiment), **texts})
    build = {
        "closedloop": cli.closedloop_config,
        "openloop": cli.openloop_config,
        "calibration": cli.calibration_config,
    }[experiment]
    try:
        return build(args)
    except UsageError as exc:
        match = _OPTION.match(str(exc))
        if match is None:
            raise UsageError(f"{name}: {exc}") from None
        key = match.group(1).replace("-", "_")
        raise UsageError(f"{name}: {where.get(key, key)}: {match.group(2)}") from None


def _points(name, experiment, fixed, axes, where) -> list[GridPoint]:
    points = []
    for combo in itertools.product(*(range(len(a.rows)) for a in axes)):
        texts = dict(fixed)
        for axis, i in zip(axes, combo, strict=True):
            texts.update(zip(axis.keys, axis.rows[i], strict=True))
        config = _configure(name, experiment, texts, where)
        points.append(GridPoint(len(points), _parameters(experiment, config), config))
    return points


def _parameters(experiment: str, c) -> dict:
    """Every parameter of a single-condition config, resolved, in column order."""
    if experiment == "closedloop":
        values = {
            "rho": c.rho,
            "interface": c.interfaces,
            "alpha": c.alpha,
            "trials": c.trials,
            "seed": c.seed,
            "radius": c.radius,
            "sigma_p": c.sigma_p,
            "sigma_v": c.sigma_v,
            "n_cal": c.n_cal,
            "max_steps": c.scenario.max_steps,
            "marginals": c.marginals,
            "dependence": c.dependence,
            "temporal_phi": c.temporal_phi,
        }
    elif experiment == "openloop":
        values = {**asdict(c), "interface": c.interfaces, "levels": list(c.levels)}
    else:
        values = asdict(c)
    return {key: _single(values[key], key, experiment) for key in PARAMETERS[experiment]}


def _single(value, key: str, experiment: str):
    if key in CONDITION_PARAMETERS[experiment]:
        (value,) = value  # one value per grid point (checked by _cli_text for names)
    return value


def _resolve(experiment: str, points: list[GridPoint], axes: list[_Axis], name: str) -> dict:
    """The canonical resolved sweep; refuses an axis that lists a value twice."""
    axis_keys = {k for a in axes if len(a.rows) > 1 for k in a.keys}
    first = points[0].params
    params = {k: v for k, v in first.items() if k not in axis_keys}
    # resolved values of each axis row, read off the points (row-major product)
    stride = 1
    strides = []
    for axis in reversed(axes):
        strides.append(stride)
        stride *= len(axis.rows)
    strides.reverse()
    grid: dict[str, list] = {}
    zips: list[dict[str, list]] = []
    for axis, s in zip(axes, strides, strict=True):
        if len(axis.rows) == 1:
            params.update({k: first[k] for k in axis.keys})
            continue
        rows = [tuple(points[i * s].params[k] for k in axis.keys) for i in range(len(axis.rows))]
        seen: dict[str, int] = {}
        for i, row in enumerate(rows):
            token = json.dumps(row)
            if token in seen:
                shown = ", ".join(_show(v) for v in row)
                raise UsageError(f"{name}: {axis.label}: {shown} is listed more than once")
            seen[token] = i
        columns = {k: [r[j] for r in rows] for j, k in enumerate(axis.keys)}
        if axis.label.startswith("zip#"):
            zips.append(columns)
        else:
            grid.update(columns)
    params = {k: params[k] for k in PARAMETERS[experiment] if k in params}
    return {"experiment": experiment, "params": params, "grid": grid, "zip": zips}


# ----------------------------------------------------------------------------- tasks


@dataclass(frozen=True)
class Task:
    """A unit of work: a grid point and, for the closed loop, a range of its trials.

    Attributes:
        task_id: Zero-padded position in the plan (names the task and part files).
        point: Grid point index.
        experiment: openloop | closedloop | calibration.
        config: The grid point's single-condition config.
        first_trial: First trial index of the range (closed loop).
        trials: Trials in the range (closed loop; 0 for a whole-point task).
        with_trials: Return the per-trial outcomes (for the Parquet part).
    """

    task_id: str
    point: int
    experiment: str
    config: object
    first_trial: int = 0
    trials: int = 0
    with_trials: bool = True


@dataclass(frozen=True)
class TaskResult:
    """What a task sends back: small, JSON-able, plus the outcomes for a part if asked.

    Attributes:
        record: task id, point, trial range, and `totals` (closed loop) or `rows`.
        outcomes: Per-trial outcomes of the range (closed loop with parts), else None.
        version: composim version of the worker that ran it.
    """

    record: dict
    outcomes: TrialOutcomes | None
    version: str


def plan_tasks(sweep: Sweep, chunk_trials: int, with_trials: bool = True) -> list[Task]:
    """Every task of the sweep in grid order (closed-loop points split into chunks)."""
    if chunk_trials < 1:
        raise ValueError("chunk_trials must be at least 1")
    spans: list[tuple[GridPoint, int, int]] = []
    for p in sweep.points:
        if sweep.experiment == "closedloop":
            n = p.config.trials
            spans.extend((p, s, min(chunk_trials, n - s)) for s in range(0, n, chunk_trials))
        else:
            spans.append((p, 0, 0))
    width = max(5, len(str(len(spans) - 1)))
    return [
        Task(
            task_id=f"{i:0{width}d}",
            point=p.index,
            experiment=sweep.experiment,
            config=p.config,
            first_trial=start,
            trials=n,
            with_trials=with_trials and sweep.experiment == "closedloop",
        )
        for i, (p, start, n) in enumerate(spans)
    ]


def execute_task(task: Task) -> TaskResult:
    """Run one task (in any process: it depends on nothing but the task)."""
    from sim import __version__

    record = {
        "task": task.task_id,
        "point": task.point,
        "first_trial": task.first_trial,
        "trials": task.trials,
    }
    c = task.config
    outcomes = None
    if task.experiment == "closedloop":
        from sim.engines.batch import run_batch

        (outcomes,) = run_batch(
            c.conditions(),
            task.trials,
            first_trial=task.first_trial,
            chunk_trials=min(task.trials, DEFAULT_CHUNK_TRIALS),  # worker memory bound
            seed=c.seed,
            sigma_p=c.sigma_p,
            sigma_v=c.sigma_v,
            radius=c.radius,
            n_cal=c.n_cal,
            scenario=c.scenario,
            marginals=c.marginals,
            dependence=c.dependence,
            temporal_phi=c.temporal_phi,
        )
        record["totals"] = asdict(ConditionTotals.of(outcomes))
        if not task.with_trials:
            outcomes = None
    elif task.experiment == "openloop":
        from sim.experiments.openloop import run_openloop

        record["rows"] = run_openloop(c)
    else:
        from sim.experiments.calibration import run_calibration_study

        record["rows"] = run_calibration_study(c)
    return TaskResult(record=record, outcomes=outcomes, version=__version__)


def result_row(sweep: Sweep, point: GridPoint, record_parts: list[dict]) -> dict:
    """The tidy row of a grid point: its parameters, then the experiment's result columns."""
    if sweep.experiment == "closedloop":
        totals = sum((ConditionTotals(**r["totals"]) for r in record_parts), ConditionTotals())
        if totals.trials != point.config.trials:
            raise RuntimeError(f"grid point {point.index}: {totals.trials} trials were summed")
        (condition,) = point.config.conditions()
        result = {
            "rho": condition.rho,
            "interface": condition.interface,
            "alpha": condition.alpha,
            **totals.statistics(point.config.scenario.dt),
        }
    else:
        ((result,),) = (r["rows"] for r in record_parts)
    row = dict(point.params)
    row.update({k: v for k, v in result.items() if k not in row})
    return row


# ----------------------------------------------------------------------------- executors


@dataclass(frozen=True)
class Executor:
    """Where tasks run.

    Attributes:
        kind: serial | processes | dask.
        workers: Worker processes (processes; dask without a scheduler).
        scheduler: Address of a running Dask scheduler (tcp://HOST:PORT), else None.
    """

    kind: str = "serial"
    workers: int = 1
    scheduler: str | None = None

    def describe(self) -> str:
        if self.kind == "serial":
            return "serial"
        if self.scheduler:
            return f"dask at {self.scheduler}"
        return f"{self.kind} x{self.workers}"


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def run_tasks(
    tasks: Iterable[Task],
    executor: Executor,
    on_done: Callable[[Task, TaskResult], None],
    log: Callable[[str], None] = log,
) -> None:
    """Run `tasks` on `executor`, calling `on_done` in this process as each one finishes.

    At most IN_FLIGHT_PER_WORKER tasks per worker are submitted ahead, so the results held
    here stay bounded whatever the sweep's size.
    """
    if executor.kind == "serial":
        for task in tasks:
            on_done(task, execute_task(task))
    elif executor.kind == "processes":
        _run_processes(list(tasks), executor.workers, on_done, log)
    elif executor.kind == "dask":
        _run_dask(iter(tasks), executor, on_done)
    else:
        raise ValueError(f"unknown executor '{executor.kind}'")


def _mp_context():
    import multiprocessing

    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        # workers fork from a server that has numpy, scipy and composim imported already
        ctx.set_forkserver_preload(list(WORKER_MODULES))
        return ctx
    return multiprocessing.get_context("spawn")


def _exit_with_driver(driver_pid: int) -> None:
    """Worker initializer: leave when the driver is gone (e.g. killed with SIGKILL)."""

    def watch() -> None:
        while True:
            time.sleep(1.0)
            try:
                os.kill(driver_pid, 0)
            except ProcessLookupError:
                os._exit(1)
            except PermissionError:  # the pid now belongs to another user's process
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="composim-driver-watch").start()


def _run_processes(tasks: list[Task], workers: int, on_done, log) -> None:
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    queue = deque(tasks)
    limit = IN_FLIGHT_PER_WORKER * workers
    ctx = _mp_context()
    restarts = 0
    while queue:
        broken = False
        pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=ctx,
            initializer=_exit_with_driver,
            initargs=(os.getpid(),),
        )
        running: dict = {}
        try:
            while (queue and not broken) or running:
                while queue and not broken and len(running) < limit:
                    task = queue.popleft()
                    try:
                        running[pool.submit(execute_task, task)] = task
                    except BrokenProcessPool:
                        queue.appendleft(task)
                        broken = True
                if not running:
                    break
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in done:
                    task = running.pop(future)
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        queue.appendleft(task)  # run it again in the next pool
                        broken = True
                        continue
                    on_done(task, result)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        if broken:
            restarts += 1
            if restarts > MAX_POOL_RESTARTS:
                raise RuntimeError(f"worker processes died {restarts} times; giving up")
            log(f"sweep: a worker process died; restarting the pool ({len(queue)} tasks left)")


def start_local_cluster(workers: int):
    """A Dask LocalCluster of `workers` single-threaded processes, on loopback only.

    Scheduler, nannies and workers bind 127.0.0.1; the scheduler's HTTP server (the
    dashboard, which needs bokeh) takes a free port on 127.0.0.1 instead of 8787.
    """
    import multiprocessing

    import dask
    from distributed import LocalCluster

    settings = {
        # Nannies export MALLOC_TRIM_THRESHOLD_=65536 to their workers by default, which
        # turns every large numpy temporary into an mmap/munmap pair: ~1.6x slower batches.
        "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    }
    if "forkserver" in multiprocessing.get_all_start_methods():
        settings["distributed.worker.multiprocessing-method"] = "forkserver"
    with dask.config.set(settings):
        if "forkserver" in settings.values():
            from distributed.utils import get_mp_context

            # workers fork from a server with distributed and composim imported (~1 s each)
            get_mp_context().set_forkserver_preload(["distributed", *WORKER_MODULES])
        return LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
            worker_dashboard_address=None,
        )


def _run_dask(tasks, executor: Executor, on_done) -> None:
    import uuid

    from distributed import Client, as_completed

    cluster = None
    try:
        if executor.scheduler is None:
            cluster = start_local_cluster(executor.workers)
            client = Client(cluster)
        else:
            try:
                client = Client(executor.scheduler, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise UsageError(
                    f"--scheduler: cannot connect to {executor.scheduler} ({exc})"
                ) from None
        try:
            slots = IN_FLIGHT_PER_WORKER * max(1, sum(client.nthreads().values()))
            token = uuid.uuid4().hex[:12]
            pending: dict[str, Task] = {}

            def submit(task: Task):
                key = f"composim-sweep-{token}-{task.task_id}"
                pending[key] = task
                return client.submit(execute_task, task, key=key, pure=False)

            # with_results: results are gathered in the background while on_done writes
            completed = as_completed(
                [submit(t) for t in itertools.islice(tasks, slots)], with_results=True
            )
            for future, result in completed:
                task = pending.pop(future.key)
                future.release()
                on_done(task, result)
                following = next(tasks, None)
                if following is not None:
                    completed.add(submit(following))
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()


# ----------------------------------------------------------------------------- progress


class Progress:
    """Tasks done, trials per second and ETA on stderr.

    A `\\r`-updated line on a terminal; otherwise one line per ~10% of the tasks.
    """

    def __init__(self, total_tasks, total_work, done_tasks, done_work, unit, stream=None):
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.total_tasks, self.total_work = total_tasks, total_work
        self.done_tasks, self.done_work = done_tasks, done_work
        self.unit = unit
        self.session_work = 0
        self.t0 = time.perf_counter()
        self.last_decile = 10 * done_tasks // max(total_tasks, 1)
        self.last_draw = 0.0

    def update(self, work: int) -> None:
        self.done_tasks += 1
        self.done_work += work
        self.session_work += work
        now = time.perf_counter()
        finished = self.done_tasks >= self.total_tasks
        if self.tty:
            if finished or now - self.last_draw >= 0.2:
                self.last_draw = now
                end = "\n" if finished else ""
                print(f"\r{self.line()}\033[K", end=end, file=self.stream, flush=True)
        else:
            decile = 10 * self.done_tasks // max(self.total_tasks, 1)
            if decile > self.last_decile or finished:
                self.last_decile = decile
                print(self.line(), file=self.stream, flush=True)

    def line(self) -> str:
        elapsed = max(time.perf_counter() - self.t0, 1e-9)
        rate = self.session_work / elapsed
        left = self.total_work - self.done_work
        eta = _clock(left / rate) if rate > 0 else "?"
        pct = 100 * self.done_tasks // max(self.total_tasks, 1)
        return (
            f"sweep: {self.done_tasks}/{self.total_tasks} tasks ({pct}%), "
            f"{rate:,.0f} {self.unit}/s, ETA {eta}"
        )


def _clock(seconds: float) -> str:
    s = math.ceil(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


# ----------------------------------------------------------------------------- run directory


def trial_part(sweep: Sweep, task: Task, outcomes: TrialOutcomes):
    """The per-trial Parquet table of a closed-loop task (a part of the sweep's trials)."""
    import pyarrow as pa

    point = sweep.points[task.point]
    n = len(outcomes)

    def constant(key: str, value):
        if isinstance(value, str):
            return pa.DictionaryArray.from_arrays(
                pa.array(np.zeros(n, dtype=np.int32)), pa.array([value])
            )
        if isinstance(value, int):
            return pa.array(np.full(n, value, dtype=np.int64))
        return pa.array(np.full(n, float(value)))

    columns = {
        "rho": constant("rho", point.params["rho"]),
        "interface": constant("interface", point.params["interface"]),
        "alpha": constant("alpha", point.params["alpha"]),
        "trial": pa.array(np.arange(task.first_trial, task.first_trial + n, dtype=np.int64)),
        "collided": outcomes.collided,
        "swept_collided": outcomes.swept_collided,
        "first_collision_step": outcomes.first_collision_step,
        "stop_steps": outcomes.stop_steps,
        "completion_time_s": outcomes.completion_time_s(point.config.scenario.dt),
        "timed_out": outcomes.timed_out,
    }
    for key in sweep.varying:
        if key not in columns:
            columns[key] = constant(key, point.params[key])
    return pa.table(columns)


def parquet_bytes(table) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def results_table(flat_rows: list[dict]):
    """The tidy results as a pyarrow Table (columns in first-seen order, as the CSV)."""
    import pyarrow as pa

    columns: list[str] = []
    for r in flat_rows:
        columns.extend(k for k in r if k not in columns)
    return pa.table({c: pa.array([r.get(c) for r in flat_rows]) for c in columns})


class _ResumedDirectory(RunDirectory):
    """A sweep's run directory opened again for --resume (its manifest read back)."""

    def __init__(self, path: Path):  # deliberately not RunDirectory.__init__: keep the files
        self.path = Path(path)
        self.files = []
        self.manifest = json.loads((self.path / MANIFEST).read_text())


@dataclass(frozen=True)
class SweepOutcome:
    """What `run_sweep` returns: the rows and what was (re)computed."""

    rows: list[dict]
    tasks: int
    reused: int
    seconds: float
    path: Path


def open_run(
    sweep: Sweep,
    out: Path,
    *,
    resume: bool,
    force: bool,
    chunk_trials: int | None,
    no_trials: bool = False,
) -> tuple[RunDirectory, int, bool]:
    """Create the run directory, or reopen it for --resume (same sweep, same version).

    Returns:
        (run directory, chunk_trials in force, whether per-trial parts are written).
    """
    from sim import __version__

    out = Path(out)
    digest = sweep.config_hash()
    if resume and force:
        raise UsageError("--resume and --force exclude each other")
    if out.exists() and not force:
        if not resume:
            raise UsageError(
                f"run directory '{out}' already exists "
                "(use --resume to continue it or --force to replace it)"
            )
        try:
            run = _ResumedDirectory(out)
            manifest = run.manifest
            command = manifest["command"]
        except (OSError, ValueError, KeyError, TypeError):
            raise UsageError(
                f"--resume: '{out}' is not a sweep's run directory (no readable manifest)"
            ) from None
        if command != "sweep" or not isinstance(manifest.get("sweep"), dict):
            raise UsageError(f"--resume: '{out}' holds a '{command}' run, not a sweep")
        stored_hash = manifest["sweep"].get("config_hash", "")
        if manifest.get("version") != __version__:
            raise UsageError(
                f"--resume: '{out}' was written by composim {manifest.get('version')}, "
                f"this is {__version__} (use --force to start over)"
            )
        if stored_hash != digest:
            raise UsageError(
                f"--resume: '{out}' was made from a different sweep (config hash "
                f"{stored_hash[:12]}, {sweep.path} has {digest[:12]}; use --force to start over)"
            )
        stored_chunk = manifest["sweep"]["chunk_trials"]
        if chunk_trials is not None and chunk_trials != stored_chunk:
            raise UsageError(
                f"--chunk-trials: {chunk_trials} differs from the run's {stored_chunk} "
                "(its tasks would not match; omit --chunk-trials to resume)"
            )
        parts = manifest["sweep"].get("trial_parts", True)
        if no_trials and parts:
            raise UsageError("--no-trials: the run being resumed writes per-trial parts")
        manifest["status"] = "incomplete"
        manifest["end_time"] = None
        manifest.setdefault("resumed", []).append({"argv": sys.argv[1:], "time": _now()})
        run._write_manifest()
        return run, stored_chunk, parts
    chunk = DEFAULT_CHUNK_TRIALS if chunk_trials is None else chunk_trials
    head = {k: sweep.resolved[k] for k in ("experiment", "params", "grid")}
    run = RunDirectory(out, command="sweep", config=head, force=force)
    run.write_text("config.toml", sweep.config_toml())
    run.manifest["seed"] = sweep.resolved["params"].get("seed", sweep.resolved["grid"].get("seed"))
    run.manifest["sweep"] = {
        "file": str(sweep.path),
        "config_hash": digest,
        "experiment": sweep.experiment,
        "points": len(sweep.points),
        "chunk_trials": chunk,
        "trial_parts": not no_trials,
    }
    run._write_manifest()
    return run, chunk, not no_trials


def _now() -> str:
    import datetime as _dt

    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _finished_records(run: RunDirectory, tasks: list[Task]) -> dict[str, dict]:
    """Records of the tasks a previous run finished (its task file, and part if needed)."""
    for folder in ("tasks", "trials"):  # temporary files of writes cut short
        for leftover in (run.path / folder).glob(".*.part"):
            with contextlib.suppress(FileNotFoundError):
                leftover.unlink()
    done = {}
    for task in tasks:
        path = run.path / "tasks" / f"{task.task_id}.json"
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        expected = (task.task_id, task.point, task.first_trial, task.trials)
        if tuple(record.get(k) for k in ("task", "point", "first_trial", "trials")) != expected:
            continue
        part = run.path / "trials" / f"part-{task.task_id}.parquet"
        if task.with_trials and not part.is_file():
            continue
        done[task.task_id] = record
    return done


def run_sweep(
    sweep: Sweep,
    out: Path,
    executor: Executor,
    *,
    resume: bool = False,
    force: bool = False,
    chunk_trials: int | None = None,
    no_trials: bool = False,
    log: Callable[[str], None] = log,
) -> SweepOutcome:
    """Run (or resume) a sweep into the run directory `out`; returns its rows in grid order.

    Args:
        chunk_trials: Closed-loop trials per task (default DEFAULT_CHUNK_TRIALS, or on
            resume the run's own).
        no_trials: Write no per-trial parts; tasks then send back only their totals.
    """
    from sim import __version__
    from sim.io.formats import flatten, to_csv

    t0 = time.perf_counter()
    run, chunk, parts = open_run(
        sweep, out, resume=resume, force=force, chunk_trials=chunk_trials, no_trials=no_trials
    )
    tasks = plan_tasks(sweep, chunk, with_trials=parts)
    done = _finished_records(run, tasks) if resume else {}
    records: dict[int, list[dict]] = {p.index: [] for p in sweep.points}
    for task in tasks:
        if task.task_id in done:
            records[task.point].append(done[task.task_id])
    todo = [t for t in tasks if t.task_id not in done]
    closed = sweep.experiment == "closedloop"
    work = (lambda t: t.trials) if closed else (lambda t: 1)
    progress = Progress(
        len(tasks),
        sum(work(t) for t in tasks),
        len(done),
        sum(work(t) for t in tasks if t.task_id in done),
        "trials" if closed else "tasks",
    )
    log(
        f"sweep: {len(sweep.points)} grid points, {len(tasks)} tasks"
        + (f" ({len(done)} already done)" if resume else "")
        + f", executor {executor.describe()}, into {run.path}"
    )
    run.manifest["sweep"]["executor"] = executor.describe()
    run._write_manifest()

    def on_done(task: Task, result: TaskResult) -> None:
        if result.version != __version__:
            raise RuntimeError(
                f"a worker runs composim {result.version}, this driver {__version__}: "
                "results would not be comparable"
            )
        if result.outcomes is not None:
            table = trial_part(sweep, task, result.outcomes)
            atomic_write_bytes(
                run.path / "trials" / f"part-{task.task_id}.parquet", parquet_bytes(table)
            )
        text = json.dumps(result.record)
        atomic_write_text(run.path / "tasks" / f"{task.task_id}.json", text)
        # keep what was written, so a fresh and a resumed run aggregate the same values
        records[task.point].append(json.loads(text))
        progress.update(work(task))

    try:
        if todo:
            run_tasks(todo, executor, on_done, log)
    except UsageError:
        raise
    except BaseException:  # a failure or an interrupt: what is finished stays finished
        log(f"sweep: stopped; {run.path} keeps the finished tasks (rerun with --resume)")
        raise

    rows = [result_row(sweep, p, records[p.index]) for p in sweep.points]
    run.write_text("results.csv", to_csv(rows))
    run.write_bytes("results.parquet", parquet_bytes(results_table([flatten(r) for r in rows])))
    run.files = ["config.toml", "results.csv", "results.parquet"]
    if any(t.with_trials for t in tasks):
        run.files += [f"trials/part-{t.task_id}.parquet" for t in tasks]
    elapsed = time.perf_counter() - t0
    resumed = len(run.manifest.get("resumed", []))
    run.timing(f"sweep_resumed_{resumed}" if resumed else "sweep", elapsed)
    run.finish()
    return SweepOutcome(rows, len(tasks), len(done), elapsed, run.path)


def default_out(sweep_file: Path) -> Path:
    """Default run directory of a sweep file: runs/paper.toml -> runs/paper-sweep."""
    sweep_file = Path(sweep_file)
    return sweep_file.with_name(f"{sweep_file.stem}-sweep")


def read_part_tables(path: Path):
    """All trial parts of a sweep's run directory as one pyarrow Table (in task order)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = sorted((Path(path) / "trials").glob("part-*.parquet"))
    return pa.concat_tables([pq.read_table(p) for p in parts])
