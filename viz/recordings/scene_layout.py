"""Where things go in a scene trial recording: the view frame, bounds, scales, the layout.

    +--------------------------------------------+-------------------------+
    | world (route frame)                        | key | plots | log       |
    +--------------------+-----------------------+-------------------------+
    | this step's values | risk (tabs)           | decision chart          |
    +--------------------+-----------------------+-------------------------+

and for a scene with pipelines (SPEC section 11) an error plane and a covariance plot
per obstacle and lane axis with errors (tabs when there are several) take the key's
place, and the key joins this step's values as tabs:

    +--------------------------+----------------+---------------------------+
    | world (route frame)      | errors (e_p,   | sigma_p, sigma_v, rho     |
    |                          | e_v) (tabs)    | per step (tabs)           |
    +--------------------------+-----+---------+-----------------------------+
    | this step | key | plots | log  | risk (tabs)   | decision chart        |
    +--------------------------------+---------------+-----------------------+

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
    ELLIPSE_SCALE,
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


@dataclass(frozen=True)
class Shares:
    """The layout's shares of the window: the top row's height; of the width, the world,
    the error planes and the covariance plots in the top row (the key: the rest), the
    values and the risk in the bottom row (the decision chart: the rest)."""

    top: float = TOP_SHARE
    world: float = WORLD_SHARE
    errors: float = 0.0
    covariance: float = 0.0
    values: float = VALUES_SHARE
    risk: float = RISK_SHARE

    @property
    def keys(self) -> float:
        return 1.0 - self.world - self.errors - self.covariance

    @property
    def chart(self) -> float:
        return 1.0 - self.values - self.risk


SCENE_SHARES = Shares()  # section 10
PIPELINE_SHARES = Shares(top=0.52, world=0.42, errors=0.25, covariance=0.33)


SERIES_TITLE = "sigma_p white, sigma_v grey, rho cyan"


def shares_of(replay) -> Shares:
    return PIPELINE_SHARES if replay.pipelines else SCENE_SHARES


@dataclass(frozen=True)
class ErrorPlane:
    """One lane axis of one obstacle in the (e_p, e_v) plane: its entity key, bounds and
    scale.

    Attributes:
        obstacle, axis: The obstacle (0-based) and its lane axis (0 along, 1 across).
        key: The entity part, the obstacle counted from 1 ("1"), "/across" after it for
            the across-lane axis ("1/across").
        box: Half-extents (e_p [m], e_v [m/s]) of the data area.
        series: The covariance plot's y range (sigmas [m, m/s] and correlations).
    """

    obstacle: int
    axis: int
    key: str
    x: tuple[float, float]
    y: tuple[float, float]
    ppu: float
    box: tuple[float, float]
    series: tuple[float, float]

    @property
    def title(self) -> str:
        return f"{self.obstacle + 1}" + (" across" if self.axis else "")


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
    planes: tuple[ErrorPlane, ...] = ()

    @classmethod
    def of(cls, replay) -> SceneView:
        return cls(**_world_bounds(replay), **_chart_bounds(replay), planes=error_planes(replay))


def plane_steps(replay, plane: ErrorPlane) -> list:
    """The plane's axis (`sim.experiments.scene_trial.AxisLawStep`) at every step of the
    longest run (the true law, reports and filter are the same in every run)."""
    longest = max(replay.runs.values(), key=lambda run: len(run.steps))
    return [s.obstacles[plane.obstacle].pipeline.axes[plane.axis] for s in longest.steps]


def _half_extent(cov) -> np.ndarray:
    """(e_p, e_v) half-extents of the 95% ellipses of (n, 3) covariances (pp, pv, vv)."""
    c = np.asarray(cov, dtype=float).reshape(-1, 3)
    c = c[np.isfinite(c).all(axis=1)]
    return ELLIPSE_SCALE * np.sqrt(np.maximum(c[:, [0, 2]], 0.0))


def error_planes(replay) -> tuple[ErrorPlane, ...]:
    """A plane per obstacle and lane axis with errors, in the scene's order (none in a
    section 10 scene): its bounds hold every step's ellipses and error samples."""
    if not replay.pipelines:
        return ()
    longest = max(replay.runs.values(), key=lambda run: len(run.steps))
    first = longest.steps[0].obstacles
    px = view_px(PIPELINE_SHARES.errors, PIPELINE_SHARES.top)
    planes = []
    for i, o in enumerate(first):
        for a, axis in enumerate(o.pipeline.axes):
            if axis is None:
                continue
            key = f"{i + 1}" + ("/across" if a else "")
            laws = [s.obstacles[i].pipeline.axes[a] for s in longest.steps]
            covs = [law.true_cov for law in laws] + [
                (law.sigma_p**2, 0.0, law.sigma_v**2) for law in laws
            ]
            covs += [law.filter_cov for law in laws if law.filter_cov is not None]
            covs += [
                s.obstacles[i].pipeline.axes[a].assumed_cov
                for run in replay.runs.values()
                for s in run.steps
            ]
            samples = np.array([s.obstacles[i].errors[2 * a : 2 * a + 2] for s in longest.steps])
            extent = np.max(np.vstack([_half_extent(covs), np.abs(samples)]), axis=0) * 1.05
            ex, ey = float(extent[0]), float(extent[1])
            x_range, y_range = (-ex, ex), (-ey, ey)
            for _ in range(2):  # tick labels left of and below the data box take pixels
                ppu = fit(px, x_range, y_range)
                x_range = (-ex - 46.0 / ppu, ex + 6.0 / ppu)
                y_range = (-ey - 50.0 / ppu, ey + 22.0 / ppu)
            values = [v for law in laws for v in (law.sigma_p, law.sigma_v, law.rho)]
            values += [
                v
                for law in laws
                if law.filter_cov is not None
                for v in (np.sqrt(law.filter_cov[0]), np.sqrt(law.filter_cov[2]), law.filter_rho)
            ]
            lo, hi = min(0.0, min(values)), max(values)
            pad = 0.08 * (hi - lo) + 1e-3
            planes.append(
                ErrorPlane(
                    obstacle=i, axis=a, key=key, x=x_range, y=y_range,
                    ppu=fit(px, x_range, y_range), box=(ex, ey),
                    series=(float(lo - pad), float(hi + pad)),
                )
            )  # fmt: skip
    return tuple(planes)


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
    shares = shares_of(replay)
    px = view_px(shares.world, shares.top)
    return {
        "world_x": x_range,
        "world_y": (lo, hi),
        "world_ppu": fit(px, x_range, (lo, hi)),
        "route_y": route_y,
    }


