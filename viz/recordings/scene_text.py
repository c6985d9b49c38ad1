"""The text and the decision chart of a scene trial recording, in the worlds' order.

`values` is a Markdown table per step: each interface's position, decision, combined risk
and every obstacle's q_i (blank once committed), then each obstacle's truth and estimate,
rounded. `log` has a line per step and interface (one entity keeps the worlds' order),
`outcome/<e>` a line at the end naming the obstacle hit. The decision chart
(`decisions/...`) has a lane per interface titled with its outcome and the obstacle it
hit, as the crossing's (trial_decisions). `key` and `key_plots` explain every mark.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from viz.recordings import marks
from viz.recordings.palette import COLLISION, STATE_COLORS, STATES, color_word, interface_color
from viz.recordings.rerun_io import entity_name, step_index
from viz.recordings.scene_layout import rho_text
from viz.recordings.trial_decisions import _segments, lane_geometry, run_states
from viz.recordings.trial_scene import LANE_LABEL_PX, RISK_FLOOR
from viz.recordings.trial_values import log_decisions


def q_text(q: float) -> str:
    """A risk in the table: three decimals, or "<.001"."""
    return f"{q:.3f}" if q >= 0.001 or q == 0 else "<.001"


def log_scene_text(log, replay, view, outcomes: dict) -> None:
    """values, log, outcome/<e>, the decision chart, the key."""
    longest = max(len(run.steps) for run in replay.runs.values())
    steps = np.arange(longest + 1)
    t = np.round(steps * replay.dt, 9)
    states = {n: run_states(run, outcomes[n]) for n, run in replay.runs.items()}
    texts = [step_table(replay, int(k), states) for k in steps]
    log.send_columns(
        "values",
        indexes=step_index(steps, t),
        columns=rr.TextDocument.columns(text=texts, media_type=["text/markdown"] * len(texts)),
    )
    log_decisions(log, replay, decision_line, replay.dt)
    for name, run in replay.runs.items():
        end = len(run.steps)
        o = outcomes[name]
        log.send_columns(
            f"outcome/{entity_name(name)}",
            indexes=step_index([end], [np.round(end * replay.dt, 9)]),
            columns=rr.TextLog.columns(
                text=[f"{name}: {outcome_text(o)}"], level=["ERROR" if o["collided"] else "INFO"]
            ),
        )
    _log_chart(log, replay, view, outcomes)
    for entity, text in (("key", key_markdown(replay)), ("key_plots", key_plots_markdown(replay))):
        log.log(entity, rr.TextDocument(text, media_type="text/markdown"), static=True)


def outcome_text(o: dict) -> str:
    """One line: the collision and the obstacle hit (or none), stop steps, the end."""
    if o["collided"]:
        head = f"HITS obstacle {o['first_obstacle_hit']} at step {o['first_collision_step']}"
    elif o["swept_collided"]:
        head = f"swept collision only, with {', '.join(map(str, o['obstacles_swept']))}"
    else:
        head = "no collision"
    end = "timed out" if o["timed_out"] else "arrived"
    return f"{head}; {o['stop_steps']} stop steps; {end} after {o['completion_time_s']:g} s"


def step_table(replay, k: int, states: dict) -> str:
    """The Markdown of step k: every interface's row, then every obstacle's."""
    n_obs = replay.scene.n_obstacles
    head = f"**step {k}** (t = {k * replay.dt:.1f} s), alpha {replay.alpha:g}, {replay.combine}"
    qs = " | ".join(f"q{i}" for i in range(1, n_obs + 1))
    rows = [
        f"| interface | x [m] | decision | risk | {qs} |",
        "|---|---:|---|---:|" + "---:|" * n_obs,
    ]
    for name, run in replay.runs.items():
        state = states[name][min(k, len(states[name]) - 1)]
        if k >= len(run.steps):
            x = run.steps[-1].robot_after[0]
            rows.append(f"| {name} | {x:+.2f} | {state} | |" + " |" * n_obs)
            continue
        s = run.steps[k]
        q = " | ".join("" if o.committed else q_text(o.risk) for o in s.obstacles)
        risk = "" if s.committed else q_text(s.risk)
        rows.append(f"| {name} | {s.robot[0]:+.2f} | {state} | {risk} | {q} |")
    longest = max(replay.runs.values(), key=lambda run: len(run.steps))
    if k < len(longest.steps):
        rows += [
            "",
            "| obstacle | x, y [m] | estimate [m] | v estimate [m/s] |",
            "|---|---|---|---|",
        ]
        for i, o in enumerate(longest.steps[k].obstacles, start=1):
            rows.append(
                f"| {i} | {o.position[0]:+.2f}, {o.position[1]:+.2f} | "
                f"{o.estimate[0]:+.2f}, {o.estimate[1]:+.2f} | "
                f"{o.estimate_velocity[0]:+.2f}, {o.estimate_velocity[1]:+.2f} |"
            )
        if replay.pipelines:
            rows += ["", *pipeline_table(longest.steps[k].obstacles)]
    return head + "\n\n" + "\n".join(rows) + "\n"


def pipeline_table(obstacles) -> list[str]:
    """A section 11 step's rows per obstacle axis with errors: its pipeline and regime, the
    detection, the reports, the true correlation and the filter's (of its P)."""
    rows = [
        "| obstacle | regime | detection [m] | sigma_p, sigma_v | rho (of P) |",
        "|---|---|---|---|---|",
    ]
    for i, o in enumerate(obstacles, start=1):
        p = o.pipeline
        z = "" if p.detection is None else f"{p.detection[0]:+.2f}, {p.detection[1]:+.2f}"
        for a, law in enumerate(p.axes):
            if law is None:
                continue
            name = f"{i} {p.pipeline}" + (" across" if a else "")
            filt = "" if law.filter_rho is None else f" ({law.filter_rho:+.2f})"
            rows.append(
                f"| {name} | {p.regime} | {z if a == 0 else ''} | "
                f"{law.sigma_p:.3f}, {law.sigma_v:.3f} | {law.rho:+.2f}{filt} |"
            )
    return rows


