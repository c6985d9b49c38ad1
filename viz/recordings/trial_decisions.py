"""The decision chart of a trial recording: one go/stop lane per interface, on the step axis.

Drawn in a 2D view rather than Rerun's state-timeline view, whose lanes are sorted by entity
path and titled by it: here the lanes come in the order of the worlds, each titled by the
interface's registry name (budget:0.5) and its outcome, and a lane holds every step of the
run (units: one step per unit along x), the final state (arrived / timed out) and a cross
at the step whose move collided. A cursor (decisions/cursor) follows the time cursor.

Entities: decisions/lanes (each run of one state as a few lines side by side; hover: the
interface, the state and its first and last step),
decisions/axis (gridlines, step labels, the key, the lanes' titles),
decisions/collisions[/cross], decisions/cursor.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from viz.recordings import marks
from viz.recordings.palette import COLLISION, STATE_COLORS, STATES, interface_color, packed
from viz.recordings.rerun_io import step_index
from viz.recordings.trial_scene import LANE_LABEL_PX, TrialScene


def run_states(run, outcome: dict) -> list[str]:
    """The state of each step (go, committed, stop), then how the run ended (arrived,
    timed out), as the step records say."""
    final = "timed out" if outcome["timed_out"] else "arrived"
    return [step_state(s) for s in run.steps] + [final]


def step_state(s) -> str:
    """go, committed (it goes whatever the risk) or stop, from a step record."""
    return "committed" if s.committed else "go" if s.go else "stop"


def lane_geometry(scene: TrialScene, i: int) -> tuple[float, float]:
    """(label line's top, bar centre) of lane i [chart units]; the chart's top is y = 0."""
    top = -i * scene.lane_pitch
    return top, top - LANE_LABEL_PX / scene.chart_ppu - 0.5 * scene.lane_bar


def _segments(states: list[str]) -> list[tuple[int, int, str]]:
    """Runs of one state: (first step, last step, state)."""
    out, start = [], 0
    for k in range(1, len(states) + 1):
        if k == len(states) or states[k] != states[start]:
            out.append((start, k - 1, states[start]))
            start = k
    return out


def log_decisions(log, replay, scene: TrialScene, outcomes: dict) -> None:
    """Every entity of the decision chart."""
    ppu = scene.chart_ppu
    strips, colors, hover = (
        [],
        [],
        {"interface": [], "state": [], "first_step": [], "last_step": []},
    )
    labels, crosses = marks.Labels(), []
    for i, (name, run) in enumerate(replay.runs.items()):
        top, y = lane_geometry(scene, i)
        rows, radius = marks.hatch(
            (0.0, 1.0), (y - 0.5 * scene.lane_bar, y + 0.5 * scene.lane_bar), ppu
        )
        for first, last, state in _segments(run_states(run, outcomes[name])):
            # a run's lines, from its first step's cell to its last's (radius: round caps)
            for row in rows:
                strips.append([[first + radius, row[0][1]], [last + 1 - radius, row[0][1]]])
                colors.append(STATE_COLORS[state])
                hover["interface"].append(name)
                hover["state"].append(state)
                hover["first_step"].append(first)
                hover["last_step"].append(last)
        text = f"{name}: {_lane_summary(outcomes[name], len(run.steps))}"
        anchor = marks.right_of(scene.chart_x[0], top - 0.5 * LANE_LABEL_PX / ppu, text, ppu)
        labels.add([anchor], [text], interface_color(name, i))
        o = outcomes[name]
        if o["collided"] and 0 <= o["first_collision_step"] < len(run.steps):
            crosses += marks.cross_strips(o["first_collision_step"] + 0.5, y, 0.45 * scene.lane_bar)
    log.log(
        "decisions/lanes",
        rr.LineStrips2D(np.array(strips), radii=radius, colors=colors, draw_order=1.0),
        rr.AnyValues(**hover),
        static=True,
    )
    if crosses:
        # red on a dark outline: it shows on a red (stop) cell as on a green one
        outline = rr.LineStrips2D(
            crosses, radii=0.2 * scene.lane_bar, colors=[(10, 10, 10)], draw_order=2.0
        )
        log.log("decisions/collisions", outline, static=True)
        log.log(
            "decisions/collisions/cross",
            rr.LineStrips2D(
                crosses, radii=0.12 * scene.lane_bar, colors=[COLLISION], draw_order=3.0
            ),
            static=True,
        )
    _log_axis(log, replay, scene, labels)
    _log_cursor(log, replay, scene)


def _lane_summary(outcome: dict, steps: int) -> str:
    """Collision, stop steps and the end, in steps (the chart's unit)."""
    head = (
        f"collides at step {outcome['first_collision_step']}"
        if outcome["collided"]
        else "no collision"
    )
    end = f"timed out at {steps}" if outcome["timed_out"] else f"arrived at {steps}"
    return f"{head}, {outcome['stop_steps']} stops, {end}"


def _log_axis(log, replay, scene: TrialScene, labels: marks.Labels) -> None:
    """Gridlines and labels every few steps, the key on one line under them, and the lanes'
    titles (`labels`), one entity."""
    ppu = scene.chart_ppu
    bottom = -len(replay.runs) * scene.lane_pitch
    longest = max(len(run.steps) for run in replay.runs.values())
    ticks = marks.nice_ticks(0, longest, 7)
    ticks = ticks[ticks <= longest]
    labels.add(
        [[float(k) + 0.5, bottom] for k in ticks], [f"{int(k)}" for k in ticks], marks.AXIS_TEXT
    )
    entries = [(state, STATE_COLORS[state]) for state in STATES] + [("x collision", COLLISION)]
    x = scene.chart_x[0]
    for text, color in entries:
        labels.add([marks.right_of(x, bottom - 40.0 / ppu, text, ppu)], [text], color)
        x += marks.text_width(text, ppu) + 2.0 * marks.PAD_PX / ppu + 2.0 / ppu
    gridlines = marks.grid(ticks + 0.5, [], scene.chart_x, (bottom, 0.0), radius=0.03)
    log.log("decisions/axis", gridlines, labels.points(), static=True)


def _log_cursor(log, replay, scene: TrialScene) -> None:
    """A line over each lane's bar at the current step (one row per step), clear of labels."""
    dt = replay.scenario.dt
    longest = max(len(run.steps) for run in replay.runs.values())
    steps = np.arange(longest + 1)
    half = 0.5 * scene.lane_bar + 2.0 / scene.chart_ppu
    centres = [lane_geometry(scene, i)[1] for i in range(len(replay.runs))]
    strips = np.array([[[k + 0.5, y - half], [k + 0.5, y + half]] for k in steps for y in centres])
    k = len(steps)
    log.send_columns(
        "decisions/cursor",
        indexes=step_index(steps, np.round(steps * dt, 9)),
        columns=[
            *rr.LineStrips2D.columns(strips=strips).partition(np.full(k, len(centres))),
            *rr.LineStrips2D.columns(
                colors=packed((235, 235, 235), k),
                radii=np.full(k, 0.08, np.float32),
                draw_order=np.full(k, 5.0, np.float32),
            ),
        ],
    )
