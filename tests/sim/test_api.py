"""sim.api, the public Python API: validation as the command line's, the same rows as
`composim closedloop --format json`, the same results on every executor, replays equal to
the batch's trials, recordings, and an import that loads nothing heavy.

The Dask test is marked `dask` (a local cluster, a few seconds).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import sim.api as api
from sim.cli import main
from sim.io.formats import to_json

OPTIONS = dict(rho=[-0.9, 0.9], interface=["independence", "oracle"], trials=2000)
CLI_OPTIONS = ["--rho=-0.9,0.9", "--interface=independence,oracle", "--trials=2000"]


@pytest.fixture(scope="module")
def experiment():
    return api.configure(**OPTIONS)


@pytest.fixture(scope="module")
def serial(experiment):
    return api.run(experiment)


def cli_error(capsys, args: list[str]) -> str:
    """The one line `composim closedloop ARGS` writes on bad input, without its prefix."""
    assert main(["closedloop", *args]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("composim: error: "), lines
    return lines[0].removeprefix("composim: error: ")


@pytest.mark.parametrize(
    ("options", "args"),
    [
        (dict(rho=2.0), ["--rho=2.0"]),
        (dict(rho="0.5,x"), ["--rho=0.5,x"]),
        (dict(rho=[0.5, 0.5]), ["--rho=0.5,0.5"]),
        (dict(interface="nope"), ["--interface=nope"]),
        (dict(interface=["oracle", "orcale"]), ["--interface=oracle,orcale"]),
        (dict(alpha=0.0), ["--alpha=0.0"]),
        (dict(trials=0), ["--trials=0"]),
        (dict(planner="nope"), ["--planner=nope"]),
        (dict(scene="no-such-scene"), ["--scene=no-such-scene"]),
    ],
)
def test_configure_refuses_what_the_cli_refuses_with_its_line(capsys, options, args):
    with pytest.raises(ValueError) as info:
        api.configure(**options)
    assert isinstance(info.value, api.OptionError)
    message = str(info.value)
    assert "\n" not in message
    assert message == cli_error(capsys, args)


def test_configure_names_the_valid_options_of_an_unknown_one():
    with pytest.raises(ValueError, match=r"unknown option 'rhoo' \(did you mean 'rho'\?\)") as info:
        api.configure(rhoo=0.5)
    valid = str(info.value).partition("valid: ")[2].split(", ")
    assert {"rho", "interface", "alpha", "trials", "seed", "scene", "planner"} <= set(valid)
    assert "engine" not in valid  # given to run()
    with pytest.raises(ValueError, match=r"engine: give it to run"):
        api.configure(engine="pymunk")
    with pytest.raises(ValueError, match=r"--trials: '2000.0' is not an integer"):
        api.configure(trials=2000.0)
    with pytest.raises(ValueError, match=r"--seed: takes a single value"):
        api.configure(seed=[1, 2])


def test_configure_takes_python_values_or_the_cli_text(experiment):
    assert api.configure(rho="-0.9,0.9", interfaces="independence,oracle", trials="2000") == (
        experiment
    )
    assert api.configure(**OPTIONS, scene=None) == experiment  # None: the default
    config = experiment.config
    assert config["rho"] == (-0.9, 0.9) and config["interfaces"] == ("independence", "oracle")
    # every default is written, the keys as_dict leaves out included
    for key in ("alpha", "seed", "radius", "sigma_p", "sigma_v", "scenario", "scene", "planner"):
        assert key in config, key
    assert config["planner"] == "go-stop" and config["scene"] == ""
    config["rho"] = "changed"  # a copy: the experiment is a value
    assert experiment.config["rho"] == (-0.9, 0.9)
    assert experiment.conditions[0] == (-0.9, "independence", 0.05)


def test_run_rows_are_the_cli_json_rows(capsys, serial):
    assert main(["closedloop", *CLI_OPTIONS, "--format", "json"]) == 0
    document = json.loads(capsys.readouterr().out)
    ours = json.loads(to_json({"rows": serial.to_dicts()}))["rows"]
    assert ours == document["rows"]
    assert serial.rows.num_rows == 4 and serial.rows.column_names[:3] == [
        "rho",
        "interface",
        "alpha",
    ]
    assert serial.outcomes.num_rows == 4 * 2000
    assert sum(serial.outcomes.column("collided").to_pylist()) == sum(
        r["collisions"] for r in document["rows"]
    )


def test_run_refuses_unknown_engines_executors_and_workers(experiment):
    with pytest.raises(ValueError, match=r"engine: 'physx' is not one of batch, pymunk"):
        api.run(experiment, engine="physx")
    with pytest.raises(ValueError, match=r"executor: 'threads' is not one of serial"):
        api.run(experiment, executor="threads")
    with pytest.raises(ValueError, match=r"workers: needs executor"):
        api.run(experiment, workers=2)
    with pytest.raises(ValueError, match=r"workers: 0 is not an integer"):
        api.run(experiment, executor="processes", workers=0)


def test_processes_give_the_serial_rows_and_outcomes(serial, experiment):
    parallel = api.run(experiment, executor="processes", workers=2)
    assert parallel.rows.equals(serial.rows)
    assert parallel.outcomes.equals(serial.outcomes)


@pytest.mark.dask
def test_dask_gives_the_serial_rows_and_outcomes(serial, experiment):
    on_dask = api.run(experiment, executor="dask", workers=2)
    assert on_dask.rows.equals(serial.rows)
    assert on_dask.outcomes.equals(serial.outcomes)


def test_the_pymunk_engine_gives_the_batch_outcomes():
    experiment = api.configure(rho=0.9, interface="independence", trials=60)
    world = api.run(experiment, engine="pymunk")
    assert world.engine == "pymunk"
    assert world.outcomes.equals(api.run(experiment).outcomes)


def batch_outcome(result, rho, interface, alpha, trial) -> dict:
    rows = [
        r
        for r in result.outcomes.to_pylist()
        if (r["rho"], r["interface"], r["alpha"], r["trial"]) == (rho, interface, alpha, trial)
    ]
    assert len(rows) == 1
    return {k: v for k, v in rows[0].items() if k not in ("rho", "interface", "alpha", "trial")}


def test_replay_equals_the_batch_trial(serial, experiment):
    table = serial.outcomes.to_pylist()
    # a trial that collided under independence at rho 0.9 (the paper's failure), and one
    # where the robot stopped: both must match the batch field by field
    collided = next(
        r["trial"]
        for r in table
        if r["collided"] and r["interface"] == "independence" and r["rho"] == 0.9
    )
    for trial, interface, rho in ((collided, "independence", 0.9), (5, "oracle", -0.9)):
        replayed = api.replay(experiment, trial, interface=interface, rho=rho)
        assert replayed.outcome == batch_outcome(serial, rho, interface, 0.05, trial)
        assert (replayed.trial, replayed.interface, replayed.rho) == (trial, interface, rho)
        steps = replayed.steps
        assert steps.num_rows == max(steps.column("step").to_pylist()) + 1
        assert sum(not g for g in steps.column("go").to_pylist()) == replayed.outcome["stop_steps"]
    assert api.replay(experiment, collided, rho=0.9).outcome["collided"]  # first interface
    with pytest.raises(ValueError, match=r"--index: 2000 is outside \[0, 2000\)"):
        api.replay(experiment, 2000)
    with pytest.raises(ValueError, match=r"replay takes one interface"):
        api.replay(experiment, 0, interface=["oracle", "independence"])
    with pytest.raises(ValueError, match=r"--rho: 1.5 is outside the valid range"):
        api.replay(experiment, 0, rho=1.5)


def test_replay_of_a_scene_trial_equals_its_batch():
    experiment = api.configure(scene="two-lanes", interface="independence", trials=300)
    result = api.run(experiment)
    for trial in (0, 7):
        replayed = api.replay(experiment, trial)
        expected = batch_outcome(result, experiment.config["rho"][0], "independence", 0.05, trial)
        assert {k: replayed.outcome[k] for k in expected} == expected
        assert "obstacles" in replayed.steps.column_names


def test_replay_under_another_planner_equals_its_batch():
    experiment = api.configure(planner="speed", rho=0.9, interface="independence", trials=200)
    assert "planner='speed'" in repr(experiment) and experiment.config["planner"] == "speed"
    result = api.run(experiment)
    for trial in (3, 11):
        replayed = api.replay(experiment, trial)
        expected = batch_outcome(result, 0.9, "independence", 0.05, trial)
        assert {k: replayed.outcome[k] for k in expected} == expected


def test_record_writes_a_recording_and_refuses_an_existing_path(tmp_path, experiment):
    path = tmp_path / "sub" / "trial3.rrd"
    assert api.record(experiment, 3, path, interface="oracle") == path
    first = path.read_bytes()
    assert first.startswith(b"RRF2")
    with pytest.raises(ValueError, match=r"already exists \(pass force=True"):
        api.record(experiment, 3, path)
    assert path.read_bytes() == first
    api.record(experiment, 4, path, force=True)  # every interface of the experiment
    assert path.read_bytes().startswith(b"RRF2") and path.read_bytes() != first
    other = tmp_path / "notes.rrd"
    other.write_text("not a recording")
    with pytest.raises(ValueError, match=r"not a file composim wrote"):
        api.record(experiment, 3, other, force=True)
    assert other.read_text() == "not a recording"


def test_registries_list_the_registered_names():
    assert {"independence", "oracle", "empirical", "robust", "budget:RB"} <= set(api.interfaces())
    assert {"go-stop", "speed"} <= set(api.planners())
    assert {"crossing", "two-lanes", "kalman-crossing"} <= set(api.scenes())


def test_public_names_are_all_and_documented():
    assert sorted(api.__all__) == sorted(
        ["configure", "run", "replay", "record", "interfaces", "planners", "scenes",
         "Experiment", "Result", "Replay", "OptionError"]
    )  # fmt: skip
    for name in api.__all__:
        assert getattr(api, name).__doc__, name
    assert "__all__" in api.__doc__ and "internal" in api.__doc__


def test_import_loads_nothing_heavy():
    heavy = ("rerun", "matplotlib", "pymunk", "dask", "distributed", "viz")
    code = (
        "import sys, sim.api; "
        f"print(sorted(m for m in sys.modules if m.split('.')[0] in {heavy!r}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"
