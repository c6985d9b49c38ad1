"""Parameter sweeps: sweep files, bit-identical results on every executor, resume, bad input.

Tests that start a Dask cluster are marked `dask`; the tests that kill a process (the driver
with SIGKILL, or a Dask worker) are marked `signals`. Deselect them with
`pytest -m "not dask and not signals"`.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from sim.cli import main
from sim.errors import UsageError
from sim.parallel.sweep import read_part_tables
from sim.parallel.sweepfile import load_sweep
from sim.parallel.tasks import plan_tasks

SMALL = """\
experiment = "closedloop"

[params]
trials = 3000
seed = 7

[grid]
rho = [-0.9, 0.9]
interface = ["independence", "oracle"]
alpha = [0.05, 0.1]
"""
SMALL_CLOSEDLOOP = [
    "--rho=-0.9,0.9",
    "--interface=independence,oracle",
    "--alpha=0.05,0.1",
    "--trials=3000",
    "--seed=7",
]

# long enough to be interrupted: 4 conditions x 24 tasks of 1024 trials
LONG = """\
experiment = "closedloop"

[params]
trials = 24576
seed = 11
alpha = 0.05

[grid]
rho = [-0.9, 0.9]
interface = ["independence", "oracle"]
"""


def composim(*args, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sim.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def start_composim(*args) -> subprocess.Popen:
    """Start `composim` in a session of its own, so that its whole tree can be ended."""
    return subprocess.Popen(
        [sys.executable, "-m", "sim.cli", *map(str, args)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def end_session(proc: subprocess.Popen) -> None:
    """End what is left of a process tree started by `start_composim`."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)


def wait_for_tasks(run: Path, at_least: int, proc: subprocess.Popen, timeout=120) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        n = len(list((run / "tasks").glob("*.json"))) if (run / "tasks").is_dir() else 0
        if n >= at_least:
            return n
        assert proc.poll() is None, "the sweep ended before it could be interrupted"
        time.sleep(0.01)
    raise AssertionError("no task finished in time")


def same_table(a: pa.Table, b: pa.Table) -> bool:
    """Same schema and values, whatever the chunks (each part has its own dictionaries)."""
    return a.schema == b.schema and a.combine_chunks().equals(b.combine_chunks())


def assert_same_results(a: Path, b: Path, parts: bool = True) -> None:
    """Bytes of results.csv, contents of results.parquet and of every trial part."""
    assert (a / "results.csv").read_bytes() == (b / "results.csv").read_bytes()
    assert pq.read_table(a / "results.parquet").equals(pq.read_table(b / "results.parquet"))
    if parts:
        assert same_table(read_part_tables(a), read_part_tables(b))


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("sweeps")
    (d / "small.toml").write_text(SMALL)
    (d / "long.toml").write_text(LONG)
    return {"dir": d, "small": d / "small.toml", "long": d / "long.toml"}


@pytest.fixture(scope="module")
def reference(files) -> dict:
    """The small sweep run serially (chunks of 1024: 3 tasks per condition)."""
    out = files["dir"] / "serial"
    proc = composim("sweep", files["small"], "--out", out, "--chunk-trials", 1024, "--format=json")
    assert proc.returncode == 0, proc.stderr
    return {"out": out, "document": json.loads(proc.stdout), "stderr": proc.stderr}


@pytest.fixture(scope="module")
def long_reference(files) -> Path:
    out = files["dir"] / "long-serial"
    proc = composim("sweep", files["long"], "--out", out, "--chunk-trials", 1024)
    assert proc.returncode == 0, proc.stderr
    return out


# ----------------------------------------------------------------------------- sweep files


