"""`composim trial --view`: the recording is written, then the viewer opens on loopback only."""

from __future__ import annotations

import typing

import pytest

from sim.cli import main
from sim.cli import trial as trial_cli
from viz.recordings.readback import RecordingData

ARGS = ["trial", "--index", "3", "--interface", "oracle", "--format", "json"]


class FakePopen:
    """Records the command instead of starting a viewer."""

    started: typing.ClassVar[list[list[str]]] = []

    def __init__(self, command, **kwargs):
        FakePopen.started.append(list(command))
        self.pid = 4242
        assert kwargs.get("start_new_session")  # the viewer outlives the command


@pytest.fixture
def fake_viewer(monkeypatch):
    FakePopen.started = []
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


def test_view_without_rrd_writes_a_temporary_file(monkeypatch, capsys, fake_viewer):
    monkeypatch.setenv("DISPLAY", ":99")
    assert main([*ARGS, "--view"]) == 0
    (command,) = fake_viewer.started
    assert command[-1].endswith("trial3.rrd")
    assert "/risk/oracle" in RecordingData(command[-1]).entities
    assert f"recording written to {command[-1]}" in capsys.readouterr().err


def test_view_keeps_the_no_overwrite_rule(tmp_path, monkeypatch, capsys, fake_viewer):
    monkeypatch.setenv("DISPLAY", ":99")
    path = tmp_path / "t.rrd"
    path.write_bytes(b"precious")
    assert main([*ARGS, "--rrd", str(path), "--view"]) == 2
    assert path.read_bytes() == b"precious"
    assert fake_viewer.started == []
