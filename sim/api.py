"""composim's public Python API: configure, run, replay and record closed-loop experiments.

Public are exactly the names in `__all__`: `configure`, `run`, `replay`, `record`,
`interfaces`, `planners`, `scenes`, and the values they return or raise (`Experiment`,
`Result`, `Replay`, `OptionError`). Everything else in composim (every other module,
class and function, including the attributes of these classes whose names begin with an
underscore) is internal and may change without notice.

A notebook uses it like this::

    import sim.api as composim

    exp = composim.configure(rho=[-0.9, 0.9], interface=["independence", "oracle"],
                             trials=5000)
    result = composim.run(exp)               # result.rows: a pyarrow.Table
    trial = composim.replay(exp, 17, interface="independence", rho=0.9)
    composim.record(exp, 17, "trial17.rrd")   # open it with `rerun trial17.rrd`

The module is thin: options are read by the command line's own option tables
(`composim closedloop`), batches are run by the closed-loop experiment (in worker
processes or on Dask through the sweep's executors), trials are replayed as
`composim trial` replays them and recorded as `composim trial --rrd` records them. So a
value the command line refuses is refused here with the same one-line message, and the
same options give the same rows as `composim closedloop --format json`.

Importing this module is cheap: NumPy, SciPy and pyarrow load on the first call, pymunk
on the first replay, Dask with the Dask executor, and Rerun only inside `record`.

Units: positions [m], speeds [m/s], times [s], correlations and risks unitless;
`sigma_p` [m], `sigma_v` [m/s], `radius` [m].
"""

from __future__ import annotations

import difflib
import math
import numbers
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sim.errors import UsageError, shown

if TYPE_CHECKING:  # pragma: no cover
    import pyarrow as pa

    from sim.experiments.closedloop import ClosedLoopConfig, ClosedLoopResult

__all__ = [
    "Experiment",
    "OptionError",
    "Replay",
    "Result",
    "configure",
    "interfaces",
    "planners",
    "record",
    "replay",
    "run",
    "scenes",
]

ENGINES = ("batch", "pymunk")
EXECUTORS = ("serial", "processes", "dask")
_RUN_KEYS = ("engine",)  # closedloop options that `run` takes, not `configure`
_ALIASES = {"interfaces": "interface"}  # the config's field name for the option's key
_MAX_WORKERS = 4096  # as `composim sweep --workers`
_RRD_SIGNATURE = b"RRF2"  # the first bytes of a Rerun recording (sim.cli.common's)


class OptionError(ValueError, UsageError):
    """A value composim refuses: the message is the command line's one line.

    A `ValueError` (and composim's `UsageError`): ``str(error)`` is what
    ``composim closedloop`` prints after ``composim: error:`` for the same option.
    """


def _refused(exc: Exception) -> OptionError:
    return OptionError(shown(str(exc)))


@dataclass(frozen=True)
class Experiment:
    """A closed-loop experiment (SPEC section 4): conditions rho x interface x alpha,
    each on the same matched trials. Made by `configure`; a frozen, hashable value.

    Attributes:
        config: The resolved configuration as a dict of plain values, every default
            written (`rho`, `interfaces`, `alpha` tuples; `trials`, `seed`; `radius` [m],
            `sigma_p` [m], `sigma_v` [m/s]; `scenario` with `dt` [s] and `max_steps`;
            `scene` "" for SPEC section 4's crossing, else the scene's description).
            A fresh copy on every access.
    """

    _config: ClosedLoopConfig = field(repr=False)

    @property
    def config(self) -> dict[str, Any]:
        c = self._config
        d = c.as_dict()
        for f in fields(c):  # as_dict leaves out the scene keys without a scene, and the
            d.setdefault(f.name, getattr(c, f.name))  # planner when it is the default
        return d

    @property
    def conditions(self) -> list[tuple[float, str, float]]:
        """(rho, interface, alpha) of every condition, in the rows' order."""
        return [(c.rho, c.interface, c.alpha) for c in self._config.conditions()]

    def __repr__(self) -> str:
        from planners.base import DEFAULT_PLANNER

        c = self._config
        scene = f", scene={c.scene!r}" if c.scene else ""
        planner = f", planner={c.planner!r}" if c.planner != DEFAULT_PLANNER else ""
        return (
            f"Experiment(rho={list(c.rho)}, interfaces={list(c.interfaces)}, "
            f"alpha={list(c.alpha)}, trials={c.trials}, seed={c.seed}{scene}{planner})"
        )


