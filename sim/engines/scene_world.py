"""The pymunk world of a scene: the robot and one kinematic body per obstacle, one trial.

Bodies live in world coordinates. The robot drives along its route; obstacle i starts at
its crossing point plus its start offset along its lane and drives along the lane. Every
box is aligned with the route (the bodies are turned by the route's angle), with half-width
w, so two boxes touch exactly when the relative position lies in the route-aligned square
of half-width w_robot + w_i (SPEC section 10). Discrete contact comes from pymunk's
collision callbacks, one collision type per obstacle; swept contact from pymunk's shape
query of the robot's box against the hull of obstacle i's box at the step's two ends, in
the robot's frame (`sim.engines.world` for the crossing, which this generalises).

The step rule that decides each move is `sim.engines.scene_step`, as for the batch engine.
The positions it is given are read back from the bodies: u = p . d for the robot, the lane
offset (p - crossing point) . lane direction for an obstacle, exact for the axis-aligned
lanes and routes, within rounding otherwise.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pymunk

from sim.engines.scene_step import SceneRule, run_scene_trials
from sim.model.collision import may_overlap_in_step_quadratic, swept_overlap_quadratic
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
from sim.model.scene_draws import OneSceneTrial, SceneDraws
from sim.model.scene_outcomes import SceneOutcomes

ROBOT = 1  # pymunk collision type of the robot; obstacle i has ROBOT + 1 + i


class SceneWorld:
    """A pymunk space with the robot and the obstacles of one scene trial."""

    def __init__(self, scene: Scene, start_offset, speed) -> None:
        self.scene = scene
        robot = scene.robot
        self.d = robot.direction
        angle = math.atan2(self.d[1], self.d[0])
        self.space = pymunk.Space()
        self.space.threads = 1  # determinism
        self.space.gravity = (0.0, 0.0)
        self.space.damping = 1.0
        self.robot = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.robot.position = robot.start
        self.robot.angle = angle
        robot_box = pymunk.Poly.create_box(self.robot, (2 * robot.w, 2 * robot.w))
        robot_box.collision_type = ROBOT
        self.space.add(self.robot, robot_box)
        self.points, self.lanes, self.bodies, self._boxes = [], [], [], []
        self._touching = [False] * scene.n_obstacles
        for i, o in enumerate(scene.obstacles):
            point, lane = crossing_point(scene, i), lane_direction(scene, i)
            body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            l0, v = float(start_offset[i]), float(speed[i])
            body.position = (point[0] + l0 * lane[0], point[1] + l0 * lane[1])
            body.velocity = (v * lane[0], v * lane[1])
            body.angle = angle
            box = pymunk.Poly.create_box(body, (2 * o.w, 2 * o.w))
            box.collision_type = ROBOT + 1 + i
            self.space.add(body, box)
            self.space.on_collision(
                ROBOT, ROBOT + 1 + i, begin=self._flag(i, True), separate=self._flag(i, False)
            )
            self.points.append(point)
            self.lanes.append(lane)
            self.bodies.append(body)
            self._boxes.append(pymunk.Poly.create_box(None, (2 * o.w, 2 * o.w)).get_vertices())
        # A separate space: the robot's box at the origin of its own (route) frame.
        self.frame = pymunk.Space()
        half = robot.w
        corners = [(-half, -half), (half, -half), (half, half), (-half, half)]
        self.frame.add(pymunk.Poly(self.frame.static_body, corners))
        self._swept_body = pymunk.Body(body_type=pymunk.Body.STATIC)

    def _flag(self, i: int, value: bool):
        def callback(arbiter, space, data) -> None:
            self._touching[i] = value

        return callback

    def route_coordinate(self) -> float:
        p = self.robot.position
        return route_coordinate(p.x, p.y, self.d)

    def offset(self, i: int) -> float:
        p = self.bodies[i].position
        return lane_offset(p.x, p.y, self.points[i], self.lanes[i])

    def across_offset(self, i: int) -> float:
        p = self.bodies[i].position
        return lane_offset(p.x, p.y, self.points[i], lane_normal(self.lanes[i]))

    def set_lane_velocity(self, i: int, along: float, across: float) -> None:
        """Obstacle i's velocity for the next step, given in its lane's frame [m/s]."""
        self.bodies[i].velocity = lane_velocity(along, across, self.lanes[i])

    def relative_position(self, i: int) -> tuple[float, float]:
        """Obstacle i's centre in the robot's frame, x along the route [m]."""
        p, r = self.bodies[i].position, self.robot.position
        return in_route_frame(p.x - r.x, p.y - r.y, self.d)

    def swept_contact(self, i: int, start, end) -> bool:
        """Whether obstacle i's box meets the robot's while the relative position moves
        linearly from `start` to `end` (route frame)."""
        vertices = [(p[0] + v.x, p[1] + v.y) for p in (start, end) for v in self._boxes[i]]
        return bool(self.frame.shape_query(pymunk.Poly(self._swept_body, vertices)))

    def step(self, go: bool, speed: float | None = None) -> None:
        """Move every body by one control step; the robot at `speed` [m/s] if it goes
        (None: its full speed)."""
        full = self.scene.robot.speed if speed is None else speed
        s = full if go else 0.0
        self.robot.velocity = (s * self.d[0], s * self.d[1])
        self.space.step(self.scene.robot.dt)

    @property
    def touching(self) -> list[bool]:
        return list(self._touching)


class SceneWorldPhysics:
    """The `ScenePhysics` of one trial in a `SceneWorld`."""

    def __init__(self, scene: Scene, start_offset, speed) -> None:
        self.world = SceneWorld(scene, start_offset, speed)
        self.n = scene.n_obstacles
        self.dt = scene.robot.dt
        self.half_widths = [o.collision_half_width(scene.robot) for o in scene.obstacles]

    def positions(self):
        w = self.world
        return np.array([w.route_coordinate()]), np.array([[w.offset(i) for i in range(self.n)]])

    def across_offsets(self, obstacles):
        return {i: np.array([self.world.across_offset(i)]) for i in obstacles}

    def move(self, go, moving=None, speed=None):
        w = self.world
        moving = moving or {}
        start = [w.relative_position(i) for i in range(self.n)]
        for i, (v, _) in moving.items():
            w.set_lane_velocity(i, float(v[0][0]), float(v[1][0]))
        w.step(bool(go[0]), None if speed is None else float(speed[0]))
        touching = w.touching
        swept = []
        for i in range(self.n):
            end = w.relative_position(i)
            if i in moving:  # a quadratic path: the analytic test both engines share
                a = moving[i][1]
                bx, by = step_curvature(float(a[0][0]), float(a[1][0]), w.lanes[i], w.d, self.dt)
                (x0, y0), (x1, y1), hw = start[i], end, self.half_widths[i]
                # the batch engine's cheap necessary condition first (most steps are far)
                path = may_overlap_in_step_quadratic(
                    x1, y1, x1 - x0, y1 - y0, bx, by, hw
                ) and swept_overlap_quadratic(x0, x1, y0, y1, bx, by, hw)
                swept.append(touching[i] or bool(path))
            else:
                swept.append(touching[i] or w.swept_contact(i, start[i], end))
        return *self.positions(), np.array([touching]), np.array([swept])

    def keep(self, running) -> None:
        pass  # one trial: when it ends, the loop ends


def run_scene_world_trial(draws, rule: SceneRule, scene: Scene, on_step=None) -> SceneOutcomes:
    """Run the one trial of `draws` (a set of one trial) in the pymunk world."""
    physics = SceneWorldPhysics(scene, draws.start_offset[0], draws.speed[0])
    return run_scene_trials(draws, rule, physics, scene, on_step)


def run_scene_world_chunk(
    draws: SceneDraws, rule: SceneRule, scene: Scene, on_step=None
) -> SceneOutcomes:
    """Every trial of `draws`, one at a time in the pymunk world (the reference engine).

    Args:
        on_step: Called with each `SceneStep`, its `trials` indexing `draws` (as the batch
            engine's do), or None.
    """
    runs = []
    for j in range(draws.n_trials):
        observe = None if on_step is None else _in_the_set(on_step, j)
        runs.append(run_scene_world_trial(OneSceneTrial(draws, j), rule, scene, observe))
    return SceneOutcomes.concatenate(runs)


def _in_the_set(on_step, j: int):
    """`on_step` for trial j run alone: its steps' trial index 0 becomes j."""
    return lambda step: on_step(replace(step, trials=step.trials + j))
