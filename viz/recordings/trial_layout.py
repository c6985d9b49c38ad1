"""The default layout of a trial recording and the key (description panel) it shows.

    +---------------------------+-------------+-------------------------------+
    | world                     | error plane | key | key: plots | decision log |
    +---------------+-----------+-------------+-------------------------------+
    | this step's values        | risk        | decision chart                |
    +---------------+-----------+-------------+-------------------------------+

One world holds every interface's robot (the worlds are matched: the same obstacle and
the same estimates); see trial_scene for the views' sizes. The layout holds from 1280 x
720 to 1920 x 1080: labels are placed at the smallest, tab and view names are short.
"""

from __future__ import annotations

import math

import rerun.blueprint as rrb

from viz.recordings.palette import color_word
from viz.recordings.trial_scene import (
    ERRORS_SHARE,
    RISK_FLOOR,
    RISK_SHARE,
    TOP_SHARE,
    VALUES_SHARE,
    WORLD_SHARE,
    TrialScene,
)


def _bounds(x_range, y_range) -> rrb.VisualBounds2D:
    """Bounds of a y-up scene (the view's own frame has y down)."""
    return rrb.VisualBounds2D(x_range=list(x_range), y_range=[-y_range[1], -y_range[0]])


def _names(names: list[str]) -> str:
    """Up to two names, or how many (the decision chart names every one)."""
    return ", ".join(names) if len(names) <= 2 else f"{len(names)} interfaces"


def world_title(replay, outcomes: dict) -> str:
    """The world view's title: what differs between the interfaces (collisions, timeouts,
    stop steps)."""
    head = f"trial {replay.index}, rho {replay.law.rho:+g}"
    parts = []
    collided = [n for n, o in outcomes.items() if o["collided"]]
    if collided:
        steps = {outcomes[n]["first_collision_step"] for n in collided}
        at = f" at step {steps.pop()}" if len(steps) == 1 else ""
        parts.append(f"{_names(collided)} collide{'s' if len(collided) == 1 else ''}{at}")
    else:
        parts.append("no collision")
    timed_out = [n for n, o in outcomes.items() if o["timed_out"]]
    if timed_out:
        parts.append(f"{_names(timed_out)} time{'s' if len(timed_out) == 1 else ''} out")
    stops = {n: o["stop_steps"] for n, o in outcomes.items()}
    if len(set(stops.values())) > 1:
        lo, hi = min(stops, key=stops.get), max(stops, key=stops.get)
        parts.append(f"stop steps {stops[lo]} ({lo}) to {stops[hi]} ({hi})")
    elif stops:
        parts.append(f"{next(iter(stops.values()))} stop steps each")
    return f"{head}: " + "; ".join(parts)


def spatial_view(entities: str, name: str, x, y) -> rrb.Spatial2DView:
    """A 2D view of `/entities/**`, titled `name`, showing x and y (min, max) [m]."""
    return rrb.Spatial2DView(
        origin="/", contents=[f"/{entities}/**"], name=name, visual_bounds=_bounds(x, y)
    )


def key_tabs() -> rrb.Tabs:
    """The key, the plots' key and the decision log, as tabs (the key first)."""
    return rrb.Tabs(
        rrb.TextDocumentView(origin="/key", name="key"),
        rrb.TextDocumentView(origin="/key_plots", name="plots"),
        _log_view(),
        active_tab=0,
    )


def trial_blueprint(replay, scene: TrialScene, outcomes: dict) -> rrb.Blueprint:
    """The default layout (see the module docstring); `outcomes` as `composim trial` writes."""
    longest = max(len(run.steps) for run in replay.runs.values())
    world = spatial_view("world", world_title(replay, outcomes), scene.world_x, scene.world_y)
    errors = spatial_view("errors", "errors (e_p, e_v), 95%", scene.errors_x, scene.errors_y)
    decisions = spatial_view("decisions", "decisions per step", scene.chart_x, scene.chart_y)
    keys = key_tabs()
    values = rrb.TextDocumentView(origin="/values", name="this step")
    rest = 1.0 - WORLD_SHARE - ERRORS_SHARE
    top = rrb.Horizontal(world, errors, keys, column_shares=[WORLD_SHARE, ERRORS_SHARE, rest])
    rest = 1.0 - VALUES_SHARE - RISK_SHARE
    bottom = rrb.Horizontal(
        values, _risk_view(replay, longest), decisions,
        column_shares=[VALUES_SHARE, RISK_SHARE, rest],
    )  # fmt: skip
    return rrb.Blueprint(
        rrb.Vertical(top, bottom, row_shares=[TOP_SHARE, 1.0 - TOP_SHARE]),
        rrb.TimePanel(timeline="step", play_state="following", state="collapsed"),
        collapse_panels=True,
    )


