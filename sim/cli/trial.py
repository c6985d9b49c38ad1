"""`composim trial`: one trial by its index, step by step, as a table, JSON or a recording.

With `--view` the recording is opened in the Rerun viewer, whose server listens on
127.0.0.1 only: with `--rrd PATH` the file written there; without, the viewer reads the
recording from its standard input, a temporary file that is removed as soon as the viewer
holds it open, so that nothing is left behind. Without a display the command says how to
open the recording instead (and, without `--rrd`, writes none).
"""

from __future__ import annotations

import contextlib
import os
import shlex
import subprocess
import sys
import tempfile
from dataclasses import asdict
from pathlib import Path

from sim.cli.columns import STEP_KEYS, TRIAL_COLUMNS
from sim.cli.common import check_format, config_of, log, rrd_path
from sim.experiments import trial
from sim.experiments.closedloop import outcome_dict
from sim.io.formats import to_csv, to_json, to_table


def trial_document(replay) -> dict:
    """The replay as `--format json` writes it: config, world, and each interface's steps."""
    dt = replay.scenario.dt
    return {
        "config": asdict(replay.config),
        "trial": {
            "index": replay.index,
            "obstacle_y0": replay.obstacle_y0,
            "obstacle_speed": replay.obstacle_speed,
        },
        "interfaces": {
            name: {
                "outcome": outcome_dict(run.outcome, 0, dt),
                "steps": [{k: getattr(s, k) for k in STEP_KEYS} for s in run.steps],
            }
            for name, run in replay.runs.items()
        },
    }


def _print_tables(document: dict, fmt: str) -> None:
    config = document["config"]
    for name, entry in document["interfaces"].items():
        rows = entry["steps"]
        if fmt == "csv":
            sys.stdout.write(to_csv([{"interface": name, **r} for r in rows], lists="columns"))
            continue
        print(
            f"# trial {config['index']}, interface {name}, rho {config['rho']:+g}, "
            f"alpha {config['alpha']:g}"
        )
        sys.stdout.write(to_table(rows, TRIAL_COLUMNS))
        o = entry["outcome"]
        print(
            f"outcome: collided={o['collided']} swept_collided={o['swept_collided']} "
            f"first_collision_step={o['first_collision_step']} stop_steps={o['stop_steps']} "
            f"completion_time_s={o['completion_time_s']:g} timed_out={o['timed_out']}\n"
        )


def scene_step_rows(steps: list[dict]) -> list[dict]:
    """A scene's steps as flat rows: the robot, the combined risk, each obstacle's q and
    contact (obstacles counted from 1)."""
    rows = []
    for s in steps:
        row = {k: s[k] for k in ("step", "t", "u", "risk", "go", "committed")}
        for i, o in enumerate(s["obstacles"], start=1):
            row[f"q{i}"] = o["q"]
            row[f"tau{i}"] = o["tau"]
            row[f"committed{i}"] = o["committed"]
        row["hit"] = [i for i, o in enumerate(s["obstacles"], start=1) if o["collided"]]
        rows.append(row)
    return rows


def scene_step_columns(n: int) -> list:
    """The table's columns for a scene of n obstacles (q_i blank once committed)."""

    def q(i):
        return lambda r: "" if r[f"committed{i}"] else f"{r[f'q{i}']:.4f}"

    def decision(r):
        return "committed" if r["committed"] else "go" if r["go"] else "STOP"

    return [
        ("step", lambda r: r["step"]),
        ("t [s]", lambda r: f"{r['t']:.1f}"),
        ("robot u", lambda r: f"{r['u']:+.2f}"),
        *((f"q{i}", q(i)) for i in range(1, n + 1)),
        ("risk", lambda r: "" if r["committed"] else f"{r['risk']:.4f}"),
        ("decision", decision),
        ("hit", lambda r: ",".join(str(i) for i in r["hit"])),
    ]


def _print_scene_tables(document: dict, fmt: str) -> None:
    config = document["config"]
    for name, entry in document["interfaces"].items():
        rows = scene_step_rows(entry["steps"])
        if fmt == "csv":
            sys.stdout.write(to_csv([{"interface": name, **r} for r in rows], lists="columns"))
            continue
        print(
            f"# scene {config['scene'] or config['scene_model']['name']}, "
            f"trial {config['index']}, interface {name}, "
            f"rho {config['rho']:+g}, alpha {config['alpha']:g}, combine {config['combine']}"
        )
        n = len(config["scene_model"]["obstacles"])
        sys.stdout.write(to_table(rows, scene_step_columns(n)))
        o = entry["outcome"]
        print(
            f"outcome: collided={o['collided']} first_obstacle_hit={o['first_obstacle_hit']} "
            f"obstacles_hit={o['obstacles_hit']} swept_collided={o['swept_collided']} "
            f"first_collision_step={o['first_collision_step']} stop_steps={o['stop_steps']} "
            f"completion_time_s={o['completion_time_s']:g} timed_out={o['timed_out']}\n"
        )


