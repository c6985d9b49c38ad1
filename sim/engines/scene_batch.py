"""The batch engine for scenes: many matched trials at once, every obstacle as an array.

Bodies are held in world coordinates and move by p + v dt per component, as the pymunk
world's kinematic bodies do (`sim.model.scene`'s geometry, written once for both): the
robot along its route, each obstacle along its lane. The planner is given the robot's
route coordinate u and each obstacle's offset along its lane; the robot moves by (s d) dt,
s the speed the planner chose for the trial (full speed or 0 for go/stop). A collision with
obstacle i is its position relative to the robot, in the route frame, inside the
route-aligned square of half-width w_robot + w_i: after the move (discrete) or at some
instant of the step (swept, exact: the relative motion is linear within a step). With the
crossing's numbers these are `sim.engines.batch.ArrayPhysics`'s operations and values.
"""

from __future__ import annotations

import numpy as np

from sim.engines.scene_step import SceneRule, run_scene_trials
from sim.model.collision import (
    may_overlap_in_step,
    may_overlap_in_step_quadratic,
    swept_overlap,
    swept_overlap_quadratic,
)
from sim.model.scene import (
    Scene,
    crossing_point,
    in_route_frame,
    lane_direction,
    lane_normal,
    lane_offset,
    lane_velocity,
    route_coordinate,
    step_curvature,
)
from sim.model.scene_draws import SceneDraws
from sim.model.scene_outcomes import SceneOutcomes


class SceneArrayPhysics:
    """Kinematics and contact of many scene trials as arrays ((n,) robot, (n, N) obstacles)."""

    def __init__(self, scene: Scene, start_offset: np.ndarray, speed: np.ndarray) -> None:
        robot = scene.robot
        self.d, self.dt = robot.direction, robot.dt
        n = start_offset.shape[0]
        self.rx, self.ry = np.full(n, robot.start[0]), np.full(n, robot.start[1])  # [m]
        self.robot_step = (robot.speed * self.d[0] * self.dt, robot.speed * self.d[1] * self.dt)
        n_obs = scene.n_obstacles
        self.points = [crossing_point(scene, i) for i in range(n_obs)]
        self.lanes = [lane_direction(scene, i) for i in range(n_obs)]
        px = np.array([p[0] for p in self.points])
        py = np.array([p[1] for p in self.points])
        lx = np.array([lane[0] for lane in self.lanes])
        ly = np.array([lane[1] for lane in self.lanes])
        offset = np.array(start_offset, dtype=float)
        self.ox, self.oy = px + offset * lx, py + offset * ly  # (n, N) [m]
        self.ox_step, self.oy_step = (speed * lx) * self.dt, (speed * ly) * self.dt
        self.half_widths = [o.collision_half_width(robot) for o in scene.obstacles]
        self._positions = self._read_positions()
        self._relative = [
            self._relative_to(i, self.rx, self.ry, self.ox, self.oy) for i in range(n_obs)
        ]

    def _read_positions(self):
        u = route_coordinate(self.rx, self.ry, self.d)
        offset = np.empty(self.ox.shape)
        for i, (point, lane) in enumerate(zip(self.points, self.lanes, strict=True)):
            offset[:, i] = lane_offset(self.ox[:, i], self.oy[:, i], point, lane)
        return u, offset

    def _relative_to(self, i, rx, ry, ox, oy):
        """Obstacle i's position relative to the robot, in the route frame."""
        return in_route_frame(ox[:, i] - rx, oy[:, i] - ry, self.d)

    def positions(self):
        return self._positions

    def across_offsets(self, obstacles):
        return {
            i: lane_offset(self.ox[:, i], self.oy[:, i], self.points[i], lane_normal(self.lanes[i]))
            for i in obstacles
        }

    def move(self, go, moving=None, speed=None):
        if speed is None:  # full speed where go
            rx, ry = np.where(go, self.rx + self.robot_step[0], self.rx), self.ry
            if self.robot_step[1] != 0.0:
                ry = np.where(go, self.ry + self.robot_step[1], self.ry)
        else:  # (s d) dt: at full speed the same bits as `robot_step`
            rx = np.where(go, self.rx + (speed * self.d[0]) * self.dt, self.rx)
            ry = self.ry
            if self.robot_step[1] != 0.0:
                ry = np.where(go, self.ry + (speed * self.d[1]) * self.dt, self.ry)
        ox, oy = self.ox + self.ox_step, self.oy + self.oy_step
        bends = {}
        for i, (v, a) in (moving or {}).items():  # accelerating: their own step this time
            vx, vy = lane_velocity(v[0], v[1], self.lanes[i])
            ox[:, i] = self.ox[:, i] + vx * self.dt
            oy[:, i] = self.oy[:, i] + vy * self.dt
            bends[i] = step_curvature(a[0], a[1], self.lanes[i], self.d, self.dt)
        hit = np.zeros(ox.shape, dtype=bool)
        swept = np.zeros(ox.shape, dtype=bool)
        relative = []
        for i, w in enumerate(self.half_widths):
            x1, y1 = self._relative_to(i, rx, ry, ox, oy)
            relative.append((x1, y1))
            hit[:, i] = (np.abs(x1) <= w) & (np.abs(y1) <= w)
            x0, y0 = self._relative[i]  # at the step's start: the last step's end
            if i in bends:
                bx, by = bends[i]
                near = may_overlap_in_step_quadratic(x1, y1, x1 - x0, y1 - y0, bx, by, w)
                if near.any():
                    j = np.flatnonzero(near)
                    swept[j, i] = swept_overlap_quadratic(
                        x0[j], x1[j], y0[j], y1[j], bx[j], by[j], w
                    )
                continue
            near = may_overlap_in_step(x1, y1, x1 - x0, y1 - y0, w)
            if near.any():
                j = np.flatnonzero(near)
                swept[j, i] = swept_overlap(x0[j], x1[j], y0[j], y1[j], w)
        self.rx, self.ry, self.ox, self.oy = rx, ry, ox, oy
        self._positions, self._relative = self._read_positions(), relative
        return (*self._positions, hit, swept)

    def keep(self, running) -> None:
        self.rx, self.ry = self.rx[running], self.ry[running]
        self.ox, self.oy = self.ox[running], self.oy[running]
        self.ox_step, self.oy_step = self.ox_step[running], self.oy_step[running]
        u, offset = self._positions
        self._positions = u[running], offset[running]
        self._relative = [(x[running], y[running]) for x, y in self._relative]


def run_scene_chunk(
    draws: SceneDraws, rule: SceneRule, scene: Scene, on_step=None
) -> SceneOutcomes:
    """Run every trial of `draws` to its end under one condition, all at once.

    Args:
        on_step: Called with each `SceneStep` (its `trials` index the set), or None.
    """
    physics = SceneArrayPhysics(scene, draws.start_offset, draws.speed)
    return run_scene_trials(draws, rule, physics, scene, on_step)