def test_grid_order_zip_groups_and_resolved_config(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(
        'experiment = "closedloop"\n'
        "[params]\ntrials = 10\n"
        '[grid]\nalpha = [0.1, 0.05]\ninterface = ["oracle", "budget:0.50"]\n'
        '[[zip]]\nmarginals = ["gaussian", "laplace"]\ndependence = ["gaussian", "t:4"]\n'
    )
    sweep = load_sweep(path)
    # [grid] keys first (first slowest), then the CLI's default rho list, then zip groups
    assert sweep.axes == (("alpha",), ("interface",), ("rho",), ("marginals", "dependence"))
    assert len(sweep.points) == 2 * 2 * 7 * 2
    first, second, last = sweep.points[0].params, sweep.points[1].params, sweep.points[-1].params
    assert (first["alpha"], first["interface"], first["rho"], first["marginals"]) == (
        0.1,
        "oracle",
        -0.9,
        "gaussian",
    )
    assert (second["rho"], second["marginals"], second["dependence"]) == (-0.9, "laplace", "t:4")
    assert (last["alpha"], last["interface"], last["rho"]) == (0.05, "budget:0.5", 0.9)
    assert sweep.resolved["params"]["max_steps"] == 150  # every default is written
    # the resolved config is itself a sweep file, with the same hash
    (tmp_path / "config.toml").write_text(sweep.config_toml())
    again = load_sweep(tmp_path / "config.toml")
    assert again.resolved == sweep.resolved
    assert again.config_hash() == sweep.config_hash()
    assert [p.params for p in again.points] == [p.params for p in sweep.points]


def test_tasks_are_bounded_chunks_of_each_condition(files):
    sweep = load_sweep(files["small"])
    tasks = plan_tasks(sweep, 1024)
    assert len(tasks) == 8 * 3
    assert [(t.first_trial, t.trials) for t in tasks[:3]] == [(0, 1024), (1024, 1024), (2048, 952)]
    assert len({t.task_id for t in tasks}) == len(tasks)


BAD_FILES = {
    "unknown top-level key": ('experiment = "closedloop"\nbogus = 1\n', "bogus"),
    "unknown grid key": ('experiment = "closedloop"\n[grid]\nrhoo = [0.1]\n', "grid.rhoo"),
    "unknown params key": (
        'experiment = "openloop"\n[params]\nalpha = 0.1\n',
        "params.alpha",
    ),
    "empty grid list": ('experiment = "closedloop"\n[grid]\nrho = []\n', "grid.rho"),
    "value out of range": (
        'experiment = "closedloop"\n[grid]\nrho = [0.5, 1.5]\n',
        "grid.rho",
    ),
    "wrong type": ('experiment = "closedloop"\n[params]\ntrials = "many"\n', "params.trials"),
    "float for an integer": (
        'experiment = "closedloop"\n[params]\ntrials = 3000.0\n',
        "params.trials",
    ),
    "list in params": ('experiment = "closedloop"\n[params]\nrho = [0.1, 0.2]\n', "params.rho"),
    "unequal zip group": (
        'experiment = "closedloop"\n[[zip]]\nrho = [0.1, 0.2]\nalpha = [0.05]\n',
        "zip#1",
    ),
    "malformed TOML": ('experiment = "closedloop"\n[grid\nrho = [0.1]\n', "malformed TOML"),
    "unknown interface": (
        'experiment = "closedloop"\n[grid]\ninterface = ["oracle", "nope"]\n',
        "grid.interface",
    ),
    "duplicate value": (
        'experiment = "closedloop"\n[grid]\ninterface = ["budget:0.5", "budget:0.50"]\n',
        "grid.interface",
    ),
    "unreachable correlation": (
        'experiment = "closedloop"\n[params]\ndependence = "clayton"\n[grid]\nrho = [-0.5]\n',
        "grid.rho",
    ),
    "key set twice": (
        'experiment = "closedloop"\n[params]\nrho = 0.1\n[grid]\nrho = [0.2]\n',
        "rho",
    ),
    "negative zero duplicates zero": (
        'experiment = "closedloop"\n[grid]\nrho = [0.0, -0.0]\n',
        "grid.rho",
    ),
    "negative zero duplicates zero in a zip": (
        'experiment = "closedloop"\n[[zip]]\nrho = [-0.0, 0.0]\nalpha = [0.1, 0.1]\n',
        "zip#1",
    ),
    "unknown experiment": ('experiment = "openlop"\n', "experiment"),
    "missing experiment": ("[grid]\nrho = [0.1]\n", "experiment"),
}


@pytest.mark.parametrize("case", BAD_FILES, ids=list(BAD_FILES))
def test_bad_sweep_file_is_one_line_and_exit_2(case, tmp_path, capsys):
    text, key = BAD_FILES[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    status = main(["sweep", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith("composim: error: ") and err.count("\n") == 1, err
    assert key in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()  # nothing written


def test_sweep_file_with_a_byte_order_mark(files, tmp_path):
    """A UTF-8 byte-order mark (as some editors write) is not part of the TOML."""
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + files["small"].read_bytes())
    sweep, plain = load_sweep(path), load_sweep(files["small"])
    assert sweep.resolved == plain.resolved and sweep.config_hash() == plain.config_hash()


def _grid_file(path: Path, rhos: int, alphas: int) -> Path:
    rho = ", ".join(f"{-0.99 + 1.98 * i / max(rhos - 1, 1):.6f}" for i in range(rhos))
    alpha = ", ".join(f"{0.9 * (i + 1) / alphas:.6f}" for i in range(alphas))
    path.write_text(
        'experiment = "closedloop"\n[params]\ntrials = 10\ninterface = "oracle"\n'
        f"[grid]\nrho = [{rho}]\nalpha = [{alpha}]\n"
    )
    return path


def test_a_grid_beyond_max_points_is_refused_with_its_size_before_planning(tmp_path, capsys):
    """The grid is counted from its axes first: 101,000 points are refused at once (they
    would take seconds and hundreds of MB to plan), and --max-points raises the limit."""
    path = _grid_file(tmp_path / "big.toml", 101, 1000)
    t0 = time.perf_counter()
    status = main(["sweep", str(path), "--out", str(tmp_path / "out")])
    seconds = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1, err
    assert "101,000 grid points" in err and "--max-points 100,000" in err, err
    assert seconds < 2.0, f"{seconds:.2f} s to refuse"
    assert not (tmp_path / "out").exists()
    with pytest.raises(UsageError, match="1,000 grid points"):
        load_sweep(_grid_file(tmp_path / "mid.toml", 10, 100), max_points=999)
    assert len(load_sweep(tmp_path / "mid.toml", max_points=1000).points) == 1000


def test_planning_a_large_grid_shows_progress(tmp_path):
    lines: list[str] = []
    sweep = load_sweep(_grid_file(tmp_path / "g.toml", 50, 400), log=lines.append)
    assert len(sweep.points) == 20_000
    assert lines and "planning 20,000 grid points" in lines[0], lines


@pytest.mark.parametrize("value", ["0", "-1", "1.5", "many"])
def test_bad_max_points(value, files, tmp_path, capsys):
    args = ["sweep", str(files["small"]), "--out", str(tmp_path / "o"), "--max-points", value]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("composim: error: --max-points") and err.count("\n") == 1, err


def test_missing_sweep_file(tmp_path, capsys):
    assert main(["sweep", str(tmp_path / "none.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "none.toml" in err and "does not exist" in err


@pytest.mark.parametrize(
    "options",
    [
        ["--executor", "threads"],
        ["--workers", "2"],  # serial has no workers
        ["--executor", "dask", "--scheduler", "localhost"],
        ["--executor", "processes", "--scheduler", "tcp://127.0.0.1:8786"],
        ["--chunk-trials", "0"],
        ["--format", "xml"],
    ],
)
def test_bad_sweep_options(options, files, tmp_path, capsys):
    assert main(["sweep", str(files["small"]), "--out", str(tmp_path / "o"), *options]) == 2
    err = capsys.readouterr().err
    assert err.startswith("composim: error: ") and err.count("\n") == 1, err


def _closed_port() -> int:
    """A loopback port that nothing listens on (it was free an instant ago)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_scheduler_is_refused_at_once_and_writes_nothing(files, tmp_path, capsys):
    """Nothing listens: one line within moments, and no run directory, so that the same
    command run again once the scheduler is up does not find an incomplete one."""
    out = tmp_path / "out"
    address = f"tcp://127.0.0.1:{_closed_port()}"
    args = ["sweep", str(files["small"]), "--out", str(out), "--executor", "dask"]
    t0 = time.perf_counter()
    status = main([*args, "--scheduler", address])
    seconds = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1, err
    assert f"--scheduler: cannot connect to {address}" in err, err
    assert seconds < 3.0, f"{seconds:.1f} s to refuse"
    assert not out.exists()


def test_a_scheduler_that_never_answers_is_refused_within_the_bound(
    files, tmp_path, capsys, monkeypatch
):
    """A listener that accepts but never speaks (distributed's handshake has no timeout of
    its own): refused when the bound expires, nothing written."""
    import sim.parallel.executors as executors

    monkeypatch.setattr(executors, "SCHEDULER_TIMEOUT_S", 1.0)
    out = tmp_path / "out"
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        address = f"tcp://127.0.0.1:{listener.getsockname()[1]}"
        args = ["sweep", str(files["small"]), "--out", str(out), "--executor", "dask"]
        t0 = time.perf_counter()
        status = main([*args, "--scheduler", address])
        seconds = time.perf_counter() - t0
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1, err
    assert "no Dask scheduler answered within 1 s" in err, err
    assert seconds < 5.0, f"{seconds:.1f} s to refuse"
    assert not out.exists()


# ----------------------------------------------------------------------------- results


def test_rows_equal_closedloop_rows_and_trials(reference, files):
    out = files["dir"] / "closedloop"
    proc = composim("closedloop", *SMALL_CLOSEDLOOP, "--format=json", "--out", out)
    assert proc.returncode == 0, proc.stderr
    expected = json.loads(proc.stdout)["rows"]
    rows = reference["document"]["rows"]
    assert len(rows) == len(expected) == 8
    for row, cl in zip(rows, expected, strict=True):  # same order: rho, interface, alpha
        assert {k: row[k] for k in cl} == cl
    # per-trial parts, in task order, are composim closedloop's trials.parquet
    trials = pq.read_table(out / "trials.parquet")
    parts = read_part_tables(reference["out"])
    assert parts.num_rows == 8 * 3000
    assert same_table(parts.select(trials.column_names), trials)


def test_outputs_of_a_run_directory(reference):
    out = reference["out"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["command"] == "sweep"
    assert len(list((out / "trials").glob("part-*.parquet"))) == 24
    assert set(manifest["files"]) >= {"config.toml", "results.csv", "results.parquet"}
    table = pq.read_table(out / "results.parquet")
    assert table.num_rows == 8
    assert table.column_names[:3] == ["rho", "interface", "alpha"]
    assert "collisions_per_10k" in table.column_names
    # progress: one line per ~10% of the tasks when stderr is not a terminal
    progress = [line for line in reference["stderr"].splitlines() if "ETA" in line]
    assert 5 <= len(progress) <= 11 and "trials/s" in progress[-1]


def test_parts_are_readable_as_a_dataset(reference):
    import pyarrow.dataset as ds

    table = ds.dataset(reference["out"] / "trials", format="parquet").to_table()
    assert table.num_rows == 8 * 3000
    assert table.schema.field("interface").type == pa.dictionary(pa.int32(), pa.string())
    pandas = pytest.importorskip("pandas")
    frame = pandas.read_parquet(reference["out"] / "results.parquet")
    assert list(frame["interface"])[:2] == ["independence", "independence"]


def test_chunk_size_does_not_change_results(reference, files, tmp_path):
    out = tmp_path / "chunk1000"
    assert main(["sweep", str(files["small"]), "--out", str(out), "--chunk-trials=1000"]) == 0
    assert_same_results(out, reference["out"])


def test_no_trials_writes_the_same_results_without_parts(reference, files, tmp_path):
    out = tmp_path / "no-trials"
    args = ["sweep", str(files["small"]), "--out", str(out), "--no-trials", "--chunk-trials=4096"]
    assert main(args) == 0
    assert_same_results(out, reference["out"], parts=False)
    assert not (out / "trials").exists()


def test_processes_give_identical_results(reference, files, tmp_path):
    out = tmp_path / "processes"
    proc = composim(
        *("sweep", files["small"], "--out", out, "--chunk-trials", 1024),
        *("--executor", "processes", "--workers", 2, "--format", "csv"),
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == (reference["out"] / "results.csv").read_text()
    assert_same_results(out, reference["out"])
    for part in (reference["out"] / "trials").iterdir():  # same tasks: same bytes
        assert part.read_bytes() == (out / "trials" / part.name).read_bytes()


@pytest.mark.dask
def test_dask_local_cluster_gives_identical_results(reference, files, tmp_path):
    out = tmp_path / "dask"
    proc = composim(
        *("sweep", files["small"], "--out", out, "--chunk-trials", 1024),
        *("--executor", "dask", "--workers", 2),
    )
    assert proc.returncode == 0, proc.stderr
    assert_same_results(out, reference["out"])


def test_openloop_and_calibration_sweeps_equal_their_commands(cli_here, tmp_path):
    path = tmp_path / "ol.toml"
    path.write_text(
        'experiment = "openloop"\n[params]\nsamples = 4000\nlevels = [0.5, 0.95]\n'
        'interface = "oracle"\n[grid]\nrho = [-0.9, 0.3]\n'
    )
    status, swept, err = cli_here("sweep", path, "--out", tmp_path / "ol", "--format=json")
    assert status == 0, err
    status, direct, err = cli_here(
        *("openloop", "--samples=4000", "--levels=0.5,0.95", "--interface=oracle"),
        *("--rho=-0.9,0.3", "--format=json"),
    )
    for row, expected in zip(json.loads(swept)["rows"], json.loads(direct)["rows"], strict=True):
        assert {k: row[k] for k in expected} == expected
    assert "coverage_0.95" in (tmp_path / "ol" / "results.csv").read_text().splitlines()[0]

    path = tmp_path / "cal.toml"
    path.write_text(
        'experiment = "calibration"\n[params]\nreps = 20\ntest_samples = 500\nrho = 0.9\n'
        "[grid]\nn_cal = [25, 100]\n"
    )
    status, swept, err = cli_here("sweep", path, "--out", tmp_path / "cal", "--format=json")
    assert status == 0, err
    for row, n_cal in zip(json.loads(swept)["rows"], (25, 100), strict=True):
        status, direct, err = cli_here(
            *("calibration", "--reps=20", "--test-samples=500", "--rho=0.9"),
            *(f"--n-cal={n_cal}", "--format=json"),
        )
        (expected,) = json.loads(direct)["rows"]
        assert {k: row[k] for k in expected} == expected


# ----------------------------------------------------------------------------- resume


def test_existing_directory_and_different_sweep_are_refused(reference, files, tmp_path, capsys):
    out = str(reference["out"])
    assert main(["sweep", str(files["small"]), "--out", out]) == 2
    assert "--resume" in capsys.readouterr().err
    other = tmp_path / "other.toml"
    other.write_text(SMALL.replace("seed = 7", "seed = 8"))
    assert main(["sweep", str(other), "--out", out, "--resume"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "different sweep" in err
    assert main(["sweep", str(files["small"]), "--out", out, "--resume", "--chunk-trials=512"]) == 2
    assert "--chunk-trials" in capsys.readouterr().err
    # resuming a complete run recomputes nothing and rewrites the same results
    before = (reference["out"] / "results.csv").read_bytes()
    assert main(["sweep", str(files["small"]), "--out", out, "--resume"]) == 0
    assert "0 of 24 tasks run" in capsys.readouterr().err
    assert (reference["out"] / "results.csv").read_bytes() == before


@pytest.mark.parametrize(
    "edit",
    [
        lambda r: r["rows"][0].update(rho=0.123),  # another grid point's row
        lambda r: r.update(rows=[{"rho": -0.9, "coverage": [1, [2]]}]),  # not plain values
        lambda r: r.update(rows=[]),
        lambda r: r.update(rows=[[1.0] * 10] * 4000),
    ],
    ids=["other point", "nested lists", "no row", "deep list"],
)
def test_resume_recomputes_a_tampered_openloop_row(edit, tmp_path, capsys):
    path = tmp_path / "ol.toml"
    path.write_text(
        'experiment = "openloop"\n[params]\nsamples = 500\ninterface = "oracle"\n'
        "[grid]\nrho = [-0.9, 0.3]\n"
    )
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


@pytest.mark.signals
def test_killed_driver_then_resume_equals_an_uninterrupted_run(files, long_reference, tmp_path):
    out = tmp_path / "killed"
    args = ("sweep", files["long"], "--out", out, "--chunk-trials", 1024)
    proc = start_composim(*args, "--executor", "processes", "--workers", 2)
    try:
        wait_for_tasks(out, 6, proc)
        os.kill(proc.pid, signal.SIGKILL)  # the driver only
        proc.wait(timeout=30)
    finally:
        end_session(proc)  # and what it left behind
    assert json.loads((out / "manifest.json").read_text())["status"] == "incomplete"
    assert not (out / "results.csv").exists()
    finished = {p.name: p.stat().st_mtime_ns for p in (out / "tasks").glob("*.json")}
    assert 6 <= len(finished) < 96

    resumed = composim(*args, "--resume", "--executor", "processes", "--workers", 2)
    assert resumed.returncode == 0, resumed.stderr
    assert f"({len(finished)} already done)" in resumed.stderr
    assert f"{96 - len(finished)} of 96 tasks run" in resumed.stderr
    for name, mtime in finished.items():  # finished tasks were not recomputed
        assert (out / "tasks" / name).stat().st_mtime_ns == mtime
    assert_same_results(out, long_reference)
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"


@pytest.mark.dask
@pytest.mark.signals
def test_dask_worker_killed_mid_run_is_survived(files, long_reference, tmp_path):
    import psutil
    from distributed import Client

    from sim.parallel.executors import start_local_cluster

    cluster = start_local_cluster(2, secure=False)  # a cluster of the user's own, over TCP
    try:
        # nothing of the cluster listens beyond loopback
        me = psutil.Process()
        for p in [me, *me.children(recursive=True)]:
            for conn in p.net_connections(kind="inet"):
                if conn.status == psutil.CONN_LISTEN:
                    assert conn.laddr.ip == "127.0.0.1", conn
        with Client(cluster) as client:
            worker_pids = sorted(client.run(os.getpid).values())
        assert len(worker_pids) == 2
        out = tmp_path / "dask-killed"
        proc = start_composim(
            *("sweep", files["long"], "--out", out, "--chunk-trials", 1024),
            *("--executor", "dask", "--scheduler", cluster.scheduler_address),
        )
        try:
            wait_for_tasks(out, 4, proc)
            os.kill(worker_pids[0], signal.SIGKILL)  # a worker of our cluster, mid-run
            _, err = proc.communicate(timeout=240)
        finally:
            end_session(proc)
        assert proc.returncode == 0, err
    finally:
        cluster.close()
    assert_same_results(out, long_reference)


def test_the_compiled_kernel_is_loaded_where_a_process_runs_enough_trial_conditions(tmp_path):
    """A task alone is below COMPILE_WORTH; the kernel is loaded when the tasks a process
    runs add up to it (all of them serially, a share of them on each worker)."""
    from sim.engines.compiled import COMPILE_WORTH
    from sim.parallel.executors import compiled_pays
    from sim.parallel.tasks import trial_conditions

    path = tmp_path / "s.toml"
    path.write_text(
        'experiment = "closedloop"\n[params]\ntrials = 30000\n'
        '[grid]\nrho = [-0.9, -0.3, 0.3, 0.9]\ninterface = ["independence", "oracle"]\n'
    )
    tasks = plan_tasks(load_sweep(path), 32768)
    assert [trial_conditions(t) for t in tasks] == [30000] * 8  # each below COMPILE_WORTH
    assert 30000 < COMPILE_WORTH <= 240_000 < 2 * COMPILE_WORTH
    assert compiled_pays(tasks, 1) and not compiled_pays(tasks, 2)
    assert not compiled_pays(tasks[:1], 1)
