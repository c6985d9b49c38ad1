"""The registry of experiments drives the command line, sweep files and tasks.

A registered experiment gets its subcommand (its options and arguments), its dispatch, and,
when sweeps may run it, its sweep-file keys and its tasks, with no other edit.
"""

from __future__ import annotations

import dataclasses
import json

import pytest

from sim.cli import build_parser
from sim.experiments import registry
from sim.experiments.registry import EXPERIMENTS, Experiment, register, sweepable
from sim.options import read_all
from sim.parallel import sweepfile
from sim.parallel.tasks import Task, check_record, execute_task, splits_trials


def _subcommands() -> dict:
    parser = build_parser()
    return next(a for a in parser._actions if a.dest == "command").choices


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_every_experiment_has_its_subcommand_with_its_options(name):
    experiment = EXPERIMENTS[name]
    sub = _subcommands()[name]
    dests = {a.dest for a in sub._actions}
    assert {o.key for o in experiment.options} <= dests
    assert {a.flag.lstrip("-").replace("-", "_") for a in experiment.arguments} <= dests
    assert callable(registry.resolve(experiment.command))


def test_sweep_files_take_the_sweepable_experiments():
    assert tuple(sweepable()) == sweepfile.EXPERIMENTS
    assert "trial" in EXPERIMENTS and "trial" not in sweepable()
    for name, experiment in sweepable().items():
        assert sweepfile.EXPERIMENT_OPTIONS[name] == (experiment.options, experiment.config_from)


def test_a_name_registered_twice_is_refused():
    with pytest.raises(ValueError, match="already registered"):
        register(EXPERIMENTS["openloop"])


@pytest.fixture
def copy_of_openloop(monkeypatch):
    """A new experiment, `openloop-copy`, registered with the open loop's parts."""
    copy = dataclasses.replace(EXPERIMENTS["openloop"], name="openloop-copy")
    monkeypatch.setitem(EXPERIMENTS, copy.name, copy)
    return copy


def test_a_new_experiment_is_a_command(copy_of_openloop, cli_here):
    """Registered, it is parsed and dispatched: its rows are the open loop's."""
    assert isinstance(copy_of_openloop, Experiment)
    args = ("--samples=2000", "--rho=0.5", "--format=json")
    status, copied, err = cli_here("openloop-copy", *args)
    assert status == 0, err
    status, original, err = cli_here("openloop", *args)
    assert status == 0, err
    assert json.loads(copied)["rows"] == json.loads(original)["rows"]


def test_a_new_sweepable_experiment_runs_as_tasks(copy_of_openloop):
    """Tasks of a registered experiment run its runner and check its rows."""
    texts = {"samples": "2000", "rho": "0.5", "interface": "oracle"}
    config = copy_of_openloop.config_from(read_all(copy_of_openloop.options, texts))
    task = Task(task_id="00000", point=0, experiment="openloop-copy", config=config)
    assert not splits_trials("openloop-copy")
    result = execute_task(task)
    (row,) = result.record["rows"]
    assert row["rho"] == 0.5
    point = sweepfile.GridPoint(index=0, params={"rho": 0.5, "interface": "oracle"}, config=config)
    record = {**result.record, "config_hash": "h"}
    assert check_record(task, point, record, "h") is None
    record["rows"] = [{**row, "coverage": "high"}]
    assert "coverage" in check_record(task, point, record, "h")
