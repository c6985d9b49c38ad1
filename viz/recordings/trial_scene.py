"""Where things go in a trial recording: view sizes, scene bounds and scales, band positions.

The default layout (trial_layout) is a tall world on the left, and on the right the error
plane and the key above the risk plot and the decision chart. Its views' sizes at
1600 x 900 fix each view's scale (`ppu`, pixels per scene unit), which places labels
(viz.recordings.marks) and sizes the decision chart's lanes. Every number here is computed
from the replay; nothing is simulated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viz.recordings.marks import ellipse_strip, legend_height, text_width

WINDOW_PX = (1600.0, 900.0)  # the default window (screenshots, README)
CHROME_PX = 72.0  # top bar and collapsed time panel
TITLE_PX = 26.0  # a view's title bar (or a tab bar)
WORLD_SHARE = 1.0 / 3.0  # of the window's width; the rest is the right-hand column
BAND_X0, BAND_DX = 0.55, 0.24  # prediction bands beside the obstacle's lane [m]
BAND_HALF_WIDTH = 0.08  # drawn half-width of a band [m]
INTERVAL_LEVEL = 0.95  # central interval of the prediction drawn at the crossing
RISK_ZOOM = 4.0  # the risk plot shows q in [0, RISK_ZOOM alpha]
ELLIPSE_LEVEL = 0.95  # the error plane's ellipses hold this much of each law
ELLIPSE_SCALE = float(np.sqrt(-2.0 * np.log(1.0 - ELLIPSE_LEVEL)))  # its radius, 2 dof
WORLD_MARGIN = 0.6  # around the robot's lane [m]
ERRORS_TRUTH_LABEL = "true law (rho +0.90)"  # the error legend's longest fixed line
LANE_BAR_PX, LANE_LABEL_PX, LANE_GAP_PX = 20.0, 17.0, 7.0  # decision chart, per lane


def _view_px(width_share: float, height_share: float) -> tuple[float, float]:
    """Inner size [px] of a view holding these shares of the window's content area."""
    width, height = WINDOW_PX
    return width * width_share - 4.0, (height - CHROME_PX) * height_share - TITLE_PX


def fit(px: tuple[float, float], x_range, y_range) -> float:
    """Pixels per unit when the view fits these bounds (the viewer keeps the aspect)."""
    return min(px[0] / (x_range[1] - x_range[0]), px[1] / (y_range[1] - y_range[0]))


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

    @classmethod
    def of(cls, replay) -> TrialScene:
        names = list(replay.runs)
        world_x, world_y, world_ppu = _world_bounds(replay, names)
        errors = _errors_bounds(replay, names)
        chart = _chart_bounds(replay, names)
        return cls(
            world_x=world_x,
            world_y=world_y,
            world_ppu=world_ppu,
            **errors,
            **chart,
            band_x=tuple(BAND_X0 + BAND_DX * i for i in range(len(names))),
        )


def world_view_px() -> tuple[float, float]:
    return _view_px(WORLD_SHARE, 1.0)


def right_view_px() -> tuple[float, float]:
    """Each of the four views of the right-hand column (two rows of two)."""
    return _view_px(0.5 * (1.0 - WORLD_SHARE), 0.5)


def _world_bounds(replay, names):
    """The robot's lane across, from below the obstacle's start up as far as the view goes."""
    scenario, r = replay.scenario, replay.radius
    x_range = (scenario.robot_start_x - WORLD_MARGIN, scenario.goal_x + WORLD_MARGIN)
    px = world_view_px()
    ppu = px[0] / (x_range[1] - x_range[0])
    y_lo = min(replay.obstacle_y0, -r) - 1.2  # room for the x tick labels
    legend_top = r + 0.6 + legend_height(len(names) + 2, ppu)
    y_hi = max(legend_top, _obstacle_y_when_clear(replay) + 0.8, y_lo + px[1] / ppu)
    ppu = fit(px, x_range, (y_lo, y_hi))
    return x_range, (y_lo, y_hi), ppu


def _obstacle_y_when_clear(replay) -> float:
    """The obstacle's position when the last robot has cleared the crossing [m]."""
    w = replay.scenario.collision_half_width
    ys = []
    for run in replay.runs.values():
        past = [s.obstacle_y for s in run.steps if s.robot_x > w]
        ys.append(past[0] if past else run.steps[-1].obstacle_y_after)
    return max(ys, default=replay.obstacle_y0)


def _errors_bounds(replay, names) -> dict:
    law = replay.law
    points = [ellipse_strip(law.covariance, ELLIPSE_SCALE)]
    for name in names:
        interface = replay.interfaces[name]
        taus = sorted({float(s.tau) for s in replay.runs[name].steps})
        for tau in taus[:: max(1, len(taus) // 8)] + taus[-1:]:
            points.append(ellipse_strip(interface.assumed_covariance(tau), ELLIPSE_SCALE))
    longest = max(replay.runs.values(), key=lambda run: len(run.steps))
    points.append(np.array([[s.e_p, s.e_v] for s in longest.steps]))
    extent = np.nanmax(np.abs(np.concatenate(points)), axis=0) * 1.08
    ex, ey = float(extent[0]), float(extent[1])
    px = right_view_px()
    x_range, y_range = (-ex, ex), (-ey, ey)
    for _ in range(2):  # the legend (left of the data) and tick labels (below) take pixels
        ppu = fit(px, x_range, y_range)
        legend_w = max(text_width(s, ppu) for s in [*names, ERRORS_TRUTH_LABEL]) + 24 / ppu
        x_range, y_range = (-ex - legend_w, ex), (-ey - 30 / ppu, ey)
    return {
        "errors_x": x_range,
        "errors_y": y_range,
        "errors_ppu": fit(px, x_range, y_range),
        "errors_box": (ex, ey),
    }


def _chart_bounds(replay, names) -> dict:
    longest = max(len(run.steps) for run in replay.runs.values())
    px = right_view_px()
    x_range = (-0.5, longest + 2.5)
    ppu = px[0] / (x_range[1] - x_range[0])
    pitch = (LANE_BAR_PX + LANE_LABEL_PX + LANE_GAP_PX) / ppu
    bar = LANE_BAR_PX / ppu
    y_top = 0.0
    y_bottom = -pitch * len(names) - 58.0 / ppu  # step labels and the key under the lanes
    return {
        "chart_x": x_range,
        "chart_y": (y_bottom, y_top),
        "chart_ppu": fit(px, x_range, (y_bottom, y_top)),
        "lane_pitch": pitch,
        "lane_bar": bar,
    }