@dataclass(frozen=True)
class Result:
    """The results of `run`.

    Attributes:
        experiment: What was run.
        engine: "batch" or "pymunk".
        rows: One row per condition, the rows of ``composim closedloop --format json``
            (rho, interface, alpha, trials, collisions, collisions_per_10k [per 10,000
            trials] and its standard error, swept collisions likewise, mean_stop_steps
            [steps], mean_completion_time_s [s], timeouts, ...). Not-a-number stays NaN
            here (JSON writes it null).
        outcomes: One row per trial x condition, as ``trials.parquet`` of a run directory
            holds: rho, interface, alpha, trial (index), collided, swept_collided,
            first_collision_step (-1: none), stop_steps [steps], completion_time_s [s],
            timed_out.
    """

    experiment: Experiment
    engine: str
    rows: pa.Table = field(repr=False)
    outcomes: pa.Table = field(repr=False)

    def to_dicts(self) -> list[dict[str, Any]]:
        """The rows as a list of dicts (one per condition)."""
        return self.rows.to_pylist()

    def __repr__(self) -> str:
        return (
            f"Result({self.experiment!r}, engine={self.engine!r}, "
            f"rows={self.rows.num_rows}, outcomes={self.outcomes.num_rows})"
        )


@dataclass(frozen=True)
class Replay:
    """One trial under one condition, step by step, as ``composim trial`` computes it
    (in the pymunk world, the reference engine, which the batch agrees with bit for bit).

    Attributes:
        trial: The trial's index in the batch.
        rho: Error correlation.
        interface: The uncertainty interface's name.
        alpha: Risk threshold.
        world: The trial's draws: without a scene ``obstacle_y0`` [m] and
            ``obstacle_speed`` [m/s]; with one, each obstacle's ``start_offset`` [m] and
            ``speed`` [m/s].
        steps: One row per step (the rows of ``composim trial --format json``): step, t
            [s], positions [m] at the start of the step and after its move, errors e_p [m]
            and e_v [m/s], the published estimates, tau [s], the prediction's mean and std
            [m], the risk q, go, collided, swept_collided, ...; with a scene, the robot's
            arc length u [m] and a list of per-obstacle structs.
        outcome: The trial's outcome: collided, swept_collided, first_collision_step (-1:
            none), stop_steps [steps], completion_time_s [s], timed_out (with a scene also
            first_obstacle_hit and obstacles_hit).
        config: The trial's resolved configuration (plain values).
    """

    trial: int
    rho: float
    interface: str
    alpha: float
    world: dict[str, Any]
    steps: pa.Table = field(repr=False)
    outcome: dict[str, Any]
    config: dict[str, Any] = field(repr=False)


# --- configure ---------------------------------------------------------------------------


def _text(option, value) -> str:
    """A Python value of an option as the command line spells it (lists comma-separated);
    the option's own reading then checks it."""

    def one(v) -> str:
        if isinstance(v, bool):
            return str(v)  # refused by the option: not a number (nor a known name)
        if isinstance(v, numbers.Integral):
            return str(int(v))
        if isinstance(v, numbers.Real):
            return repr(float(v))
        if isinstance(v, os.PathLike):
            return os.fspath(v)
        return str(v)

    if isinstance(value, str):
        return value
    if isinstance(value, Sequence | set | frozenset):
        if not option.many:
            raise OptionError(f"{option.flag}: takes a single value, not {value!r}")
        return ",".join(one(v) for v in value)
    return one(value)


def _closedloop_options() -> dict:
    from sim.experiments import closedloop

    return {o.key: o for o in closedloop.OPTIONS if o.key not in _RUN_KEYS}


