"""Reliability: bad input, interruption, numerical edge cases, network, untrusted files.

Each section proves one promise of the README's GUARANTEES:

- bad input of every command (beyond the option matrix of test_cli.py): exit 2, exactly one
  line `composim: error: ...` naming the option or key (and its valid range), no traceback,
  and no output written;
- an existing run directory, recording or log is never replaced without --force;
- SIGINT / SIGTERM end a run within about a second with exit 130 / 143, stop every worker
  process and leave the run directory marked incomplete; a sweep resumes;
- degenerate parameters (|rho| = 1, h = 0, tiny or huge sigma ratios, alpha near 0 and 1,
  a radius larger than the world) give the closed-form answers and no NaN;
- nothing listens beyond 127.0.0.1 and nothing connects outside it;
- a run directory, a sweep file or a log is data: nothing in it is executed, and no file
  name in it reaches outside the run directory.

Tests that start processes and send them signals are marked `signals`; tests that start a
Dask cluster are marked `dask` (`pytest -m "not dask and not signals"` leaves them out).
"""

from __future__ import annotations

import ast
import contextlib
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from estimators.interfaces import PAPER_INTERFACES
from sim.cli import main
from sim.errors import UsageError
from sim.experiments.closedloop import ClosedLoopConfig, run_closedloop
from sim.experiments.openloop import OpenLoopConfig, run_openloop
from sim.io.formats import to_json
from sim.io.rundir import RunDirectory, member_path
from sim.model.deployment import calibration_errors
from sim.model.scenario import PAPER_SCENARIO
from sim.stats.metrics import central_quantile

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sim", "estimators", "planners", "viz")


def assert_one_error_line(status, out, err):
    """Exit 2, exactly one stderr line `composim: error: ...`, no traceback, no stdout."""
    assert status == 2, err
    assert err.startswith("composim: error: "), err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert "Traceback" not in err
    assert out == ""


def tree_digest(path: Path) -> dict[str, bytes]:
    """Every file below `path` (or the file itself) with its bytes."""
    path = Path(path)
    if path.is_file():
        return {".": path.read_bytes()}
    return {
        str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()
    }


# ----------------------------------------------------------------------------- bad input

GOOD_LOG = "e_p,e_v,regime\n" + "".join(
    f"{0.1 * ((i * 7) % 11) - 0.5:.3f},{0.05 * ((i * 5) % 13):.3f},{'ab'[i % 2]}\n"
    for i in range(40)
)
SWEEP_HEAD = 'experiment = "closedloop"\n'


def _write(d: Path, name: str, content: str | bytes) -> str:
    path = d / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
    return str(path)


def _afile(d: Path) -> Path:
    """A regular file: paths below it cannot be created (root ignores permission bits)."""
    path = d / "afile"
    path.write_text("not a directory\n")
    return path


def _parquet(d: Path, name: str, table: pa.Table) -> str:
    path = d / name
    pq.write_table(table, path)
    return str(path)


def _truncated_parquet(d: Path) -> str:
    path = Path(_parquet(d, "t.parquet", pa.table({"e_p": np.arange(50.0), "e_v": np.ones(50)})))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return str(path)


def _sweep(d: Path, text: str, *extra) -> tuple[list, list]:
    path = _write(d, "s.toml", text)
    return ["sweep", path, "--out", d / "out", *extra], [d / "out", d / "s-sweep"]


def _sweep_default_out(d: Path, text: str) -> tuple[list, list]:
    path = _write(d, "s.toml", text)
    return ["sweep", path], [d / "s-sweep"]


