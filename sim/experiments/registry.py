"""The registry of experiments: one entry per experiment, which every front end reads.

An entry names the experiment and where its parts are. The command line builds the
experiment's subcommand from it (name, help, the option table, the arguments beyond the
options, in order) and calls its command; sweep files accept the entries that sweeps may
run, with their option tables and `config_from`, and tasks run them with their runner.
Parts are named as "module:attribute" references or attributes of the entry's module and
imported on use, so that each command loads only its own code.

Registering an experiment is one call of `register` at the end of this module, and no edit
anywhere else: the parser, the dispatch, sweep files and tasks read the registry. Its
module defines `OPTIONS` (its option table) and `config_from(values)` (the config of
checked option values); its command is a function `cmd(args) -> exit status` of the
command line:

    register(Experiment(
        name="scenes",
        help="every built-in scene under every interface",
        module="sim.experiments.scenes",
        command="sim.cli.scenes:cmd_scenes",
        arguments=output_arguments(rrd="write the study as a Rerun recording"),
    ))

An experiment that sweeps may run also sets `sweep=Sweepable(...)`: its runner, whether a
grid point's trials are split into tasks (the closed loop's `run_closedloop(config,
first_trial=, trials=)` and its outcomes) or a grid point is one task whose runner returns
its rows, the check of a row read back, and the columns of its table for people.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType


@dataclass(frozen=True)
class Argument:
    """A command-line argument of an experiment's command beyond its option table.

    Attributes:
        flag: The argument as written (``--record-collisions``).
        help: Its help text, as shown (a default it has is written in it).
        default: Its default text (None: none).
        switch: A flag without a value (True when given).
    """

    flag: str
    help: str
    default: str | None = None
    switch: bool = False


def output_arguments(*, out: bool = True, rrd: str | None = None) -> tuple[Argument, ...]:
    """The output arguments of a command: --format, --rrd (with this help), --out, --force."""
    arguments = [Argument("--format", "table | json | csv (default table)", "table")]
    if rrd:
        arguments.append(Argument("--rrd", rrd))
    if out:
        arguments.append(Argument("--out", "write a run directory here"))
    arguments.append(Argument("--force", "replace an existing output", switch=True))
    return tuple(arguments)


@dataclass(frozen=True)
class Sweepable:
    """How a sweep runs an experiment's grid points.

    Attributes:
        runner: Name of the runner in the experiment's module. Split into trials: it takes
            (config, first_trial=, trials=) and returns a result whose `outcomes` hold one
            `TrialOutcomes`; otherwise it takes the config and returns the point's rows.
        per_trial: A grid point's trials are split into tasks, whose totals add up.
        check_row: Name of a function (config, row) -> why the row cannot be the
            experiment's, or None, in the experiment's module (None: no check of its own).
        columns: "module:attribute" of the table's columns for people: a list, or a
            function of the grid point's config that returns one.
        shown: Parameters the columns already show (no column of their own when varying).
    """

    runner: str
    columns: str
    per_trial: bool = False
    check_row: str | None = None
    shown: tuple[str, ...] = ()


@dataclass(frozen=True)
class Experiment:
    """One experiment as every front end sees it.

    Attributes:
        name: Its command and its name in sweep files.
        help: The command's help, one line.
        module: The module that defines `OPTIONS` and `config_from`.
        command: "module:attribute" of the command-line function (args -> exit status).
        arguments: The command's arguments beyond the options, in order.
        sweep: How sweeps run it (None: sweeps refuse it).
    """

    name: str
    help: str
    module: str
    command: str
    arguments: tuple[Argument, ...] = ()
    sweep: Sweepable | None = None

    def code(self) -> ModuleType:
        """The experiment's module (imported on first use)."""
        return importlib.import_module(self.module)

    @property
    def options(self):
        """The experiment's option table."""
        return self.code().OPTIONS

    @property
    def config_from(self):
        """The config of checked option values: `config_from(values)`."""
        return self.code().config_from

    def runner(self):
        """The sweep's runner of the experiment (see `Sweepable.runner`)."""
        return getattr(self.code(), self.sweep.runner)

    def check_row(self, config, row: dict) -> str | None:
        """Why `row` cannot be a row of this experiment at `config`, or None."""
        if self.sweep is None or self.sweep.check_row is None:
            return None
        return getattr(self.code(), self.sweep.check_row)(config, row)


