"""Rerun recordings of single trials: the matched world under every interface, step by step.

Entities (SPEC section 8; <i> is the interface name with ':' written as '_'):

    world/zone                  conflict zone at the crossing (static)
    world/lanes                 the two lanes and the goal (static)
    world/obstacle              true obstacle box, per step
    world/obstacle/estimate     published position y_hat and velocity v_hat (arrow: 1 s)
    world/<i>/robot             the robot driven by interface <i>
    world/<i>/prediction        predicted obstacle position at the crossing: mean (point)
                                and central 95% interval (band) under <i>'s law
    world/<i>/collision         where the boxes first overlapped (from that step on)
    risk/<i>                    conflict risk q (Scalars)
    risk/alpha                  the threshold alpha (Scalars)
    decision/<i>                go (1) / stop (0): Scalars and TextLog per step, and
                                StateChange lanes (one more row: arrived / timed out)
    outcome/<i>                 the trial's outcome under <i> (TextLog, at the end: the
                                step after the longest run's last one)
    errors/true_covariance      95% ellipse of the true joint law of (e_p, e_v) (static)
    errors/<i>/covariance       95% ellipse of the joint law <i> assumes at this step's tau
    errors/sample               this step's error sample (e_p, e_v)
    errors/history              every sample up to this step

Every per-step entity has one row per step on the `step` (sequence) and `sim_time`
(duration) timelines; positions are those at the start of the step, as in the step table
of `composim trial`. The `world` and `errors` subtrees are flipped so that y points up.
The viz package only reads the runs; every number comes from the step records.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from sim.experiments.closedloop import outcome_dict
from viz.recordings.rerun_io import (
    ALPHA_COLOR,
    FLIP_Y,
    TRUTH_COLOR,
    entity_name,
    interface_color,
    step_index,
    write_recording,
)

APPLICATION_ID = "composim_trial"
INTERVAL_LEVEL = 0.95  # central interval of the prediction drawn at the crossing
ELLIPSE_SCALE = float(np.sqrt(-2.0 * np.log(1.0 - INTERVAL_LEVEL)))  # 95% region, 2 dof
ELLIPSE_POINTS = 64
BAND_HALF_WIDTH = 0.45  # drawn half-width (along x) of the prediction band [m]
MAX_DRAWN_HALF_WIDTH = 100.0  # an infinite conformal interval is drawn this wide [m]
ZONE_COLOR = (255, 190, 40, 70)
OBSTACLE_COLOR = (235, 235, 235)
ESTIMATE_COLOR = (255, 230, 90)
STATES = ("go", "stop", "arrived", "timed out")
STATE_COLORS = np.array([0x4CAF50FF, 0xEF5350FF, 0x9E9E9EFF, 0xFFA726FF], dtype=np.uint32)  # RGBA


def ellipse_strip(cov: np.ndarray, scale: float = ELLIPSE_SCALE, n: int = ELLIPSE_POINTS):
    """Closed polyline (n + 1, 2) of {x : x' cov^-1 x = scale^2} (a segment if singular)."""
    vals, vecs = np.linalg.eigh(np.asarray(cov, dtype=float))
    angle = np.linspace(0.0, 2.0 * np.pi, n + 1)
    circle = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    return scale * (circle * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T


def _field(run, name: str, dtype=float) -> np.ndarray:
    return np.array([getattr(s, name) for s in run.steps], dtype=dtype)


def _outcome(run, dt: float) -> dict:
    return outcome_dict(run.outcome, 0, dt)  # as `composim trial --format json` writes it


def _outcome_text(outcome: dict) -> str:
    if outcome["collided"]:
        head = f"COLLIDED at step {outcome['first_collision_step']}"
    elif outcome["swept_collided"]:
        head = "swept collision only (boxes crossed within a step)"
    else:
        head = "no collision"
    end = "timed out" if outcome["timed_out"] else "reached the goal"
    return (
        f"outcome: {head}; {outcome['stop_steps']} stop steps; {end} after "
        f"{outcome['completion_time_s']:g} s"
    )


def _outcome_title(run, dt: float) -> str:
    o = _outcome(run, dt)
    return "collided" if o["collided"] else "no collision"


def record_trial(path: Path, replay) -> None:
    """Write one trial, under every interface of the replay, as a Rerun recording.

    Args:
        path: Target .rrd file (written atomically; parent directories are created).
        replay: A `sim.experiments.trial.TrialReplay`.
    """
    names = list(replay.runs)
    write_recording(
        Path(path),
        APPLICATION_ID,
        lambda stream: _log_trial(stream, replay),
        trial_blueprint(names, replay),
    )


def _log_trial(stream: rr.RecordingStream, replay) -> None:
    scenario, law = replay.scenario, replay.law
    dt, w = scenario.dt, scenario.collision_half_width
    names = list(replay.runs)
    outcomes = {name: _outcome(run, dt) for name, run in replay.runs.items()}
    stream.send_recording_name(
        f"composim trial {replay.index} (rho {law.rho:+g}, alpha {replay.alpha:g}, "
        f"seed {replay.seed})"
    )
    stream.send_property(
        "trial",
        rr.AnyValues(
            seed=int(replay.seed),
            index=int(replay.index),
            rho=float(law.rho),
            alpha=float(replay.alpha),
            interfaces=names,
            radius=float(replay.radius),
            sigma_p=float(law.sigma_p),
            sigma_v=float(law.sigma_v),
            error_law=str(law.description),
            obstacle_y0=float(replay.obstacle_y0),
            obstacle_speed=float(replay.obstacle_speed),
            dt=float(dt),
        ),
    )
    stream.send_property(
        "outcome",
        rr.AnyValues(**{entity_name(n): json.dumps(o) for n, o in outcomes.items()}),
    )

    # The obstacle, its estimate and the error samples are the same under every interface
    # (matched worlds): take them from the longest run.
    longest = max(replay.runs.values(), key=lambda run: len(run.steps))
    steps, t = _field(longest, "step", np.int64), _field(longest, "t")
    index = step_index(steps, t)
    n = len(steps)
    y, y_hat, v_hat = (_field(longest, k) for k in ("obstacle_y", "y_hat", "v_hat"))
    e = np.column_stack([_field(longest, "e_p"), _field(longest, "e_v")])

    _log_static(stream, replay, names)
    zeros = np.zeros(n)
    obstacle = np.column_stack([zeros, y])
    stream.send_columns(
        "world/obstacle",
        indexes=index,
        columns=[
            *rr.Boxes2D.columns(centers=obstacle, half_sizes=np.full((n, 2), 0.5 * w)),
            *rr.Points2D.columns(positions=obstacle),  # carries the label (see _log_static)
        ],
    )
    estimate = np.column_stack([zeros, y_hat])
    stream.send_columns(
        "world/obstacle/estimate",
        indexes=index,
        columns=[
            *rr.Points2D.columns(positions=estimate),
            *rr.Arrows2D.columns(origins=estimate, vectors=np.column_stack([zeros, v_hat])),
        ],
    )
    stream.send_columns(
        "risk/alpha", indexes=index, columns=rr.Scalars.columns(scalars=np.full(n, replay.alpha))
    )
    stream.send_columns("errors/sample", indexes=index, columns=rr.Points2D.columns(positions=e))
    history = np.concatenate([e[: k + 1] for k in range(n)])
    stream.send_columns(
        "errors/history",
        indexes=index,
        columns=rr.Points2D.columns(positions=history).partition(np.arange(1, n + 1)),
    )
    # every outcome at the end of the recording (after the longest run's last move)
    for name, run in replay.runs.items():
        _log_interface(stream, replay, name, run, outcomes[name], n)


def _log_static(stream: rr.RecordingStream, replay, names: list[str]) -> None:
    scenario, law = replay.scenario, replay.law
    w, r = scenario.collision_half_width, replay.radius
    stream.log("world", FLIP_Y, static=True)  # y up in both planes
    stream.log("errors", FLIP_Y, static=True)
    stream.log(
        "world/zone",
        rr.Boxes2D(
            centers=[[0.0, 0.0]],
            half_sizes=[[w, r]],
            colors=[ZONE_COLOR],
            labels=["conflict zone"],
            draw_order=1.0,
        ),
        static=True,
    )
    top = _world_top(replay)
    stream.log(
        "world/lanes",
        rr.LineStrips2D(
            [
                [[scenario.robot_start_x, 0.0], [scenario.goal_x, 0.0]],
                [[0.0, scenario.obstacle_y_min], [0.0, top]],
                [[scenario.goal_x, -0.4], [scenario.goal_x, 0.4]],
            ],
            radii=[0.01, 0.01, 0.03],
            colors=[(90, 90, 90), (90, 90, 90), (200, 200, 200)],
            draw_order=0.0,
        ),
        static=True,
    )
    # Labels go on points: the viewer places Boxes2D labels without the y flip.
    stream.log(
        "world/obstacle",
        rr.Boxes2D.from_fields(colors=[OBSTACLE_COLOR], radii=0.02, draw_order=4.0),
        rr.Points2D.from_fields(
            colors=[OBSTACLE_COLOR], labels=["obstacle"], radii=0.03, draw_order=4.5
        ),
        static=True,
    )
    stream.log(
        "world/obstacle/estimate",
        rr.Points2D.from_fields(colors=[ESTIMATE_COLOR], radii=0.07, draw_order=5.0),
        rr.Arrows2D.from_fields(colors=[ESTIMATE_COLOR], radii=0.025, draw_order=5.0),
        static=True,
    )
    stream.log(
        "errors/true_covariance",
        rr.LineStrips2D(
            [ellipse_strip(law.covariance)],
            radii=0.016,
            colors=[TRUTH_COLOR],
            labels=[f"true law (rho {law.rho:+g})"],
            draw_order=3.0,
        ),
        static=True,
    )
    sp, sv = 3.6 * law.sigma_p, 3.6 * law.sigma_v
    stream.log(
        "errors/axes",
        rr.LineStrips2D(
            [[[-sp, 0.0], [sp, 0.0]], [[0.0, -sv], [0.0, sv]]],
            radii=0.003,
            colors=[(110, 110, 110)],
            labels=["e_p [m]", "e_v [m/s]"],
            draw_order=0.0,
        ),
        static=True,
    )
    stream.log(
        "errors/sample",
        rr.Points2D.from_fields(
            colors=[TRUTH_COLOR], radii=0.03, labels=["this step"], draw_order=6.0
        ),
        static=True,
    )
    stream.log(
        "errors/history",
        rr.Points2D.from_fields(colors=[(150, 150, 150)], radii=0.012, draw_order=5.0),
        static=True,
    )
    stream.log(
        "risk/alpha",
        rr.SeriesLines(colors=[ALPHA_COLOR], names=[f"alpha = {replay.alpha:g}"], widths=1.5),
        static=True,
    )
    for i, name in enumerate(names):
        e, color = entity_name(name), interface_color(name, i)
        stream.log(
            f"world/{e}/robot",
            rr.Boxes2D.from_fields(colors=[color], radii=0.025, draw_order=6.0),
            rr.Points2D.from_fields(colors=[color], labels=["robot"], radii=0.03, draw_order=6.5),
            static=True,
        )
        stream.log(
            f"world/{e}/prediction",
            rr.Boxes2D.from_fields(colors=[(*color, 60)], draw_order=2.0),
            rr.Points2D.from_fields(colors=[color], radii=0.06, draw_order=3.0),
            static=True,
        )
        stream.log(
            f"risk/{e}", rr.SeriesLines(colors=[color], names=[name], widths=2.0), static=True
        )
        stream.log(
            f"decision/{e}",
            rr.SeriesLines(colors=[color], names=[f"{name} go"], widths=1.5),
            rr.StateConfiguration(values=list(STATES), colors=STATE_COLORS),
            static=True,
        )
        stream.log(
            f"errors/{e}/covariance",
            rr.LineStrips2D.from_fields(colors=[color], radii=0.006, labels=[name], draw_order=4.0),
            static=True,
        )


def _log_interface(
    stream: rr.RecordingStream, replay, name: str, run, outcome: dict, end_step: int
) -> None:
    """The per-step entities of one interface's run; its outcome at `end_step`."""
    e = entity_name(name)
    interface = replay.interfaces[name]
    w = replay.scenario.collision_half_width
    steps, t = _field(run, "step", np.int64), _field(run, "t")
    index = step_index(steps, t)
    n = len(steps)
    x, tau = _field(run, "robot_x"), _field(run, "tau")
    risk, go = _field(run, "risk"), _field(run, "go", bool)
    mean = _field(run, "pred_mean")
    zeros = np.zeros(n)

    robot = np.column_stack([x, zeros])
    stream.send_columns(
        f"world/{e}/robot",
        indexes=index,
        columns=[
            *rr.Boxes2D.columns(centers=robot, half_sizes=np.full((n, 2), 0.5 * w)),
            *rr.Points2D.columns(positions=robot),
        ],
    )
    prediction = interface.predict(_field(run, "y_hat"), _field(run, "v_hat"), tau)
    lo, hi = prediction.central_interval(INTERVAL_LEVEL)  # its own law's (conformal too)
    half = np.minimum(0.5 * (np.asarray(hi) - np.asarray(lo)), MAX_DRAWN_HALF_WIDTH)
    half = np.where(np.isfinite(half), half, MAX_DRAWN_HALF_WIDTH)
    centre = np.column_stack([zeros, mean])
    stream.send_columns(
        f"world/{e}/prediction",
        indexes=index,
        columns=[
            *rr.Points2D.columns(positions=centre),
            *rr.Boxes2D.columns(
                centers=centre,
                half_sizes=np.column_stack([np.full(n, BAND_HALF_WIDTH), half]),
            ),
        ],
    )
    stream.send_columns(f"risk/{e}", indexes=index, columns=rr.Scalars.columns(scalars=risk))

    # decisions: a series (1 go, 0 stop), a text line per step, and go/stop lanes
    commit_x = replay.scenario.commit_x
    text, level = [], []
    for s in run.steps:
        if s.go and s.robot_x > commit_x:
            text.append(f"{name}: go, committed (x {s.robot_x:+.2f} m > {commit_x:g} m)")
        elif s.go:
            text.append(f"{name}: go, risk {s.risk:.4f} < alpha {replay.alpha:g}")
        else:
            text.append(f"{name}: STOP, risk {s.risk:.4f} >= alpha {replay.alpha:g}")
        level.append("WARN" if not s.go else "INFO")
        if s.collided:
            text[-1] += f"; COLLISION after the move (x {s.robot_x_after:+.2f} m)"
            level[-1] = "ERROR"
    stream.send_columns(
        f"decision/{e}",
        indexes=index,
        columns=[
            *rr.Scalars.columns(scalars=go.astype(np.float64)),
            *rr.TextLog.columns(text=text, level=level),
        ],
    )
    final = "timed out" if outcome["timed_out"] else "arrived"
    states = [("go" if g else "stop") for g in go] + [final]
    stream.send_columns(
        f"decision/{e}",
        indexes=step_index(np.append(steps, n), np.append(t, np.round(n * replay.scenario.dt, 9))),
        columns=rr.StateChange.columns(state=states),
    )
    stream.send_columns(
        f"outcome/{e}",
        indexes=step_index([end_step], [np.round(end_step * replay.scenario.dt, 9)]),
        columns=rr.TextLog.columns(
            text=[f"{name}: {_outcome_text(outcome)}"],
            level=["ERROR" if outcome["collided"] else "INFO"],
        ),
    )
    cache: dict[bytes, np.ndarray] = {}  # most interfaces assume one law at every tau
    strips = []
    for h in tau:
        c = interface.assumed_covariance(float(h))
        key = c.tobytes()
        if key not in cache:
            cache[key] = ellipse_strip(c)
        strips.append(cache[key])
    stream.send_columns(
        f"errors/{e}/covariance", indexes=index, columns=rr.LineStrips2D.columns(strips=strips)
    )
    first = outcome["first_collision_step"]
    if outcome["collided"] and 0 <= first < n:
        s = run.steps[first]
        stream.send_columns(
            f"world/{e}/collision",
            indexes=step_index([first], [t[first]]),
            columns=rr.Points2D.columns(
                positions=[[s.robot_x_after, 0.0]],
                labels=[f"collision, step {first}"],
                colors=[(255, 60, 60)],
                radii=[0.12],
                draw_order=[7.0],
            ),
        )


# ----------------------------------------------------------------------------- blueprint


def _world_top(replay) -> float:
    """Highest world y worth showing: just above the obstacle's last position [m]."""
    last = [run.steps[-1].obstacle_y_after for run in replay.runs.values() if run.steps]
    return max([replay.scenario.obstacle_y_max, *last]) + 0.5


def trial_blueprint(names: list[str], replay) -> rrb.Blueprint:
    """Worlds side by side (one per interface), the error plane, the risk, the decisions."""
    scenario = replay.scenario
    longest = max(len(run.steps) for run in replay.runs.values())
    # world y in [y_min, y_max]: VisualBounds2D is in the view's frame, where y points down
    y_min, y_max = scenario.obstacle_y_min - 0.5, min(_world_top(replay), 12.0)
    x_pad = 0.5
    bounds = rrb.VisualBounds2D(
        x_range=[scenario.robot_start_x - x_pad, scenario.goal_x + x_pad],
        y_range=[-y_max, -y_min],
    )
    worlds = [
        rrb.Spatial2DView(
            origin="/",
            contents=[
                "/world",
                "/world/zone",
                "/world/lanes",
                "/world/obstacle/**",
                f"/world/{entity_name(name)}/**",
            ],
            name=f"{name}: {_outcome_title(replay.runs[name], scenario.dt)}",
            visual_bounds=bounds,
        )
        for name in names
    ]
    law = replay.law
    errors = rrb.Spatial2DView(
        origin="/",
        contents=["/errors/**"],
        name="(e_p, e_v): 95% ellipses, true (white) vs assumed",
        visual_bounds=rrb.VisualBounds2D(
            x_range=[-3.6 * law.sigma_p, 3.6 * law.sigma_p],
            y_range=[-3.6 * law.sigma_v, 3.6 * law.sigma_v],
        ),
    )
    risk = rrb.TimeSeriesView(
        origin="/risk",
        name="conflict risk q vs alpha",
        axis_y=rrb.ScalarAxis(range=(0.0, 1.0)),
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.RightTop),
        axis_x=rrb.TimeAxis(
            view_range=rrb.TimeRange(
                start=rrb.TimeRangeBoundary.absolute(seq=0),
                end=rrb.TimeRangeBoundary.absolute(seq=longest),
            )
        ),
    )
    decisions = rrb.StateTimelineView(origin="/decision", name="decisions: go / stop")
    log = rrb.TextLogView(
        origin="/",
        contents=["/decision/**", "/outcome/**"],
        name="decision log",
        columns=rrb.TextLogColumns(
            timeline_columns=[
                rrb.components.TimelineColumn("step"),
                rrb.components.TimelineColumn("sim_time", visible=False),
            ],
            text_log_columns=[
                rrb.components.TextLogColumn("loglevel"),
                rrb.components.TextLogColumn("body"),
                rrb.components.TextLogColumn("entitypath", visible=False),
            ],
        ),
    )
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(*worlds, errors, column_shares=[1] * len(worlds) + [1.4]),
            rrb.Horizontal(
                risk, rrb.Vertical(decisions, log, row_shares=[1.1, 1.3]), column_shares=[1, 1.3]
            ),
            row_shares=[1, 1.1],
        ),
        rrb.TimePanel(timeline="step", play_state="following", state="collapsed"),
        collapse_panels=True,
    )


# ----------------------------------------------------------------------------- failures
