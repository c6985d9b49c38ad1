"""The default layout of a trial recording and the key (description panel) it shows.

    +-----------+----------------------+----------------------------------+
    |           | error plane          | key | key: plots | decision log  |
    |  world    +----------------------+----------------------------------+
    |  (tall)   | risk: zoom | full    | decision chart                   |
    +-----------+----------------------+----------------------------------+

One world holds every interface's robot (the worlds are matched: the same obstacle and
the same estimates), so the views are few and large; see trial_scene for their sizes.
"""

from __future__ import annotations

import rerun.blueprint as rrb

from viz.recordings.marks import emptiest_corner
from viz.recordings.palette import COLOR_WORDS
from viz.recordings.trial_scene import RISK_ZOOM, WORLD_SHARE, TrialScene

CORNERS = {
    "left_top": rrb.Corner2D.LeftTop,
    "right_top": rrb.Corner2D.RightTop,
    "left_bottom": rrb.Corner2D.LeftBottom,
    "right_bottom": rrb.Corner2D.RightBottom,
}


def _bounds(x_range, y_range) -> rrb.VisualBounds2D:
    """Bounds of a y-up scene (the view's own frame has y down)."""
    return rrb.VisualBounds2D(x_range=list(x_range), y_range=[-y_range[1], -y_range[0]])


def world_title(replay, outcomes: dict) -> str:
    """The world view's title: the trial, and who collided (and when)."""
    head = f"world, trial {replay.index} at rho {replay.law.rho:+g}"
    collided = [name for name, o in outcomes.items() if o["collided"]]
    if not collided:
        return f"{head}: no collision"
    steps = {outcomes[name]["first_collision_step"] for name in collided}
    verb = "collides" if len(collided) == 1 else "collide"
    at = f" at step {steps.pop()}" if len(steps) == 1 else ""
    return f"{head}: {', '.join(collided)} {verb}{at}"


def trial_blueprint(replay, scene: TrialScene, outcomes: dict) -> rrb.Blueprint:
    """The default layout (see the module docstring); `outcomes` as `composim trial` writes."""
    longest = max(len(run.steps) for run in replay.runs.values())
    world = rrb.Spatial2DView(
        origin="/",
        contents=["/world/**"],
        name=world_title(replay, outcomes),
        visual_bounds=_bounds(scene.world_x, scene.world_y),
    )
    errors = rrb.Spatial2DView(
        origin="/",
        contents=["/errors/**"],
        name="errors (e_p, e_v): 95% ellipses, true and assumed",
        visual_bounds=_bounds(scene.errors_x, scene.errors_y),
    )
    decisions = rrb.Spatial2DView(
        origin="/",
        contents=["/decisions/**"],
        name="decisions per step",
        visual_bounds=_bounds(scene.chart_x, scene.chart_y),
    )
    zoom = RISK_ZOOM * replay.alpha
    risk = [
        _risk_view(
            replay, f"risk q, zoomed to [0, {zoom:g}] = [0, {RISK_ZOOM:g} alpha]", zoom, longest
        ),
        _risk_view(replay, "risk q, full range", 1.0, longest),
    ]
    keys = [
        rrb.TextDocumentView(origin="/key", name="key"),
        rrb.TextDocumentView(origin="/key_plots", name="key: plots"),
    ]
    right = rrb.Vertical(
        rrb.Horizontal(errors, rrb.Tabs(*keys, _log_view(), active_tab=0)),
        rrb.Horizontal(rrb.Tabs(*risk, active_tab=0), decisions),
    )
    return rrb.Blueprint(
        rrb.Horizontal(world, right, column_shares=[WORLD_SHARE, 1.0 - WORLD_SHARE]),
        rrb.TimePanel(timeline="step", play_state="following", state="collapsed"),
        collapse_panels=True,
    )


def _risk_view(replay, name: str, top: float, longest: int) -> rrb.TimeSeriesView:
    xs, ys = [], []
    for run in replay.runs.values():
        xs += [s.step for s in run.steps]
        ys += [min(s.risk, top) for s in run.steps]
    corner = emptiest_corner(xs, ys, (0, longest + 1), (0.0, top))
    return rrb.TimeSeriesView(
        origin="/risk",
        name=name,
        axis_y=rrb.ScalarAxis(range=(0.0, top), zoom_lock=False),
        plot_legend=rrb.PlotLegend(corner=CORNERS[corner]),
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


def key_markdown(replay) -> str:
    """The key's first tab: the trial, the world and the colours."""
    colours = ", ".join(f"{n} {_colour_word(n)}" for n in replay.runs)
    r = replay.radius
    return f"""\
#### Trial {replay.index}: rho {replay.law.rho:+g}, alpha {replay.alpha:g}, seed {replay.seed}

One world (obstacle, estimates, error draws) under every interface; only the interface
differs. Steps of {replay.scenario.dt:g} s on the `step` timeline; hover a mark for its values.

**World** [m], y up. White box: the obstacle, driving up x = 0. Yellow: its estimate
y_hat, with v_hat as an arrow of 1 s. Grey: the conflict zone, |y| <= {r:g} m.
On the lane y = 0, one box per interface's robot: all are the true size (two boxes
overlap exactly when the trial counts a collision), and a dot of the interface's colour,
each in its own slot, tells robots at the same place apart. Bars right of x = 0, one per
interface: the predicted position Y at the crossing, mean (dot) and 95% interval; a bar
reaching into the grey strip |y| <= {r:g} m carries risk. Red cross: where the boxes
first overlapped. One step past its end, a run's robot stands where it stopped.

**Colours.** {colours}. Green, red, orange, grey mean only go, stop or collision, timed
out, arrived; white is the truth, yellow the estimate.
"""


def key_plots_markdown(replay) -> str:
    """The key's second tab: the error plane, the risk plot and the decision chart."""
    alpha, r = replay.alpha, replay.radius
    return f"""\
**Error plane** (e_p [m], e_v [m/s]). White: the true law's 95% ellipse; in colour, the
law each interface assumes at this step's horizon tau. independence's is upright: it
drops the correlation. robust's is a segment: it assumes correlation 1, the
Cauchy-Schwarz bound, so its law lies on a line. White dot: this step's error draw;
grey dots: the draws so far.

**Risk** q = P(|Y| <= {r:g} m), with alpha = {alpha:g} in grey: a robot goes when q < alpha.
The first tab zooms to [0, {RISK_ZOOM:g} alpha], where go and stop flip; the second shows
[0, 1]. Where risks coincide each line is drawn on a wider one. Red cross: the step
whose move collided.

**Decisions**: a lane per interface, in the worlds' order: green go, red stop, grey
arrived, orange timed out, a cross the collision; the white line is the time cursor.
The decision log has a line per step.
"""


def _colour_word(name: str) -> str:
    return COLOR_WORDS.get(name.partition(":")[0], "pink")