def _risk_view(replay, longest: int) -> rrb.TimeSeriesView:
    top = math.log10(1.0 / replay.alpha) + 0.15  # q = 1
    return rrb.TimeSeriesView(
        origin="/risk",
        name="log10(q / alpha): stop above 0",
        axis_y=rrb.ScalarAxis(range=(RISK_FLOOR - 0.15, top), zoom_lock=False),
        plot_legend=rrb.PlotLegend(visible=False),
        axis_x=rrb.TimeAxis(
            view_range=rrb.TimeRange(
                start=rrb.TimeRangeBoundary.absolute(seq=0),
                end=rrb.TimeRangeBoundary.absolute(seq=longest + 1),
            )
        ),
    )


def _log_view() -> rrb.TextLogView:
    return rrb.TextLogView(
        origin="/",
        contents=["/log/**", "/outcome/**"],
        name="log",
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


def key_markdown(replay) -> str:
    """The key's first tab: the trial, the world and the colours."""
    colours = ", ".join(f"{n} {color_word(n)}" for n in replay.runs)
    r, alpha = replay.radius, replay.alpha
    commit = replay.scenario.commit_x
    return f"""\
#### Trial {replay.index}: rho {replay.law.rho:+g}, alpha {alpha:g}, seed {replay.seed}

One world (obstacle, estimates, error draws) under every interface; only the interface
differs. Steps of {replay.scenario.dt:g} s on the `step` timeline. **this step** (bottom
left) lists every interface's numbers at the time cursor.

**World** [m], y up. White box: the obstacle, driving up x = 0; grey dot and arrow (1 s):
its estimate y_hat, v_hat. Grey: the conflict zone, |y| <= {r:g} m. On the lane y = 0,
one box per robot, all of the true size (two boxes overlap exactly when the trial counts
a collision); a dot of the interface's colour, each in its own slot, tells robots at the
same place apart. The ring round a dot is the robot's state: green go, pale green
committed (past the dashed commit line x = {commit:g} m it goes whatever the risk), red
stop, grey arrived, orange timed out; an arrow: it moves this step.

**Bars** left of the start, one per interface in the worlds' order: the interval the
rule tests, from the predicted Y's alpha to its 1 - alpha quantile at the crossing, and
its mean (dot). A bar clear of the grey strip |y| <= {r:g} m means q < alpha: go. A bar
reaching into it may still go; its q is written above it. The bar's outline is the
step's decision (green, pale green, red).

**Collision**: at the step whose move collided, dashed boxes show the robot and the
obstacle where the move left them, and a yellow cross where they overlap; from the next
step on, a small cross stays on that robot's dot.

**Colours.** {colours}. Green, pale green, red, orange, grey mean only go, committed,
stop, timed out, arrived; a yellow cross on black is a collision; white is the truth.
"""


def key_plots_markdown(replay) -> str:
    """The key's second tab: the error plane, the risk plot and the decision chart."""
    alpha, r = replay.alpha, replay.radius
    return f"""\
**Error plane** (e_p [m], e_v [m/s]). White on black, drawn over the others: the true
law's 95% ellipse. In colour, the law each interface composes at this step's horizon tau
(where one lies exactly on the truth, only the white line shows). independence's is
upright: it drops the correlation. robust's is a segment: it assumes correlation 1, the
Cauchy-Schwarz bound. conformal composes no covariance (it uses the empirical law of
e_p + tau e_v over its calibration set): it has no ellipse. White dot: this step's error
draw; grey dots: the draws so far.

**Risk**: log10(q / alpha), q = P(|Y| <= {r:g} m) under each interface, alpha = {alpha:g}.
0 (grey line) is the threshold: above it the robot stops, below it goes. One point per
step on which q was tested; none once a robot has committed. q below 10^{RISK_FLOOR:g}
alpha (or 0) is drawn at {RISK_FLOOR:g}. Yellow cross: the step whose move collided.

**Decisions**: a lane per interface, in the worlds' order: green go, pale green
committed, red stop, grey arrived, orange timed out, a yellow cross the collision; the
white line is the time cursor. **log** has a line per step and interface.

The viewer's hover shows no logged values (click a mark for its numbers in the selection
panel); its position readout is in the view's own frame, y down: read y with the sign
flipped, or from **this step**.
"""