def _chart_bounds(replay) -> dict:
    longest = max(len(run.steps) for run in replay.runs.values())
    shares = shares_of(replay)
    px = view_px(shares.chart, 1.0 - shares.top)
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


def rho_text(replay) -> str:
    """ ", rho +0.9", or nothing when every obstacle has a pipeline (--rho does not apply)."""
    injected = any(o.pipeline == "injected" for o in replay.scene.obstacles)
    return f", rho {replay.rho:+g}" if injected else ""


def world_title(replay, outcomes: dict) -> str:
    """What differs between the interfaces: who hits which obstacle, timeouts, stop steps."""
    head = f"{replay.scene.name} trial {replay.index}" + rho_text(replay)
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
    shares = shares_of(replay)
    if view.planes:
        planes = _one_or_tabs([_plane_view(replay, p) for p in view.planes])
        one = len(view.planes) == 1  # a tab's name is short; the key names the colours
        series = _one_or_tabs(
            [
                _series_view(replay, view, p, SERIES_TITLE if one else f"{p.title}: sigma, rho")
                for p in view.planes
            ]
        )
        top = rrb.Horizontal(
            world, planes, series, column_shares=[shares.world, shares.errors, shares.covariance]
        )
        values = rrb.Tabs(values, *keys.contents, active_tab=0)
    else:
        top = rrb.Horizontal(world, keys, column_shares=[shares.world, shares.keys])
    bottom = rrb.Horizontal(
        values, _risk_tabs(replay), decisions,
        column_shares=[shares.values, shares.risk, shares.chart],
    )  # fmt: skip
    return rrb.Blueprint(
        rrb.Vertical(top, bottom, row_shares=[shares.top, 1.0 - shares.top]),
        rrb.TimePanel(timeline="step", play_state="following", state="collapsed"),
        collapse_panels=True,
    )