def decision_line(name: str, s, alpha: float) -> tuple[str, str]:
    """(text, level) of one step's decision, naming the obstacle of the highest q."""
    open_ = [(o.risk, i) for i, o in enumerate(s.obstacles, start=1) if not o.committed]
    if s.committed:
        text, level = f"{name}: go, committed to every crossing", "INFO"
    elif s.go:
        text, level = f"{name}: go, risk {s.risk:.4f} < alpha {alpha:g}", "INFO"
    else:
        top = max(open_)[1]
        text = f"{name}: STOP, risk {s.risk:.4f} >= alpha {alpha:g} (highest: q{top})"
        level = "WARN"
    if s.hit:
        text = text + f"; hits obstacle {s.hit[0] + 1} after its move"
        level = "ERROR"
    return text, level


def lane_summary(o: dict, steps: int) -> str:
    """A lane's title: the obstacle hit ("hits 2": obstacle 2; or none), stop steps and
    the end, in steps."""
    head = (
        f"hits {o['first_obstacle_hit']} at step {o['first_collision_step']}"
        if o["collided"]
        else "no collision"
    )
    end = f"timed out at {steps}" if o["timed_out"] else f"arrived {steps}"
    return f"{head}, {o['stop_steps']} stops, {end}"


def _log_chart(log, replay, view, outcomes: dict) -> None:
    """The decision chart: a lane per interface (its states as hatched runs), its title,
    a cross at the collision, the step axis and its key, and the time cursor."""
    ppu = view.chart_ppu
    strips, colors, labels, crosses = [], [], marks.Labels(), []
    for i, (name, run) in enumerate(replay.runs.items()):
        top, y = lane_geometry(view, i)
        half = 0.5 * view.lane_bar
        rows, radius = marks.hatch((0.0, 1.0), (y - half, y + half), ppu)
        for first, last, state in _segments(run_states(run, outcomes[name])):
            for row in rows:
                strips.append([[first + radius, row[0][1]], [last + 1 - radius, row[0][1]]])
                colors.append(STATE_COLORS[state])
        text = f"{name}: {lane_summary(outcomes[name], len(run.steps))}"
        anchor = marks.right_of(view.chart_x[0], top - 0.5 * LANE_LABEL_PX / ppu, text, ppu)
        labels.add([anchor], [text], interface_color(name, i))
        o = outcomes[name]
        if o["collided"]:
            crosses += marks.cross_strips(o["first_collision_step"] + 0.5, y, 0.45 * view.lane_bar)
    log.log(
        "decisions/lanes",
        rr.LineStrips2D(np.array(strips), radii=radius, colors=colors, draw_order=1.0),
        static=True,
    )
    if crosses:
        log.log(
            "decisions/collisions",
            rr.LineStrips2D(
                crosses, radii=0.2 * view.lane_bar, colors=[(10, 10, 10)], draw_order=2.0
            ),
            static=True,
        )
        log.log(
            "decisions/collisions/cross",
            rr.LineStrips2D(
                crosses, radii=0.12 * view.lane_bar, colors=[COLLISION], draw_order=3.0
            ),
            static=True,
        )
    bottom = -len(replay.runs) * view.lane_pitch
    longest = max(len(run.steps) for run in replay.runs.values())
    ticks = marks.nice_ticks(0, longest, 7)
    ticks = ticks[ticks <= longest]
    labels.add(
        [[float(k) + 0.5, bottom] for k in ticks], [f"{int(k)}" for k in ticks], marks.AXIS_TEXT
    )
    x = view.chart_x[0]
    for text, color in [(s, STATE_COLORS[s]) for s in STATES] + [("x collision", COLLISION)]:
        labels.add([marks.right_of(x, bottom - 40.0 / ppu, text, ppu)], [text], color)
        x += marks.text_width(text, ppu) + 2.0 * marks.PAD_PX / ppu + 2.0 / ppu
    grid = marks.grid(ticks + 0.5, [], view.chart_x, (bottom, 0.0), radius=0.03)
    log.log("decisions/axis", grid, labels.points(), static=True)
    steps = np.arange(longest + 1)
    centres = [lane_geometry(view, i)[1] for i in range(len(replay.runs))]
    h = 0.5 * view.lane_bar + 2.0 / ppu
    cursor = np.array([[[k + 0.5, c - h], [k + 0.5, c + h]] for k in steps for c in centres])
    n = len(steps)
    log.send_columns(
        "decisions/cursor",
        indexes=step_index(steps, np.round(steps * replay.dt, 9)),
        columns=[
            *rr.LineStrips2D.columns(strips=cursor).partition(np.full(n, len(centres))),
            *rr.LineStrips2D.columns(
                colors=np.full(n, 0xEBEBEBFF, np.uint32),
                radii=np.full(n, 0.08, np.float32),
                draw_order=np.full(n, 5.0, np.float32),
            ),
        ],
    )