# Each case: d -> (argv, paths that must not exist afterwards), and the substrings the one
# error line must hold (the option or key, and its valid range where there is one).
BAD_INPUT = {
    # paper
    "paper workers 0": (
        lambda d: (["paper", "--workers=0", "--out", d / "o"], [d / "o"]),
        ("--workers", "[1, 64]"),
    ),
    "paper workers 65": (
        lambda d: (["paper", "--workers=65", "--out", d / "o"], [d / "o"]),
        ("--workers", "[1, 64]"),
    ),
    "paper workers nan": (
        lambda d: (["paper", "--workers=nan", "--out", d / "o"], [d / "o"]),
        ("--workers", "not an integer"),
    ),
    "paper seed negative": (
        lambda d: (["paper", "--seed=-1", "--out", d / "o"], [d / "o"]),
        ("--seed", "[0, "),
    ),
    "paper seed float": (
        lambda d: (["paper", "--seed=1e3", "--out", d / "o"], [d / "o"]),
        ("--seed", "not an integer"),
    ),
    "paper out under a file": (
        lambda d: (["paper", "--quick", "--out", _afile(d) / "sub"], [d / "afile" / "sub"]),
        ("--out", "Not a directory"),
    ),
    "paper out is a file": (
        lambda d: (["paper", "--quick", "--force", "--out", _afile(d)], []),
        ("--out", "not a directory"),
    ),
    "paper unknown option": (
        lambda d: (["paper", "--trials=5", "--out", d / "o"], [d / "o"]),
        ("--trials",),
    ),
    # new bounds of sizes and scales, duplicates, paths of the single-run commands
    "openloop one sample": (
        lambda d: (["openloop", "--samples=1", "--out", d / "o"], [d / "o"]),
        ("--samples", "[2, 1e+09]"),
    ),
    "openloop samples beyond memory": (
        lambda d: (["openloop", "--samples=10000000000"], []),
        ("--samples", "[2, 1e+09]"),
    ),
    "openloop horizon huge": (
        lambda d: (["openloop", "--horizon=1e7"], []),
        ("--horizon", "[-1e+06, 1e+06]"),
    ),
    "openloop sigma huge": (
        lambda d: (["openloop", "--sigma-p=1e13"], []),
        ("--sigma-p", "[1e-12, 1e+12]"),
    ),
    "openloop sigma tiny": (
        lambda d: (["openloop", "--sigma-v=1e-300"], []),
        ("--sigma-v", "[1e-12, 1e+12]"),
    ),
    "openloop radius huge": (
        lambda d: (["openloop", "--radius=1e300"], []),
        ("--radius", "(0, 1e+12]"),
    ),
    "openloop duplicated level": (
        lambda d: (["openloop", "--levels=0.5,0.50"], []),
        ("--levels", "more than once"),
    ),
    "openloop duplicated interface": (
        lambda d: (["openloop", "--interface=budget:0.5,budget:0.50"], []),
        ("--interface", "more than once"),
    ),
    "openloop duplicated horizon": (
        lambda d: (["openloop", "--horizon=3,3.0"], []),
        ("--horizon", "more than once"),
    ),
    "openloop rrd under a file": (
        lambda d: (
            ["openloop", "--samples=50", "--rrd", _afile(d) / "x.rrd", "--out", d / "o"],
            [d / "afile" / "x.rrd", d / "o"],
        ),
        ("--rrd", "not a directory"),
    ),
    "openloop out under a file": (
        lambda d: (["openloop", "--samples=50", "--out", _afile(d) / "o"], [d / "afile" / "o"]),
        ("--out", "Not a directory"),
    ),
    "closedloop trials beyond memory": (
        lambda d: (["closedloop", "--trials=99999999999999999999999"], []),
        ("--trials", "[1, 1e+09]"),
    ),
    "closedloop duplicated rho": (
        lambda d: (["closedloop", "--rho=0.5,0.50"], []),
        ("--rho", "more than once"),
    ),
    "closedloop duplicated alpha": (
        lambda d: (["closedloop", "--alpha=0.05,5e-2"], []),
        ("--alpha", "more than once"),
    ),
    "closedloop empty interface list": (
        lambda d: (["closedloop", "--interface=,"], []),
        ("--interface",),
    ),
    "closedloop temporal phi 1": (
        lambda d: (["closedloop", "--temporal-phi=1"], []),
        ("--temporal-phi", "[0, 1)"),
    ),
    "closedloop unknown marginal": (
        lambda d: (["closedloop", "--marginals=cauchy"], []),
        ("--marginals", "gaussian"),
    ),
    "closedloop t marginal df 1": (
        lambda d: (["closedloop", "--marginals=t:1"], []),
        ("--marginals",),
    ),
    "closedloop copula cannot reach rho": (
        lambda d: (["closedloop", "--dependence=clayton", "--rho=-0.5"], []),
        ("--rho",),
    ),
    "closedloop recordings need out": (
        lambda d: (["closedloop", "--record-collisions=2"], []),
        ("--record-collisions", "--out"),
    ),
    "closedloop rrd under a file": (
        lambda d: (
            ["closedloop", "--trials=20", "--rrd", _afile(d) / "x.rrd", "--out", d / "o"],
            [d / "afile" / "x.rrd", d / "o"],
        ),
        ("--rrd", "not a directory"),
    ),
    "closedloop rrd is a directory": (
        lambda d: (["closedloop", "--trials=20", "--rrd", d, "--out", d / "o"], [d / "o"]),
        ("--rrd", "is a directory"),
    ),
    "closedloop chunk beyond memory": (
        lambda d: (["closedloop", "--chunk-trials=1000000001"], []),
        ("--chunk-trials", "[1, 1e+09]"),
    ),
    "closedloop n-cal huge": (
        lambda d: (["closedloop", "--n-cal=100000001"], []),
        ("--n-cal", "[3, 1e+08]"),
    ),
    "calibration reps huge": (
        lambda d: (["calibration", "--reps=1000001", "--out", d / "o"], [d / "o"]),
        ("--reps", "[1, 1e+06]"),
    ),
    "calibration duplicated n-cal": (
        lambda d: (["calibration", "--n-cal=25,25"], []),
        ("--n-cal", "more than once"),
    ),
    "calibration horizon huge": (
        lambda d: (["calibration", "--horizon=-1e7"], []),
        ("--horizon", "[-1e+06, 1e+06]"),
    ),
    "calibration out under a file": (
        lambda d: (["calibration", "--reps=2", "--out", _afile(d) / "o"], [d / "afile" / "o"]),
        ("--out", "Not a directory"),
    ),
    "trial rrd under a file": (
        lambda d: (["trial", "--rrd", _afile(d) / "x.rrd"], [d / "afile" / "x.rrd"]),
        ("--rrd", "not a directory"),
    ),
    "trial trials beyond memory": (
        lambda d: (["trial", "--trials=1000000001"], []),
        ("--trials", "[1, 1e+09]"),
    ),
    "trial index float": (
        lambda d: (["trial", "--index=1e3"], []),
        ("--index", "not an integer"),
    ),
    "value with a line break": (
        lambda d: (["closedloop", "--rho=0.1\n0.2"], []),
        ("--rho", "'0.1\\n0.2'"),
    ),
    "out not utf-8": (
        lambda d: (["closedloop", "--trials=5", "--out", f"{d}/o\udcff"], [f"{d}/o\udcff"]),
        ("--out", "not a UTF-8 path"),
    ),
    "rrd not utf-8": (
        lambda d: (["trial", "--rrd", f"{d}/t\udcff.rrd"], [f"{d}/t\udcff.rrd"]),
        ("--rrd", "not a UTF-8 path"),
    ),
    "sweep name with a line break": (
        lambda d: _sweep(d, SWEEP_HEAD + '[params]\ninterface = "oracle\\nrobust"\n'),
        ("params.interface", "oracle\\nrobust"),
    ),
    # audit: options, logs and places (test_audit.py has the basic log errors)
    "audit duplicated error column": (
        lambda d: (["audit", _write(d, "l.csv", GOOD_LOG), "--errors", "e_p,e_p"], []),
        ("--errors", "more than once"),
    ),
    "audit nan weight": (
        lambda d: (["audit", _write(d, "l.csv", GOOD_LOG), "--weights", "1,nan"], []),
        ("--weights", "finite"),
    ),
    "audit duplicated weights": (
        lambda d: (
            ["audit", _write(d, "l.csv", GOOD_LOG), "--weights", "1,2", "--weights", "1,2"],
            [],
        ),
        ("--weights", "more than once"),
    ),
    "audit duplicated horizon": (
        lambda d: (["audit", _write(d, "l.csv", GOOD_LOG), "--horizon", "1,1.0"], []),
        ("--horizon", "more than once"),
    ),
    "audit tolerance 1": (
        lambda d: (["audit", _write(d, "l.csv", GOOD_LOG), "--tolerance", "1"], []),
        ("--tolerance", "(0, 1)"),
    ),
    "audit bootstrap huge": (
        lambda d: (["audit", _write(d, "l.csv", GOOD_LOG), "--bootstrap", "1000001"], []),
        ("--bootstrap", "[0, 1e+06]"),
    ),
    "audit unknown group column": (
        lambda d: (["audit", _write(d, "l.csv", GOOD_LOG), "--group-by", "weather"], []),
        ("--group-by", "weather", "available: e_p, e_v, regime"),
    ),
    "audit nan sigma": (
        lambda d: (["audit", _write(d, "l.csv", GOOD_LOG), "--sigmas", "nan,fit"], []),
        ("--sigmas", "positive finite"),
    ),
    "audit format": (
        lambda d: (["audit", _write(d, "l.csv", GOOD_LOG), "--format", "yaml"], []),
        ("--format", "table, json, csv"),
    ),
    "audit out under a file": (
        lambda d: (
            ["audit", _write(d, "l.csv", GOOD_LOG), "--bootstrap=0", "--out", _afile(d) / "o"],
            [d / "afile" / "o"],
        ),
        ("--out", "Not a directory"),
    ),
    "audit example under a file": (
        lambda d: (["audit", "--example", _afile(d) / "x.csv"], [d / "afile" / "x.csv"]),
        ("--example",),
    ),
    "audit example is a directory": (
        lambda d: (["audit", "--example", d], []),
        ("--example", "is a directory"),
    ),
    "audit ragged csv": (
        lambda d: (["audit", _write(d, "r.csv", "e_p,e_v\n1,2,3\n4\n")], []),
        ("FILE", "CSV"),
    ),
    "audit unclosed quote": (
        lambda d: (["audit", _write(d, "q.csv", 'e_p,e_v\n"1,2\n3,4\n')], []),
        ("FILE",),
    ),
    "audit latin-1 bytes": (
        lambda d: (["audit", _write(d, "b.csv", b"e_p,e_v\n\xe9,1\n" + b"1,2\n" * 20)], []),
        ("FILE",),
    ),
    "audit utf-16 csv": (
        lambda d: (["audit", _write(d, "u.csv", GOOD_LOG.encode("utf-16"))], []),
        ("FILE",),
    ),
    "audit truncated parquet": (
        lambda d: (["audit", _truncated_parquet(d)], []),
        ("FILE", "Parquet"),
    ),
    "audit parquet text column": (
        lambda d: (
            [
                "audit",
                _parquet(d, "s.parquet", pa.table({"e_p": ["a"] * 20, "e_v": np.ones(20)})),
            ],
            [],
        ),
        ("--errors", "not numeric"),
    ),
    "audit parquet without rows": (
        lambda d: (
            [
                "audit",
                _parquet(d, "z.parquet", pa.table({"e_p": pa.array([], pa.float64()), "e_v": []})),
            ],
            [],
        ),
        ("FILE", "no data rows"),
    ),
    "audit parquet missing column": (
        lambda d: (["audit", _parquet(d, "m.parquet", pa.table({"e_p": np.arange(20.0)}))], []),
        ("--errors", "e_v"),
    ),
    # sweep files: types, ranges, duplicates, structure, places
    "sweep empty file": (lambda d: _sweep(d, ""), ("experiment",)),
    "sweep not utf-8": (lambda d: _sweep(d, b"\xff\xfe\x00x"), ("malformed TOML",)),
    "sweep unclosed table": (lambda d: _sweep(d, "[grid\nrho = [0.1]\n"), ("malformed TOML",)),
    "sweep experiment not a string": (lambda d: _sweep(d, "experiment = 1\n"), ("experiment",)),
    "sweep experiment list": (
        lambda d: _sweep(d, 'experiment = ["closedloop"]\n'),
        ("experiment",),
    ),
    "sweep params not a table": (lambda d: _sweep(d, SWEEP_HEAD + "params = 3\n"), ("params",)),
    "sweep zip not tables": (lambda d: _sweep(d, SWEEP_HEAD + "zip = [1, 2]\n"), ("zip",)),
    "sweep empty list": (
        lambda d: _sweep(d, SWEEP_HEAD + "[grid]\nrho = []\n"),
        ("grid.rho", "empty"),
    ),
    "sweep grid value not a list": (
        lambda d: _sweep(d, SWEEP_HEAD + "[grid]\nrho = 0.5\n"),
        ("grid.rho", "list"),
    ),
    "sweep duplicated value": (
        lambda d: _sweep(d, SWEEP_HEAD + "[grid]\nrho = [0.5, 0.50]\n"),
        ("grid.rho", "more than once"),
    ),
    "sweep nan": (
        lambda d: _sweep(d, SWEEP_HEAD + "[grid]\nrho = [nan]\n"),
        ("grid.rho", "finite"),
    ),
    "sweep inf": (
        lambda d: _sweep(d, SWEEP_HEAD + "[grid]\nalpha = [inf]\n"),
        ("grid.alpha", "finite"),
    ),
    "sweep string for a number": (
        lambda d: _sweep(d, SWEEP_HEAD + '[grid]\nrho = ["0.5"]\n'),
        ("grid.rho", "a number"),
    ),
    "sweep rho out of range": (
        lambda d: _sweep(d, SWEEP_HEAD + "[grid]\nrho = [0.5, 1.5]\n"),
        ("grid.rho", "[-1, 1]"),
    ),
    "sweep trials zero": (
        lambda d: _sweep(d, SWEEP_HEAD + "[params]\ntrials = 0\n"),
        ("params.trials", "[1, 1e+09]"),
    ),
    "sweep trials beyond memory": (
        lambda d: _sweep_default_out(d, SWEEP_HEAD + "[params]\ntrials = 99999999999999999999\n"),
        ("params.trials", "[1, 1e+09]"),
    ),
    "sweep trials float": (
        lambda d: _sweep(d, SWEEP_HEAD + "[params]\ntrials = 1.5\n"),
        ("params.trials", "integer"),
    ),
    "sweep trials boolean": (
        lambda d: _sweep(d, SWEEP_HEAD + "[params]\ntrials = true\n"),
        ("params.trials", "integer"),
    ),
    "sweep date": (
        lambda d: _sweep(d, SWEEP_HEAD + "[params]\nrho = 1979-05-27\n"),
        ("params.rho", "a number"),
    ),
    "sweep unknown key": (
        lambda d: _sweep(d, SWEEP_HEAD + "[params]\nsamples = 5\n"),
        ("samples", "valid: rho"),
    ),
    "sweep unequal zip": (
        lambda d: _sweep(d, SWEEP_HEAD + "[[zip]]\nrho = [0.1, 0.2]\nalpha = [0.1]\n"),
        ("zip#1", "unequal"),
    ),
    "sweep empty zip": (lambda d: _sweep(d, SWEEP_HEAD + "[[zip]]\n"), ("zip#1", "empty")),
    "sweep seed negative": (
        lambda d: _sweep(d, SWEEP_HEAD + "[params]\nseed = -1\n"),
        ("params.seed", "[0, "),
    ),
    "sweep levels empty": (
        lambda d: _sweep(d, 'experiment = "openloop"\n[params]\nlevels = []\n'),
        ("params.levels",),
    ),
    "sweep calibration n_cal 2": (
        lambda d: _sweep(d, 'experiment = "calibration"\n[grid]\nn_cal = [2, 25]\n'),
        ("grid.n_cal", "[3, 1e+08]"),
    ),
    "sweep out under a file": (
        lambda d: (
            ["sweep", _write(d, "s.toml", SWEEP_HEAD), "--out", _afile(d) / "o"],
            [d / "afile" / "o", d / "s-sweep"],
        ),
        ("--out", "Not a directory"),
    ),
    "sweep resume of a non-run": (
        lambda d: (
            ["sweep", _write(d, "s.toml", SWEEP_HEAD), "--out", d, "--resume"],
            [d / "s-sweep"],
        ),
        ("--resume",),
    ),
    "sweep resume and force": (
        lambda d: _sweep(d, SWEEP_HEAD, "--resume", "--force"),
        ("--resume", "--force"),
    ),
    "sweep file is a directory": (
        lambda d: (["sweep", d, "--out", d / "o"], [d / "o"]),
        ("is not a file",),
    ),
    "sweep workers zero": (
        lambda d: _sweep(d, SWEEP_HEAD, "--executor", "dask", "--workers", "0"),
        ("--workers", "[1, 4096]"),
    ),
    "sweep workers nan": (
        lambda d: _sweep(d, SWEEP_HEAD, "--executor", "processes", "--workers", "nan"),
        ("--workers",),
    ),
    "sweep scheduler port 0": (
        lambda d: _sweep(d, SWEEP_HEAD, "--executor", "dask", "--scheduler", "tcp://host:0"),
        ("--scheduler",),
    ),
    "sweep chunk float": (
        lambda d: _sweep(d, SWEEP_HEAD, "--chunk-trials", "1.5"),
        ("--chunk-trials", "integer"),
    ),
    "sweep chunk huge": (
        lambda d: _sweep(d, SWEEP_HEAD, "--chunk-trials", "1e10"),
        ("--chunk-trials",),
    ),
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_is_one_line_and_writes_nothing(case, tmp_path, cli_here):
    """Exit 2, one line naming the option or key and its range, nothing written."""
    make, expected = BAD_INPUT[case]
    argv, targets = make(tmp_path)
    before = {p for p in tmp_path.rglob("*")}
    status, out, err = cli_here(*argv)
    assert_one_error_line(status, out, err)
    for text in expected:
        assert text in err, err
    for target in targets:
        assert not Path(target).exists(), target
    assert {p for p in tmp_path.rglob("*")} == before  # nothing else either


def test_bad_input_in_a_real_process(cli_many, tmp_path):
    """A sample of the matrix through `python -m sim.cli`: same one line, no traceback."""
    sample = [
        "paper workers 0",
        "audit truncated parquet",
        "sweep unclosed table",
        "openloop rrd under a file",
        "closedloop trials beyond memory",
    ]
    arg_lists, targets = [], []
    for i, case in enumerate(sample):
        d = tmp_path / str(i)
        d.mkdir()
        argv, must_not_exist = BAD_INPUT[case][0](d)
        arg_lists.append(tuple(str(a) for a in argv))
        targets += must_not_exist
    for case, (status, out, err) in zip(sample, cli_many(arg_lists), strict=True):
        assert_one_error_line(status, out, err)
        for text in BAD_INPUT[case][1]:
            assert text in err, (case, err)
    assert not any(Path(t).exists() for t in targets)


def test_out_of_memory_is_one_line(cli_here, monkeypatch):
    """A size the machine cannot hold ends with one line, not a traceback."""
    import sim.experiments.openloop

    def no_memory(config):
        raise MemoryError

    monkeypatch.setattr(sim.experiments.openloop, "run_openloop", no_memory)
    status, out, err = cli_here("openloop", "--samples=100")
    assert_one_error_line(status, out, err)
    assert "out of memory" in err


# ----------------------------------------------------------------------------- overwriting

PRECIOUS = b"precious results\n"


def _existing_run(d: Path) -> Path:
    """A complete-looking run directory of someone else's work."""
    run = d / "run"
    run.mkdir()
    (run / "manifest.json").write_text('{"status": "complete"}\n')
    (run / "results.json").write_bytes(PRECIOUS)
    return run


def _not_a_run(d: Path) -> Path:
    """A directory of someone's own files (no manifest): --force must not delete it."""
    mine = d / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_bytes(PRECIOUS)
    return mine


def _existing_file(d: Path, name: str) -> Path:
    path = d / name
    path.write_bytes(PRECIOUS)
    return path


OVERWRITE = {
    "closedloop --out": lambda d: (["closedloop", "--trials=20", "--out"], _existing_run(d)),
    "openloop --out": lambda d: (["openloop", "--samples=50", "--out"], _existing_run(d)),
    "calibration --out": lambda d: (["calibration", "--reps=2", "--out"], _existing_run(d)),
    "audit --out": lambda d: (
        ["audit", _write(d, "l.csv", GOOD_LOG), "--bootstrap=0", "--out"],
        _existing_run(d),
    ),
    "paper --out": lambda d: (["paper", "--quick", "--out"], _existing_run(d)),
    "sweep --out": lambda d: (
        ["sweep", _write(d, "s.toml", SWEEP_HEAD), "--out"],
        _existing_run(d),
    ),
    "openloop --rrd": lambda d: (["openloop", "--samples=50", "--rrd"], _existing_file(d, "x.rrd")),
    "closedloop --rrd": lambda d: (
        ["closedloop", "--trials=20", "--rrd"],
        _existing_file(d, "x.rrd"),
    ),
    "trial --rrd": lambda d: (["trial", "--rrd"], _existing_file(d, "x.rrd")),
    "audit --example": lambda d: (["audit", "--example"], _existing_file(d, "x.csv")),
    "--force on a directory that is no run": lambda d: (
        ["closedloop", "--trials=20", "--force", "--out"],
        _not_a_run(d),
    ),
}


@pytest.mark.parametrize("case", list(OVERWRITE))
def test_existing_outputs_are_never_replaced_without_force(case, tmp_path, cli_here):
    """An existing run directory, recording or log stays byte for byte as it was."""
    argv, target = OVERWRITE[case](tmp_path)
    before = tree_digest(target)
    status, out, err = cli_here(*argv, target)
    assert_one_error_line(status, out, err)
    assert "--force" in err or "--resume" in err, err
    assert tree_digest(target) == before


# ----------------------------------------------------------------------------- interruption


Proc = tuple[int, int]  # (pid, start time in clock ticks): a process, not a reusable number


def _stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (state first), or None."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _descendants(pid: int) -> set[Proc]:
    """Every live descendant of `pid`, from /proc."""
    children: dict[int, list[Proc]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (fields := _stat(int(entry))) and fields[0] != "Z":
            children.setdefault(int(fields[1]), []).append((int(entry), int(fields[19])))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child[0])
    return found


def _alive(proc: Proc) -> bool:
    """The process runs (not a zombie), and its pid was not given to another since."""
    fields = _stat(proc[0])
    return fields is not None and fields[0] != "Z" and int(fields[19]) == proc[1]


def _left_alive(procs, within_s: float) -> list[Proc]:
    """The processes of `procs` still alive after waiting up to `within_s` for them."""
    deadline = time.monotonic() + within_s
    while (left := [p for p in procs if _alive(p)]) and time.monotonic() < deadline:
        time.sleep(0.02)
    return left


class Started:
    """`composim` in a session of its own, so that whatever is left can be ended."""

    def __init__(self, *args, cwd=ROOT):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim.cli", *map(str, args)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            cwd=cwd,
            start_new_session=True,
        )
        self.seen: set[Proc] = set()

    def wait_for(self, condition, timeout=120.0, what="the run to start"):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.seen |= _descendants(self.proc.pid)
            if condition():
                return
            assert self.proc.poll() is None, f"ended before {what}: {self.proc.stderr.read()}"
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {what}")

    def interrupt(self, signum) -> tuple[int, float, str]:
        """Send `signum` to composim only; return (exit status, seconds to exit, stderr)."""
        self.seen |= _descendants(self.proc.pid)
        t0 = time.monotonic()
        self.proc.send_signal(signum)
        try:
            _, err = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.end()
            raise AssertionError("composim did not end within 30 s of the signal") from None
        return self.proc.returncode, time.monotonic() - t0, err

    def end(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        for proc in self.seen:
            if _alive(proc):  # never a later process that was given the same pid
                with contextlib.suppress(ProcessLookupError):
                    os.kill(proc[0], signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.communicate(timeout=30)


@contextlib.contextmanager
def started(*args, **kwargs):
    run = Started(*args, **kwargs)
    try:
        yield run
    finally:
        run.end()


EXIT_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}
SIGNALS = pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["INT", "TERM"])
GRACE_S = 2.0  # [s] from the signal to the exit, with margin for a loaded machine
STOP_S = 1.0  # [s] from composim's exit until none of its processes is left


