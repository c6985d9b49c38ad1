"""Where things go in a trial recording: view sizes, scene bounds and scales, band positions.

The default layout (trial_layout) is two rows: the world, the error plane and the key
above the step's values, the risk plot and the decision chart. Label offsets are in
pixels while scenes are in metres: each view's scale (`ppu`, pixels per scene unit) is
taken at the smallest window the layout is made for, 1280 x 720, so labels that clear
each other there clear each other in any larger window (the scene grows, the text does
not). Every number here is computed from the replay; nothing is simulated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viz.recordings.marks import ellipse_strip

WINDOW_PX = (1280.0, 720.0)  # the smallest window the layout holds in (labels placed at it)
CHROME_PX = 72.0  # top bar and collapsed time panel
TITLE_PX = 26.0  # a view's title bar (or a tab bar)
TOP_SHARE = 0.58  # of the height, for the world row
WORLD_SHARE, ERRORS_SHARE = 0.5, 0.22  # of the width, in the top row (the key: the rest)
VALUES_SHARE, RISK_SHARE = 0.40, 0.26  # of the width, in the bottom row (the chart: the rest)
BAND_GAP, BAND_DX = 0.75, 0.5  # prediction bands left of the start, and apart [m]
BAND_HALF_WIDTH = 0.09  # drawn half-width of a band [m]
ELLIPSE_LEVEL = 0.95  # the error plane's ellipses hold this much of each law
ELLIPSE_SCALE = float(np.sqrt(-2.0 * np.log(1.0 - ELLIPSE_LEVEL)))  # its radius, 2 dof
RISK_FLOOR = -3.0  # log10(q / alpha) below this (q = 0 too) is drawn at it
LANE_BAR_PX, LANE_LABEL_PX, LANE_GAP_PX = 13.0, 15.0, 4.0  # decision chart, per lane
CHART_AXIS_PX = 50.0  # step labels and the key under the lanes
Q_LABEL_ROWS = 2  # the q labels over the bands, staggered in this many rows


def view_px(width_share: float, height_share: float) -> tuple[float, float]:
    """Inner size [px] of a view holding these shares of the window's content area."""
    width, height = WINDOW_PX
    return width * width_share - 4.0, (height - CHROME_PX) * height_share - TITLE_PX


def fit(px: tuple[float, float], x_range, y_range) -> float:
    """Pixels per unit when the view fits these bounds (the viewer keeps the aspect)."""
    return min(px[0] / (x_range[1] - x_range[0]), px[1] / (y_range[1] - y_range[0]))


def world_view_px() -> tuple[float, float]:
    return view_px(WORLD_SHARE, TOP_SHARE)


def errors_view_px() -> tuple[float, float]:
    return view_px(ERRORS_SHARE, TOP_SHARE)


def chart_view_px() -> tuple[float, float]:
    return view_px(1.0 - VALUES_SHARE - RISK_SHARE, 1.0 - TOP_SHARE)


@dataclass(frozen=True)
class TrialScene:
    """Bounds [scene units] and scales [px per unit] of a trial recording's 2D views."""

    world_x: tuple[float, float]
    world_y: tuple[float, float]
    world_ppu: float
    errors_x: tuple[float, float]
    errors_y: tuple[float, float]
    errors_ppu: float
    errors_box: tuple[float, float]  # half-extents (e_p, e_v) of the data area
    chart_x: tuple[float, float]
    chart_y: tuple[float, float]
    chart_ppu: float
    lane_pitch: float  # chart units between lanes
    lane_bar: float  # chart units of a lane's bar
    band_x: tuple[float, ...]  # x of each interface's prediction band [m]
    q_label_y: tuple[float, ...]  # y of each row of q labels over the bands [m]

    @classmethod
    def of(cls, replay) -> TrialScene:
        names = list(replay.runs)
        start = replay.scenario.robot_start_x
        band_x = tuple(start - BAND_GAP - BAND_DX * (len(names) - 1 - i) for i in range(len(names)))
        world = _world_bounds(replay, band_x)
        return cls(**world, **_errors_bounds(replay), **_chart_bounds(replay), band_x=band_x)