def key_markdown(replay) -> str:
    """The key's first tab: the trial, the world and its marks, the colours."""
    robot = replay.scene.robot
    colours = ", ".join(f"{n} {color_word(n)}" for n in replay.runs)
    rho = rho_text(replay)
    head = f"Scene {replay.scene.name}, trial {replay.index}: {rho[2:] + ', ' if rho else ''}"
    return f"""\
#### {head}alpha {replay.alpha:g}, seed {replay.seed}

One world (obstacles, estimates, error draws) under every interface; only the interface
differs. Steps of {robot.dt:g} s on the `step` timeline; **this step** (bottom left) lists
every number at the time cursor.

**World** [m], in the route's frame (x along the route, y to its left). The robot drives
the route from start to goal. Each lane is a grey line, its arrow the direction of travel,
its number where it enters the view; white box: that obstacle's truth, grey dot and arrow
(1 s): its estimate. Grey squares: each crossing's conflict square, |A|, |B| <= {robot.radius:g} m
in the lane's frame. Dashed pale green ticks: commit lines, {robot.commit:g} m past each
crossing; past one the robot no longer stops for that obstacle.

**Robots**: one box per interface, of the true size (boxes overlap exactly when the trial
counts a collision); a dot of the interface's colour, each in its own slot, and a ring in
the robot's state: green go, pale green committed (past every commit line), red stop,
grey arrived, orange timed out; an arrow: it moves this step.

**Predictions**, per interface and obstacle, while the robot still stops for it: the dot
is where the interface predicts the obstacle when the robot reaches its crossing, the
outline that law's 95% region (an ellipse with the chi-square quantile of as many degrees
of freedom as the covariance has rank: a segment along the lane when the across axis is
exact; conformal: the rectangle of its own per-axis intervals). Segments on one lane lie
on each other: each interface's is drawn narrower than the one before it. The region is
not the rule: the robot stops when the combined risk of the q_i reaches alpha (risk view).

**Collision**: at the step whose move collided, dashed boxes show the robot and the
obstacle it hit where the move left them, and a yellow cross where they overlap; the note
above the start names the obstacle ("hits 2": obstacle 2). From the next step a small
cross stays on that robot.

**Colours.** {colours}. Green, pale green, red, orange, grey mean only go, committed,
stop, timed out, arrived; a yellow cross is a collision; white is the truth.
{pipeline_key_markdown(replay) if replay.pipelines else ""}"""