def resolve(reference: str):
    """The object of a "module:attribute" reference (the module imported on use)."""
    module, _, attribute = reference.partition(":")
    return getattr(importlib.import_module(module), attribute)


EXPERIMENTS: dict[str, Experiment] = {}


def register(experiment: Experiment) -> Experiment:
    """Add an experiment to the registry (a name registered twice is an error)."""
    if experiment.name in EXPERIMENTS:
        raise ValueError(f"experiment '{experiment.name}' is already registered")
    EXPERIMENTS[experiment.name] = experiment
    return experiment


def sweepable() -> dict[str, Experiment]:
    """The experiments that sweeps may run, in registry order."""
    return {name: e for name, e in EXPERIMENTS.items() if e.sweep is not None}


register(
    Experiment(
        name="openloop",
        help="open-loop calibration of the interfaces (paper Sec. IV-A)",
        module="sim.experiments.openloop",
        command="sim.cli.experiments:cmd_openloop",
        arguments=output_arguments(rrd="write the statistics as a Rerun recording"),
        sweep=Sweepable(
            runner="run_openloop",
            check_row="check_row",
            columns="sim.cli.columns:openloop_columns",
            shown=("rho", "interface"),
        ),
    )
)
register(
    Experiment(
        name="calibration",
        help="finite joint calibration study (paper Sec. IV-C)",
        module="sim.experiments.calibration",
        command="sim.cli.experiments:cmd_calibration",
        arguments=output_arguments(),
        sweep=Sweepable(
            runner="run_calibration_study",
            check_row="check_row",
            columns="sim.cli.columns:CALIBRATION_COLUMNS",
            shown=("rho", "n_cal", "reps"),
        ),
    )
)
register(
    Experiment(
        name="closedloop",
        help="closed-loop crossing trials (paper Sec. IV-B)",
        module="sim.experiments.closedloop",
        command="sim.cli.experiments:cmd_closedloop",
        arguments=(
            Argument(
                "--record-collisions",
                "record the first N collided trials of the batch, N in all, in order of rho,"
                " alpha, trial (default 0)",
                "0",
            ),
            Argument(
                "--log-residuals",
                "write the residuals of every trial, step and obstacle to PATH (.csv or "
                ".parquet by its extension) for `composim audit PATH --sigmas sigma_p,sigma_v"
                " --group-by regime`: columns rho, trial, step, obstacle (from 1), regime, "
                "e_p, e_v, sigma_p, sigma_v (along the lane) and, where some obstacle's "
                "across axis has errors, the same four with _across (empty where exact); "
                "for each rho the steps each trial ran under that rho's first interface and "
                "alpha, so audit one rho at a time (or --group-by rho)",
            ),
            *output_arguments(rrd="write the batch statistics as a Rerun recording"),
        ),
        sweep=Sweepable(
            runner="run_closedloop",
            per_trial=True,
            columns="sim.cli.columns:CLOSEDLOOP_COLUMNS",
            shown=("rho", "interface", "alpha", "trials"),
        ),
    )
)
register(
    Experiment(
        name="trial",
        help="replay one trial by its index, step by step",
        module="sim.experiments.trial",
        command="sim.cli.trial:cmd_trial",
        arguments=(
            *output_arguments(out=False, rrd="write the trial as a Rerun recording"),
            Argument(
                "--view",
                "open the recording in the Rerun viewer, listening on 127.0.0.1 only (the "
                "file of --rrd; without --rrd the viewer reads it from its input and no file "
                "is kept)",
                switch=True,
            ),
        ),
    )
)
register(
    Experiment(
        name="scenes",
        help="every scene under every interface, rho and risk combination (SPEC section 10)",
        module="sim.experiments.scenes",
        command="sim.cli.scenes:cmd_scenes",
        arguments=(
            Argument("--workers", "worker processes (default 2)", "2"),
            *output_arguments(),
        ),
    )
)
register(
    Experiment(
        name="pipelines",
        help="scenes under estimator pipelines, closed and open loop (SPEC section 11)",
        module="sim.experiments.pipelines",
        command="sim.cli.pipelines:cmd_pipelines",
        arguments=(
            Argument("--workers", "worker processes; results do not depend on it (default 2)", "2"),
            *output_arguments(),
        ),
    )
)