def _status(run_dir: Path) -> str:
    return json.loads((run_dir / "manifest.json").read_text())["status"]


def assert_interrupted(run: Started, out: Path, signum, status, seconds, err):
    assert status == EXIT_STATUS[signum], err
    assert seconds < GRACE_S, f"{seconds:.2f} s from the signal to the exit"
    assert "Traceback" not in err, err
    word = "terminated" if signum == signal.SIGTERM else "interrupted"
    lines = err.strip().splitlines()
    assert lines[-1].startswith(f"composim: {word}"), err
    assert sum(line.startswith("composim: ") for line in lines) == 1, err
    assert _status(out) == "incomplete"
    assert not list(out.rglob("*.part")), "a temporary file was left behind"
    left = _left_alive(run.seen, STOP_S)
    assert not left, f"processes of the run are still alive: {left}"


@SIGNALS
@pytest.mark.signals
def test_interrupt_closedloop_run_directory(signum, tmp_path):
    out = tmp_path / "run"
    with started("closedloop", "--trials", "2000000", "--out", out) as run:
        run.wait_for(lambda: (out / "manifest.json").exists())
        time.sleep(0.3)
        status, seconds, err = run.interrupt(signum)
        assert_interrupted(run, out, signum, status, seconds, err)


@SIGNALS
@pytest.mark.signals
def test_interrupt_paper_ends_its_worker_processes(signum, tmp_path):
    """The paper's worker processes end with it (a pool would wait for their work)."""
    out = tmp_path / "paper"
    with started("paper", "--out", out, "--workers", "2", "--quiet") as run:
        run.wait_for(lambda: (out / "manifest.json").exists())
        run.wait_for(lambda: len(_descendants(run.proc.pid)) >= 2, what="the worker processes")
        time.sleep(0.5)  # the workers hold closed-loop suites of many seconds
        status, seconds, err = run.interrupt(signum)
        assert_interrupted(run, out, signum, status, seconds, err)


