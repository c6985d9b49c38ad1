"""Rerun recordings of a scene trial (SPEC section 10): one world under every interface.

Entities (<e> is the interface name with ':' written as '_', <i> the obstacle counted
from 1):

    world/route[/commit]        the route, start and goal; each crossing's commit line
    world/lanes[/direction]     every lane across the view, its number, its direction
    world/zone                  each obstacle's conflict square, |A|, |B| <= r in its
                                lane's frame round its crossing point (static)
    world/obstacles/<i>         obstacle i's true box, per step; /label its number
    world/obstacles/<i>/estimate   its published position (dot) and velocity (arrow: 1 s)
    world/<e>/robot             the robot of interface <e>: box of the true size, dot in
                                its slot, /state a ring in the state's colour, /move an
                                arrow on the steps it moves, /collided a cross from the
                                step after its collision on
    world/<e>/prediction/<i>    the predicted position of obstacle i when the robot
                                reaches its crossing (dot) and its 95% region (ellipse,
                                or the rectangle of an empirical law), while the robot
                                still stops for obstacle i
    world/<e>/collision         at the step whose move collided: the robot's and the hit
                                obstacle's boxes where the move left them (dashed) and a
                                cross where they overlap, with the obstacle named
    risk/<e>/<i>                log10(q_i / alpha) until the robot commits to obstacle i
    risk/<e>                    the combined risk, log10(risk / alpha), until every
                                crossing is committed; /collision at the collision step
    risk/alpha                  the threshold, 0
    decision/<e>                go (1) / stop (0)

and values (this step's numbers, a table), log (the decisions), outcome/<e>,
decisions/... (the chart) and key, key_plots (scene_text); a scene with pipelines (SPEC
section 11) adds each obstacle's detections, its estimate's published region, an error
plane and a covariance plot per obstacle axis, and its regime switches (scene_pipelines).
Rows are per step on `step` and `sim_time`, positions at the start of the step; one more
row at the end holds where each run ended. Every number is read from the step records
(`sim.experiments.scene_trial`); nothing is predicted or decided here.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import rerun as rr

from estimators.plane import ellipse_points
from viz.recordings import marks
from viz.recordings import scene_pipelines as sp
from viz.recordings import world_marks as wm
from viz.recordings.palette import ALPHA, COLLISION, TRUTH, interface_color, packed
from viz.recordings.rerun_io import (
    application_id_of,
    content_id,
    entity_name,
    flip_y_columns,
    step_index,
    write_recording,
)
from viz.recordings.scene_layout import SceneView, cov_to_view, scene_blueprint, to_view
from viz.recordings.scene_static import log_scene_static
from viz.recordings.scene_text import log_scene_text
from viz.recordings.trial_decisions import run_states
from viz.recordings.trial_scene import RISK_FLOOR

APPLICATION_ID = "composim_scene_trial"
REGION_LEVEL = 0.95
ELLIPSE_POINTS = 48
MARKERS = ("diamond", "square", "up", "down", "asterisk", "plus", "left", "right")


def record_scene_trial(path: Path, replay) -> None:
    """Write a `sim.experiments.scene_trial.SceneTrialReplay` as a Rerun recording
    (atomically; parent directories are created)."""
    view = SceneView.of(replay)
    outcomes = replay.outcomes()
    recording_id = content_id("scene-trial", replay.config.as_dict(), list(replay.runs))
    write_recording(
        Path(path),
        application_id_of(APPLICATION_ID, recording_id),
        lambda log: _log_scene_trial(log, replay, view, outcomes),
        scene_blueprint(replay, view, outcomes),
        recording_id=recording_id,
    )


def run_rows(run, dt: float, *, end: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(steps, sim_time [s]) of a run's rows; with `end`, one more row at step n."""
    steps = np.array([s.step for s in run.steps], dtype=np.int64)
    if end:
        steps = np.append(steps, len(steps))
    return steps, np.round(steps * dt, 9)


