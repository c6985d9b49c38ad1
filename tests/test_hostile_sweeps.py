"""Hostile and surprising input to sweeps: each refused in one line, computed again, or said.

- a resumed task record whose counts break a relation that real trials always keep
  (swept >= discrete collisions, step sums that the stops and the moves to the goal
  explain, ...) is reported and its task computed again;
- `interface = "all"` / `"paper"` in a sweep file stands for the interfaces it stands for
  on the command line;
- TOML nested or dotted beyond what a sweep file needs, JSON nested too deeply, and
  oversized files are one line, never a traceback or a parser's blow-up;
- defaults a sweep file relies on are said on stderr; `--resume` of nothing is refused;
- configs and scenarios made in Python are checked where they are made;
- a sweep file that is a link loop, a dangling link, a folder or a FIFO says which.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.cli import main
from sim.errors import UsageError
from sim.model.outcomes import NO_COLLISION, ConditionTotals, TrialOutcomes
from sim.model.scenario import PAPER_SCENARIO, CrossingScenario
from sim.parallel.sweepfile import load_sweep

# 2 conditions x 2 tasks of 200 trials; with 38 steps, task 0 has collisions, 128 timeouts
# and 72 arrivals, so that every relation between its counts is at work
TAMPER = """\
experiment = "closedloop"

[params]
trials = 400
seed = 3
alpha = 0.05
max_steps = 38

