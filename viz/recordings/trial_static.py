"""The static parts of a trial recording's world and error plane: zone, lanes, grids, axes.

Labels are placed with viz.recordings.marks at the views' scales of trial_scene (the
smallest window the layout holds in), outside the data wherever the data can reach.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from viz.recordings import marks
from viz.recordings.palette import COMMITTED, LANE, TEXT, TRUTH, ZONE, ZONE_EDGE
from viz.recordings.trial_scene import ELLIPSE_SCALE, TrialScene


def log_world_static(log, replay, scene: TrialScene) -> None:
    """The zone (and its strip behind the bands), the lanes, the commit line, the grid."""
    scenario, r = replay.scenario, replay.radius
    w, ppu = scenario.collision_half_width, scene.world_ppu
    x0, x1 = scene.band_x[0] - 0.25, scene.band_x[-1] + 0.25
    zone = rr.Boxes2D(
        centers=[[0.0, 0.0]], half_sizes=[[w, r]], colors=[ZONE_EDGE], radii=0.01, draw_order=1.0
    )
    fill, radius = marks.hatch((-w, w), (-r, r), ppu)
    beside, _ = marks.hatch((x0, x1), (-r, r), ppu)
    fill = rr.LineStrips2D(
        np.concatenate([fill, beside]), radii=radius, colors=[ZONE], draw_order=-5.0
    )
    head = "rule's interval"
    texts = ["conflict zone", head]
    anchors = [
        marks.left_of(-w - 0.05, r + 0.2, texts[0], ppu),
        marks.centred_on(0.5 * (x0 + x1), scene.world_y[1] - 20.0 / ppu, ppu),
    ]
    label = marks.Labels().add(anchors, texts)
    log.log("world/zone", zone, fill, label.points(), static=True)
    _log_lanes(log, replay, scene)
    _log_world_grid(log, scene)


def _log_lanes(log, replay, scene: TrialScene) -> None:
    scenario, ppu = replay.scenario, scene.world_ppu
    c = scenario.commit_x
    lanes = rr.LineStrips2D(
        [
            [[scenario.robot_start_x, 0.0], [scenario.goal_x, 0.0]],
            [[0.0, scene.world_y[0] + 0.5], [0.0, scene.world_y[1] - 0.3]],
            [[scenario.goal_x, -0.35], [scenario.goal_x, 0.35]],
        ],
        radii=[0.008, 0.008, 0.025],
        colors=[LANE, LANE, TEXT],
        draw_order=0.0,
    )
    commit = marks.dashes([[c, -0.8], [c, 0.8]], 0.06)
    commit = rr.LineStrips2D(commit, radii=0.014, colors=[COMMITTED], draw_order=1.5)
    texts = ["start", "goal", f"commit x = {c:g} m"]
    anchors = [
        marks.centred_on(scenario.robot_start_x, 0.45, ppu),
        marks.centred_on(scenario.goal_x, -0.5, ppu),
        marks.right_of(c - 0.1, 1.0, texts[2], ppu),
    ]
    labels = marks.Labels().add(anchors[:2], texts[:2]).add(anchors[2:], texts[2:], COMMITTED)
    log.log("world/lanes", lanes, labels.points(), static=True)
    log.log("world/lanes/commit", commit, static=True)


def _log_world_grid(log, scene: TrialScene) -> None:
    """The 1 m grid, its tick labels and axis names, one entity."""
    (x0, x1), (y0, y1) = scene.world_x, scene.world_y
    ppu = scene.world_ppu
    xs = np.arange(np.ceil(x0 + 0.3), np.floor(x1 - 0.3) + 1)
    ys = np.arange(np.ceil(y0 + 0.6), np.floor(y1 - 45.0 / ppu) + 1)
    labels = marks.Labels().axis(xs=xs, ys=ys, x_at=x0 + 0.42, y_at=y0 + 0.32, ppu=ppu)
    names_at = [
        marks.left_of(x1 - 0.05, y0 + 0.55, "x [m]", ppu),
        marks.centred_on(x0 + 0.22, float(ys[-1]) + 24.0 / ppu, ppu),
    ]
    labels.add(names_at, ["x [m]", "y [m]"], marks.AXIS_TEXT)
    grid = marks.grid(xs, ys, (x0, x1), (y0 + 0.5, y1), radius=0.006)
    log.log("world/grid", grid, labels.points(draw_order=20.0), static=True)


def log_errors_static(log, replay, scene: TrialScene) -> None:
    """The true law's ellipse (over every assumed one), the data box, ticks and names."""
    law = replay.law
    strip = [marks.ellipse_strip(law.covariance, ELLIPSE_SCALE)]
    log.log(
        "errors/true_covariance",
        rr.LineStrips2D(strip, radii=0.0045, colors=[TRUTH], draw_order=8.0),
        static=True,
    )
    log.log(  # a dark edge: the white line shows over a coloured one it lies on
        "errors/true_covariance/edge",
        rr.LineStrips2D(strip, radii=0.009, colors=[(0, 0, 0)], draw_order=7.9),
        static=True,
    )
    ex, ey = scene.errors_box
    ppu = scene.errors_ppu
    axes, labels = marks.error_plane_axes(ex, ey, ppu, line=0.003, grid=0.0015)
    log.log("errors/axes", axes, labels, static=True)