def _log_scene_trial(log, replay, view: SceneView, outcomes: dict) -> None:
    _log_properties(log, replay, outcomes)
    longest = max(replay.runs.values(), key=lambda run: len(run.steps))
    steps, t = run_rows(longest, replay.dt, end=True)
    n = len(longest.steps)
    for parent in ("world", "errors", "decisions") if view.planes else ("world", "decisions"):
        log.send_columns(parent, *flip_y_columns(steps, t))
    log_scene_static(log, replay, view)
    for i in range(replay.scene.n_obstacles):
        _log_obstacle(log, replay, view, longest, i)
        if replay.pipelines:
            sp.log_pipeline_world(log, replay, view, longest, i)
    for plane in view.planes:
        sp.log_error_plane(log, replay, plane)
        sp.log_covariance_series(log, replay, plane)
    if replay.pipelines:
        sp.log_regime_switches(log, replay, view)
    log.send_columns(
        "risk/alpha",
        indexes=step_index(steps[:n], t[:n]),
        columns=[
            *rr.Scalars.columns(scalars=np.zeros(n)),
            *rr.SeriesLines.columns(
                colors=packed(ALPHA, n),
                names=[f"threshold q = alpha = {replay.alpha:g}"] * n,
                widths=np.full(n, 1.5, np.float32),
            ),
        ],
    )
    for k, (name, run) in enumerate(replay.runs.items()):
        _log_interface(log, replay, view, name, run, outcomes[name], k)
    log_scene_text(log, replay, view, outcomes)


def _log_properties(log, replay, outcomes: dict) -> None:
    log.send_recording_name(
        f"composim trial --scene {replay.scene.name} {replay.index} (rho {replay.rho:+g}, "
        f"alpha {replay.alpha:g}, {replay.combine}, seed {replay.seed})"
    )
    log.send_property(
        "trial",
        rr.AnyValues(
            scene=replay.scene.name,
            seed=int(replay.seed),
            index=int(replay.index),
            rho=float(replay.rho),
            alpha=float(replay.alpha),
            combine=replay.combine,
            interfaces=list(replay.runs),
            start_offset=list(replay.start_offset),
            speed=list(replay.speed),
            dt=float(replay.dt),
        ),
    )
    log.send_property(
        "outcome",
        rr.AnyValues(**{entity_name(n): json.dumps(o) for n, o in outcomes.items()}),
    )


def _log_obstacle(log, replay, view: SceneView, longest, i: int) -> None:
    """Obstacle i's true box and number on every row, its estimate on every step (the
    worlds are matched: the longest run holds them all)."""
    steps, t = run_rows(longest, replay.dt, end=True)
    n = len(longest.steps)
    obs = [s.obstacles[i] for s in longest.steps]
    truth = to_view(replay, [o.position for o in obs] + [obs[-1].position_after])
    half = replay.scene.obstacles[i].w
    e = f"world/obstacles/{i + 1}"
    log.send_columns(
        e,
        indexes=step_index(steps, t),
        columns=rr.Boxes2D.columns(
            centers=truth,
            half_sizes=np.full((n + 1, 2), half),
            colors=packed(TRUTH, n + 1),
            radii=np.full(n + 1, 0.016, np.float32),
            draw_order=np.full(n + 1, 4.0, np.float32),
        ),
    )
    at = truth + np.array([half + 6.0 / view.world_ppu, half + 4.0 / view.world_ppu])
    log.send_columns(
        f"{e}/label",
        indexes=step_index(steps, t),
        columns=rr.Points2D.columns(
            positions=at + np.array([0.5 * marks.CHAR_PX / view.world_ppu, 0.0]),
            labels=[f"{i + 1}"] * (n + 1),
            colors=packed(TRUTH, n + 1),
            radii=np.full(n + 1, 1e-4, np.float32),
            draw_order=np.full(n + 1, 25.0, np.float32),
        ),
    )
    estimate = to_view(replay, [o.estimate for o in obs])
    velocity = to_view(replay, [o.estimate_velocity for o in obs]) - to_view(replay, [0.0, 0.0])
    wm.log_estimate(
        log,
        f"{e}/estimate",
        step_index(steps[:n], t[:n]),
        estimate,
        velocity,
        radius=0.05,
        arrow=0.016,
    )