@pytest.mark.signals
def test_interrupt_paper_from_a_terminal(tmp_path):
    """Ctrl-C in a terminal signals the whole process group: the workers stay quiet (no
    KeyboardInterrupt traceback each) and end with the driver."""
    out = tmp_path / "paper"
    with started("paper", "--out", out, "--workers", "2", "--quiet") as run:
        run.wait_for(lambda: (out / "manifest.json").exists())
        run.wait_for(lambda: len(_descendants(run.proc.pid)) >= 2, what="the worker processes")
        time.sleep(0.5)
        run.seen |= _descendants(run.proc.pid)
        t0 = time.monotonic()
        os.killpg(run.proc.pid, signal.SIGINT)
        _, err = run.proc.communicate(timeout=30)
        seconds = time.monotonic() - t0
        assert_interrupted(run, out, signal.SIGINT, run.proc.returncode, seconds, err)
        assert err.count("composim: interrupted") == 1, err


@pytest.mark.signals
def test_killed_paper_driver_takes_its_workers_with_it(tmp_path):
    """SIGKILL of `composim paper` (no handler runs): its workers end within moments, also
    while the dead driver is not yet reaped by its parent (a zombie still answers kill 0)."""
    out = tmp_path / "paper"
    with started("paper", "--out", out, "--workers", "2", "--quiet") as run:
        run.wait_for(lambda: (out / "manifest.json").exists())
        run.wait_for(lambda: len(_descendants(run.proc.pid)) >= 2, what="the worker processes")
        time.sleep(0.5)
        workers = _descendants(run.proc.pid)
        run.seen |= workers
        os.kill(run.proc.pid, signal.SIGKILL)  # the driver only, left unreaped
        left = _left_alive(workers, 5.0)
        assert not left, f"workers still alive 5 s after the driver was killed: {left}"


SWEEP = """\
experiment = "closedloop"

[params]
trials = 24576
seed = 5

[grid]
rho = [-0.9, 0.9]
interface = ["independence", "oracle"]
"""


def _tasks_done(out: Path) -> int:
    return len(list((out / "tasks").glob("*.json"))) if (out / "tasks").is_dir() else 0


@pytest.fixture(scope="module")
def sweep_reference(tmp_path_factory) -> dict:
    """The sweep run without interruption (in-process, serial)."""
    d = tmp_path_factory.mktemp("sweep")
    (d / "s.toml").write_text(SWEEP)
    out = d / "reference"
    argv = ["sweep", str(d / "s.toml"), "--out", str(out), "--chunk-trials", "1024"]
    with (
        open(os.devnull, "w") as null,
        contextlib.redirect_stdout(null),
        contextlib.redirect_stderr(null),
    ):
        assert main(argv) == 0
    return {"file": d / "s.toml", "out": out}


@pytest.mark.parametrize(
    ("executor", "signum"),
    [("serial", signal.SIGINT), ("processes", signal.SIGTERM)],
    ids=["serial-INT", "processes-TERM"],
)
@pytest.mark.signals
def test_interrupt_sweep_then_resume(executor, signum, sweep_reference, tmp_path, cli_here):
    """An interrupted sweep is incomplete, keeps its finished tasks and resumes to the same
    results as a run that was never interrupted."""
    out = tmp_path / "sweep"
    args = ["sweep", sweep_reference["file"], "--out", out, "--chunk-trials", "1024"]
    extra = ["--executor", executor] + (["--workers", "2"] if executor == "processes" else [])
    with started(*args, *extra) as run:
        run.wait_for(lambda: _tasks_done(out) >= 4, what="four finished tasks")
        status, seconds, err = run.interrupt(signum)
        assert_interrupted(run, out, signum, status, seconds, err)
    done = _tasks_done(out)
    assert 4 <= done < 96
    status, _, err = cli_here(*args, "--resume")
    assert status == 0, err
    assert f"{96 - done} of 96 tasks run" in err
    assert _status(out) == "complete"
    reference = sweep_reference["out"]
    assert (out / "results.csv").read_bytes() == (reference / "results.csv").read_bytes()


SWALLOWING = """\
import os, signal, sys, threading, time
import sim.cli as cli

cli._install_handlers()
threading.Timer(0.1, os.kill, (os.getpid(), signal.SIGINT)).start()
t0, swallowed = time.monotonic(), None

def work():
    while time.monotonic() - t0 < 3:
        sum(range(1000))

kept = []
for attempt in range(2):
    try:
        work()
    except KeyboardInterrupt as exc:
        if swallowed is None:  # as a C extension whose import the signal cut short can
            swallowed = time.monotonic()
            if KEEP:  # as library code that catches it and keeps it
                kept.append(exc)
            continue
        print(f"{time.monotonic() - swallowed:.3f}")
        sys.exit(0)
sys.exit(1)
"""


@pytest.mark.parametrize("keep", [False, True], ids=["cleared", "kept"])
def test_a_swallowed_interrupt_is_raised_again(keep):
    """An interrupt that library code swallows (NumPy's import clears it when it lands in
    the registration of its types; other code may catch it and keep a reference) is raised
    again moments later: the command stops."""
    script = f"KEEP = {keep}\n" + SWALLOWING
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert proc.returncode == 0, f"never raised again: {proc.stderr[-500:]}"
    assert float(proc.stdout) < GRACE_S


LONG_TASKS = """\
experiment = "closedloop"

[params]
trials = 1000000
seed = 5
interface = "oracle"

[grid]
rho = [-0.9, 0.9]
"""  # 2 tasks of a million trials: about half a minute each on a core


