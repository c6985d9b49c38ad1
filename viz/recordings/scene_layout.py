"""Where things go in a scene trial recording: the view frame, bounds, scales, the layout.

    +--------------------------------------------+-------------------------+
    | world (route frame)                        | key | plots | log       |
    +--------------------+-----------------------+-------------------------+
    | this step's values | risk (tabs)           | decision chart          |
    +--------------------+-----------------------+-------------------------+

The world is drawn in the route's frame: x along the route, y to its left, both in metres
(for a route along +x, as every built-in scene's, that is the world's own frame). Labels
are placed at the smallest window the layout is made for, 1280 x 720 (trial_scene), so
that they clear each other in any larger one. Every number here comes from the replay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import rerun.blueprint as rrb

from sim.model.scene import in_route_frame
from viz.recordings.rerun_io import entity_name
from viz.recordings.trial_layout import key_tabs, spatial_view
from viz.recordings.trial_scene import (
    CHART_AXIS_PX,
    LANE_BAR_PX,
    LANE_GAP_PX,
    LANE_LABEL_PX,
    RISK_FLOOR,
    fit,
    view_px,
)

TOP_SHARE = 0.60  # of the height, for the world row
WORLD_SHARE = 0.64  # of the width, in the top row (the key: the rest)
VALUES_SHARE, RISK_SHARE = 0.36, 0.30  # of the width, in the bottom row (the chart: the rest)
MAX_HALF_HEIGHT = 3.0  # the world view shows at most this far either side of the route [m]
MARGIN = 0.8  # beyond the route's ends [m]


def to_view(replay, xy) -> np.ndarray:
    """World points (..., 2) in the view's frame (route frame, rotation about the origin)."""
    xy = np.asarray(xy, dtype=float)
    u, v = in_route_frame(xy[..., 0], xy[..., 1], replay.scene.robot.direction)
    return np.stack([u, v], axis=-1)


def cov_to_view(replay, cov) -> np.ndarray:
    """World covariances (..., 3) as (xx, xy, yy) in the view's frame: (..., 2, 2)."""
    c = np.asarray(cov, dtype=float)
    m = np.stack([c[..., [0, 1]], c[..., [1, 2]]], axis=-2)
    d0, d1 = replay.scene.robot.direction
    r = np.array([[d0, d1], [-d1, d0]])
    return r @ m @ r.T


@dataclass(frozen=True)
class SceneView:
    """Bounds [m or chart units] and scales [px per unit] of the recording's 2D views."""

    world_x: tuple[float, float]
    world_y: tuple[float, float]
    world_ppu: float
    route_y: float  # the route's y in the view [m]
    chart_x: tuple[float, float]
    chart_y: tuple[float, float]
    chart_ppu: float
    lane_pitch: float
    lane_bar: float

    @classmethod
    def of(cls, replay) -> SceneView:
        return cls(**_world_bounds(replay), **_chart_bounds(replay))


def _world_bounds(replay) -> dict:
    """The route and its margins across; from the obstacles' lowest to highest position
    while some robot still stops for them (at most MAX_HALF_HEIGHT from the route)."""
    robot = replay.scene.robot
    u0, u1 = robot.u_start, robot.u_goal
    route_y = float(to_view(replay, robot.start)[1])
    r = robot.radius
    ys = [route_y - r - 1.0, route_y + r + 1.0]
    for run in replay.runs.values():
        for s in run.steps:
            for o in s.obstacles:
                if not o.committed:
                    ys.append(float(to_view(replay, o.position)[1]))
    lo = max(min(ys) - 0.5, route_y - MAX_HALF_HEIGHT)
    hi = min(max(ys) + 0.5, route_y + MAX_HALF_HEIGHT)
    lo -= 0.55  # the x tick labels and the collision notes below the data
    x_range = (u0 - MARGIN, u1 + MARGIN)
    px = view_px(WORLD_SHARE, TOP_SHARE)
    return {
        "world_x": x_range,
        "world_y": (lo, hi),
        "world_ppu": fit(px, x_range, (lo, hi)),
        "route_y": route_y,
    }