def robot_slot(n: int, k: int, half: float) -> tuple[float, float, float]:
    """(dx, dy, radius) [m] of interface k's dot (of n) inside the robot's box: every
    robot's box has the true size, so robots at one place share an outline and each dot
    has a slot of its own."""
    cols = n if n <= 2 else -(-n // 2)
    rows = 1 if n <= 2 else 2
    pitch = 2.0 * half / max(cols, rows)
    col, row = k % cols, k // cols
    return (col - 0.5 * (cols - 1)) * pitch, (0.5 * (rows - 1) - row) * pitch, 0.3 * pitch


def _log_interface(log, replay, view, name: str, run, outcome: dict, k: int) -> None:
    e, color = entity_name(name), interface_color(name, k)
    steps, t = run_rows(run, replay.dt, end=True)
    n = len(run.steps)
    states = run_states(run, outcome)
    centres = to_view(replay, [s.robot for s in run.steps] + [run.steps[-1].robot_after])
    move = np.zeros((n + 1, 2))
    move[:n] = to_view(replay, [s.robot_after for s in run.steps]) - centres[:n]
    half = replay.scene.robot.w
    slot = robot_slot(len(replay.runs), k, half)
    wm.log_robot(
        log, f"world/{e}/robot", step_index(steps, t), centres, states, half=half,
        color=color, slot=slot, order=k, move=move,
        values={"u_m": np.append([s.u for s in run.steps], run.steps[-1].u_after),
                "decision": states},
    )  # fmt: skip
    index = step_index(steps[:n], t[:n])
    for i in range(replay.scene.n_obstacles):
        _log_prediction(log, replay, f"world/{e}/prediction/{i + 1}", run, i, index, color, k)
        tested = np.array([not s.obstacles[i].committed for s in run.steps])
        wm.log_risk(
            log, f"risk/{e}/{i + 1}", steps[:n][tested], t[:n][tested],
            [s.obstacles[i].risk for s in run.steps if not s.obstacles[i].committed],
            replay.alpha, floor=RISK_FLOOR, color=color, name=f"{name}: q{i + 1}",
            marker=MARKERS[i % len(MARKERS)],
        )  # fmt: skip
    log.send_columns(  # the run is over: its predictions go
        f"world/{e}/prediction",
        indexes=step_index([n], [np.round(n * replay.dt, 9)]),
        columns=rr.Clear.columns(is_recursive=[True]),
    )
    tested = np.array([not s.committed for s in run.steps])
    wm.log_risk(
        log, f"risk/{e}", steps[:n][tested], t[:n][tested],
        [s.risk for s in run.steps if not s.committed], replay.alpha, floor=RISK_FLOOR,
        color=color, name=f"{name}: combined risk", marker="circle", size=5.0,
    )  # fmt: skip
    log.send_columns(
        f"decision/{e}",
        indexes=index,
        columns=rr.Scalars.columns(scalars=np.array([float(s.go) for s in run.steps])),
    )
    _log_collision(log, replay, view, e, name, run, outcome, slot, centres)


def region_strips(replay, obstacles, i: int) -> np.ndarray:
    """(m, ELLIPSE_POINTS + 1, 2) outlines of obstacle i's 95% regions in the view frame:
    the ellipse of a Gaussian law's covariance (as many degrees of freedom as its rank;
    a segment for an exact across axis), the rectangle of an empirical law."""
    mean = to_view(replay, [o.predicted for o in obstacles])
    cov = cov_to_view(replay, [o.cov for o in obstacles])
    strips = ellipse_points(mean, cov, REGION_LEVEL, n=ELLIPSE_POINTS)
    lane = to_view(replay, replay.lanes[i]) - to_view(replay, [0.0, 0.0])
    for j, o in enumerate(obstacles):
        if o.region == "rectangle":
            strips[j] = rectangle_strip(mean[j], lane, *o.half_widths, ELLIPSE_POINTS)
    return strips


def rectangle_strip(centre, lane, half_along: float, half_across: float, n: int) -> np.ndarray:
    """The closed outline (n + 1, 2) of the lane-frame rectangle |A| <= half_along,
    |B| <= half_across round `centre`, its points spread evenly round the corners."""
    normal = np.array([-lane[1], lane[0]])
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1)]
    ring = np.array([centre + a * half_along * lane + b * half_across * normal for a, b in corners])
    s = np.linspace(0.0, 4.0, n + 1)
    return np.column_stack([np.interp(s, np.arange(5), ring[:, axis]) for axis in (0, 1)])