[grid]
rho = [0.9]
interface = ["independence", "robust"]
"""


def one_error_line(err: str) -> None:
    assert err.startswith("composim: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err


@pytest.fixture(scope="module")
def tamper_run(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("tamper")
    path = d / "t.toml"
    path.write_text(TAMPER)
    out = d / "run"
    assert main(["sweep", str(path), "--out", str(out), "--chunk-trials", "200"]) == 0
    record = json.loads((out / "tasks" / "00000.json").read_text())
    return {"path": path, "out": out, "record": record, "truth": out / "results.csv"}


# ----------------------------------------------------------------------------- 4: invariants


def check_totals(totals, trials, scenario):
    from sim.parallel.tasks import check_totals

    return check_totals(totals, trials, scenario)


def moves_to_goal(scenario):
    from sim.parallel.tasks import moves_to_goal

    return moves_to_goal(scenario)


def _set(**changes):
    def edit(t: dict) -> None:
        for key, value in changes.items():
            t[key] = value(t) if callable(value) else value

    return edit


TAMPERINGS = {
    # the reported case: fewer swept than discrete collisions
    "swept below discrete": _set(swept_collisions=lambda t: t["collisions"] - 1),
    "collisions beyond the trials": _set(collisions=201, swept_collisions=201),
    "timeouts beyond the trials": _set(timeouts=201),
    "stop steps beyond trials x max_steps": _set(stop_steps_sum=200 * 38 + 1),
    "steps beyond trials x max_steps": _set(steps_sum=200 * 38 + 1),
    "steps off by one": _set(steps_sum=lambda t: t["steps_sum"] + 1),
    "sum of squares of steps off by one": _set(steps_sq_sum=lambda t: t["steps_sq_sum"] - 1),
    "stop steps off by one": _set(stop_steps_sum=lambda t: t["stop_steps_sum"] - 1),
    "more timeouts than the step sums allow": _set(timeouts=lambda t: t["timeouts"] + 50),
    "sum of squares below the sum's least": _set(stop_steps_sq_sum=lambda t: t["stop_steps_sum"]),
    "trials": _set(trials=199),
}


@pytest.mark.parametrize("case", TAMPERINGS, ids=list(TAMPERINGS))
def test_resume_recomputes_a_record_whose_counts_break_an_invariant(
    case, tamper_run, tmp_path, capsys
):
    """Each edit gives counts no set of 200 trials of 38 steps can have: the resume says
    so, computes the task again and writes the uninterrupted run's results."""
    out = tmp_path / "run"
    shutil.copytree(tamper_run["out"], out)
    record = json.loads(json.dumps(tamper_run["record"]))
    TAMPERINGS[case](record["totals"])
    (out / "tasks" / "00000.json").write_text(json.dumps(record))
    capsys.readouterr()
    assert main(["sweep", str(tamper_run["path"]), "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "cannot be trusted (tasks/00000.json: totals" in err, err
    assert "1 of 4 tasks run" in err, err
    assert (out / "results.csv").read_bytes() == tamper_run["truth"].read_bytes()


def test_each_tampering_breaks_a_relation_that_check_totals_names(tamper_run):
    scenario = dataclasses.replace(PAPER_SCENARIO, max_steps=38)
    assert check_totals(tamper_run["record"]["totals"], 200, scenario) is None
    for case, edit in TAMPERINGS.items():
        totals = dict(tamper_run["record"]["totals"])
        edit(totals)
        why = check_totals(totals, 200, scenario)
        assert why is not None and why.startswith("totals"), case


def test_resume_of_the_reported_case_names_the_broken_relation(tamper_run, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(tamper_run["out"], out)
    record = json.loads(json.dumps(tamper_run["record"]))
    record["totals"]["swept_collisions"] = record["totals"]["collisions"] - 1
    (out / "tasks" / "00000.json").write_text(json.dumps(record))
    capsys.readouterr()
    assert main(["sweep", str(tamper_run["path"]), "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "totals.collisions 3 exceed totals.swept_collisions 2" in err, err


def _outcomes(rng: random.Random, n: int, top: int, moves: int | None) -> TrialOutcomes:
    """Outcomes that the step rule can give (each step a stop or a move, the goal after
    `moves` moves, a discrete collision also a swept one), drawn at random."""
    rows = []
    for _ in range(n):
        arrive = moves is not None and moves <= top and rng.random() < 0.6
        if arrive:
            stops = rng.randint(0, top - moves)
            steps = stops + moves
        else:  # a timeout: fewer than `moves` moves in `top` steps
            least = 0 if moves is None or moves > top else top - moves + 1
            stops, steps = rng.randint(least, top), top
        swept = rng.random() < 0.3
        collided = swept and rng.random() < 0.5
        first = rng.randint(0, steps - 1) if collided else NO_COLLISION
        rows.append((collided, swept, first, stops, steps, not arrive))
    c, s, f, st, sp, to = (np.array(col) for col in zip(*rows, strict=True))
    return TrialOutcomes(c, s, f.astype(np.int32), st.astype(np.int32), sp.astype(np.int32), to)


@pytest.mark.parametrize("top", [1, 29, 30, 31, 38, 150])
def test_every_count_real_trials_can_have_is_accepted(top):
    """Soundness: counts of trials drawn from the step rule's own model always pass, at
    max_steps below, at and beyond the 30 moves to the goal."""
    scenario = dataclasses.replace(PAPER_SCENARIO, max_steps=top)
    moves = moves_to_goal(scenario)
    assert moves == (30 if top >= 30 else None)
    rng = random.Random(top)
    for n in (1, 2, 3, 17, 200):
        for _ in range(30):
            totals = dataclasses.asdict(ConditionTotals.of(_outcomes(rng, n, top, moves)))
            assert check_totals(totals, n, scenario) is None, totals


@pytest.mark.parametrize(
    "kw",
    [
        dict(max_steps=1),
        dict(max_steps=30, alpha=(1 - 1e-9,)),
        dict(max_steps=31),
        dict(radius=1e3),  # every trial times out
        dict(rho=(-1.0, 1.0), interfaces=("oracle", "robust", "conformal")),
    ],
    ids=["one step", "no stops", "one step to spare", "all timeouts", "degenerate laws"],
)
def test_the_engine_counts_are_accepted(kw):
    from sim.experiments.closedloop import ClosedLoopConfig, run_closedloop

    kw = dict(kw)
    scenario = dataclasses.replace(PAPER_SCENARIO, max_steps=kw.pop("max_steps", 150))
    config = ClosedLoopConfig(trials=300, scenario=scenario, **kw)
    for outcomes in run_closedloop(config).outcomes:
        for part in (outcomes, outcomes.take(slice(0, 7))):
            totals = dataclasses.asdict(ConditionTotals.of(part))
            assert check_totals(totals, len(part), scenario) is None, totals


def test_a_goal_out_of_reach_means_every_trial_times_out():
    scenario = dataclasses.replace(PAPER_SCENARIO, max_steps=29)
    totals = dict(
        trials=2, collisions=0, swept_collisions=0, timeouts=1,
        stop_steps_sum=3, stop_steps_sq_sum=9, steps_sum=29 + 29, steps_sq_sum=2 * 29**2,
    )  # fmt: skip
    assert "every trial times out" in check_totals(totals, 2, scenario)


OPENLOOP = (
    'experiment = "openloop"\n[params]\nsamples = 500\ninterface = "oracle"\n'
    "[grid]\nrho = [-0.9, 0.3]\n"
)
CALIBRATION = (
    'experiment = "calibration"\n[params]\nreps = 7\ntest_samples = 50\nrho = 0.9\n'
    "[grid]\nn_cal = [25, 100]\n"
)


def _row(edit):
    return lambda record: edit(record["rows"][0])


ROW_TAMPERINGS = {
    "openloop coverage above 1": (OPENLOOP, _row(lambda r: r["coverage"].update({"0.95": 1.5}))),
    "openloop coverage not a share of the samples": (
        OPENLOOP,
        _row(lambda r: r["coverage"].update({"0.95": r["coverage"]["0.95"] + 1e-4})),
    ),
    "openloop level missing": (OPENLOOP, _row(lambda r: r["coverage"].pop("0.5"))),
    "openloop column missing": (OPENLOOP, _row(lambda r: r.pop("brier"))),
    "openloop extra column": (OPENLOOP, _row(lambda r: r.update(bogus=1))),
    "openloop negative ECE": (OPENLOOP, _row(lambda r: r.update(ece=-0.1))),
    "openloop correlation beyond 1": (OPENLOOP, _row(lambda r: r.update(achieved_rho=1.5))),
    "calibration fraction not a share of reps": (
        CALIBRATION,
        _row(lambda r: r.update(fraction_within_tolerance=0.5)),
    ),
    "calibration quantile above 1": (
        CALIBRATION,
        _row(lambda r: r["test_coverage_quantiles"].update({"0.5": 2.0})),
    ),
}


@pytest.mark.parametrize("case", ROW_TAMPERINGS, ids=list(ROW_TAMPERINGS))
def test_resume_recomputes_an_impossible_row(case, tmp_path, capsys):
    text, edit = ROW_TAMPERINGS[case]
    path = tmp_path / "s.toml"
    path.write_text(text)
    out = tmp_path / "run"
    assert main(["sweep", str(path), "--out", str(out)]) == 0
    truth = (out / "results.csv").read_bytes()
    record = json.loads((out / "tasks" / "00000.json").read_text())
    edit(record)
    (out / "tasks" / "00000.json").write_text(json.dumps(record))
    capsys.readouterr()
    assert main(["sweep", str(path), "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "cannot be trusted (tasks/00000.json: rows" in err and "1 of 2 tasks run" in err, err
    assert (out / "results.csv").read_bytes() == truth


def test_real_rows_of_every_kind_are_accepted(tmp_path):
    """Open-loop rows of every interface, Gaussian or not (analytic coverage null), and
    calibration rows of Gaussian and copula laws all pass the row checks."""
    from sim.parallel.tasks import check_record, execute_task, plan_tasks

    texts = [
        'experiment = "openloop"\n[params]\nsamples = 301\ninterface = "all"\n'
        "[grid]\nrho = [-0.99, 0.0, 0.99]\nhorizon = [0.0, 3.0]\n"
        '[[zip]]\nmarginals = ["gaussian", "laplace", "t:5"]\n'
        'dependence = ["gaussian", "gaussian", "t:4"]\n',
        'experiment = "openloop"\n[params]\nsamples = 2\nn_cal = 3\n[grid]\nrho = [-1.0, 1.0]\n',
        'experiment = "calibration"\n[params]\nreps = 7\ntest_samples = 33\n'
        '[grid]\nrho = [-0.99, 0.9]\n[[zip]]\nmarginals = ["gaussian", "uniform"]\n'
        'dependence = ["gaussian", "frank"]\n',
    ]
    for i, text in enumerate(texts):
        path = tmp_path / f"s{i}.toml"
        path.write_text(text)
        sweep = load_sweep(path)
        digest = sweep.config_hash()
        for task in plan_tasks(sweep, 1000):
            record = json.loads(json.dumps({**execute_task(task).record, "config_hash": digest}))
            assert check_record(task, sweep.points[task.point], record, digest) is None, record


# ----------------------------------------------------------------------------- 5: 'all'


def _closedloop_rows(cli_here, *options) -> list[dict]:
    status, out, err = cli_here("closedloop", "--trials=40", "--seed=5", *options, "--format=json")
    assert status == 0, err
    return json.loads(out)["rows"]


def _sweep_rows(cli_here, tmp_path, text: str) -> tuple[list[dict], str]:
    path = tmp_path / "s.toml"
    path.write_text('experiment = "closedloop"\n[params]\ntrials = 40\nseed = 5\n' + text)
    status, out, err = cli_here("sweep", path, "--out", tmp_path / "run", "--format=json")
    assert status == 0, err
    return json.loads(out)["rows"], err


@pytest.mark.parametrize(
    ("text", "options"),
    [
        ('rho = 0.3\ninterface = "all"\n', ["--rho=0.3", "--interface=all"]),
        ('rho = 0.3\ninterface = "paper"\n', ["--rho=0.3", "--interface=paper"]),
        ('[grid]\nrho = [0.3, -0.6]\ninterface = ["all"]\n', ["--rho=0.3,-0.6", "--interface=all"]),
        ("alpha = 0.1\n[grid]\nrho = [-0.6]\ninterface = [\"paper\", \"conformal\"]\n",
         ["--rho=-0.6", "--alpha=0.1", "--interface=paper,conformal"]),
    ],
    ids=["params all", "params paper", "grid all", "grid paper and more"],
)  # fmt: skip
def test_interface_words_expand_as_on_the_command_line(text, options, cli_here, tmp_path):
    """'all' and 'paper' stand for the same interfaces, in the same order, as
    `--interface all|paper`: a grid value 'all' is every interface at that place."""
    swept, _ = _sweep_rows(cli_here, tmp_path, text)
    if "paper,conformal" in options[-1]:  # the command line takes no word inside a list
        options = [*options[:-1], "--interface=independence,empirical,oracle,robust,conformal"]
    direct = _closedloop_rows(cli_here, *options)
    assert len(swept) == len(direct) > 1
    for row, expected in zip(swept, direct, strict=True):
        assert {k: row[k] for k in expected} == expected


def test_interface_all_in_a_zip_group_is_every_interface_at_that_row(cli_here, tmp_path):
    text = '[[zip]]\nrho = [0.3, 0.9]\ninterface = ["all", "oracle"]\n'
    swept, _ = _sweep_rows(cli_here, tmp_path, text)
    direct = _closedloop_rows(cli_here, "--rho=0.3", "--interface=all")
    direct += _closedloop_rows(cli_here, "--rho=0.9", "--interface=oracle")
    assert [(r["rho"], r["interface"]) for r in swept] == [
        (r["rho"], r["interface"]) for r in direct
    ]
    for row, expected in zip(swept, direct, strict=True):
        assert {k: row[k] for k in expected} == expected
    config = (tmp_path / "run" / "config.toml").read_text()
    assert 'interface = ["independence", "empirical", "oracle", "robust", "budget:0.5"' in config


def test_interface_words_resolve_to_the_sweep_that_lists_them(tmp_path):
    """'paper' in [params] is the same sweep (config hash) as leaving interface unset, and
    grid ["all"] the same as listing every interface."""
    head = 'experiment = "closedloop"\n[params]\ntrials = 10\n'
    a, b, c, d = (tmp_path / f"{x}.toml" for x in "abcd")
    a.write_text(head + 'interface = "paper"\n')
    b.write_text(head)
    c.write_text(head + '[grid]\ninterface = ["all"]\n')
    names = '", "'.join(["independence", "empirical", "oracle", "robust", "budget:0.5"])
    d.write_text(head + f'[grid]\ninterface = ["{names}", "conformal"]\n')
    assert load_sweep(a).config_hash() == load_sweep(b).config_hash()
    assert load_sweep(c).config_hash() == load_sweep(d).config_hash()


@pytest.mark.parametrize(
    "text",
    [
        '[grid]\ninterface = ["oracle", "all"]\n',
        '[grid]\ninterface = ["all", "paper"]\n',
        '[[zip]]\nrho = [0.3, 0.3]\ninterface = ["all", "oracle"]\n',
    ],
)
def test_an_interface_listed_twice_through_a_word_is_one_line(text, tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text('experiment = "closedloop"\n' + text)
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    one_error_line(err)
    assert "listed more than once" in err and "'all' stands for" in err, err
    assert not (tmp_path / "out").exists()


def test_openloop_interface_all(cli_here, tmp_path):
    path = tmp_path / "ol.toml"
    path.write_text(
        'experiment = "openloop"\n[params]\nsamples = 300\nrho = 0.3\ninterface = "all"\n'
    )
    status, out, err = cli_here("sweep", path, "--out", tmp_path / "run", "--format=json")
    assert status == 0, err
    status, direct, err = cli_here(
        "openloop", "--samples=300", "--rho=0.3", "--interface=all", "--format=json"
    )
    expected_rows = json.loads(direct)["rows"]
    rows = json.loads(out)["rows"]
    assert len(rows) == len(expected_rows) == 6
    for row, expected in zip(rows, expected_rows, strict=True):
        assert {k: row[k] for k in expected} == expected


# ----------------------------------------------------------------------------- 8: nesting


def _deep(kind: str, n: int = 100_000) -> str:
    head = 'experiment = "closedloop"\n'
    return {
        "array": head + "[params]\nx = " + "[" * n + "]" * n + "\n",
        "inline table": head + "[params]\nx = " + "{a = " * n + "1" + "}" * n + "\n",
        "dotted key": head + "[params]\n" + "a." * n + "b = 1\n",
        "table header": head + "[" + "a." * n + "b]\n",
        "array of tables": head + "[[" + "a." * n + "b]]\n",
    }[kind]


def test_an_array_nested_100000_deep_is_one_line_in_a_real_process(tmp_path):
    path = tmp_path / "deep.toml"
    path.write_text(_deep("array"))
    proc = subprocess.run(
        [sys.executable, "-m", "sim.cli", "sweep", str(path), "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    one_error_line(proc.stderr)
    assert "nested too deeply" in proc.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kind", ["inline table", "dotted key", "table header", "array of tables"])
def test_toml_nested_or_dotted_beyond_a_sweep_file_is_one_line(kind, tmp_path, capsys):
    """Dotted keys cost tomllib time and memory with the square of their length (100,000
    parts: tens of GB): they are refused before the parse."""
    path = tmp_path / "deep.toml"
    path.write_text(_deep(kind))
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    one_error_line(err)
    assert "malformed TOML" in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "text",
    [
        '# see a.b.c.d.e.f.g.h.i.j.k\nexperiment = "closedloop"\n[params]\ntrials = 10\nrho = 0.1\n'
        'interface = "oracle"\n',
        'experiment = "closedloop"\n[params]\ntrials = 10\nrho = 0.1\ninterface = "oracle"\n'
        'marginals = """gaussian"""  # x.y.z.a.b.c.d.e.f.g\n',
    ],
    ids=["comment", "string"],
)
def test_dots_in_comments_and_strings_are_no_keys(text, tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(text)
    assert len(load_sweep(path).points) == 1


HUGE_DECIMAL, HUGE_HEX = "1" * 5000, "0x" + "f" * 5000  # Python spells neither as text


@pytest.mark.parametrize(
    "text",
    [
        f'experiment = "closedloop"\n[params]\nseed = {HUGE_DECIMAL}\n',
        f'experiment = "closedloop"\n[params]\nseed = {HUGE_HEX}\n',
        f'experiment = "closedloop"\n[params]\nsigma_p = {HUGE_HEX}\n',
        f'experiment = "closedloop"\n[params]\nmarginals = {HUGE_HEX}\n',
        f'experiment = "openloop"\n[params]\nlevels = [0.5, {HUGE_HEX}]\n',
        f'experiment = "closedloop"\n[grid]\nrho = [{HUGE_HEX}]\n',
        f"experiment = {HUGE_HEX}\n",
    ],
    ids=["decimal", "hex", "hex number", "hex name", "hex level", "hex grid", "hex experiment"],
)
def test_integers_too_long_to_spell_are_one_line(text, tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text(text)
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    one_error_line(err)
    assert len(err) < 400, err
    assert not (tmp_path / "out").exists()


def test_a_sweep_file_larger_than_the_limit_is_one_line(tmp_path, capsys):
    path = tmp_path / "big.toml"
    with open(path, "wb") as f:
        f.truncate(9 << 20)  # sparse: no disk used
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    one_error_line(err)
    assert "bytes, more than a sweep file's" in err


def test_json_nested_too_deeply_on_resume_is_refused_or_recomputed(tamper_run, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(tamper_run["out"], out)
    deep = "[" * 100_000 + "]" * 100_000
    (out / "tasks" / "00001.json").write_text(deep)
    capsys.readouterr()
    assert main(["sweep", str(tamper_run["path"]), "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "tasks/00001.json: not a readable JSON file" in err, err
    assert (out / "results.csv").read_bytes() == tamper_run["truth"].read_bytes()
    (out / "manifest.json").write_text(deep)
    assert main(["sweep", str(tamper_run["path"]), "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    one_error_line(err)
    assert "no readable manifest" in err


@pytest.mark.parametrize(
    "content",
    [
        "[" * 100_000 + "]" * 100_000,
        "[1]",
        '{"protocol": 1}',
        "\udcff",
        '{"a": ' + "1" * 5000 + "}",
    ],
    ids=["deep", "a list", "odd protocol", "not UTF-8", "huge integer"],
)
def test_check_of_a_hostile_results_json_is_one_line(content, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_bytes(content.encode("utf-8", "surrogateescape"))
    assert main(["check", str(run)]) == 2
    one_error_line(capsys.readouterr().err)


# ----------------------------------------------------------------------------- 15: defaults


def test_resume_of_a_directory_that_does_not_exist_is_refused(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text(TAMPER)
    for out in (tmp_path / "none", tmp_path / "dangling", tmp_path / "loop"):
        if out.name == "dangling":
            out.symlink_to(tmp_path / "nothing")
        if out.name == "loop":
            out.symlink_to(out)
        assert main(["sweep", str(path), "--out", str(out), "--resume"]) == 2
        err = capsys.readouterr().err
        one_error_line(err)
        assert "nothing to resume" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dangling", "loop", "s.toml"]


@pytest.mark.parametrize(
    ("text", "note"),
    [
        ("[params]\ntrials = 10\n", "has no [grid]: 28 grid points, from the command line's "
         "default rho (7 values), interface (4 values)"),
        ("[params]\ntrials = 10\n[grid]\n", "has no [grid]: 28 grid points"),
        ('[params]\ntrials = 10\nrho = 0.1\ninterface = "oracle"\n',
         "has no [grid]: one grid point"),
        ('[params]\ntrials = 10\nrho = 0.1\ninterface = "all"\n',
         "has no [grid]: 6 grid points, from params.interface = 'all' (6 values)"),
        ('[params]\ntrials = 10\ninterface = "oracle"\n[grid]\nalpha = [0.05, 0.1]\n',
         "rho is not set in s.toml: the grid takes the command line's default rho (7 values); "
         "14 grid points"),
    ],
    ids=["no grid", "empty grid", "one point", "params all", "a default axis"],
)  # fmt: skip
def test_what_a_sweep_file_leaves_to_defaults_is_said(text, note, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    Path("s.toml").write_text('experiment = "closedloop"\n' + text)
    assert main(["sweep", "s.toml", "--out", "run"]) == 0
    err = capsys.readouterr().err
    assert note in err, err
    # the note comes once every input is checked: a refusal stays one line, whether the
    # run directory is refused before (it exists) or while it is made (under a file)
    assert main(["sweep", "s.toml", "--out", "run"]) == 2
    one_error_line(capsys.readouterr().err)
    Path("afile").write_text("")
    assert main(["sweep", "s.toml", "--out", "afile/run"]) == 2
    one_error_line(capsys.readouterr().err)


def test_a_sweep_that_sets_every_axis_says_nothing_new(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text(TAMPER)
    assert main(["sweep", str(path), "--out", str(tmp_path / "run")]) == 0
    lines = capsys.readouterr().err.splitlines()
    assert lines[0].startswith("sweep: 2 grid points, 2 tasks, executor serial"), lines
    assert not [line for line in lines if "default" in line or "[grid]" in line]


SCENARIO_FIELDS = [
    ("dt", -0.2, "(0, inf)"),
    ("dt", 0.0, "(0, inf)"),
    ("dt", float("nan"), "not a finite number"),
    ("speed", -1.0, "(0, inf)"),
    ("collision_half_width", 0.0, "(0, inf)"),
    ("max_steps", 0, "[1, 100000]"),
    ("max_steps", 10**6, "[1, 100000]"),
    ("max_steps", 2.5, "not an integer"),
    ("goal_x", -3.0, "beyond robot_start_x + goal_tolerance"),
    ("obstacle_y_max", -5.0, "from obstacle_y_min"),
    ("obstacle_speed_min", -0.5, "[0, inf)"),
    ("obstacle_speed_max", 0.1, "from obstacle_speed_min"),
    ("goal_tolerance", -1e-9, "[0, inf)"),
    ("robot_start_x", float("inf"), "not a finite number"),
]


@pytest.mark.parametrize(("field", "value", "range_"), SCENARIO_FIELDS)
def test_a_scenario_is_checked_where_it_is_made(field, value, range_):
    with pytest.raises(ValueError, match=rf"CrossingScenario\.{field}: .*{re.escape(range_)}"):
        dataclasses.replace(PAPER_SCENARIO, **{field: value})


def test_the_paper_scenarios_and_configs_still_construct(monkeypatch):
    """Every config the paper run makes passes the checks (its studies not run: the
    extension studies' runs are replaced by a record of the configs they are given)."""
    from sim.experiments import extensions
    from sim.experiments.paper import PaperConfig
    from sim.experiments.trial import TrialConfig

    assert CrossingScenario() == PAPER_SCENARIO
    assert TrialConfig().scenario == PAPER_SCENARIO
    made = []
    monkeypatch.setattr(extensions, "run_openloop", lambda c: made.append(c) or [])
    monkeypatch.setattr(extensions, "run_closedloop", lambda c: made.append(c))
    monkeypatch.setattr(extensions, "closedloop_rows", lambda c, r: [])
    for quick in (False, True):
        paper = PaperConfig.protocol(quick=quick)
        for config in (paper.closedloop(), paper.sensitivity()):
            assert config.scenario == PAPER_SCENARIO and config.conditions()
        paper.openloop(), paper.calibration()  # they construct
        studies = paper.extension_studies()
        extensions.dependence_study(studies)
        extensions.temporal_study(studies)
    assert len(made) == 2 * (4 * 5 + 3)
    CrossingScenario(dt=0.25, collision_half_width=0.2, commit_x=0.2, obstacle_y_min=-3.0)
    CrossingScenario(obstacle_y_min=-16.0, obstacle_speed_min=2.0, obstacle_speed_max=5.0)
    CrossingScenario(max_steps=np.int64(12), dt=np.float64(0.1))


@pytest.mark.parametrize(
    ("make", "message"),
    [
        ("ClosedLoopConfig(alpha=(1.5,))", r"ClosedLoopConfig\.alpha: 1\.5 .*\(0, 1\)"),
        ("ClosedLoopConfig(radius=-1.0)", r"ClosedLoopConfig\.radius: .*\(0, 1e\+12\]"),
        ("ClosedLoopConfig(trials=0)", r"ClosedLoopConfig\.trials: 0 .*\[1, 1e\+09\]"),
        ("ClosedLoopConfig(seed=-1)", r"ClosedLoopConfig\.seed: .*9223372036854775807\]"),
        ("ClosedLoopConfig(rho=0.5)", r"ClosedLoopConfig\.rho: expected a non-empty tuple"),
        ("ClosedLoopConfig(scenario=None)", r"ClosedLoopConfig\.scenario"),
        ("OpenLoopConfig(samples=1)", r"OpenLoopConfig\.samples: 1 .*\[2, 1e\+09\]"),
        ("CalibrationStudyConfig(n_cal=(2,))", r"CalibrationStudyConfig\.n_cal: 2"),
        ("Condition(2.0, 'oracle', 0.05)", r"Condition\.rho: 2\.0 .*\[-1, 1\]"),
        ("TrialConfig(alpha=1.5)", r"TrialConfig\.alpha: 1\.5 .*\(0, 1\)"),
        ("TrialConfig(index=30000)", r"TrialConfig\.index: 30000 .*\[0, 30000\)"),
        ("TrialConfig(max_steps=0)", r"TrialConfig\.max_steps: 0 .*\[1, 100000\]"),
    ],
)
def test_configs_made_in_python_are_checked_as_the_options_are(make, message):
    from sim.experiments.calibration import CalibrationStudyConfig  # noqa: F401
    from sim.experiments.closedloop import ClosedLoopConfig  # noqa: F401
    from sim.experiments.openloop import OpenLoopConfig  # noqa: F401
    from sim.experiments.trial import TrialConfig  # noqa: F401
    from sim.model.deployment import Condition  # noqa: F401

    with pytest.raises(ValueError, match=message):
        eval(make)


# ----------------------------------------------------------------------------- paths, ranges


def test_a_sweep_file_that_is_not_a_file_says_what_it_is(tmp_path, capsys):
    loop = tmp_path / "loop.toml"
    loop.symlink_to(loop)
    dangling = tmp_path / "dangling.toml"
    dangling.symlink_to(tmp_path / "nothing.toml")
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    for path, what in [
        (loop, "is a symbolic link loop"),
        (dangling, "is a symbolic link to"),
        (folder, "is not a file: it is a folder"),
        (fifo, "is not a file: it is a FIFO"),
        (tmp_path / "none.toml", "does not exist"),
        (tmp_path / "none.toml" / "x.toml", "does not exist"),
    ]:
        assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        one_error_line(err)
        assert what in err, err
    assert not (tmp_path / "out").exists()


def test_integer_ranges_print_exactly(tmp_path, capsys):
    assert main(["closedloop", "--seed=-1"]) == 2
    err = capsys.readouterr().err
    assert "outside the valid range [0, 9223372036854775807]" in err, err
    assert main(["closedloop", "--trials=0"]) == 2  # exact as g: unchanged
    assert "[1, 1e+09]" in capsys.readouterr().err
    path = tmp_path / "s.toml"
    path.write_text('experiment = "closedloop"\n[params]\nseed = -1\n')
    with pytest.raises(UsageError, match=r"params\.seed: .*\[0, 9223372036854775807\]"):
        load_sweep(path)
