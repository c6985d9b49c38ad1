"""The numbers of a trial recording as text: a table of every interface at each step, and
the decision log, both in the worlds' order.

`values` is a Markdown table per step (TextDocument): hover in a 2D view shows no logged
values, and the selection panel shows them unrounded, so the step's numbers are here,
rounded, one row per interface. `log` holds every decision as a line (TextLog), each
step's lines in the worlds' order (the log view sorts by time, then by entity: one
entity keeps that order).
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from viz.recordings.rerun_io import step_index
from viz.recordings.trial_decisions import run_states
from viz.recordings.world_marks import q_text

HEADER = (
    "| interface | x [m] | decision | q | tau [s] | mean [m] | std [m] | rule's interval [m] |\n"
    "|---|---:|---|---:|---:|---:|---:|---|\n"
)


def _row(name: str, run, state: str, k: int) -> str:
    if k >= len(run.steps):  # the run is over: where it ended
        x = run.steps[-1].robot_x_after
        return f"| {name} | {x:+.2f} | {state} | | | | | |"
    s = run.steps[k]
    return (
        f"| {name} | {s.robot_x:+.2f} | {state} | {q_text(s.risk)} | {s.tau:.2f} | "
        f"{s.pred_mean:+.2f} | {s.pred_std:.2f} | [{s.decision_lo:+.2f}, {s.decision_hi:+.2f}] |"
    )


def step_table(replay, outcomes: dict, k: int, states: dict) -> str:
    """The Markdown table of step k (every interface; a finished run's end state)."""
    longest = max(replay.runs.values(), key=lambda run: len(run.steps))
    head = f"**step {k}** (t = {k * replay.scenario.dt:.1f} s)"
    if k < len(longest.steps):
        s = longest.steps[k]
        head += (
            f": obstacle y {s.obstacle_y:+.2f} m; its estimate y_hat {s.y_hat:+.2f} m, "
            f"v_hat {s.v_hat:+.2f} m/s; alpha {replay.alpha:g}, r {replay.radius:g} m"
        )
    rows = []
    for name, run in replay.runs.items():
        mine = states[name]
        rows.append(_row(name, run, mine[min(k, len(mine) - 1)], k))
    note = (
        "\n\nrule's interval: the predicted Y's alpha and 1 - alpha quantiles; clear of "
        f"|y| <= {replay.radius:g} m means q < alpha."
    )
    return head + "\n\n" + HEADER + "\n".join(rows) + note + "\n"


def log_values(log, replay, outcomes: dict, steps, t) -> None:
    """`values`: the table of each step, and of the end row."""
    states = {name: run_states(run, outcomes[name]) for name, run in replay.runs.items()}
    texts = [step_table(replay, outcomes, int(k), states) for k in steps]
    log.send_columns(
        "values",
        indexes=step_index(steps, t),
        columns=rr.TextDocument.columns(text=texts, media_type=["text/markdown"] * len(texts)),
    )


def decision_line(name: str, s, alpha: float) -> tuple[str, str]:
    """(text, level) of one step's decision."""
    if s.committed:
        text, level = f"{name}: go, committed (past the commit line)", "INFO"
    elif s.go:
        text, level = f"{name}: go, q {s.risk:.4f} < alpha {alpha:g}", "INFO"
    else:
        text, level = f"{name}: STOP, q {s.risk:.4f} >= alpha {alpha:g}", "WARN"
    if s.collided:
        text, level = text + "; collides after its move", "ERROR"
    return text, level


def log_decision_log(log, replay, outcomes: dict) -> None:
    """`log`: every decision, step by step, each step in the worlds' order."""
    log_decisions(log, replay, decision_line, replay.scenario.dt)


def log_decisions(log, replay, line, dt: float) -> None:
    """`log`: `line(name, step record, alpha)` -> (text, level) of every interface's every
    step, step by step, each step in the worlds' order (crossing and scene trials)."""
    rows = []
    for order, (name, run) in enumerate(replay.runs.items()):
        for s in run.steps:
            rows.append((s.step, order, *line(name, s, replay.alpha)))
    rows.sort(key=lambda row: (row[0], row[1]))
    steps = np.array([row[0] for row in rows], dtype=np.int64)
    log.send_columns(
        "log",
        indexes=step_index(steps, np.round(steps * dt, 9)),
        columns=rr.TextLog.columns(text=[row[2] for row in rows], level=[row[3] for row in rows]),
    )