def _replay_of(config):
    """(replay, its document, how to print it, its recorder) of a crossing or scene trial."""
    from sim.experiments.scene_trial import SceneTrialConfig

    if isinstance(config, SceneTrialConfig):  # a scene, or a planner other than go-stop
        from sim.experiments.scene_trial import replay_scene_trial, scene_trial_document
        from viz.recordings.scene_trial import record_scene_trial

        replay = replay_scene_trial(config)
        return replay, scene_trial_document(replay), _print_scene_tables, record_scene_trial
    from viz.recordings.trial import record_trial

    replay = trial.replay_trial(config)
    return replay, trial_document(replay), _print_tables, record_trial


def cmd_trial(args) -> int:
    fmt = check_format(args)
    from sim.experiments import scene_trial

    config = config_of(args, trial.OPTIONS, scene_trial.config_from)
    rrd = rrd_path(args)
    view = getattr(args, "view", False)
    replay, document, print_tables, record = _replay_of(config)
    if fmt == "json":
        sys.stdout.write(to_json(document))
    else:
        print_tables(document, fmt)
    if rrd is not None:
        record(rrd, replay)
        log(f"trial: recording written to {rrd}")
        if view:
            open_viewer(rrd)
    elif view:
        view_unsaved(replay, record)
    return 0


VIEWER_START_S = 1.5  # [s] a viewer still running this long after its start has its window


def viewer_command(path: Path | str) -> list[str]:
    """The Rerun viewer on `path` ("-": its standard input), its server on loopback only,
    never a running viewer."""
    rerun = Path(sys.executable).with_name("rerun")
    program = str(rerun) if rerun.exists() else "rerun"
    return [program, "--bind", "127.0.0.1", "--new", str(path)]


def has_display() -> bool:
    """Whether a viewer window can open (on Linux and BSD: an X11 or Wayland display)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _how(path: Path | str) -> str:
    return " ".join(shlex.quote(c) for c in viewer_command(path))


def open_viewer(path: Path) -> None:
    """Start the viewer on the recording and return; without a display, say how instead."""
    how = _how(path)
    if not has_display():
        log(f"trial: no display to open the viewer on; open the recording with: {how}")
        return
    _start_viewer(viewer_command(path), None, f"open the recording with: {how}")


def view_unsaved(replay, record=None) -> None:
    """`--view` without `--rrd`: the viewer reads the recording from its standard input.

    The recording is written to a temporary file, which is opened as the viewer's input and
    removed before the viewer starts: the viewer's descriptor keeps its data readable until
    the viewer has read it (and closes it), and no file is left, whatever becomes of the
    viewer. Without a display no recording is written: the line says how to keep one.
    """
    keep = f"to keep the recording, add --rrd PATH and open it with: {_how('PATH')}"
    if not has_display():
        log(f"trial: no display to open the viewer on; {keep}")
        return
    if record is None:
        from viz.recordings.trial import record_trial as record

    with tempfile.TemporaryDirectory(prefix="composim-trial-", ignore_cleanup_errors=True) as tmp:
        path = Path(tmp) / f"trial{replay.index}.rrd"
        record(path, replay)
        with open(path, "rb") as recording:
            with contextlib.suppress(OSError):  # where an open file cannot be removed: below
                path.unlink()
            _start_viewer(viewer_command("-"), recording, keep)


def _start_viewer(command: list[str], stdin, otherwise: str) -> None:
    """Start the viewer, detached, reading `stdin` (None: nothing); if it cannot start, say
    so and what to do `otherwise`."""
    try:
        process = subprocess.Popen(
            command,
            stdin=subprocess.DEVNULL if stdin is None else stdin,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # the viewer outlives this command
        )
    except OSError as exc:
        log(f"trial: cannot start the viewer ({exc.strerror}); {otherwise}")
        return
    try:  # a viewer that cannot open its window (a DISPLAY with no X server) ends at once
        status = process.wait(timeout=VIEWER_START_S)
    except subprocess.TimeoutExpired:
        status = None
    if status is not None:
        log(f"trial: the viewer ended at once (exit status {status}); {otherwise}")
        return
    source = "" if stdin is None else "; it reads the recording from its standard input"
    log(f"trial: viewer started (pid {process.pid}), listening on 127.0.0.1 only{source}")