def _one_or_tabs(views: list):
    return views[0] if len(views) == 1 else rrb.Tabs(*views, active_tab=0)


def plane_contents(replay, plane: ErrorPlane) -> list[str]:
    """The entities of one error plane: its axes, the true law, the reports, each
    interface's covariance, the samples (exact paths: the view shows this plane only)."""
    k = plane.key
    names = [entity_name(n) for n, run in replay.runs.items() if composes(run, plane)]
    parts = ["axes", "reported", *(f"{e}/covariance" for e in names)]
    parts += ["true_covariance", "history", "sample"]
    return [f"+ /errors/{part}/{k}" for part in parts] + [f"+ /errors/true_covariance/{k}/edge"]


def shown_switches(replay) -> list:
    """The regime switches within the recording's steps (the longest run's)."""
    longest = max(len(run.steps) for run in replay.runs.values())
    return [s for s in replay.switches if s.step < longest]


def composes(run, plane: ErrorPlane) -> bool:
    """Whether the run's interface composes an (e_p, e_v) covariance on the plane's axis at
    some step (an empirical law, conformal's, composes none)."""
    return any(
        np.isfinite(s.obstacles[plane.obstacle].pipeline.axes[plane.axis].assumed_cov).all()
        for s in run.steps
    )


def _plane_view(replay, plane: ErrorPlane) -> rrb.Spatial2DView:
    return rrb.Spatial2DView(
        origin="/",
        contents=plane_contents(replay, plane),
        name=f"errors {plane.title} (e_p, e_v), 95%",
        # the plane is flipped to y up: its bounds in the view's own frame, y down
        visual_bounds=rrb.VisualBounds2D(x_range=list(plane.x), y_range=[-plane.y[1], -plane.y[0]]),
    )


def _series_view(replay, view: SceneView, plane: ErrorPlane, name: str) -> rrb.TimeSeriesView:
    """sigma_p, sigma_v and rho of the true law (lines) and of the filter's P (points),
    and the obstacle's regime switches."""
    longest = max(len(run.steps) for run in replay.runs.values())
    k = plane.key
    contents = [f"+ /covariance/{k}/**"]
    if any(s.obstacle == plane.obstacle for s in shown_switches(replay)):
        contents.append(f"+ /covariance/regime/{plane.obstacle + 1}/**")
    if any(p.obstacle == plane.obstacle and p.axis for p in view.planes) and not plane.axis:
        contents.append(f"- /covariance/{k}/across/**")  # the across axis has a tab of its own
    return rrb.TimeSeriesView(
        origin="/covariance",
        contents=contents,
        name=name,
        axis_y=rrb.ScalarAxis(range=plane.series, zoom_lock=False),
        plot_legend=rrb.PlotLegend(visible=False),
        axis_x=rrb.TimeAxis(
            view_range=rrb.TimeRange(
                start=rrb.TimeRangeBoundary.absolute(seq=0),
                end=rrb.TimeRangeBoundary.absolute(seq=longest + 1),
            )
        ),
    )


def _risk_tabs(replay) -> rrb.Tabs:
    """The risk plot: every series, the combined risks only, and one tab per obstacle."""
    names = [entity_name(n) for n in replay.runs]
    combined = ["+ /risk/alpha"] + [f"+ /risk/{e}" for e in names]
    collided = [entity_name(n) for n, o in replay.outcomes().items() if o["collided"]]
    combined += [f"+ /risk/{e}/collision" for e in collided]
    switches = sorted({s.obstacle + 1 for s in shown_switches(replay)})
    combined += [f"+ /risk/regime/{i}/**" for i in switches]
    tabs = [
        _risk_view(replay, "all", ["/risk/**"]),
        _risk_view(replay, "risk", combined),
    ]
    for i in range(1, replay.scene.n_obstacles + 1):
        regime = [f"+ /risk/regime/{i}/**"] if i in switches else []
        tabs.append(
            _risk_view(
                replay, f"q{i}", ["+ /risk/alpha"] + [f"+ /risk/{e}/{i}" for e in names] + regime
            )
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