@pytest.mark.signals
def test_interrupt_processes_sweep_does_not_wait_for_running_tasks(tmp_path):
    """Ctrl-C while the workers hold tasks of half a minute: the workers are ended at
    once (a pool's shutdown would wait for the tasks), exit 130 within about a second."""
    (tmp_path / "long.toml").write_text(LONG_TASKS)
    out = tmp_path / "sweep"
    args = ["sweep", tmp_path / "long.toml", "--out", out, "--chunk-trials", "1000000"]
    with started(*args, "--executor", "processes", "--workers", "2") as run:
        run.wait_for(lambda: (out / "manifest.json").exists())
        # the resource tracker, the forkserver and two workers
        run.wait_for(lambda: len(_descendants(run.proc.pid)) >= 4, what="the worker processes")
        time.sleep(1.0)  # the workers hold their tasks
        status, seconds, err = run.interrupt(signal.SIGINT)
        assert_interrupted(run, out, signal.SIGINT, status, seconds, err)
    assert _tasks_done(out) == 0


@pytest.mark.dask
@pytest.mark.signals
def test_interrupt_dask_sweep_while_the_cluster_starts(sweep_reference, tmp_path):
    """Ctrl-C while the local Dask cluster starts: exit 130, one line, no worker left."""
    out = tmp_path / "sweep"
    with started(
        "sweep", sweep_reference["file"], "--out", out, "--executor", "dask", "--workers", "2"
    ) as run:
        run.wait_for(lambda: (out / "manifest.json").exists())
        # the forkserver and the first nannies exist: the cluster is half started
        run.wait_for(lambda: len(_descendants(run.proc.pid)) >= 3, what="the cluster")
        status, seconds, err = run.interrupt(signal.SIGINT)
        assert_interrupted(run, out, signal.SIGINT, status, seconds, err)


# Moments [s] after the start at which a sweep is interrupted: the imports, the parser, the
# sweep file, the run directory, the forkserver (or the Dask cluster) and its workers
# starting, tasks running, the last ones finishing.
INTERRUPT_MOMENTS_S = {
    "processes": (0.08, 0.2, 0.35, 0.5, 0.7, 0.95, 1.3, 2.0),
    "dask": (0.9, 1.5, 2.1, 2.6),
}
# How each is signalled, in turn: SIGINT or SIGTERM to composim, SIGINT to its process
# group (Ctrl-C in a terminal: the workers get it too)
HOW = ((signal.SIGINT, False), (signal.SIGTERM, False), (signal.SIGINT, True))


def _interrupt_at(moment: float, signum, group: bool, args) -> tuple[int, float, str, list]:
    """Signal a run `moment` s after its start: (exit status, seconds from the signal to
    the exit, stderr, its processes still alive STOP_S after the exit)."""
    with started(*args) as run:
        time.sleep(moment)
        if group:
            run.seen |= _descendants(run.proc.pid)
            t0 = time.monotonic()
            os.killpg(run.proc.pid, signum)
            _, err = run.proc.communicate(timeout=30)
            status, seconds = run.proc.returncode, time.monotonic() - t0
        else:
            status, seconds, err = run.interrupt(signum)
        return status, seconds, err, _left_alive(run.seen, STOP_S)  # before end() kills


def _started_python_only(status: int, err: str) -> bool:
    """The signal came while the Python interpreter itself started, before the first line
    of composim ran: CPython was killed before it installs its handler, its site import was
    cut short, or it was still finding the `sim` package (a traceback of its own frames)."""
    if status == -signal.SIGINT and not err:
        return True
    frames = re.findall(r'^  File "([^"]*)"', err, flags=re.MULTILINE)
    return "init_import_site" in err or (
        err.rstrip().endswith("KeyboardInterrupt") and all(f.startswith("<frozen") for f in frames)
    )


@pytest.mark.dask
@pytest.mark.signals
def test_interrupt_at_any_moment_is_one_line_and_exit_130(sweep_reference, tmp_path):
    """SIGINT or SIGTERM at any moment of a sweep on worker processes or Dask: the exit
    status of the signal, within about a second, one line and no traceback (also not from
    a worker, the forkserver or the cluster being started), no process left, and a run
    directory that is incomplete or absent."""
    runs = []
    for executor, moments in INTERRUPT_MOMENTS_S.items():
        for i, moment in enumerate(moments):
            out = tmp_path / f"{executor}-at{moment}"
            args = ["sweep", sweep_reference["file"], "--out", out, "--chunk-trials", "1024"]
            args += ["--executor", executor, "--workers", "2"]
            runs.append((moment, *HOW[i % len(HOW)], out, args))
    with ThreadPoolExecutor(max_workers=3) as pool:
        ended = list(pool.map(lambda r: _interrupt_at(r[0], r[1], r[2], r[4]), runs))
    problems, interrupted = [], 0
    for (moment, signum, group, out, args), result in zip(runs, ended, strict=True):
        status, seconds, err, left = result
        if status == 0 or _started_python_only(status, err):
            continue  # finished before the signal, or the signal came before composim did
        interrupted += 1
        lines = err.strip().splitlines()
        word = "terminated" if signum == signal.SIGTERM else "interrupted"
        failed = [
            what
            for what, ok in (
                (f"exit status {EXIT_STATUS[signum]}", status == EXIT_STATUS[signum]),
                (f"exit within {GRACE_S} s", seconds < GRACE_S),
                (
                    "sweep progress or composim lines only",
                    all(line.startswith(("sweep: ", "composim: ")) for line in lines),
                ),
                ("one composim line", sum(line.startswith("composim: ") for line in lines) == 1),
                (f"'composim: {word}' last", lines and lines[-1].startswith(f"composim: {word}")),
                (
                    "run directory incomplete or absent",
                    not out.exists() or _status(out) == "incomplete",
                ),
                ("no temporary file", not list(out.rglob("*.part"))),
                (f"no process left {STOP_S} s after the exit (left: {left})", not left),
            )
            if not ok
        ]
        if failed:
            how = f"{signal.Signals(signum).name}{' to the group' if group else ''}"
            problems.append(
                f"{args[7]} at {moment} s ({how}): exit {status} after {seconds:.2f} s; "
                f"not met: {'; '.join(failed)}; stderr: {err[-600:]}"
            )
    assert not problems, "\n".join(problems)
    assert interrupted >= len(runs) // 2, "too few runs were interrupted"


# ----------------------------------------------------------------------------- numerics

ALL_INTERFACES = (*PAPER_INTERFACES, "budget:0.5", "conformal")
SMALL_OPENLOOP = dict(samples=4000, n_cal=200, interfaces=ALL_INTERFACES)


def _nulls(document) -> list[str]:
    """Paths of every null in a JSON document (NaN and inf are written as null)."""
    found = []

    def walk(x, path):
        if isinstance(x, dict):
            for k, v in x.items():
                walk(v, f"{path}.{k}")
        elif isinstance(x, list):
            for i, v in enumerate(x):
                walk(v, f"{path}[{i}]")
        elif x is None:
            found.append(path)

    walk(json.loads(to_json(document)), "")
    return found


def assert_documented_nulls(rows: list[dict]) -> None:
    """Only the documented undefined values are null: the NLL of conformal (no density) and
    of a degenerate Gaussian law (variance 0: -inf at its point, written null)."""
    for i, path in enumerate(_nulls({"rows": rows})):
        index = int(re.match(r"\.rows\[(\d+)\]", path).group(1))
        row = rows[index]
        assert path.endswith(".nll"), (i, path, row)
        assert row["interface"] == "conformal" or row["variance"] == 0.0, (path, row)


@pytest.mark.parametrize(
    ("sigma_p", "sigma_v"), [(0.3, 0.2), (0.25, 0.7), (1.3, 0.11), (0.05, 1.9)]
)
@pytest.mark.parametrize("rho", [-1.0, 1.0])
def test_degenerate_law_is_exact(rho, sigma_p, sigma_v):
    """|rho| = 1 at h = -rho sigma_p / sigma_v: e_h = 0, so the oracle's variance is 0, every
    coverage and analytic coverage 1, its risk exact (Brier 0, ECE 0), its NLL -inf."""
    h = -rho * sigma_p / sigma_v
    config = OpenLoopConfig(
        rho=(rho,), horizon=(h,), sigma_p=sigma_p, sigma_v=sigma_v, **SMALL_OPENLOOP
    )
    rows = run_openloop(config)
    for row in rows:
        assert all(c == 1.0 for c in row["coverage"].values()), row
        assert all(c == 1.0 for c in row["analytic_coverage"].values()), row
    oracle = next(r for r in rows if r["interface"] == "oracle")
    assert oracle["variance"] == 0.0
    assert oracle["nll"] == -math.inf
    assert oracle["brier"] == 0.0 and oracle["ece"] == 0.0
    assert_documented_nulls(rows)


@pytest.mark.parametrize("rho", [-1.0, -0.5, 0.0, 1.0])
def test_zero_horizon_every_variance_is_the_position_variance(rho):
    """h = 0: e_h = e_p, so every model interface says sigma_p^2, exactly, and covers at its
    level; the fitted ones say the calibration set's variance of e_p."""
    config = OpenLoopConfig(rho=(rho,), horizon=(0.0,), **SMALL_OPENLOOP)
    rows = run_openloop(config)
    e_p = calibration_errors(config_law(config, rho), config.seed, config.n_cal)[:, 0]
    for row in rows:
        if row["interface"] == "empirical":
            assert row["variance"] == pytest.approx(np.var(e_p, ddof=1), rel=1e-12)
        elif row["interface"] == "conformal":
            assert row["variance"] == pytest.approx(np.var(e_p), rel=1e-12)
        else:
            assert row["variance"] == config.sigma_p**2, row
            for level, value in row["analytic_coverage"].items():
                assert value == pytest.approx(float(level), abs=1e-12)
    assert_documented_nulls(rows)