def _world_bounds(replay, band_x) -> dict:
    """The robot's lane and the bands across; from below the obstacle's start up to where
    it is once every robot has cleared the crossing (and the bands' q labels)."""
    scenario, r = replay.scenario, replay.radius
    x_range = (band_x[0] - 0.55, scenario.goal_x + 0.55)
    px = world_view_px()
    y_lo = min(replay.obstacle_y0, -r) - 0.75  # room for the x tick labels
    y_hi = max(replay.radius + 1.9, _obstacle_y_when_clear(replay) + 0.6)
    ppu = fit(px, x_range, (y_lo, y_hi))
    label_px = 24.0  # one row of q labels
    rows = tuple(y_hi - (12.0 + label_px * (k + 1.5)) / ppu for k in range(Q_LABEL_ROWS))
    return {
        "world_x": x_range,
        "world_y": (y_lo, y_hi),
        "world_ppu": ppu,
        "q_label_y": rows,
    }


def _obstacle_y_when_clear(replay) -> float:
    """The obstacle's position when the last robot has cleared the crossing [m]."""
    w = replay.scenario.collision_half_width
    ys = []
    for run in replay.runs.values():
        past = [s.obstacle_y for s in run.steps if s.robot_x > w]
        ys.append(past[0] if past else run.steps[-1].obstacle_y_after)
    return max(ys, default=replay.obstacle_y0)


def assumed_covariances(run) -> np.ndarray:
    """(n, 2, 2) covariance each step's record says the interface composed (NaN: none)."""
    c = np.array([s.assumed_cov for s in run.steps], dtype=float).reshape(-1, 3)
    return np.stack([c[:, [0, 1]], c[:, [1, 2]]], axis=1)


def _errors_bounds(replay) -> dict:
    law = replay.law
    points = [ellipse_strip(law.covariance, ELLIPSE_SCALE)]
    for run in replay.runs.values():
        covs = assumed_covariances(run)
        for c in covs[:: max(1, len(covs) // 8)]:
            if np.isfinite(c).all():
                points.append(ellipse_strip(c, ELLIPSE_SCALE))
    longest = max(replay.runs.values(), key=lambda run: len(run.steps))
    points.append(np.array([[s.e_p, s.e_v] for s in longest.steps]))
    extent = np.nanmax(np.abs(np.concatenate(points)), axis=0) * 1.05
    ex, ey = float(extent[0]), float(extent[1])
    px = errors_view_px()
    x_range, y_range = (-ex, ex), (-ey, ey)
    for _ in range(2):  # tick labels left of and below the data box take pixels
        ppu = fit(px, x_range, y_range)
        x_range, y_range = (-ex - 46.0 / ppu, ex + 6.0 / ppu), (-ey - 50.0 / ppu, ey + 22 / ppu)
    return {
        "errors_x": x_range,
        "errors_y": y_range,
        "errors_ppu": fit(px, x_range, y_range),
        "errors_box": (ex, ey),
    }


def _chart_bounds(replay) -> dict:
    names = list(replay.runs)
    longest = max(len(run.steps) for run in replay.runs.values())
    px = chart_view_px()
    x_range = (-1.5, longest + 2.5)
    ppu = px[0] / (x_range[1] - x_range[0])
    pitch = (LANE_BAR_PX + LANE_LABEL_PX + LANE_GAP_PX) / ppu
    y_top = 4.0 / ppu
    y_bottom = -pitch * len(names) - CHART_AXIS_PX / ppu
    return {
        "chart_x": x_range,
        "chart_y": (y_bottom, y_top),
        "chart_ppu": fit(px, x_range, (y_bottom, y_top)),
        "lane_pitch": pitch,
        "lane_bar": LANE_BAR_PX / ppu,
    }
