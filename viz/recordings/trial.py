"""Rerun recordings of single trials: the matched world under every interface, step by step.

Entities (SPEC section 8 first; <i> is the interface name with ':' written as '_'):

    world/zone                  conflict zone at the crossing, and the same |y| <= r
                                behind the prediction bands (static)
    world/obstacle              true obstacle box, per step
    world/obstacle/estimate     published position y_hat and velocity v_hat (arrow: 1 s)
    world/<i>/robot             the robot driven by interface <i>: box, dot in its slot;
                                /state a ring in the state's colour (go, committed, stop,
                                arrived, timed out), /move an arrow on the steps it moves,
                                /collided a cross from the step after its collision on
    world/<i>/prediction        the interval the rule tests, the predicted Y's alpha and
                                1 - alpha quantiles at the crossing, outlined in the
                                decision's colour, and its mean; /q the risk q over it;
                                left of the start, cleared once the run has ended
    world/<i>/collision         at the step whose move collided: both boxes where the
                                move left them (dashed) and a cross where they overlap
    risk/<i>                    log10(q / alpha) on the steps that tested q (not once
                                committed); risk/<i>/collision at the collision step
    risk/alpha                  the threshold, log10(q / alpha) = 0
    decision/<i>                go (1) / stop (0) (Scalars)
    errors/true_covariance      95% ellipse of the true joint law of (e_p, e_v) (static)
    errors/<i>/covariance       95% ellipse of the (e_p, e_v) law <i> composes at this
                                step's tau (none for an empirical law: conformal)
    errors/sample               this step's error sample (e_p, e_v)

and beside them: world/lanes (lanes, start, goal, the commit line), world/grid (grid and
tick labels), values (this step's numbers of every interface, a table), log (the decision
log, in the worlds' order), outcome/<i> (TextLog at the end), errors/axes, errors/history
(every sample so far), decisions/... (the decision chart, viz.recordings.trial_decisions),
key and key_plots (the description panel).

Rows are per step on the `step` (sequence) and `sim_time` (duration) timelines, positions at
the start of the step, as in the step table of `composim trial`; one more row, at step n
(the number of steps the run took), holds where the run ended. The flips that make y point
up are logged at every step: `rerun rrd split` drops static transforms. Every number comes
from the step records (viz.recordings.world_marks draws them).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import rerun as rr

from sim.experiments.closedloop import outcome_dict
from viz.recordings import marks
from viz.recordings import world_marks as wm
from viz.recordings.palette import (
    ALPHA,
    COLLISION,
    TRUTH,
    interface_color,
    packed,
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
    ELLIPSE_SCALE,
    Q_LABEL_ROWS,
    RISK_FLOOR,
    TrialScene,
    assumed_covariances,
)
from viz.recordings.trial_static import log_errors_static, log_world_static
from viz.recordings.trial_values import log_decision_log, log_values

APPLICATION_ID = "composim_trial"
ELLIPSE_POINTS = 64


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
    end = "timed out" if outcome["timed_out"] else "arrived"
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
    _log_properties(log, replay, names, outcomes)
    # The obstacle, its estimate and the error samples are the same under every interface
    # (matched worlds): take them from the longest run.
    longest = max(replay.runs.values(), key=lambda run: len(run.steps))
    n = len(longest.steps)
    steps, t = run_index(longest, replay.scenario.dt, end=True)
    for parent in ("world", "errors", "decisions"):
        log.send_columns(parent, *flip_y_columns(steps, t))
    log_world_static(log, replay, scene)
    log_errors_static(log, replay, scene)
    _log_obstacle(log, replay, longest)
    index = step_index(steps[:n], t[:n])
    log.send_columns(
        "risk/alpha",
        indexes=index,
        columns=[
            *rr.Scalars.columns(scalars=np.zeros(n)),
            *series_style(n, ALPHA, f"threshold q = alpha = {replay.alpha:g}", 1.5),
        ],
    )
    _log_samples(log, longest, index)
    for i, (name, run) in enumerate(replay.runs.items()):
        _log_interface(log, replay, name, run, outcomes[name], n, scene, i)
    log_values(log, replay, outcomes, steps, t)
    log_decision_log(log, replay, outcomes)
    log_decisions(log, replay, scene, outcomes)
    for entity, text in (("key", key_markdown(replay)), ("key_plots", key_plots_markdown(replay))):
        log.log(entity, rr.TextDocument(text, media_type="text/markdown"), static=True)


def _log_samples(log, longest, index) -> None:
    e = np.column_stack([longest.column("e_p"), longest.column("e_v")])
    n = len(e)
    log.send_columns(
        "errors/sample",
        indexes=index,
        columns=rr.Points2D.columns(
            positions=e,
            colors=packed(TRUTH, n),
            radii=np.full(n, 0.022, np.float32),
            draw_order=np.full(n, 9.0, np.float32),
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
    return dx, dy, 0.3 * pitch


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
    wm.log_estimate(
        log, "world/obstacle/estimate", step_index(steps[:n], t[:n]), estimate,
        np.column_stack([zeros[:n], v_hat]), radius=0.06, arrow=0.02,
        values={"y_hat_m": y_hat, "v_hat_mps": v_hat, "e_p_m": longest.column("e_p"),
                "e_v_mps": longest.column("e_v")},
    )  # fmt: skip


# ----------------------------------------------------------------------------- per interface


def _log_interface(log, replay, name, run, outcome, end_step, scene, i) -> None:
    """The per-step entities of one interface's run; its outcome at `end_step`."""
    e = entity_name(name)
    dt = replay.scenario.dt
    steps, t = run_index(run, dt, end=True)
    n = len(run.steps)
    color = interface_color(name, i)
    _log_robot(log, replay, e, run, outcome, i)
    states = run_states(run, outcome)
    wm.log_band(
        log,
        f"world/{e}/prediction",
        step_index(steps[:n], t[:n]),
        scene.band_x[i],
        run.column("decision_lo"),
        run.column("decision_hi"),
        run.column("pred_mean"),
        states[:n],
        run.column("risk"),
        color=color,
        q_at=scene.q_label_y[i % Q_LABEL_ROWS],
    )
    # the run is over: its prediction goes (the obstacle moves on)
    log.send_columns(
        f"world/{e}/prediction",
        indexes=step_index([n], [np.round(n * dt, 9)]),
        columns=rr.Clear.columns(is_recursive=[True]),
    )
    tested = ~run.column("committed", bool)
    wm.log_risk(
        log,
        f"risk/{e}",
        steps[:n][tested],
        t[:n][tested],
        run.column("risk")[tested],
        replay.alpha,
        floor=RISK_FLOOR,
        color=color,
        name=name,
    )
    log.send_columns(
        f"decision/{e}",
        indexes=step_index(steps[:n], t[:n]),
        columns=rr.Scalars.columns(scalars=run.column("go", bool).astype(np.float64)),
    )
    log.send_columns(
        f"outcome/{e}",
        indexes=step_index([end_step], [np.round(end_step * dt, 9)]),
        columns=rr.TextLog.columns(
            text=[f"{name}: {outcome_text(outcome)}"],
            level=["ERROR" if outcome["collided"] else "INFO"],
        ),
    )
    _log_assumed_ellipses(log, run, e, color, step_index(steps[:n], t[:n]), i)
    _log_collision(log, replay, e, name, run, outcome, scene, i)


