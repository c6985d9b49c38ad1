"""`composim trial --view`: the recording is written, then the viewer opens on loopback only."""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import typing

import pytest

from sim.cli import main
from sim.cli import trial as trial_cli
from viz.recordings.readback import RecordingData

ARGS = ["trial", "--index", "3", "--interface", "oracle", "--format", "json"]


class FakePopen:
    """Records the command instead of starting a viewer, and reads its input as one would:
    `inputs` holds (bytes read, whether the input's file had been removed already)."""

    started: typing.ClassVar[list[list[str]]] = []
    inputs: typing.ClassVar[list[tuple[bytes, bool]]] = []

    def __init__(self, command, **kwargs):
        FakePopen.started.append(list(command))
        self.pid = 4242
        assert kwargs.get("start_new_session")  # the viewer outlives the command
        stdin = kwargs.get("stdin")
        if hasattr(stdin, "fileno"):
            removed = os.fstat(stdin.fileno()).st_nlink == 0
            FakePopen.inputs.append((os.read(stdin.fileno(), 1 << 26), removed))

    exit_status: typing.ClassVar[int | None] = None  # None: the viewer keeps running

    def wait(self, timeout=None):
        if FakePopen.exit_status is None:
            raise subprocess.TimeoutExpired("rerun", timeout)
        return FakePopen.exit_status


@pytest.fixture
def fake_viewer(monkeypatch):
    FakePopen.started, FakePopen.inputs, FakePopen.exit_status = [], [], None
    monkeypatch.setattr(trial_cli.subprocess, "Popen", FakePopen)
    return FakePopen


def test_view_writes_the_recording_and_opens_a_viewer_on_loopback(
    tmp_path, monkeypatch, capsys, fake_viewer
):
    monkeypatch.setenv("DISPLAY", ":99")
    path = tmp_path / "t.rrd"
    assert main([*ARGS, "--rrd", str(path), "--view"]) == 0
    assert "/risk/oracle" in RecordingData(path).entities
    (command,) = fake_viewer.started
    assert command[1:] == ["--bind", "127.0.0.1", "--new", str(path)]
    assert "viewer started (pid 4242)" in capsys.readouterr().err


@pytest.mark.parametrize("rrd", [True, False])
def test_a_viewer_that_ends_at_once_is_not_reported_as_started(
    tmp_path, monkeypatch, capsys, fake_viewer, rrd
):
    """DISPLAY set with no X server: the viewer exits within a moment; the command says so
    and how to open the recording, instead of "viewer started"."""
    monkeypatch.setenv("DISPLAY", ":99")
    fake_viewer.exit_status = 1
    path = tmp_path / "t.rrd"
    assert main([*ARGS, *(["--rrd", str(path)] if rrd else []), "--view"]) == 0
    err = capsys.readouterr().err
    assert "viewer started" not in err
    (line,) = [line for line in err.splitlines() if "viewer ended at once" in line]
    assert "exit status 1" in line and ("--new " + str(path) if rrd else "--rrd PATH") in line


def test_view_without_a_display_says_how_to_open_the_file(
    tmp_path, monkeypatch, capsys, fake_viewer
):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(trial_cli.sys, "platform", "linux")
    path = tmp_path / "t.rrd"
    assert main([*ARGS, "--rrd", str(path), "--view"]) == 0
    assert fake_viewer.started == []
    lines = [line for line in capsys.readouterr().err.splitlines() if "viewer" in line]
    assert len(lines) == 1
    assert "no display" in lines[0] and f"--bind 127.0.0.1 --new {path}" in lines[0]
    assert path.exists()


@pytest.fixture
def tmpdir_of_run(tmp_path, monkeypatch):
    """A fresh, empty system temporary directory for this test (and its subprocesses)."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))
    monkeypatch.setattr(tempfile, "tempdir", None)  # tempfile reads $TMPDIR again
    return tmp


def test_view_without_rrd_streams_the_recording_and_leaves_no_file(
    tmp_path, tmpdir_of_run, monkeypatch, capsys, fake_viewer
):
    monkeypatch.setenv("DISPLAY", ":99")
    assert main([*ARGS, "--view"]) == 0
    (command,) = fake_viewer.started
    assert command[1:] == ["--bind", "127.0.0.1", "--new", "-"]  # "-": its standard input
    ((data, removed),) = fake_viewer.inputs
    assert removed, "the temporary file was still there when the viewer started"
    seen = tmp_path / "seen.rrd"
    seen.write_bytes(data)
    assert "/risk/oracle" in RecordingData(seen).entities
    assert list(tmpdir_of_run.iterdir()) == []
    err = capsys.readouterr().err
    assert "viewer started (pid 4242)" in err and "standard input" in err
    assert "recording written" not in err


def test_view_without_rrd_leaves_nothing_when_the_viewer_cannot_start(
    tmpdir_of_run, monkeypatch, capsys
):
    def missing(command, **kwargs):
        raise FileNotFoundError(2, "No such file or directory", command[0])

    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(trial_cli.subprocess, "Popen", missing)
    assert main([*ARGS, "--view"]) == 0
    assert list(tmpdir_of_run.iterdir()) == []
    (line,) = [line for line in capsys.readouterr().err.splitlines() if "viewer" in line]
    assert "cannot start the viewer" in line and "add --rrd PATH" in line


def test_view_without_rrd_or_display_leaves_nothing_in_the_temporary_directory(
    tmpdir_of_run, monkeypatch, cli
):
    """As `make test` runs it: a process of its own, no display, $TMPDIR fresh."""
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    code, out, err = cli(*ARGS, "--view")
    assert code == 0, err
    assert json.loads(out)["trial"]["index"] == 3
    assert list(tmpdir_of_run.iterdir()) == []
    (line,) = [line for line in err.splitlines() if "viewer" in line]
    assert "no display" in line and "add --rrd PATH" in line
    assert "--bind 127.0.0.1 --new PATH" in line


def test_view_keeps_the_no_overwrite_rule(tmp_path, monkeypatch, capsys, fake_viewer):
    monkeypatch.setenv("DISPLAY", ":99")
    path = tmp_path / "t.rrd"
    path.write_bytes(b"precious")
    assert main([*ARGS, "--rrd", str(path), "--view"]) == 2
    assert path.read_bytes() == b"precious"
    assert fake_viewer.started == []