def _chart_bounds(replay) -> dict:
    longest = max(len(run.steps) for run in replay.runs.values())
    px = view_px(1.0 - VALUES_SHARE - RISK_SHARE, 1.0 - TOP_SHARE)
    x_range = (-1.5, longest + 2.5)
    ppu = px[0] / (x_range[1] - x_range[0])
    pitch = (LANE_BAR_PX + LANE_LABEL_PX + LANE_GAP_PX) / ppu
    y_top = 4.0 / ppu
    y_bottom = -pitch * len(replay.runs) - CHART_AXIS_PX / ppu
    return {
        "chart_x": x_range,
        "chart_y": (y_bottom, y_top),
        "chart_ppu": fit(px, x_range, (y_bottom, y_top)),
        "lane_pitch": pitch,
        "lane_bar": LANE_BAR_PX / ppu,
    }


def world_title(replay, outcomes: dict) -> str:
    """What differs between the interfaces: who hits which obstacle, timeouts, stop steps."""
    head = f"{replay.scene.name} trial {replay.index}, rho {replay.rho:+g}"
    parts = []
    hits = [f"{n} hits {o['first_obstacle_hit']}" for n, o in outcomes.items() if o["collided"]]
    if len(hits) > 2:
        hits = [f"{len(hits)} interfaces collide"]
    parts.append(", ".join(hits) if hits else "no collision")
    timed_out = [n for n, o in outcomes.items() if o["timed_out"]]
    if timed_out:
        many = len(timed_out) > 2
        who = f"{len(timed_out)} interfaces" if many else ", ".join(timed_out)
        parts.append(f"{who} time{'s' if len(timed_out) == 1 else ''} out")
    stops = {n: o["stop_steps"] for n, o in outcomes.items()}
    if len(set(stops.values())) > 1:
        lo, hi = min(stops, key=stops.get), max(stops, key=stops.get)
        parts.append(f"stops {stops[lo]} ({lo}) to {stops[hi]} ({hi})")
    elif stops:
        parts.append(f"{next(iter(stops.values()))} stops each")
    return f"{head}: " + "; ".join(parts)


def scene_blueprint(replay, view: SceneView, outcomes: dict) -> rrb.Blueprint:
    """The default layout (see the module docstring)."""
    world = spatial_view("world", world_title(replay, outcomes), view.world_x, view.world_y)
    decisions = spatial_view("decisions", "decisions per step", view.chart_x, view.chart_y)
    keys = key_tabs()
    values = rrb.TextDocumentView(origin="/values", name="this step")
    top = rrb.Horizontal(world, keys, column_shares=[WORLD_SHARE, 1.0 - WORLD_SHARE])
    rest = 1.0 - VALUES_SHARE - RISK_SHARE
    bottom = rrb.Horizontal(
        values, _risk_tabs(replay), decisions, column_shares=[VALUES_SHARE, RISK_SHARE, rest]
    )
    return rrb.Blueprint(
        rrb.Vertical(top, bottom, row_shares=[TOP_SHARE, 1.0 - TOP_SHARE]),
        rrb.TimePanel(timeline="step", play_state="following", state="collapsed"),
        collapse_panels=True,
    )


def _risk_tabs(replay) -> rrb.Tabs:
    """The risk plot: every series, the combined risks only, and one tab per obstacle."""
    names = [entity_name(n) for n in replay.runs]
    combined = ["+ /risk/alpha"] + [f"+ /risk/{e}" for e in names]
    collided = [entity_name(n) for n, o in replay.outcomes().items() if o["collided"]]
    combined += [f"+ /risk/{e}/collision" for e in collided]
    tabs = [
        _risk_view(replay, "all", ["/risk/**"]),
        _risk_view(replay, "risk", combined),
    ]
    for i in range(1, replay.scene.n_obstacles + 1):
        tabs.append(
            _risk_view(replay, f"q{i}", ["+ /risk/alpha"] + [f"+ /risk/{e}/{i}" for e in names])
        )
    return rrb.Tabs(*tabs, active_tab=0)


def _risk_view(replay, name: str, contents: list[str]) -> rrb.TimeSeriesView:
    longest = max(len(run.steps) for run in replay.runs.values())
    top = math.log10(1.0 / replay.alpha) + 0.15  # q = 1
    return rrb.TimeSeriesView(
        origin="/risk",
        contents=contents,
        name=name,
        axis_y=rrb.ScalarAxis(range=(RISK_FLOOR - 0.15, top), zoom_lock=False),
        plot_legend=rrb.PlotLegend(visible=False),
        axis_x=rrb.TimeAxis(
            view_range=rrb.TimeRange(
                start=rrb.TimeRangeBoundary.absolute(seq=0),
                end=rrb.TimeRangeBoundary.absolute(seq=longest + 1),
            )
        ),
    )