def config_law(config, rho):
    from estimators.laws import make_error_law

    return make_error_law(config.sigma_p, config.sigma_v, rho)


@pytest.mark.parametrize(("sigma_p", "sigma_v"), [(0.3, 1e-9), (0.3, 1e6), (1e-9, 0.2)])
@pytest.mark.parametrize("rho", [-1.0, -0.9, 0.0, 0.9, 1.0])
def test_extreme_sigma_ratios_follow_the_closed_forms(rho, sigma_p, sigma_v):
    """sigma_v tiny or huge next to sigma_p: finite results equal to Eq. 3 and Eq. 5."""
    h = 3.0
    config = OpenLoopConfig(
        rho=(rho,), horizon=(h,), sigma_p=sigma_p, sigma_v=sigma_v, **SMALL_OPENLOOP
    )
    rows = run_openloop(config)
    assert_documented_nulls(rows)
    true_var = sigma_p**2 + h * h * sigma_v**2 + 2 * h * rho * sigma_p * sigma_v
    expected = {
        "independence": sigma_p**2 + h * h * sigma_v**2,
        "oracle": true_var,
        "robust": (sigma_p + h * sigma_v) ** 2,
        "budget:0.5": sigma_p**2 + h * h * sigma_v**2 + h * sigma_p * sigma_v,
    }
    from scipy.special import ndtr

    for row in rows:
        if row["interface"] not in expected:
            continue
        assert row["variance"] == pytest.approx(expected[row["interface"]], rel=1e-12)
        for level, value in row["analytic_coverage"].items():
            ratio = math.sqrt(expected[row["interface"]] / true_var)
            closed = 2 * ndtr(central_quantile(float(level)) * ratio) - 1
            assert value == pytest.approx(closed, abs=1e-9), (row["interface"], level)
        for key in ("nll", "brier", "ece"):
            assert math.isfinite(row[key]), (key, row)


def _closedloop(**kw) -> dict:
    from sim.experiments.closedloop import closedloop_document

    config = ClosedLoopConfig(**{"trials": 300, "interfaces": ALL_INTERFACES, **kw})
    document = closedloop_document(config, run_closedloop(config))
    assert _nulls({"rows": document["rows"]}) == []
    return {(r["rho"], r["interface"], r["alpha"]): r for r in document["rows"]}


def test_alpha_near_one_always_goes():
    """alpha = 1 - 1e-9: a Gaussian risk with s >= sigma_p sqrt(1 - rho^2) stays below it,
    so the robot never stops: 30 steps, 6.0 s, no timeout (conformal's empirical risk can be
    exactly 1, so it may stop)."""
    rows = _closedloop(rho=(-0.9, 0.0, 0.9), alpha=(1 - 1e-9,))
    for (_, interface, _), row in rows.items():
        if interface == "conformal":
            continue
        assert row["mean_stop_steps"] == 0.0, row
        assert row["mean_completion_time_s"] == pytest.approx(6.0, abs=1e-9), row
        assert row["timeouts"] == 0


def test_alpha_near_zero_is_finite_and_cautious():
    """alpha = 1e-9: no NaN, and on every matched trial the robot stops at least as often as
    at alpha = 0.05, by more than 4 standard errors on average.

    Per trial this is exact: the risk depends on the robot's position and the step's draws
    only, so at the same position a stricter threshold goes only where a laxer one does;
    both robots move on the same grid, so the stricter one is never ahead and never finishes
    first. The mean excess is tested against the sd of the per-trial excess over sqrt(n).
    """
    rows = _closedloop(rho=(-1.0, 0.0, 1.0), alpha=(1e-9, 0.05))  # no NaN in any row
    config = ClosedLoopConfig(
        trials=300, interfaces=ALL_INTERFACES, rho=(-1.0, 0.0, 1.0), alpha=(1e-9, 0.05)
    )
    result = run_closedloop(config)
    for rho, interface, alpha in rows:
        if alpha != 1e-9:
            continue
        strict, lax = result.at(rho, interface, 1e-9), result.at(rho, interface, 0.05)
        excess = strict.stop_steps.astype(float) - lax.stop_steps
        assert np.all(excess >= 0) and np.all(strict.steps >= lax.steps), (interface, rho)
        se = excess.std(ddof=1) / math.sqrt(excess.size)
        assert excess.mean() > 4.0 * se, (interface, rho, excess.mean(), se)


def test_radius_larger_than_the_world_times_out():
    """A conflict radius of 1 km: the risk is 1 before the commit line, so the robot never
    moves and every trial times out after max_steps, without a collision."""
    rows = _closedloop(rho=(-1.0, 0.0, 1.0), radius=1e3)
    steps = PAPER_SCENARIO.max_steps
    for row in rows.values():
        assert row["timeouts"] == row["trials"] == 300, row
        assert row["mean_stop_steps"] == steps
        assert row["mean_completion_time_s"] == pytest.approx(steps * PAPER_SCENARIO.dt)
        assert row["collisions"] == 0


@pytest.mark.parametrize("rho", [-1.0, 1.0])
def test_engines_agree_on_degenerate_laws(rho):
    """The pymunk world and the batch engine agree bit for bit at |rho| = 1 (where the
    oracle's variance reaches exactly 0 at tau = sigma_p / sigma_v)."""
    from sim.model.outcomes import FIELDS

    kw = dict(rho=(rho,), interfaces=("oracle", "empirical"), alpha=(0.05, 1 - 1e-9), trials=24)
    batch = run_closedloop(ClosedLoopConfig(engine="batch", **kw))
    world = run_closedloop(ClosedLoopConfig(engine="pymunk", **kw))
    for a, b in zip(batch.outcomes, world.outcomes, strict=True):
        for name in FIELDS:
            assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_degenerate_calibration_study_covers_exactly():
    """rho = -1 at h = sigma_p / sigma_v: the composed test error is exactly 0, so every
    repetition covers it (test coverage 1) and its analytic coverage is 1."""
    from sim.experiments.calibration import CalibrationStudyConfig, run_calibration_study

    config = CalibrationStudyConfig(rho=(-1.0,), horizon=1.5, reps=20, test_samples=500)
    for row in run_calibration_study(config):
        assert set(row["test_coverage_quantiles"].values()) == {1.0}, row
        assert set(row["analytic_coverage_quantiles"].values()) == {1.0}, row
        assert row["fraction_within_tolerance"] == 0.0  # 100% is 5 points off 95%


def test_cli_edge_values_have_no_undocumented_null(cli_here):
    """Through the command line: the smallest sample, |rho| = 1, h = 0 and negative h."""
    status, out, err = cli_here(
        "openloop",
        "--samples=2",
        "--n-cal=3",
        "--rho=-1,0,1",
        "--horizon=-1.5,0,1.5",
        "--interface=" + ",".join(ALL_INTERFACES),
        "--format=json",
    )
    assert status == 0, err
    assert_documented_nulls(json.loads(out)["rows"])


# ----------------------------------------------------------------------------- network


def _listening(pids: set[int]) -> list[tuple[int, str, int]]:
    """(pid, local address, port) of every listening TCP socket that `pids` hold."""
    owner = {}
    for pid in pids:
        with contextlib.suppress(OSError):
            for fd in os.listdir(f"/proc/{pid}/fd"):
                with contextlib.suppress(OSError):
                    link = os.readlink(f"/proc/{pid}/fd/{fd}")
                    if link.startswith("socket:["):
                        owner[link[8:-1]] = pid
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError), open(table) as f:
            for line in f.readlines()[1:]:
                fields = line.split()
                local, state, inode = fields[1], fields[3], fields[9]
                if state != "0A" or inode not in owner:  # 0A: LISTEN
                    continue
                address, port = local.split(":")
                found.append((owner[inode], _address(address), int(port, 16)))
    return found


def _address(hex_address: str) -> str:
    raw = bytes.fromhex(hex_address)
    if len(raw) == 4:
        return socket.inet_ntop(socket.AF_INET, raw[::-1])
    words = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
    return socket.inet_ntop(socket.AF_INET6, words)


LOOPBACK = ("127.0.0.1", "::1", "::ffff:127.0.0.1")


