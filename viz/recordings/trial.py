"""Rerun recordings of single trials: the matched world under every interface, step by step.

Entities (SPEC section 8 first; <i> is the interface name with ':' written as '_'):

    world/zone                  conflict zone at the crossing: outline, fill, label, and the
                                same |y| <= r beside the prediction bands (static)
    world/obstacle              true obstacle box, per step (hover: y, v)
    world/obstacle/estimate     published position y_hat and velocity v_hat (arrow: 1 s)
    world/<i>/robot             the robot driven by interface <i> (hover: x, decision, risk,
                                tau, predicted mean and std)
    world/<i>/prediction        predicted obstacle position at the crossing: mean (point) and
                                central 95% interval (box), drawn beside the obstacle's lane at
                                x = 0.55 + 0.24 k m (hover: mean, std, interval, risk, tau);
                                cleared once the run has ended
    risk/<i>                    conflict risk q (Scalars); risk/<i>/collision marks the step
                                whose move collided
    risk/alpha                  the threshold alpha (Scalars)
    decision/<i>                go (1) / stop (0): Scalars and TextLog per step, and
                                StateChange lanes (one more row: arrived / timed out)
    errors/true_covariance      95% ellipse of the true joint law of (e_p, e_v) (static)
    errors/<i>/covariance       95% ellipse of the joint law <i> assumes at this step's tau
    errors/sample               this step's error sample (e_p, e_v)

and beside them: world/lanes (lanes, start, goal), world/grid (1 m grid, tick labels, the
legend), world/<i>/collision (a cross
where the boxes first overlapped, and its label, from that step on), outcome/<i> (TextLog
at the end), errors/axes (axes, grid, ticks, the legend), errors/history (every sample
so far), decisions/... (the decision chart, viz.recordings.trial_decisions), key and
key_plots (the description panel). Styles (colours, widths, draw order) are logged on the
rows themselves rather than as static chunks: fewer chunks, a faster file.

Rows are per step on the `step` (sequence) and `sim_time` (duration) timelines, positions at
the start of the step, as in the step table of `composim trial`; one more row, at step n
(the number of steps the run took), holds where the run ended (the robot on the goal line
after an arrival). The flips that make y point up are logged at every step: `rerun rrd
split` drops static transforms. The viz package only reads the runs; every number comes
from the step records.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import rerun as rr

from sim.experiments.closedloop import outcome_dict
from viz.recordings import marks
from viz.recordings.palette import (
    ALPHA,
    COLLISION,
    ESTIMATE,
    LANE,
    STATE_COLORS,
    STATES,
    TEXT,
    TRUTH,
    ZONE,
    ZONE_EDGE,
    interface_color,
    packed,
    rgba32,
)
from viz.recordings.rerun_io import (
    application_id_of,
    content_id,
    entity_name,
    flip_y_columns,
    step_index,
    write_recording,
)
from viz.recordings.trial_decisions import log_decisions, run_states
from viz.recordings.trial_layout import key_markdown, key_plots_markdown, trial_blueprint
from viz.recordings.trial_scene import (
    BAND_HALF_WIDTH,
    ELLIPSE_SCALE,
    INTERVAL_LEVEL,
    RISK_ZOOM,
    TrialScene,
)

APPLICATION_ID = "composim_trial"
ELLIPSE_POINTS = 64
MAX_DRAWN_HALF_WIDTH = 100.0  # an infinite conformal interval is drawn this wide [m]


def ellipse_strip(cov: np.ndarray, scale: float = ELLIPSE_SCALE, n: int = ELLIPSE_POINTS):
    """Closed polyline (n + 1, 2) of {x : x' cov^-1 x = scale^2} (a segment if singular)."""
    return marks.ellipse_strip(cov, scale, n)


def replay_outcomes(replay) -> dict[str, dict]:
    """Each interface's outcome, as `composim trial --format json` writes it."""
    dt = replay.scenario.dt
    return {name: outcome_dict(run.outcome, 0, dt) for name, run in replay.runs.items()}


def outcome_text(outcome: dict) -> str:
    """One line: collision (or not), stop steps, and how the run ended."""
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


def record_trial(path: Path, replay) -> None:
    """Write one trial, under every interface of the replay, as a Rerun recording.

    Args:
        path: Target .rrd file (written atomically; parent directories are created).
        replay: A `sim.experiments.trial.TrialReplay`.
    """
    scene = TrialScene.of(replay)
    outcomes = replay_outcomes(replay)
    recording_id = content_id("trial", asdict(replay.config), list(replay.runs))
    write_recording(
        Path(path),
        application_id_of(APPLICATION_ID, recording_id),
        lambda log: _log_trial(log, replay, scene, outcomes),
        trial_blueprint(replay, scene, outcomes),
        recording_id=recording_id,
    )


def _log_trial(log, replay, scene: TrialScene, outcomes: dict) -> None:
    names = list(replay.runs)
    dt = replay.scenario.dt
    _log_properties(log, replay, names, outcomes)
    # The obstacle, its estimate and the error samples are the same under every interface
    # (matched worlds): take them from the longest run.
    longest = max(replay.runs.values(), key=lambda run: len(run.steps))
    n = len(longest.steps)
    steps, t = run_index(longest, dt, end=True)
    for parent in ("world", "errors", "decisions"):
        log.send_columns(parent, *flip_y_columns(steps, t))
    _log_world_static(log, replay, scene, names)
    _log_errors_static(log, replay, scene, names)
    _log_obstacle(log, replay, longest)
    index = step_index(steps[:n], t[:n])
    log.send_columns(
        "risk/alpha",
        indexes=index,
        columns=[
            *rr.Scalars.columns(scalars=np.full(n, replay.alpha)),
            *series_style(n, ALPHA, f"alpha = {replay.alpha:g}", 1.5),
        ],
    )
    e = np.column_stack([longest.column("e_p"), longest.column("e_v")])
    log.send_columns(
        "errors/sample",
        indexes=index,
        columns=rr.Points2D.columns(
            positions=e,
            colors=packed(TRUTH, n),
            radii=np.full(n, 0.022, np.float32),
            draw_order=np.full(n, 6.0, np.float32),
        ),
    )
    history = np.concatenate([e[: k + 1] for k in range(n)])
    log.send_columns(
        "errors/history",
        indexes=index,
        columns=[
            *rr.Points2D.columns(positions=history).partition(np.arange(1, n + 1)),
            *rr.Points2D.columns(
                colors=packed((150, 150, 150), n),
                radii=np.full(n, 0.008, np.float32),
                draw_order=np.full(n, 5.0, np.float32),
            ),
        ],
    )
    for i, (name, run) in enumerate(replay.runs.items()):
        _log_interface(log, replay, name, run, outcomes[name], n, scene, i)
    log_decisions(log, replay, scene, outcomes)
    for entity, text in (("key", key_markdown(replay)), ("key_plots", key_plots_markdown(replay))):
        log.log(entity, rr.TextDocument(text, media_type="text/markdown"), static=True)


def run_index(run, dt: float, *, end: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(steps, sim_time [s]) of a run's rows; with `end`, one more row at step n."""
    steps = run.column("step", np.int64)
    if end:
        steps = np.append(steps, len(steps))
    return steps, np.round(steps * dt, 9)


def _log_properties(log, replay, names, outcomes) -> None:
    law = replay.law
    log.send_recording_name(
        f"composim trial {replay.index} (rho {law.rho:+g}, alpha {replay.alpha:g}, "
        f"seed {replay.seed})"
    )
    log.send_property(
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
            dt=float(replay.scenario.dt),
        ),
    )
    log.send_property(
        "outcome",
        rr.AnyValues(**{entity_name(n): json.dumps(o) for n, o in outcomes.items()}),
    )


# ----------------------------------------------------------------------------- world


def robot_slot(replay, i: int) -> tuple[float, float, float]:
    """(dx, dy, radius) [m] of interface i's dot inside its robot's box.

    Every robot's box has the true size (boxes of that size overlap exactly when the trial
    counts a collision), so robots at the same place share one outline; each carries a
    dot of its colour in a slot of its own, so all of them still show.
    """
    n = max(len(replay.runs), 1)
    half = 0.5 * replay.scenario.collision_half_width
    cols = n if n <= 2 else -(-n // 2)
    rows = 1 if n <= 2 else 2
    pitch = 2.0 * half / max(cols, rows)
    col, row = i % cols, i // cols
    dx = (col - 0.5 * (cols - 1)) * pitch
    dy = (0.5 * (rows - 1) - row) * pitch
    return dx, dy, 0.36 * pitch


def _log_world_static(log, replay, scene: TrialScene, names) -> None:
    scenario, r = replay.scenario, replay.radius
    w, ppu = scenario.collision_half_width, scene.world_ppu
    x0, x1 = scene.band_x[0] - 0.16, scene.band_x[-1] + 0.16
    zone = rr.Boxes2D(
        centers=[[0.0, 0.0]], half_sizes=[[w, r]], colors=[ZONE_EDGE], radii=0.01, draw_order=1.0
    )
    # the zone's fill, and the same |y| <= r beside the prediction bands
    fill, radius = marks.hatch((-w, w), (-r, r), ppu)
    beside, _ = marks.hatch((x0, x1), (-r, r), ppu)
    fill = rr.LineStrips2D(
        np.concatenate([fill, beside]), radii=radius, colors=[ZONE], draw_order=-5.0
    )
    text = "conflict zone"
    label = marks.Labels().add([marks.right_of(x1, r + 0.12, text, ppu)], [text])
    log.log("world/zone", zone, fill, label.points(), static=True)
    _log_lanes(log, replay, scene)
    entries = [(name, interface_color(name, i)) for i, name in enumerate(names)]
    entries += [("obstacle (truth)", TRUTH), ("its estimate", ESTIMATE)]
    widest = max(marks.text_width(text, ppu) for text, _ in entries)
    x_legend = scene.world_x[0] + 0.6 + 0.5 * widest
    legend = marks.Labels().legend(entries, x_legend, scene.world_y[1] - 0.15, ppu)
    _log_world_grid(log, scene, legend)


def _log_lanes(log, replay, scene: TrialScene) -> None:
    scenario = replay.scenario
    lanes = rr.LineStrips2D(
        [
            [[scenario.robot_start_x, 0.0], [scenario.goal_x, 0.0]],
            [[0.0, scene.world_y[0] + 0.6], [0.0, scene.world_y[1]]],
            [[scenario.goal_x, -0.35], [scenario.goal_x, 0.35]],
        ],
        radii=[0.01, 0.01, 0.025],
        colors=[LANE, LANE, TEXT],
        draw_order=0.0,
    )
    start = marks.centred_on(scenario.robot_start_x, 0.36, scene.world_ppu)
    labels = marks.Labels().add([start, [scenario.goal_x, -0.4]], ["start", "goal"])
    log.log("world/lanes", lanes, labels.points(), static=True)


def _log_world_grid(log, scene: TrialScene, labels: marks.Labels) -> None:
    """The 1 m grid, its tick labels and axis names, and the legend (`labels`), one entity."""
    (x0, x1), (y0, y1) = scene.world_x, scene.world_y
    ppu = scene.world_ppu
    xs = np.arange(np.ceil(x0), np.floor(x1) + 1)
    ys = np.arange(np.ceil(y0 + 0.7), np.floor(y1 - 0.2) + 1)
    labels.axis(xs=xs, ys=ys, x_at=x0 + 0.4, y_at=y0 + 0.3, ppu=ppu)
    names_at = [
        marks.centred_on(x1 - 0.3, y0 + 0.55, ppu),
        marks.centred_on(x0 + 0.3, y1 - 0.3 - marks.legend_height(0, ppu), ppu),
    ]
    labels.add(names_at, ["x [m]", "y [m]"], marks.AXIS_TEXT)
    grid = marks.grid(xs, ys, (x0, x1), (y0, y1), radius=0.006)
    log.log("world/grid", grid, labels.points(draw_order=20.0), static=True)


def _log_obstacle(log, replay, longest) -> None:
    dt, w = replay.scenario.dt, replay.scenario.collision_half_width
    steps, t = run_index(longest, dt, end=True)
    n = len(longest.steps)
    y = np.append(longest.column("obstacle_y"), longest.steps[-1].obstacle_y_after)
    zeros = np.zeros(n + 1)
    log.send_columns(
        "world/obstacle",
        indexes=step_index(steps, t),
        columns=[
            *rr.Boxes2D.columns(
                centers=np.column_stack([zeros, y]),
                half_sizes=np.full((n + 1, 2), 0.5 * w),
                colors=packed(TRUTH, n + 1),
                radii=np.full(n + 1, 0.02, np.float32),
                draw_order=np.full(n + 1, 4.0, np.float32),
            ),
            *rr.AnyValues.columns(y_m=y, v_mps=np.full(n + 1, replay.obstacle_speed)),
        ],
    )
    y_hat, v_hat = longest.column("y_hat"), longest.column("v_hat")
    estimate = np.column_stack([zeros[:n], y_hat])
    log.send_columns(
        "world/obstacle/estimate",
        indexes=step_index(steps[:n], t[:n]),
        columns=[
            *rr.Points2D.columns(
                positions=estimate,
                colors=packed(ESTIMATE, n),
                radii=np.full(n, 0.06, np.float32),
                draw_order=np.full(n, 5.0, np.float32),
            ),
            *rr.Arrows2D.columns(
                origins=estimate,
                vectors=np.column_stack([zeros[:n], v_hat]),
                colors=packed(ESTIMATE, n),
                radii=np.full(n, 0.02, np.float32),
                draw_order=np.full(n, 5.0, np.float32),
            ),
            *rr.AnyValues.columns(
                y_hat_m=y_hat,
                v_hat_mps=v_hat,
                e_p_m=longest.column("e_p"),
                e_v_mps=longest.column("e_v"),
            ),
        ],
    )


# ----------------------------------------------------------------------------- per interface


def _log_interface(log, replay, name, run, outcome, end_step, scene, i) -> None:
    """The per-step entities of one interface's run; its outcome at `end_step`."""
    e = entity_name(name)
    dt = replay.scenario.dt
    steps, t = run_index(run, dt, end=True)
    n = len(run.steps)
    index = step_index(steps[:n], t[:n])
    _log_robot(log, replay, e, name, run, outcome, i)
    _log_prediction(log, replay, e, name, run, scene.band_x[i], interface_color(name, i))
    log.send_columns(
        f"risk/{e}",
        indexes=index,
        columns=[
            *rr.Scalars.columns(scalars=run.column("risk")),
            *series_style(n, interface_color(name, i), name, risk_width(replay, name)),
        ],
    )
    _log_decision_log(log, replay, e, name, run, outcome, interface_color(name, i))
    log.send_columns(
        f"outcome/{e}",
        indexes=step_index([end_step], [np.round(end_step * dt, 9)]),
        columns=rr.TextLog.columns(
            text=[f"{name}: {outcome_text(outcome)}"],
            level=["ERROR" if outcome["collided"] else "INFO"],
        ),
    )
    _log_assumed_ellipses(log, replay, e, name, run, index, i)
    _log_collision(log, replay, e, name, run, outcome, scene.world_ppu)


def _log_robot(log, replay, e: str, name: str, run, outcome: dict, i: int) -> None:
    """Per step: the robot's box, its dot, and the step's numbers; then where it ended."""
    steps, t = run_index(run, replay.scenario.dt, end=True)
    n = len(run.steps)
    x = np.append(run.column("robot_x"), run.steps[-1].robot_x_after)
    centres = np.column_stack([x, np.zeros(n + 1)])
    half = 0.5 * replay.scenario.collision_half_width
    dx, dy, dot = robot_slot(replay, i)
    color = interface_color(name, i)
    for rows, values in (
        (
            slice(0, n),
            {
                "decision": [_decision_word(s, replay) for s in run.steps],
                "risk": run.column("risk"),
                "tau_s": run.column("tau"),
                "pred_mean_m": run.column("pred_mean"),
                "pred_std_m": run.column("pred_std"),
            },
        ),
        # the end row: no decision is taken there (the hover keeps the last step's numbers)
        (slice(n, n + 1), {"decision": ["timed out" if outcome["timed_out"] else "arrived"]}),
    ):
        k = len(x[rows])
        log.send_columns(
            f"world/{e}/robot",
            indexes=step_index(steps[rows], t[rows]),
            columns=[
                *rr.Boxes2D.columns(
                    centers=centres[rows],
                    half_sizes=np.full((k, 2), half),
                    colors=packed(color, k),
                    radii=np.full(k, 0.012, np.float32),
                    draw_order=np.full(k, 6.0 + 0.1 * i, np.float32),
                ),
                *rr.Points2D.columns(
                    positions=centres[rows] + np.array([dx, dy]),
                    colors=packed(color, k),
                    radii=np.full(k, dot, np.float32),
                    draw_order=np.full(k, 6.5 + 0.1 * i, np.float32),
                ),
                *rr.AnyValues.columns(x_m=x[rows], **values),
            ],
        )


def _decision_word(step, replay) -> str:
    if step.go and step.robot_x > replay.scenario.commit_x:
        return "go (committed)"
    return "go" if step.go else "stop"


def _log_prediction(log, replay, e: str, name: str, run, band_x: float, color) -> None:
    dt = replay.scenario.dt
    steps, t = run_index(run, dt)
    n = len(steps)
    interface = replay.interfaces[name]
    tau, mean = run.column("tau"), run.column("pred_mean")
    prediction = interface.predict(run.column("y_hat"), run.column("v_hat"), tau)
    lo, hi = (np.asarray(v, dtype=float) for v in prediction.central_interval(INTERVAL_LEVEL))
    half = np.minimum(0.5 * (hi - lo), MAX_DRAWN_HALF_WIDTH)  # its own law's (conformal too)
    half = np.where(np.isfinite(half), half, MAX_DRAWN_HALF_WIDTH)
    centre = np.column_stack([np.full(n, band_x), mean])
    log.send_columns(
        f"world/{e}/prediction",
        indexes=step_index(steps, t),
        columns=[
            *rr.Points2D.columns(
                positions=centre,
                colors=packed(color, n),
                radii=np.full(n, 0.05, np.float32),
                draw_order=np.full(n, 3.0, np.float32),
            ),
            *rr.Boxes2D.columns(
                centers=centre,
                half_sizes=np.column_stack([np.full(n, BAND_HALF_WIDTH), half]),
                colors=packed(color, n),
                radii=np.full(n, 0.012, np.float32),
                draw_order=np.full(n, 2.0, np.float32),
            ),
            *rr.AnyValues.columns(
                mean_m=mean,
                std_m=run.column("pred_std"),
                interval_lo_m=lo,
                interval_hi_m=hi,
                risk=run.column("risk"),
                tau_s=tau,
            ),
        ],
    )
    # the run is over: its prediction goes (the obstacle moves on)
    log.send_columns(
        f"world/{e}/prediction",
        indexes=step_index([n], [np.round(n * dt, 9)]),
        columns=rr.Clear.columns(is_recursive=[False]),
    )


def _log_decision_log(log, replay, e: str, name: str, run, outcome: dict, color) -> None:
    """decision/<i>: a series (1 go, 0 stop), a text line per step, and go/stop lanes."""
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
    steps, t = run_index(run, replay.scenario.dt)
    log.send_columns(
        f"decision/{e}",
        indexes=step_index(steps, t),
        columns=[
            *rr.Scalars.columns(scalars=run.column("go", bool).astype(np.float64)),
            *rr.TextLog.columns(text=text, level=level),
            *series_style(len(text), color, f"{name} go", 1.5),
        ],
    )
    steps, t = run_index(run, replay.scenario.dt, end=True)
    states = run_states(run, outcome)
    k = len(states)
    log.send_columns(
        f"decision/{e}",
        indexes=step_index(steps, t),
        columns=[
            *rr.StateChange.columns(state=states),
            # the lanes' colours, on every row: go green, stop red, arrived, timed out
            *rr.StateConfiguration.columns(
                values=list(STATES) * k,
                colors=np.tile([rgba32(STATE_COLORS[v]) for v in STATES], k).astype(np.uint32),
            ).partition(np.full(k, len(STATES))),
        ],
    )


def _log_assumed_ellipses(log, replay, e: str, name: str, run, index, i: int) -> None:
    color = interface_color(name, i)
    interface = replay.interfaces[name]
    cache: dict[bytes, np.ndarray] = {}  # most interfaces assume one law at every tau
    strips = []
    for h in run.column("tau"):
        c = interface.assumed_covariance(float(h))
        key = c.tobytes()
        if key not in cache:
            cache[key] = ellipse_strip(c)
        strips.append(cache[key])
    n = len(strips)
    log.send_columns(  # one (n, k, 2) array: the SDK converts it without a Python loop
        f"errors/{e}/covariance",
        indexes=index,
        columns=rr.LineStrips2D.columns(
            strips=np.stack(strips),
            colors=packed(color, n),
            radii=np.full(n, 0.0045, np.float32),
            draw_order=np.full(n, 4.0 + 0.1 * i, np.float32),
        ),
    )


def _log_collision(log, replay, e: str, name: str, run, outcome: dict, ppu: float) -> None:
    """A cross where the boxes first overlapped, and a label below the robots' lane."""
    first = outcome["first_collision_step"]
    if not outcome["collided"] or not 0 <= first < len(run.steps):
        return
    dt = replay.scenario.dt
    s = run.steps[first]
    log.set_time("step", sequence=first)
    log.set_time("sim_time", duration=round(first * dt, 9))
    x, y = s.robot_x_after, 0.5 * s.obstacle_y_after  # between the two boxes' centres
    colliders = [n for n, o in replay_outcomes(replay).items() if o["collided"]]
    text = f"collision: {name}, step {first}"
    y_text = -0.45 - 0.32 * colliders.index(name)  # stacked: one line per collider
    anchor = marks.right_of(replay.scenario.robot_start_x - 0.45, y_text, text, ppu)
    log.log(
        f"world/{e}/collision",
        rr.LineStrips2D(marks.cross_strips(x, y, 0.13), colors=[COLLISION], radii=0.03),
        marks.Labels().add([anchor], [text], COLLISION).points(),
    )
    # on the risk plot: at this step's risk, kept inside the zoomed range
    log.log(
        f"risk/{e}/collision",
        rr.Scalars(min(max(s.risk, 0.0), 0.9 * RISK_ZOOM * replay.alpha)),
        rr.SeriesPoints(
            colors=[COLLISION],
            names=[f"{name}: collision (step {first})"],
            markers=["cross"],
            marker_sizes=[8.0],
        ),
    )


def _log_errors_static(log, replay, scene: TrialScene, names) -> None:
    law = replay.law
    log.log(
        "errors/true_covariance",
        rr.LineStrips2D(
            [ellipse_strip(law.covariance)], radii=0.011, colors=[(*TRUTH, 150)], draw_order=3.0
        ),
        static=True,
    )
    ex, ey = scene.errors_box
    ppu = scene.errors_ppu
    xs = marks.nice_ticks(-ex, ex, 5)
    xs = xs[(xs > -ex) & (xs < ex)]
    ys = marks.nice_ticks(-ey, ey, 5)
    ys = ys[(ys > -ey) & (ys < ey)]
    # the axes through the origin over a grid at the ticks, one entity
    strips = np.concatenate(
        [
            [[[-ex, 0.0], [ex, 0.0]], [[0.0, -ey], [0.0, ey]]],
            marks.grid_strips(xs, ys, (-ex, ex), (-ey, ey)),
        ]
    )
    axes = rr.LineStrips2D(
        strips,
        radii=[0.003] * 2 + [0.0015] * (len(strips) - 2),
        colors=[(120, 120, 120)] * 2 + [marks.GRID] * (len(strips) - 2),
        draw_order=0.0,
    )
    labels = marks.Labels().axis(xs=xs, x_at=0.0, y_at=-ey, ppu=ppu)
    # y ticks right of the e_v axis, clear of its name at the top
    ys = [float(y) for y in ys if y and y < ey - 30.0 / ppu]
    labels.add(
        [marks.right_of(4.0 / ppu, y, marks.tick_text(y), ppu) for y in ys],
        [marks.tick_text(y) for y in ys],
        marks.AXIS_TEXT,
    )
    labels.add(
        [
            marks.left_of(ex, 10.0 / ppu, "e_p [m]", ppu),
            marks.right_of(4.0 / ppu, ey - 8.0 / ppu, "e_v [m/s]", ppu),
        ],
        ["e_p [m]", "e_v [m/s]"],
        marks.AXIS_TEXT,
    )
    entries = [(f"true law (rho {law.rho:+.2f})", TRUTH)]
    entries += [(name, interface_color(name, i)) for i, name in enumerate(names)]
    widest = max(marks.text_width(text, ppu) for text, _ in entries)
    labels.legend(entries, scene.errors_x[0] + 0.5 * widest + 8.0 / ppu, ey, ppu)
    log.log("errors/axes", axes, labels.points(draw_order=20.0), static=True)


def series_style(n: int, color, name: str, width: float) -> list:
    """SeriesLines colour, name and width on each of n rows (no separate style chunk)."""
    return list(
        rr.SeriesLines.columns(
            colors=packed(color, n), names=[name] * n, widths=np.full(n, width, np.float32)
        )
    )


def risk_width(replay, name: str) -> float:
    """Line width of an interface's risk: where risks coincide, each line shows on a wider.

    The view draws series in entity-path order, so the first in that order is the widest.
    """
    order = sorted(replay.runs, key=entity_name)
    widths = np.linspace(5.0, 1.5, max(len(order), 2))
    return float(widths[order.index(name)])
