"""Data safety: what `--force` may replace, one writer per run directory, full disks.

Each section proves one promise of the README's GUARANTEES:

- `--force` replaces only a run directory or file composim wrote: never the working
  directory or a parent of it, a directory whose entries composim did not write, a file
  changed since, a device, a FIFO or a link (all made here, in a temporary directory);
- one writer per run directory: a second writer, a `--force` or a `--resume` is refused
  while another composim writes it, naming its pid; a killed writer's lock is stale;
- a full disk (a 1 MB tmpfs, when the tests run as root) is one line naming the file, and
  leaves a directory that `--force` replaces or `--resume` finishes.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim.cli import main
from sim.errors import UsageError
from sim.io.lock import LOCK, RunLock
from sim.io.rundir import RunDirectory, atomic_write_bytes

ROOT = Path(__file__).resolve().parents[1]
PRECIOUS = b"precious work\n"


def assert_one_error_line(status, err, *parts):
    assert status == 2, err
    assert err.startswith("composim: error: ") and err.count("\n") == 1, err
    for part in parts:
        assert part in err, err


def snapshot(path: Path) -> dict:
    """Every entry at and below `path` as lstat sees it: kind, bytes, link target, device."""
    path = Path(path)

    def entry(p: Path):
        st = os.lstat(p)
        if stat.S_ISLNK(st.st_mode):
            return ("link", os.readlink(p))
        if stat.S_ISREG(st.st_mode):
            return ("file", p.read_bytes())
        if stat.S_ISDIR(st.st_mode):
            return ("dir",)
        return (stat.S_IFMT(st.st_mode), st.st_rdev)

    found = {".": entry(path)}
    if stat.S_ISDIR(os.lstat(path).st_mode):
        for p in path.rglob("*"):
            found[str(p.relative_to(path))] = entry(p)
    return found


def composim_run(d: Path, name: str = "run") -> Path:
    """A complete run directory composim wrote (a small open-loop run)."""
    out = d / name
    assert main(["openloop", "--samples=50", "--rho=0", "--out", str(out)]) == 0
    return out


# ----------------------------------------------------------------- directories: --out --force


def _webapp(d: Path) -> Path:
    """Someone's project that happens to hold a manifest.json (a web app's)."""
    app = d / "webapp"
    (app / "src").mkdir(parents=True)
    (app / "manifest.json").write_text('{"name": "app", "start_url": "/"}\n')
    (app / "src" / "app.js").write_bytes(PRECIOUS)
    return app


def _empty_manifest(d: Path) -> Path:
    p = d / "p"
    (p / "src").mkdir(parents=True)
    (p / "manifest.json").write_text("{}\n")
    (p / "src" / "a.js").write_bytes(PRECIOUS)
    return p


def _with_extra_file(d: Path) -> Path:
    run = composim_run(d)
    (run / "notes.txt").write_bytes(PRECIOUS)
    return run


def _with_changed_file(d: Path) -> Path:
    run = composim_run(d)
    with open(run / "summary.md", "ab") as f:
        f.write(PRECIOUS)
    return run


def _with_foreign_folder(d: Path) -> Path:
    run = composim_run(d)
    (run / "mine").mkdir()
    return run


def _with_link_inside(d: Path) -> Path:
    run = composim_run(d)
    (d / "elsewhere.txt").write_bytes(PRECIOUS)
    (run / "summary.csv").unlink()
    (run / "summary.csv").symlink_to(d / "elsewhere.txt")
    return run


def _with_fifo_inside(d: Path) -> Path:
    run = composim_run(d)
    os.mkfifo(run / "pipe")
    return run


def _link_to_a_run(d: Path) -> Path:
    run = composim_run(d)
    link = d / "link"
    link.symlink_to(run, target_is_directory=True)
    return link


def _listed_but_hostile_names(d: Path) -> Path:
    run = composim_run(d)
    manifest = json.loads((run / "manifest.json").read_text())
    manifest["files"]["../outside.txt"] = None
    (run / "manifest.json").write_text(json.dumps(manifest))
    (d / "outside.txt").write_bytes(PRECIOUS)
    return run


FOREIGN = {
    "someone's web app with a manifest.json": _webapp,
    "a manifest.json holding {}": _empty_manifest,
    "a run with a file added": _with_extra_file,
    "a run with a file changed since": _with_changed_file,
    "a run with a folder added": _with_foreign_folder,
    "a run with a link inside": _with_link_inside,
    "a run with a FIFO inside": _with_fifo_inside,
    "a link to a run": _link_to_a_run,
    "a manifest listing a name outside": _listed_but_hostile_names,
}
COMMANDS = {
    "openloop": ["openloop", "--samples=50"],
    "closedloop": ["closedloop", "--trials=20"],
    "calibration": ["calibration", "--reps=2"],
    "paper": ["paper", "--quick"],
}


@pytest.mark.parametrize("case", list(FOREIGN))
def test_force_never_replaces_a_directory_composim_did_not_write(case, tmp_path, capsys, cli_here):
    """Refused in one line, and every entry (and what links point to) stays as it was."""
    target = FOREIGN[case](tmp_path)
    before = snapshot(tmp_path)
    capsys.readouterr()
    status, _, err = cli_here(*COMMANDS["openloop"], "--out", target, "--force")
    assert_one_error_line(status, err, "--out", "even with --force")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("command", [*COMMANDS, "sweep", "audit"])
def test_force_refuses_someone_elses_directory_in_every_command(
    command, tmp_path, capsys, cli_here
):
    target = _webapp(tmp_path)
    if command == "sweep":
        (tmp_path / "s.toml").write_text('experiment = "openloop"\n[params]\nsamples = 50\n')
        argv = ["sweep", tmp_path / "s.toml"]
    elif command == "audit":
        assert main(["audit", "--example", str(tmp_path / "log.csv")]) == 0
        argv = ["audit", tmp_path / "log.csv", "--bootstrap=0"]
    else:
        argv = COMMANDS[command]
    before = snapshot(tmp_path)
    capsys.readouterr()
    status, _, err = cli_here(*argv, "--out", target, "--force")
    assert_one_error_line(status, err, "not a composim run")
    assert snapshot(tmp_path) == before


def test_force_never_replaces_the_working_directory_or_a_parent(
    tmp_path, capsys, monkeypatch, cli_here
):
    """The issue's reproduction: `--out . --force` in a folder with a manifest.json; and a
    real composim run that the working directory lies inside."""
    p = _empty_manifest(tmp_path)
    monkeypatch.chdir(p)
    before = snapshot(tmp_path)
    status, _, err = cli_here(*COMMANDS["openloop"], "--out", ".", "--force")
    assert_one_error_line(status, err, "working directory")
    run = composim_run(tmp_path, "run")
    (run / "recordings").mkdir()
    monkeypatch.chdir(run / "recordings")
    before = snapshot(tmp_path)
    capsys.readouterr()
    for out in ("..", str(run), "../../run"):
        status, _, err = cli_here(*COMMANDS["openloop"], "--out", out, "--force")
        assert_one_error_line(status, err, "working directory or one of its parents")
    assert snapshot(tmp_path) == before


def _interrupted_run(d: Path) -> Path:
    """A run cut short: manifest incomplete, a temporary file and a stale lock left."""
    out = d / "run"
    run = RunDirectory(out, command="closedloop", config={"seed": 1})
    run.write_text("summary.csv", "a\n1\n")
    run.file("recordings/x.rrd")  # listed, never written
    run.file("trials.parquet")  # listed before its write, which was cut short:
    (out / ".trials.parquet.abcd1234.part").write_bytes(b"half")
    run.lock.release(remove=False)
    (out / LOCK).write_text("999999999\n")
    return out


def _killed_sweep(d: Path) -> Path:
    (d / "s.toml").write_text(
        'experiment = "closedloop"\n[params]\ntrials = 40\ninterface = "oracle"\n'
        "[grid]\nrho = [0.0, 0.5]\n"
    )
    assert main(["sweep", str(d / "s.toml"), "--out", str(d / "run"), "--chunk-trials=16"]) == 0
    manifest = json.loads((d / "run" / "manifest.json").read_text())
    manifest["status"] = "incomplete"
    (d / "run" / "manifest.json").write_text(json.dumps(manifest))
    (d / "run" / "results.csv").unlink()
    (d / "run" / "tasks" / ".00003.json.0123wxyz.part").write_bytes(b"{")
    return d / "run"


def _interrupted_run_listing_nothing(d: Path) -> Path:
    """Cut short while computing, by a version that listed files only when complete."""
    out = composim_run(d)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest.update(status="incomplete", files={})
    (out / "manifest.json").write_text(json.dumps(manifest))
    for p in out.iterdir():
        if p.name not in ("manifest.json", "config.toml"):
            p.unlink()
    return out


OURS = {
    "a complete run": composim_run,
    "an interrupted run": _interrupted_run,
    "an interrupted run listing nothing": _interrupted_run_listing_nothing,
    "a killed sweep": _killed_sweep,
    "an empty directory": lambda d: (d / "run").mkdir() or d / "run",
}


@pytest.mark.parametrize("case", list(OURS))
def test_force_replaces_a_run_directory_composim_wrote(case, tmp_path, capsys, cli_here):
    out = OURS[case](tmp_path)
    (tmp_path / "beside.txt").write_bytes(PRECIOUS)
    capsys.readouterr()
    status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert status == 0, err
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["command"] == "calibration"
    assert sorted(p.name for p in out.iterdir()) == sorted(["manifest.json", *manifest["files"]])
    assert (tmp_path / "beside.txt").read_bytes() == PRECIOUS


def test_incomplete_manifest_lists_each_file_before_it_is_written(tmp_path):
    run = RunDirectory(tmp_path / "run", command="test", config={"seed": 1})
    path = run.file("recordings/a.rrd")
    listed = json.loads((run.path / "manifest.json").read_text())
    assert listed["status"] == "incomplete" and listed["files"] == {
        "config.toml": None,
        "recordings/a.rrd": None,
    }
    assert not path.exists()
    path.write_bytes(b"RRF2")
    run.finish()
    listed = json.loads((run.path / "manifest.json").read_text())["files"]
    assert list(listed) == ["config.toml", "recordings/a.rrd"] and None not in listed.values()
    assert not (run.path / LOCK).exists()


# ------------------------------------------------------------- single files: devices, FIFOs


def _device(d: Path) -> Path:
    path = d / "null"
    try:
        os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    except PermissionError:
        pytest.skip("making a character device needs root")
    return path


def _fifo(d: Path) -> Path:
    os.mkfifo(d / "fifo")
    return d / "fifo"


def _link(d: Path) -> Path:
    (d / "target.txt").write_bytes(PRECIOUS)
    (d / "link").symlink_to(d / "target.txt")
    return d / "link"


def _dangling_link(d: Path) -> Path:
    (d / "dangling").symlink_to(d / "nowhere")
    return d / "dangling"


def _link_to_a_recording(d: Path) -> Path:
    assert main(["trial", "--interface=oracle", "--rrd", str(d / "real.rrd")]) == 0
    (d / "link.rrd").symlink_to(d / "real.rrd")
    return d / "link.rrd"


def _foreign_file(d: Path) -> Path:
    (d / "thesis.tex").write_bytes(PRECIOUS)
    return d / "thesis.tex"


def _socket(d: Path) -> Path:
    import socket

    path = d / "sock"
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(path))
    s.close()
    return path


TARGETS = {
    "character device": _device,
    "FIFO": _fifo,
    "socket": _socket,
    "link to a file": _link,
    "dangling link": _dangling_link,
    "link to a recording": _link_to_a_recording,
    "someone's file": _foreign_file,
}
WRITERS = {
    "trial --rrd": ["trial", "--index", "1", "--interface=oracle", "--rrd"],
    "openloop --rrd": ["openloop", "--samples=50", "--rho=0", "--rrd"],
    "closedloop --rrd": ["closedloop", "--trials=20", "--rho=0", "--rrd"],
    "audit --example": ["audit", "--example"],
    "openloop --out": ["openloop", "--samples=50", "--rho=0", "--out"],
    "paper --out": ["paper", "--quick", "--out"],
}


@pytest.mark.parametrize("writer", list(WRITERS))
@pytest.mark.parametrize("target", list(TARGETS))
def test_force_never_replaces_a_device_fifo_or_link(target, writer, tmp_path, capsys, cli_here):
    """Made here, in a temporary directory: each stays what it was, and so does what a
    link points to; the command refuses in one line before any work."""
    path = TARGETS[target](tmp_path)
    before = snapshot(tmp_path)
    capsys.readouterr()
    status, out, err = cli_here(*WRITERS[writer], path, "--force")
    assert_one_error_line(status, err)
    assert out == ""
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("make", [_fifo, _link, _dangling_link, _socket])
def test_no_file_inside_a_run_directory_is_written_over_a_special_file(make, tmp_path):
    """A member of a run directory, a sweep's task file, a recording: never renamed over
    a link, a FIFO or a socket that appeared in its place."""
    from viz.recordings.rerun_io import write_recording

    run = RunDirectory(tmp_path / "run", command="test", config={"seed": 1})
    special = make(run.path)
    before = snapshot(tmp_path)
    for write in (
        lambda: run.write_text(special.name, "x"),
        lambda: run.write_bytes(special.name, b"x"),
        lambda: atomic_write_bytes(special, b"x"),
        lambda: write_recording(special, "composim_test", lambda stream: None),
    ):
        with pytest.raises(UsageError, match="not a regular file"):
            write()
    assert snapshot(tmp_path) == before
    import pyarrow as pa

    with pytest.raises(UsageError, match="not a regular file"):
        run.write_parquet(special.name, pa.table({"a": [1]}))
    assert snapshot(tmp_path) == before
    assert not list(tmp_path.rglob("*.part"))


def test_force_replaces_a_file_composim_wrote_or_an_empty_one(tmp_path, cli_here):
    rrd, log = tmp_path / "t.rrd", tmp_path / "log.csv"
    rrd.touch()
    log.touch()
    for _ in range(2):  # an empty file, then composim's own
        assert cli_here("trial", "--interface=oracle", "--rrd", rrd, "--force")[0] == 0
        assert cli_here("audit", "--example", log, "--force")[0] == 0
    assert rrd.read_bytes().startswith(b"RRF2")
    assert log.read_text().startswith("t_s,regime,")


# ----------------------------------------------------------------- one writer per run directory


def _lock_pid(out: Path) -> int | None:
    with contextlib.suppress(OSError, ValueError):
        return int((out / LOCK).read_text())
    return None


@contextlib.contextmanager
def composim_process(*args):
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim.cli", *map(str, args)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        start_new_session=True,
    )
    try:
        yield proc
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=60)


def _wait_for(condition, proc, timeout=120.0):
    deadline = time.monotonic() + timeout
    while not condition():
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_one_writer_per_run_directory(tmp_path, cli_here):
    """The issue's reproduction: `closedloop --out mix &`, then `openloop --out mix --force`
    (or any other command) is refused naming the writer's pid, and the writer's directory
    is untouched; killed, the writer leaves a stale lock that the next writer takes over."""
    out = tmp_path / "mix"
    # about a minute of work: it is killed long before it would write its results
    with composim_process("closedloop", "--trials=2000000", "--rho=0", "--out", out) as proc:
        _wait_for(lambda: _lock_pid(out) == proc.pid and (out / "config.toml").exists(), proc)
        before = snapshot(out)
        for argv in (
            ["openloop", "--samples=50", "--out", out, "--force"],
            ["calibration", "--reps=2", "--out", out, "--force"],
        ):
            status, _, err = cli_here(*argv)
            assert_one_error_line(status, err, f"pid {proc.pid}", "one writer")
        assert snapshot(out) == before
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    # killed: the lock file stays, stale; the next writer takes the directory over
    assert _lock_pid(out) == proc.pid
    status, _, err = cli_here("openloop", "--samples=50", "--out", out, "--force")
    assert status == 0, err
    assert json.loads((out / "manifest.json").read_text())["command"] == "openloop"
    assert not (out / LOCK).exists()


def test_sweep_resume_and_force_are_refused_while_another_writes(tmp_path, cli_here):
    sweep = tmp_path / "s.toml"
    sweep.write_text('experiment = "closedloop"\n[params]\ntrials = 40\n[grid]\nrho = [0.0]\n')
    out = tmp_path / "run"
    assert cli_here("sweep", sweep, "--out", out, "--chunk-trials=16")[0] == 0
    held = RunLock(out)  # another writer of this directory (here, this process)
    try:
        for extra in (["--resume"], ["--force"]):
            status, _, err = cli_here("sweep", sweep, "--out", out, *extra)
            assert_one_error_line(status, err, f"pid {os.getpid()}")
    finally:
        held.release()
    assert cli_here("sweep", sweep, "--out", out, "--resume")[0] == 0
    assert cli_here("sweep", sweep, "--out", out, "--force")[0] == 0


def test_a_run_that_fails_in_this_process_gives_its_lock_up(tmp_path, cli_here, monkeypatch):
    from sim.experiments import calibration

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    out = tmp_path / "run"
    monkeypatch.setattr(calibration, "run_calibration_study", interrupted)
    assert cli_here("calibration", "--reps=2", "--out", out)[0] == 130
    monkeypatch.undo()
    status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert status == 0, err


@pytest.mark.signals
def test_killed_writer_leaves_no_lock_in_its_forked_workers(tmp_path, cli_here):
    """`paper` forks worker processes while it holds the lock; killed, its workers (still
    alive for a moment) do not keep the directory locked."""
    out = tmp_path / "paper"
    with composim_process("paper", "--quick", "--out", out, "--quiet") as proc:
        _wait_for(lambda: _lock_pid(out) == proc.pid, proc)
        time.sleep(1.5)  # the pool's workers have started
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        status, _, err = cli_here("openloop", "--samples=50", "--out", out, "--force")
        assert status == 0, err


# ------------------------------------------------------------------------------ full disks


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MB tmpfs mounted under tmp_path (root only), unmounted afterwards."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)])
    if made.returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def _grow(mount: Path) -> None:
    subprocess.run(["mount", "-o", "remount,size=64m", str(mount)], check=True)


def assert_full_disk_line(status, err, path_part):
    assert status == 2, err
    mine = [line for line in err.splitlines() if line.startswith("composim")]
    assert len(mine) == 1 and mine[0].startswith("composim: error: cannot write"), err
    assert "No space left on device" in mine[0] or "no space left" in mine[0], err
    assert path_part in mine[0] and "Traceback" not in err, err


def test_full_disk_during_paper_is_one_line_and_force_replaces_it(small_disk, cli_here):
    out = small_disk / "paper"
    status, _, err = cli_here("paper", "--quick", "--quiet", "--out", out)
    assert_full_disk_line(status, err, str(out))
    assert json.loads((out / "manifest.json").read_text())["status"] == "incomplete"
    assert not list(out.rglob("*.part"))
    _grow(small_disk)
    status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert status == 0, err


def test_full_disk_during_sweep_is_one_line_and_resumes(small_disk, tmp_path, cli_here):
    sweep = tmp_path / "s.toml"
    # two tasks whose trial parts are about 0.9 MB each: the second does not fit
    sweep.write_text(
        'experiment = "closedloop"\n[params]\ntrials = 30000\n[grid]\nrho = [-0.9, 0.9]\n'
    )
    reference = tmp_path / "reference"
    assert cli_here("sweep", sweep, "--out", reference)[0] == 0
    out = small_disk / "sweep"
    status, _, err = cli_here("sweep", sweep, "--out", out)
    assert_full_disk_line(status, err, str(out))
    assert not list(out.rglob("*.part"))
    _grow(small_disk)
    status, _, err = cli_here("sweep", sweep, "--out", out, "--resume")
    assert status == 0, err
    assert (out / "results.csv").read_bytes() == (reference / "results.csv").read_bytes()


def test_full_disk_during_a_recording_is_one_line(small_disk, tmp_path, cli_here):
    """The recording is refused, with no file left; the next one, elsewhere, is written
    (the SDK reports the failed one's sink again at every later write)."""
    path = small_disk / "trial.rrd"
    big = small_disk / "filler"
    big.write_bytes(b"\0" * (1024 * 1024 - 64 * 1024))  # leave 64 kB
    status, _, err = cli_here("trial", "--index=40", "--rrd", path)
    assert_full_disk_line(status, err, str(path))
    assert not path.exists() and not list(small_disk.glob("*.part"))
    status, _, err = cli_here("trial", "--index=40", "--rrd", tmp_path / "next.rrd")
    assert status == 0, err


def test_full_disk_in_an_atomic_write_is_one_line_anywhere(tmp_path, monkeypatch):
    """Without root: the temporary file of the write is /dev/full, which takes nothing."""
    from sim.io import rundir

    monkeypatch.setattr(rundir, "create_temporary", lambda tmp: os.open("/dev/full", os.O_WRONLY))
    target = tmp_path / "results.json"
    target.write_bytes(PRECIOUS)
    with pytest.raises(UsageError, match="No space left on device") as caught:
        atomic_write_bytes(target, b"new results")
    assert str(target) in str(caught.value)
    assert target.read_bytes() == PRECIOUS


@pytest.mark.parametrize("writer", ["bytes", "parquet"])
def test_a_signal_just_after_the_temporary_file_is_made_leaves_nothing(
    writer, tmp_path, monkeypatch
):
    """The temporary name is chosen before the file exists: an interrupt that lands between
    the file's creation and the write's first line (a signal, under load) still finds it."""
    import pyarrow as pa

    from sim.io import rundir

    made = rundir.create_temporary

    def then_interrupted(tmp):
        os.close(made(tmp))
        raise KeyboardInterrupt  # as the signal handler raises it, mid-creation

    run = rundir.RunDirectory(tmp_path / "run", command="test", config={})
    monkeypatch.setattr(rundir, "create_temporary", then_interrupted)
    with pytest.raises(KeyboardInterrupt):
        if writer == "bytes":
            run.write_text("config.toml", "x = 1\n")
        else:
            run.write_parquet("trials.parquet", pa.table({"a": [1]}))
    assert not list((tmp_path / "run").glob("*.part"))


def test_a_signal_before_the_first_manifest_leaves_no_directory(tmp_path, monkeypatch):
    """Interrupted between making the run directory and writing its manifest: the folder
    it made goes (an empty folder would stand where the run was asked for); a directory
    that was there before stays."""
    from sim.io import rundir

    def interrupted(self, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(rundir.RunDirectory, "_write_manifest", interrupted)
    out = tmp_path / "a" / "run"
    with pytest.raises(KeyboardInterrupt):
        rundir.RunDirectory(out, command="test", config={})
    assert not out.exists() and out.parent.exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    with pytest.raises(UsageError):
        rundir.RunDirectory(mine, command="test", config={})
    assert mine.is_dir()