@pytest.mark.dask
def test_dask_local_cluster_listens_on_loopback_only(sweep_reference, tmp_path):
    """Scheduler, nannies and workers of `sweep --executor dask` bind 127.0.0.1 only."""
    out = tmp_path / "sweep"
    seen: set[tuple[int, str, int]] = set()
    with started(
        "sweep",
        sweep_reference["file"],
        "--out",
        out,
        "--executor",
        "dask",
        "--workers",
        "2",
        "--chunk-trials",
        "24576",  # 4 tasks: the cluster is what is looked at
    ) as run:
        while run.proc.poll() is None:
            pids = {run.proc.pid} | {pid for pid, _ in _descendants(run.proc.pid)}
            seen |= set(_listening(pids))
            time.sleep(0.05)
        assert run.proc.returncode == 0, run.proc.stderr.read()
    assert len({pid for pid, _, _ in seen}) >= 3, seen  # scheduler, nannies, workers
    assert all(address in LOOPBACK for _, address, _ in seen), seen


@pytest.mark.dask
def test_dask_local_cluster_refuses_clients_without_its_certificate():
    """composim's local cluster speaks TLS with mutual authentication under a certificate
    made for it: another local user can reach its ports but not submit work, neither in
    plain TCP nor with a certificate of their own. (The HTTP server serves no route.)"""
    from distributed import Client
    from distributed.security import Security

    from sim.parallel.executors import start_local_cluster

    cluster = start_local_cluster(1)
    try:
        address = cluster.scheduler_address
        assert address.startswith("tls://127.0.0.1:"), address
        for intruder in (
            {"address": address.replace("tls://", "tcp://")},
            {"address": address, "security": Security.temporary()},
        ):
            with pytest.raises((OSError, TimeoutError)):
                Client(**intruder, timeout="2s")
        with Client(cluster) as client:  # the cluster's own credentials
            assert client.submit(sum, [1, 2]).result() == 3
    finally:
        cluster.close()


def _strace_connections(log: Path) -> list[str]:
    """Addresses of every IPv4/IPv6 connect() and bind() in an strace log."""
    addresses = []
    for line in log.read_text().splitlines():
        if not re.search(r"\b(connect|bind)\(", line) or "AF_INET" not in line:
            continue
        v4 = re.search(r'inet_addr\("([^"]+)"\)', line)
        v6 = re.search(r'inet_pton\(AF_INET6, "([^"]+)"', line)
        addresses.append(v4.group(1) if v4 else v6.group(1) if v6 else line)
    return addresses


STRACE = ("strace", "-f", "-qq", "-e", "trace=connect,bind")
STRACE_DRIVER = """
import sys
from sim.cli import main
runs = {runs!r}
for argv in runs:
    status = main(argv)
    assert status == 0, (argv, status)
"""


