"""The static parts of a scene trial's world view: route, lanes, conflict squares, grid.

Everything is in the view's frame (scene_layout: the route's frame). Lanes are drawn
across the whole view with an arrowhead in their direction of travel and their obstacle's
number where they enter the view; obstacle i's conflict square is the lane-frame square
|A| <= r, |B| <= r round its crossing point, turned with its lane; its commit line, past
which the robot no longer stops for it, is a dashed tick across the route.
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from viz.recordings import marks
from viz.recordings.palette import COMMITTED, LANE, TEXT, ZONE_EDGE
from viz.recordings.scene_layout import SceneView, to_view

LANE_COLOR = (120, 120, 120)


def lane_geometry(replay, i: int) -> tuple[np.ndarray, np.ndarray]:
    """(crossing point, lane unit vector) of obstacle i in the view's frame."""
    point = to_view(replay, replay.crossings[i])
    ahead = to_view(replay, np.add(replay.crossings[i], replay.lanes[i]))
    return point, ahead - point


def square_corners(point, lane, r: float) -> np.ndarray:
    """The closed outline (5, 2) of the lane-frame square |A|, |B| <= r round `point`."""
    normal = np.array([-lane[1], lane[0]])
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1)]
    return np.array([point + r * (a * lane + b * normal) for a, b in corners])


def _reach(point, lane, box, sign: float) -> float:
    """How far from `point` along sign * lane the line stays inside `box` ((x0, x1),
    (y0, y1))."""
    out = np.inf
    for axis in (0, 1):
        d = sign * lane[axis]
        if abs(d) > 1e-12:
            edge = box[axis][1] if d > 0 else box[axis][0]
            out = min(out, (edge - point[axis]) / d)
    return max(float(out), 0.0)


def log_scene_static(log, replay, view: SceneView) -> None:
    """Route, start and goal; each lane, its number, conflict square and commit line; grid."""
    robot, r, ppu = replay.scene.robot, replay.scene.robot.radius, view.world_ppu
    u0, u1, y = robot.u_start, robot.u_goal, view.route_y
    inner = (
        (view.world_x[0] + 0.05, view.world_x[1] - 0.05),
        (view.world_y[0] + 0.6, view.world_y[1] - 0.05),
    )
    lanes, heads, squares, commits = [], [], [], []
    labels = marks.Labels()
    for i in range(replay.scene.n_obstacles):
        point, lane = lane_geometry(replay, i)
        back, ahead = _reach(point, lane, inner, -1.0), _reach(point, lane, inner, 1.0)
        lanes.append([point - back * lane, point + ahead * lane])
        head_at = point + max(ahead - 0.45, 0.0) * lane
        heads.append((head_at, 0.4 * lane))
        squares.append(square_corners(point, lane, r))
        c = robot.u_start + replay.scene.obstacles[i].at + robot.commit
        commits += marks.dashes([[c, y - 0.3], [c, y + 0.3]], 0.05)
        entry = point - max(back - 14.0 / ppu, 0.0) * lane
        at = marks.centred_on(entry[0] + 12.0 / ppu, entry[1], ppu)
        labels.add([at], [f"{i + 1}"], TEXT)
    log.log(
        "world/lanes",
        rr.LineStrips2D(lanes, radii=0.008, colors=[LANE_COLOR], draw_order=0.0),
        labels.points(),
        static=True,
    )
    log.log(
        "world/lanes/direction",
        rr.Arrows2D(
            origins=[h[0] for h in heads], vectors=[h[1] for h in heads],
            radii=0.012, colors=[LANE_COLOR], draw_order=0.1,
        ),
        static=True,
    )  # fmt: skip
    log.log(
        "world/zone",
        rr.LineStrips2D(squares, radii=0.012, colors=[ZONE_EDGE], draw_order=1.0),
        static=True,
    )
    route = [[[u0, y], [u1, y]], [[u1, y - 0.3], [u1, y + 0.3]]]
    texts = ["start", "goal"]
    anchors = [marks.centred_on(u0, y + 0.32, ppu), marks.centred_on(u1, y - 0.42, ppu)]
    log.log(
        "world/route",
        rr.LineStrips2D(route, radii=[0.01, 0.025], colors=[LANE, TEXT], draw_order=0.0),
        marks.Labels().add(anchors, texts).points(),
        static=True,
    )
    log.log(
        "world/route/commit",
        rr.LineStrips2D(commits, radii=0.012, colors=[COMMITTED], draw_order=1.5),
        static=True,
    )
    _log_grid(log, view)


def _log_grid(log, view: SceneView) -> None:
    """The 1 m grid, its tick labels and axis names."""
    (x0, x1), (y0, y1) = view.world_x, view.world_y
    ppu = view.world_ppu
    xs = np.arange(np.ceil(x0 + 0.3), np.floor(x1 - 0.3) + 1)
    ys = np.arange(np.ceil(y0 + 0.6), np.floor(y1 - 30.0 / ppu) + 1)
    labels = marks.Labels().axis(xs=xs, ys=ys, x_at=x0 + 0.42, y_at=y0 + 0.32, ppu=ppu)
    labels.add([marks.left_of(x1 - 0.05, y0 + 0.55, "x [m]", ppu)], ["x [m]"], marks.AXIS_TEXT)
    log.log(
        "world/grid",
        marks.grid(xs, ys, (x0, x1), (y0 + 0.5, y1), radius=0.006),
        labels.points(draw_order=20.0),
        static=True,
    )