def configure(**options) -> Experiment:
    """A closed-loop experiment from the options of ``composim closedloop``.

    Options are keywords with the command line's names (``sigma_p`` for ``--sigma-p``),
    given as Python values (a float or int, a list or tuple of them, a name as a str, a
    list of names) or as the command line's text (``rho="-0.9,0,0.9"``). An option left
    out, or given as None, takes its default. ``interfaces`` is accepted for ``interface``.

    Args:
        rho: Error correlations between the position and velocity errors (list; unitless,
            [-1, 1]).
        interface: Uncertainty interfaces (list of names; "paper", "all"; see
            `interfaces()`).
        alpha: Risk thresholds (list, in (0, 1)).
        trials: Matched trials per condition.
        seed: Root seed.
        radius: Conflict radius [m].
        sigma_p: Position error standard deviation [m].
        sigma_v: Velocity error standard deviation [m/s].
        n_cal: Calibration samples of the empirical interface.
        max_steps: Steps before a timeout (each step `dt` = 0.2 s).
        marginals, dependence, temporal_phi: The error law's marginals, copula and AR(1)
            coefficient across steps.
        scene: A scene's name (see `scenes()`) or a scene file's path; "" for SPEC
            section 4's crossing.
        combine: With a scene, how per-obstacle risks combine (product | union | max).
        chunk_trials: Trials per chunk (memory only; results do not depend on it).
        planner: The planner that decides each step (see `planners()`; default
            "go-stop"; another runs the crossing through the scene engine).
        **options: Any other option of ``composim closedloop --help`` but ``--engine``
            (give it to `run`) and the output options (``--out``, ``--rrd``, ...).

    Returns:
        The experiment, every option checked and resolved.

    Raises:
        OptionError: (a ValueError) a value the command line refuses, with its one-line
            message; an unknown keyword, naming the valid ones.
    """
    table = _closedloop_options()
    valid = sorted([*table, *_ALIASES])
    texts: dict[str, str] = {}
    try:
        for name, value in options.items():
            key = _ALIASES.get(name, name)
            if key in _RUN_KEYS:
                raise OptionError(f"{name}: give it to run(experiment, {name}=...)")
            if key not in table:
                close = difflib.get_close_matches(name, valid, n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else ""
                raise OptionError(
                    f"unknown option '{shown(name)}'{hint}; valid: {', '.join(valid)}"
                )
            if key in texts:
                raise OptionError(f"{name}: given twice (as '{key}' and as an alias)")
            if value is not None:
                texts[key] = _text(table[key], value)
        from sim.experiments import closedloop
        from sim.options import read_all

        values = read_all(closedloop.OPTIONS, texts)
        return Experiment(closedloop.config_from(values))
    except OptionError:
        raise
    except UsageError as exc:
        raise _refused(exc) from None


def _config(experiment) -> ClosedLoopConfig:
    if not isinstance(experiment, Experiment):
        raise TypeError(f"expected an Experiment (from configure), got {type(experiment)!r}")
    return experiment._config


# --- run ---------------------------------------------------------------------------------


def _executor(kind: str, workers):
    from sim.parallel.executors import Executor, default_workers

    if kind not in EXECUTORS:
        raise OptionError(f"executor: '{shown(kind)}' is not one of {', '.join(EXECUTORS)}")
    if kind == "serial":
        if workers is not None:
            raise OptionError("workers: needs executor='processes' or 'dask'")
        return Executor("serial", 1)
    if workers is None:
        return Executor(kind, default_workers())
    if (
        isinstance(workers, bool)
        or not isinstance(workers, numbers.Integral)
        or not 1 <= workers <= _MAX_WORKERS
    ):
        raise OptionError(f"workers: {workers!r} is not an integer in [1, {_MAX_WORKERS}]")
    return Executor(kind, int(workers))


def _log(message: str) -> None:
    print(shown(message), file=sys.stderr, flush=True)


def _run_on(config: ClosedLoopConfig, executor) -> ClosedLoopResult:
    """The batch as tasks of one condition and a range of trials each, on `executor`
    (the sweep's executors: worker processes or Dask); trials are a pure function of
    (seed, index, condition), so the outcomes equal those of one serial run."""
    from sim.experiments.closedloop import ClosedLoopResult
    from sim.model.outcomes import TrialOutcomes
    from sim.parallel.executors import run_tasks
    from sim.parallel.tasks import Task

    conditions = config.conditions()
    n = config.trials
    chunk = min(config.chunk_trials, max(1, math.ceil(n / max(1, executor.workers))))
    tasks = []
    for point, c in enumerate(conditions):
        single = replace(config, rho=(c.rho,), interfaces=(c.interface,), alpha=(c.alpha,))
        for start in range(0, n, chunk):
            tasks.append(
                Task(
                    task_id=f"{len(tasks):05d}",
                    point=point,
                    experiment="closedloop",
                    config=single,
                    first_trial=start,
                    trials=min(chunk, n - start),
                    with_trials=True,
                )
            )
    parts: dict[int, list] = {i: [] for i in range(len(conditions))}

    def on_done(task, result) -> None:
        parts[task.point].append((task.first_trial, result.outcomes))

    run_tasks(tasks, executor, on_done, log=_log)
    outcomes = [
        TrialOutcomes.concatenate([o for _, o in sorted(parts[i], key=lambda p: p[0])])
        for i in range(len(conditions))
    ]
    return ClosedLoopResult(conditions, outcomes)


def run(
    experiment: Experiment,
    *,
    engine: str = "batch",
    executor: str = "serial",
    workers: int | None = None,
) -> Result:
    """Run every condition of the experiment on the same matched trials.

    The rows are those of ``composim closedloop --format json`` for the same options, and
    they and the outcomes are identical, bit for bit, whatever the engine, executor and
    number of workers (SPEC section 6).

    On the "processes" executor a script (not a notebook) must guard its entry point with
    ``if __name__ == "__main__":``, as multiprocessing requires.

    Args:
        experiment: From `configure`.
        engine: "batch" (vectorised NumPy) or "pymunk" (the physics world, slower).
        executor: "serial" (this process), "processes" (worker processes) or "dask" (a
            local Dask cluster started for the run).
        workers: Worker processes for "processes" and "dask" (default: the CPUs this
            process may use); not with "serial".

    Returns:
        The `Result`: `rows` per condition and `outcomes` per trial x condition.

    Raises:
        OptionError: (a ValueError) an unknown engine or executor, or workers that do not
            fit the executor.
        estimators.registry.PluginError: (a ValueError) a plug-in's interface or planner
            gave a bad value or raised at a step; the message names it and the step.
    """
    from sim.experiments import closedloop

    config = _config(experiment)
    if engine not in ENGINES:
        raise OptionError(f"engine: '{shown(engine)}' is not one of {', '.join(ENGINES)}")
    chosen = _executor(executor, workers)
    config = replace(config, engine=engine)
    if chosen.kind == "serial":
        result = closedloop.run_closedloop(config)
    else:
        result = _run_on(config, chosen)
    import pyarrow as pa

    rows = pa.Table.from_pylist(closedloop.closedloop_rows(config, result))
    return Result(experiment, engine, rows, closedloop.trials_table(config, result))


# --- replay and record -------------------------------------------------------------------


def _one(table, key: str, value):
    """A value of the trial command's option `key`, checked as the command line does."""
    option = table[key]
    try:
        return option.read(_text(option, value))
    except UsageError as exc:
        raise _refused(exc) from None


def _trial_replay(experiment, trial: int, names, rho, alpha):
    """The internal replay of trial `trial` at (rho, alpha) under the interfaces `names`
    (default: every interface of the experiment), as `composim trial` computes it."""
    from sim.experiments import trial as trials

    config = _config(experiment)
    table = {o.key: o for o in trials.OPTIONS}
    if isinstance(trial, bool) or not isinstance(trial, numbers.Integral):
        raise OptionError(f"--index: {trial!r} is not an integer")
    if not 0 <= trial < config.trials:
        raise OptionError(f"--index: {trial} is outside [0, {config.trials}) (the batch's trials)")
    rho = config.rho[0] if rho is None else _one(table, "rho", rho)
    if isinstance(rho, tuple):
        if len(rho) != 1:
            raise OptionError("--rho: trial takes a single value")
        (rho,) = rho
    alpha = config.alpha[0] if alpha is None else _one(table, "alpha", alpha)
    interfaces = config.interfaces if names is None else _one(table, "interface", names)
    base = replace(
        trials.TrialConfig.of_closedloop(config, rho=rho, alpha=alpha, index=int(trial)),
        interfaces=tuple(interfaces),
    )
    if not config.on_scene_engine:
        return trials.replay_trial(base)
    from sim.experiments.scene_trial import SceneTrialConfig, replay_scene_trial

    shared = {k: getattr(base, k) for k in trials.TrialConfig.__dataclass_fields__}
    own = {k: getattr(config, k) for k in ("scene", "combine", "planner")}
    return replay_scene_trial(SceneTrialConfig(**shared, **own))


def replay(
    experiment: Experiment,
    trial: int,
    *,
    interface: str | None = None,
    rho: float | None = None,
    alpha: float | None = None,
) -> Replay:
    """Trial `trial` of the experiment's batch under one condition, step by step.

    The same computation as ``composim trial --index TRIAL``: its outcome equals that
    trial's row of ``run(experiment).outcomes`` for the condition.

    Args:
        experiment: From `configure`.
        trial: The trial's index in the batch, in [0, trials).
        interface: One interface's name (default: the experiment's first).
        rho: The error correlation (default: the experiment's first) [unitless].
        alpha: The risk threshold (default: the experiment's first).

    Returns:
        The `Replay`: `steps` (a pyarrow.Table, one row per step) and `outcome`.

    Raises:
        OptionError: (a ValueError) a trial index outside the batch, more than one
            interface or rho, or a value the command line refuses.
    """
    import pyarrow as pa

    config = _config(experiment)
    name = config.interfaces[0] if interface is None else interface
    if not isinstance(name, str) or "," in name:
        raise OptionError(f"--interface: replay takes one interface, not {name!r}")
    r = _trial_replay(experiment, trial, name, rho, alpha)
    ((name, one_run),) = r.runs.items()
    if config.on_scene_engine:
        from sim.experiments.scene_trial import step_row

        steps = [step_row(s) for s in one_run.steps]
        outcome = r.outcomes()[name]
        world = {"start_offset": list(r.start_offset), "speed": list(r.speed)}
        described = r.config.as_dict()
    else:
        from dataclasses import asdict

        from sim.experiments.closedloop import outcome_dict

        steps = [asdict(s) for s in one_run.steps]
        outcome = outcome_dict(one_run.outcome, 0, r.scenario.dt)
        world = {"obstacle_y0": r.obstacle_y0, "obstacle_speed": r.obstacle_speed}
        described = asdict(r.config)
    return Replay(
        trial=int(trial),
        rho=r.config.rho,
        interface=name,
        alpha=r.config.alpha,
        world=world,
        steps=pa.Table.from_pylist(steps),
        outcome=outcome,
        config=described,
    )


def _check_recording_path(path: Path, force: bool) -> None:
    """Refuse a path `composim trial --rrd` would refuse; an existing one without force."""
    from sim.io.ownership import check_output_file

    try:  # links, devices, files composim did not write, unwritable places: always refused
        check_output_file(
            path, force=True, what="recording", option="path", signature=_RRD_SIGNATURE
        )
    except UsageError as exc:
        raise _refused(exc) from None
    if not force and os.path.lexists(path):
        raise OptionError(
            f"recording '{shown(path)}' already exists (pass force=True to replace it)"
        )


def record(
    experiment: Experiment,
    trial: int,
    path: str | os.PathLike,
    *,
    interface: str | Sequence[str] | None = None,
    rho: float | None = None,
    alpha: float | None = None,
    force: bool = False,
) -> Path:
    """Write trial `trial` as a Rerun recording (.rrd), as ``composim trial --rrd`` does:
    the matched world under each interface, step by step. Open it with ``rerun PATH``.

    Args:
        experiment: From `configure`.
        trial: The trial's index in the batch, in [0, trials).
        path: The .rrd file to write (atomically; missing folders are made).
        interface: An interface's name or a list of them (default: every interface of
            the experiment, in one recording).
        rho: The error correlation (default: the experiment's first) [unitless].
        alpha: The risk threshold (default: the experiment's first).
        force: Replace an existing recording. A file composim did not write (one that is
            not a Rerun recording), a link or a device is never replaced.

    Returns:
        The path written.

    Raises:
        OptionError: (a ValueError) an existing path without force, a path that may not
            be written, or a value the command line refuses.
    """
    target = Path(os.fspath(path))
    _check_recording_path(target, force)
    r = _trial_replay(experiment, trial, interface, rho, alpha)
    if _config(experiment).on_scene_engine:
        from viz.recordings.scene_trial import record_scene_trial as write
    else:
        from viz.recordings.trial import record_trial as write
    write(target, r)
    return target


# --- registries --------------------------------------------------------------------------


def interfaces() -> tuple[str, ...]:
    """The names of the registered uncertainty interfaces, plug-ins included
    (a parameterised one with its placeholder: ``budget:RB``)."""
    from estimators.interfaces import available_interfaces

    return tuple(available_interfaces())


def planners() -> tuple[str, ...]:
    """The names of the registered planners, built-ins first, plug-ins included."""
    from planners.base import available_planners

    return tuple(available_planners())


def scenes() -> tuple[str, ...]:
    """The names `configure(scene=...)` takes besides a file's path: the scenes (built-in,
    then the installed plug-ins'), then the pipeline scenes (the examples of SPEC section
    11, then the plug-ins')."""
    from sim.model.scenefile import pipeline_scene_names, scene_names

    return (*scene_names(), *pipeline_scene_names())