def _log_prediction(log, replay, entity: str, run, i: int, index, color, k: int) -> None:
    """Obstacle i's predicted position and 95% region on the steps that still test it."""
    n = len(run.steps)
    open_ = [s.obstacles[i] for s in run.steps if not s.obstacles[i].committed]
    rows = np.array([0 if s.obstacles[i].committed else 1 for s in run.steps], np.int32)
    strips = region_strips(replay, open_, i) if open_ else np.zeros((0, ELLIPSE_POINTS + 1, 2))
    # a segment (rank 1) lies on the lane under every interface's: the earlier drawn wider
    below = len(replay.runs) - 1 - k
    radii = np.array([0.014 if o.rank == 2 else 0.014 + 0.012 * below for o in open_], np.float32)
    mean = to_view(replay, [o.predicted for o in open_]) if open_ else np.zeros((0, 2))
    log.send_columns(
        entity,
        indexes=index,
        columns=[
            *rr.LineStrips2D.columns(strips=strips).partition(rows),
            *rr.Points2D.columns(positions=mean).partition(rows),
            *rr.LineStrips2D.columns(radii=radii).partition(rows),
            *rr.LineStrips2D.columns(
                colors=packed(color, n),
                draw_order=np.full(n, 3.0 + 0.1 * k, np.float32),
            ),
            *rr.Points2D.columns(
                radii=np.full(n, 0.045, np.float32),
                draw_order=np.full(n, 3.05 + 0.1 * k, np.float32),
            ),
        ],
    )


def overlap_centre(a, half_a: float, b, half_b: float) -> tuple[float, float]:
    """Centre of the overlap of two squares (half-sizes half_a, half_b at a and b)."""
    lo = np.maximum(np.asarray(a) - half_a, np.asarray(b) - half_b)
    hi = np.minimum(np.asarray(a) + half_a, np.asarray(b) + half_b)
    c = 0.5 * (lo + hi)
    return float(c[0]), float(c[1])


def _log_collision(log, replay, view, e, name, run, outcome, slot, centres) -> None:
    """At the step whose move collided: both boxes after the move and a cross where they
    overlap, the obstacle named; then a cross on this robot's dot."""
    first = outcome["first_collision_step"]
    if not outcome["collided"] or not 0 <= first < len(run.steps):
        return
    j = outcome["first_obstacle_hit"] - 1
    s = run.steps[first]
    robot = to_view(replay, s.robot_after)
    other = to_view(replay, s.obstacles[j].position_after)
    hr, ho = replay.scene.robot.w, replay.scene.obstacles[j].w
    x, y = overlap_centre(robot, hr, other, ho)
    ghosts = wm.dashed_box(*robot, hr, 0.05) + wm.dashed_box(*other, ho, 0.05)
    colliders = [m for m, o in replay.outcomes().items() if o["collided"]]
    text = f"{name} hits {j + 1}"
    row = colliders.index(name)
    ppu = view.world_ppu
    # above the start, right of the y ticks: clear of the lanes' numbers and the x ticks
    y_note = view.route_y + 0.32 + (30.0 + 20.0 * row) / ppu
    anchor = marks.right_of(view.world_x[0] + 0.5, y_note, text, ppu)
    dt = replay.dt
    log.set_time("step", sequence=first)
    log.set_time("sim_time", duration=round(first * dt, 9))
    log.log(
        f"world/{e}/collision",
        rr.LineStrips2D(ghosts + marks.cross_strips(x, y, 0.12), colors=[COLLISION], radii=0.02,
                        draw_order=9.0),
        rr.Points2D([anchor], labels=[text], colors=[COLLISION], radii=1e-4, draw_order=30.0),
    )  # fmt: skip
    log.set_time("step", sequence=first + 1)
    log.set_time("sim_time", duration=round((first + 1) * dt, 9))
    log.log(f"world/{e}/collision", rr.Clear(recursive=True))
    steps, t = run_rows(run, dt, end=True)
    after = first + 1
    dx, dy, dot = slot
    wm.log_collided_badge(
        log, f"world/{e}/robot/collided", step_index(steps[after:], t[after:]),
        centres[after:] + np.array([dx, dy]), 1.6 * dot,
    )  # fmt: skip
    risk = float(wm.risk_ratio([s.risk], replay.alpha, RISK_FLOOR)[0])
    log.set_time("step", sequence=first)
    log.set_time("sim_time", duration=round(first * dt, 9))
    log.log(
        f"risk/{e}/collision",
        rr.Scalars(risk),
        rr.SeriesPoints(
            colors=[COLLISION], names=[f"{name}: collision with {j + 1} (step {first})"],
            markers=["cross"], marker_sizes=[9.0],
        ),
    )  # fmt: skip