@pytest.mark.dask
def test_no_command_connects_beyond_loopback(tmp_path):
    """Every command, traced by strace (children too): connect() and bind() only on
    loopback. Rerun's recordings are native code, which a Python-level check would miss."""
    if shutil.which("strace") is None:
        pytest.skip("strace is not installed")
    log_csv = tmp_path / "log.csv"
    s = tmp_path / "s.toml"
    s.write_text('experiment = "closedloop"\n[params]\ntrials = 200\n[grid]\nrho = [0.5]\n')
    runs = [
        [
            "openloop",
            "--samples=500",
            "--rrd",
            str(tmp_path / "o.rrd"),
            "--out",
            str(tmp_path / "o"),
        ],
        [
            "closedloop",
            "--trials=300",
            "--rho=0.9",
            "--interface=independence",
            "--record-collisions=1",
            "--rrd",
            str(tmp_path / "c.rrd"),
            "--out",
            str(tmp_path / "c"),
        ],
        ["trial", "--rrd", str(tmp_path / "t.rrd")],
        ["calibration", "--reps=3", "--out", str(tmp_path / "k")],
        ["audit", "--example", str(log_csv)],
        ["audit", str(log_csv), "--bootstrap=20", "--out", str(tmp_path / "a")],
        ["sweep", str(s), "--out", str(tmp_path / "s1")],
        ["sweep", str(s), "--out", str(tmp_path / "s2"), "--executor", "dask", "--workers", "1"],
    ]
    trace = tmp_path / "strace.log"
    proc = subprocess.run(
        [*STRACE, "-o", str(trace), sys.executable, "-c", STRACE_DRIVER.format(runs=runs)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    if proc.returncode != 0 and "ptrace" in proc.stderr:
        pytest.skip(f"strace cannot trace here: {proc.stderr.strip()[:200]}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    addresses = _strace_connections(trace)
    assert addresses, "the Dask sweep connects on loopback: the trace should show it"
    outside = [a for a in addresses if a not in LOOPBACK]
    assert not outside, outside


def test_no_outbound_connection_with_the_network_blocked(tmp_path, cli_here, monkeypatch):
    """In-process, with every Python socket connect to a non-loopback address refused: the
    commands succeed, so none of them needs the network."""
    attempts = []
    real_connect, real_connect_ex = socket.socket.connect, socket.socket.connect_ex

    def guarded(real):
        def connect(self, address):
            host = address[0] if isinstance(address, tuple) else address
            if self.family in (socket.AF_INET, socket.AF_INET6) and host not in LOOPBACK:
                attempts.append(address)
                raise OSError("network blocked by the test")
            return real(self, address)

        return connect

    monkeypatch.setattr(socket.socket, "connect", guarded(real_connect))
    monkeypatch.setattr(socket.socket, "connect_ex", guarded(real_connect_ex))
    log_csv = tmp_path / "log.csv"
    for argv in (
        ["openloop", "--samples=500", "--rrd", tmp_path / "o.rrd"],
        ["closedloop", "--trials=50", "--out", tmp_path / "c"],
        ["trial", "--rrd", tmp_path / "t.rrd"],
        ["audit", "--example", log_csv],
        ["audit", log_csv, "--bootstrap=20", "--out", tmp_path / "a"],
    ):
        status, _, err = cli_here(*argv)
        assert status == 0, err
    assert attempts == []


def test_viz_never_calls_rerun_network_apis():
    """Recordings are files: no viewer spawn, gRPC connect or server in composim's code."""
    forbidden = {"connect", "connect_grpc", "connect_tcp", "spawn", "serve", "serve_web"}
    forbidden |= {"serve_grpc", "serve_web_viewer", "send_recording", "stdout"}
    hits = []
    for path in _sources():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if (
                isinstance(node, ast.Attribute)
                and node.attr in forbidden
                and isinstance(node.value, ast.Name)
                and node.value.id in ("rr", "rerun")
            ):
                hits.append(f"{path}:{node.lineno}: rr.{node.attr}")
    assert not hits, hits


# ----------------------------------------------------------------------------- untrusted


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_no_code_executes_data():
    """No pickle, eval, exec, compile, yaml.load, marshal or np.load(allow_pickle) anywhere
    in composim's packages: reading a file can only give data."""
    calls = {"eval", "exec", "compile", "__import__"}
    attributes = {
        ("pickle", "load"),
        ("pickle", "loads"),
        ("marshal", "load"),
        ("marshal", "loads"),
        ("yaml", "load"),
        ("yaml", "unsafe_load"),
        ("np", "load"),
        ("numpy", "load"),
        ("shelve", "open"),
        ("dill", "load"),
        ("cloudpickle", "load"),
    }
    hits = []
    for path in _sources():
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
                if any(n.split(".")[0] in ("pickle", "marshal", "shelve", "dill") for n in names):
                    hits.append(f"{path}:{node.lineno}: import")
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            if isinstance(f, ast.Name) and f.id in calls:
                hits.append(f"{path}:{node.lineno}: {f.id}()")
            if (
                isinstance(f, ast.Attribute)
                and isinstance(f.value, ast.Name)
                and (f.value.id, f.attr) in attributes
            ):
                hits.append(f"{path}:{node.lineno}: {f.value.id}.{f.attr}()")
            for keyword in node.keywords:
                if keyword.arg == "allow_pickle":
                    hits.append(f"{path}:{node.lineno}: allow_pickle")
    assert not hits, hits


CODE = "__import__('os').system('touch {marker}')"


def test_code_in_a_sweep_file_is_data(tmp_path, cli_here):
    """Python in a sweep file's strings is a name to check, never code to run."""
    marker = tmp_path / "pwned"
    text = (
        'experiment = "closedloop"\n[params]\ntrials = 20\n'
        f'interface = "{CODE.format(marker=marker)}"\n'
    )
    path = tmp_path / "s.toml"
    path.write_text(text)
    status, out, err = cli_here("sweep", path, "--out", tmp_path / "o")
    assert_one_error_line(status, out, err)
    assert "params.interface" in err and "unknown interface" in err
    assert not marker.exists()


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_code_in_a_log_is_data(fmt, tmp_path, capsys, cli_here):
    """Python in a log's cells and column names is text: a group label, a refused number."""
    marker = tmp_path / "pwned"
    code = CODE.format(marker=marker)
    n = 40
    rng = np.random.default_rng(1)
    table = pa.table(
        {
            "e_p": rng.normal(size=n),
            "e_v": rng.normal(size=n),
            code: [code if i % 2 else "=cmd|' /C calc'!A0" for i in range(n)],
        }
    )
    path = tmp_path / f"log.{fmt}"
    if fmt == "csv":
        import pyarrow.csv as pacsv

        pacsv.write_csv(table, path)
    else:
        pq.write_table(table, path)
    status, out, err = cli_here("audit", path, "--group-by", code, "--bootstrap=0", "--format=json")
    assert status == 0, err
    labels = {row["group"] for row in json.loads(out)["rows"]}
    assert code in labels
    status, out, err = cli_here("audit", path, "--errors", f"e_p,{code}")
    assert_one_error_line(status, out, err)
    assert "not numeric" in err
    assert not marker.exists()


@pytest.mark.parametrize(
    "name", ["../x", "/etc/passwd", "a/../../x", "", ".", "a\\..\\x", "nul\x00byte", "a/.."]
)
def test_member_path_refuses_names_outside_the_run_directory(name, tmp_path):
    with pytest.raises(UsageError, match="not a file name inside the run directory"):
        member_path(tmp_path, name)


def test_member_path_refuses_a_symlink_out_of_the_directory(tmp_path):
    run = tmp_path / "run"
    (run / "recordings").mkdir(parents=True)
    (run / "outside").symlink_to(tmp_path)
    assert member_path(run, "recordings/x.rrd") == run / "recordings" / "x.rrd"
    with pytest.raises(UsageError):
        member_path(run, "outside/x")


def test_run_directory_writes_nothing_outside_itself(tmp_path):
    run = RunDirectory(tmp_path / "run", command="test", config={"seed": 1})
    for name in ("../escaped.txt", str(tmp_path / "escaped.txt")):
        with pytest.raises(UsageError):
            run.write_text(name, "x")
        with pytest.raises(UsageError):
            run.add(name)
    assert not (tmp_path / "escaped.txt").exists()
    run.finish()
    assert set(json.loads((run.path / "manifest.json").read_text())["files"]) == {"config.toml"}


TAMPER_SWEEP = """\
experiment = "closedloop"

[params]
trials = 32
seed = 3
interface = "oracle"

[grid]
rho = [-0.9, 0.9]
"""  # 2 grid points x 2 tasks of 16 trials


def _manifest(d: Path) -> dict:
    return json.loads((d / "manifest.json").read_text())


def _set_manifest(d: Path, edit) -> None:
    m = _manifest(d)
    m["status"] = "incomplete"
    edit(m)
    (d / "manifest.json").write_text(json.dumps(m))


def _set_task(d: Path, edit) -> None:
    path = d / "tasks" / "00000.json"
    record = json.loads(path.read_text())
    edit(record)
    path.write_text(json.dumps(record))


def _symlinked_folder(d: Path, folder: str) -> None:
    """`folder` of the run replaced by a link to a folder outside it holding a copy of the
    run's files and a temporary-looking file that a clean-up would delete."""
    _set_manifest(d, lambda m: None)
    outside = d.parent / "outside"
    shutil.copytree(d / folder, outside)
    (outside / ".00000.json.x.part").write_text("not composim's\n")
    shutil.rmtree(d / folder)
    (d / folder).symlink_to(outside)


def _symlinked_file(d: Path, name: str) -> None:
    """A file of the run replaced by a link to a copy of it outside the run."""
    _set_manifest(d, lambda m: None)
    outside = d.parent / "outside-file"
    shutil.copyfile(d / name, outside)
    (d / name).unlink()
    (d / name).symlink_to(outside)


def _fifo(d: Path, name: str) -> None:
    _set_manifest(d, lambda m: None)
    (d / name).unlink()
    os.mkfifo(d / name)


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


TAMPERED = {
    "file list outside": lambda d: _set_manifest(
        d, lambda m: m.update(files={"../../evil": "0", "/etc/passwd": "0"})
    ),
    "manifest not an object": lambda d: (d / "manifest.json").write_text("[1, 2]"),
    "manifest a FIFO": lambda d: _fifo(d, "manifest.json"),
    "manifest a link outside": lambda d: _symlinked_file(d, "manifest.json"),
    "chunk_trials text": lambda d: _set_manifest(
        d, lambda m: m["sweep"].update(chunk_trials="../x")
    ),
    "chunk_trials zero": lambda d: _set_manifest(d, lambda m: m["sweep"].update(chunk_trials=0)),
    "chunk_trials boolean": lambda d: _set_manifest(
        d, lambda m: m["sweep"].update(chunk_trials=True)
    ),
    "chunk_trials huge": lambda d: _set_manifest(
        d, lambda m: m["sweep"].update(chunk_trials=10**30)
    ),
    "trial_parts text": lambda d: _set_manifest(d, lambda m: m["sweep"].update(trial_parts="no")),
    "resumed not a list": lambda d: _set_manifest(d, lambda m: m.update(resumed={"a": 1})),
    "timings not a table": lambda d: _set_manifest(d, lambda m: m.update(timings_s=[1])),
    "config hash not text": lambda d: _set_manifest(
        d, lambda m: m["sweep"].update(config_hash=[1])
    ),
    "task totals unknown key": lambda d: (
        _set_manifest(d, lambda m: None),
        _set_task(d, lambda r: r["totals"].update(evil=1)),
    ),
    "task totals code": lambda d: (
        _set_manifest(d, lambda m: None),
        _set_task(d, lambda r: r.update(totals=CODE.format(marker=d / "pwned"))),
    ),
    "task totals wrong count": lambda d: (
        _set_manifest(d, lambda m: None),
        _set_task(d, lambda r: r["totals"].update(trials=5)),
    ),
    "task totals negative": lambda d: (
        _set_manifest(d, lambda m: None),
        _set_task(d, lambda r: r["totals"].update(collisions=-3)),
    ),
    "task totals float": lambda d: (
        _set_manifest(d, lambda m: None),
        _set_task(d, lambda r: r["totals"].update(collisions=1.5)),
    ),
    "task totals more collisions than trials": lambda d: (
        _set_manifest(d, lambda m: None),
        _set_task(d, lambda r: r["totals"].update(collisions=17)),
    ),
    "task totals impossible sums": lambda d: (
        _set_manifest(d, lambda m: None),
        _set_task(d, lambda r: r["totals"].update(steps_sq_sum=0)),
    ),
    "task of another sweep": lambda d: (
        _set_manifest(d, lambda m: None),
        _set_task(d, lambda r: r.update(config_hash="0" * 64)),
    ),
    "task record not an object": lambda d: (
        _set_manifest(d, lambda m: None),
        (d / "tasks" / "00000.json").write_text('"totals"'),
    ),
    "task record truncated": lambda d: (
        _set_manifest(d, lambda m: None),
        _truncate(d / "tasks" / "00000.json"),
    ),
    "task record a FIFO": lambda d: _fifo(d, "tasks/00000.json"),
    "task record a link outside": lambda d: _symlinked_file(d, "tasks/00000.json"),
    "trial part truncated": lambda d: (
        _set_manifest(d, lambda m: None),
        _truncate(d / "trials" / "part-00001.parquet"),
    ),
    "trial part a link outside": lambda d: _symlinked_file(d, "trials/part-00001.parquet"),
    "results a link outside": lambda d: _symlinked_file(d, "results.csv"),
    "tasks symlinked outside": lambda d: _symlinked_folder(d, "tasks"),
    "trials symlinked outside": lambda d: _symlinked_folder(d, "trials"),
}
# A record that cannot be trusted is computed again: the run then ends as if never tampered.
RECOMPUTED = {c for c in TAMPERED if c.startswith(("task ", "trial part"))}


@pytest.mark.parametrize("case", list(TAMPERED))
def test_resume_of_a_tampered_sweep_run_is_refused_or_safe(case, tmp_path, cli_here):
    """--resume reads a run directory written by anyone: a corrupt or hostile manifest or
    task record is refused in one line or computed again, nothing outside the run is read
    through a link, written or deleted, and a task computed again gives the true results."""
    path = tmp_path / "s.toml"
    path.write_text(TAMPER_SWEEP)
    out = tmp_path / "run"
    args = ["sweep", path, "--out", out, "--chunk-trials", "16"]
    status, _, err = cli_here(*args)
    assert status == 0, err
    truth = (out / "results.csv").read_bytes()
    TAMPERED[case](out)
    (out / "results.csv").unlink(missing_ok=True) if case in RECOMPUTED else None
    outside_before = {
        p: p.read_bytes() if p.is_file() else None
        for p in tmp_path.rglob("*")
        if out not in p.parents and p != out and not p.is_fifo()
    }
    status, _, err = cli_here("sweep", path, "--out", out, "--resume")
    outside_after = {
        p: p.read_bytes() if p.is_file() else None
        for p in tmp_path.rglob("*")
        if out not in p.parents and p != out and not p.is_fifo()
    }
    assert "Traceback" not in err, err
    assert status == 0 or (status == 2 and err.count("\n") == 1), (status, err)
    assert outside_after == outside_before, "a file outside the run was touched"
    assert not (out / "pwned").exists()
    tasks = out / "tasks"
    if not tasks.is_symlink():
        assert len(list(tasks.glob("*.json"))) <= 4  # the run's own 4 tasks
    if case in RECOMPUTED:
        assert status == 0, err
        assert "computing it again" in err or "computing them again" in err, err
        assert "1 of 4 tasks run" in err, err
        assert (out / "results.csv").read_bytes() == truth