def _log_robot(log, replay, e: str, run, outcome: dict, i: int) -> None:
    """Per step: the robot's box, dot, state and move; then where it ended."""
    steps, t = run_index(run, replay.scenario.dt, end=True)
    n = len(run.steps)
    x = np.append(run.column("robot_x"), run.steps[-1].robot_x_after)
    move = np.zeros((n + 1, 2))
    move[:n, 0] = run.column("robot_x_after") - run.column("robot_x")
    states = run_states(run, outcome)
    wm.log_robot(
        log,
        f"world/{e}/robot",
        step_index(steps, t),
        np.column_stack([x, np.zeros(n + 1)]),
        states,
        half=0.5 * replay.scenario.collision_half_width,
        color=interface_color(run.interface, i),
        slot=robot_slot(replay, i),
        order=i,
        move=move,
        values={"x_m": x, "decision": states},
    )


def _log_assumed_ellipses(log, run, e: str, color, index, i: int) -> None:
    covs = assumed_covariances(run)
    if not np.isfinite(covs).all():
        return  # an empirical law composes no covariance: nothing to draw
    cache: dict[bytes, np.ndarray] = {}  # most interfaces assume one law at every tau
    strips = []
    for c in covs:
        key = c.tobytes()
        if key not in cache:
            cache[key] = ellipse_strip(c)
        strips.append(cache[key])
    wm.log_ellipses(
        log, f"errors/{e}/covariance", index, np.stack(strips), color=color, radius=0.008,
        order=4.0 + 0.1 * i,
    )  # fmt: skip


def _log_collision(log, replay, e: str, name: str, run, outcome: dict, scene, i: int) -> None:
    """The contact at the step whose move collided, then a cross on the robot."""
    first = outcome["first_collision_step"]
    if not outcome["collided"] or not 0 <= first < len(run.steps):
        return
    dt = replay.scenario.dt
    s = run.steps[first]
    half = 0.5 * replay.scenario.collision_half_width
    colliders = [m for m, o in replay_outcomes(replay).items() if o["collided"]]
    text = f"{name} collides"
    y_text = -replay.radius - 0.8 - 0.32 * colliders.index(name)
    # centred (the text grows with no scale): it stays where it is in any window
    anchor = marks.centred_on(0.5 * (half + replay.scenario.goal_x), y_text, scene.world_ppu)
    after = first + 1
    wm.log_contact(
        log,
        f"world/{e}/collision",
        (first, round(first * dt, 9)),
        (after, round(after * dt, 9)),
        (s.robot_x_after, 0.0),
        (0.0, s.obstacle_y_after),
        half=half,
        label=(anchor, text),
    )
    dx, dy, dot = robot_slot(replay, i)
    steps, t = run_index(run, dt, end=True)
    x = np.append(run.column("robot_x"), run.steps[-1].robot_x_after)[after:]
    wm.log_collided_badge(
        log,
        f"world/{e}/robot/collided",
        step_index(steps[after:], t[after:]),
        np.column_stack([x + dx, np.full(len(x), dy)]),
        1.6 * dot,
    )
    # on the risk plot: at this step's value
    risk = float(wm.risk_ratio([s.risk], replay.alpha, RISK_FLOOR)[0])
    log.set_time("step", sequence=first)
    log.set_time("sim_time", duration=round(first * dt, 9))
    log.log(
        f"risk/{e}/collision",
        rr.Scalars(risk),
        rr.SeriesPoints(
            colors=[COLLISION],
            names=[f"{name}: collision (step {first})"],
            markers=["cross"],
            marker_sizes=[9.0],
        ),
    )


def series_style(n: int, color, name: str, width: float) -> list:
    """SeriesLines colour, name and width on each of n rows (no separate style chunk)."""
    return list(
        rr.SeriesLines.columns(
            colors=packed(color, n), names=[name] * n, widths=np.full(n, width, np.float32)
        )
    )