def pipeline_key_markdown(replay) -> str:
    """The key's lines for a scene with pipelines (SPEC section 11)."""
    regimes = any(o.regimes for o in replay.scene.obstacles)
    regime = (
        " Beside an obstacle with regimes: the regime in force; a switch is a line in **log**"
        " and a sand vertical line on the risk and sigma plots."
        if regimes
        else ""
    )
    return f"""
**Pipelines** (estimators fed with detections). Grey crosses: the obstacle's last
detections, fading, the larger one this step's; grey outline round its estimate: the
published reports' 95% region (a segment with a tick at each end, along the lane, when the
across axis is exact). The reports are exact, so that is the true position law too: what
they leave out is the dependence between the position and velocity errors, shown in the
**errors** plane.{regime}
"""


def key_plots_markdown(replay) -> str:
    """The key's second tab: the risk view and the decision chart."""
    alpha, r = replay.alpha, replay.scene.robot.radius
    return f"""\
**Risk**: log10(q / alpha), alpha = {alpha:g}; 0 (grey line) is the threshold. Per
obstacle i, q_i = P(|A| <= {r:g} m) P(|B| <= {r:g} m) under the interface's prediction at
its crossing (small markers, one shape per obstacle: diamond 1, square 2, triangle up 3,
down 4, asterisk 5); none once the robot is past its commit line. Large dots: the
combined risk ({replay.combine}), which the rule compares with alpha: the robot stops at
or above 0, goes below it. Values below 10^{RISK_FLOOR:g} alpha (or 0) are drawn at
{RISK_FLOOR:g}. Yellow cross: the combined risk of the step whose move collided. Tabs:
**all**, **risk** (the combined risks only), **q1**, **q2**, ... (one obstacle).

**Decisions**: a lane per interface, in the worlds' order, titled with its outcome
("hits 2 at step 32": its move at step 32 collided with obstacle 2):
green go, pale green committed, red stop, grey arrived, orange timed out, a yellow cross
the collision; the white line is the time cursor. **log** has a line per step and
interface, naming the obstacle of the highest q when it stops.

The hover shows no logged values (click a mark for its numbers); its position readout is
in the view's own frame, y down: read y with the sign flipped, or from **this step**.
{pipeline_plots_markdown(replay) if replay.pipelines else ""}"""


def pipeline_plots_markdown(replay) -> str:
    """The plots' key for the error planes and the covariance plots (SPEC section 11)."""
    kalman = any(o.pipeline == "kalman" for o in replay.scene.obstacles)
    filt = (
        " Points of the same colours: the Kalman filter's own P (sqrt P_pp, sqrt P_vv, its"
        " correlation), on the lines when the filter's model is the truth's."
        if kalman
        else ""
    )
    return f"""
**errors** (a tab per obstacle axis with errors): the (e_p, e_v) plane of the lane axis,
95% ellipses (2 degrees of freedom) at the time cursor. White: the true joint law, tilted
by the correlation the pipeline makes. Dashed grey: the published marginals
diag(sigma_p^2, sigma_v^2), upright (no correlation). In each interface's colour: the
covariance it composes at its horizon (none for conformal; one that knows the true law,
the oracle's, lies under the white one). White dot: this step's error; grey dots: the
ones before it (the errors are correlated across steps).

**sigma, rho**: per step, lines for the true law: sigma_p [m] white, sigma_v [m/s] grey
(the reports) and rho cyan.{filt} Sand vertical line: a regime switch. **this step** lists
them with the regime and the detection ("rho (of P)": the true rho, the filter's).
"""
