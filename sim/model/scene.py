"""Scenes: several obstacles whose lanes cross the robot's straight route (SPEC section 10).

A scene generalises the crossing scenario (section 4) without changing it: the scene
`crossing` (`CROSSING_SCENE`) is section 4 exactly. Geometry is held in the route frame:
the robot's route coordinate u runs along the route's direction (u = start . d at the
start), obstacle i's crossing is at u = c_i = u_start + at_i, and the obstacle's offset l
along its lane (negative before the crossing) places it at route-frame position
(c_i + l cos h_i, l sin h_i). Unit vectors at multiples of 90 degrees are exact.

The errors of each obstacle are held in its lane frame, per axis (along, across); each
axis is either exact (both standard deviations 0) or has two positive ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from sim.model.scenario import MAX_STEPS
from sim.options import check_value

MIN_LANE_ANGLE = 5.0  # lanes within this of the route's direction are refused [deg]
AXES = ("along", "across")  # an obstacle's lane-frame axes, in order
MAX_OBSTACLES = 64  # obstacles in one scene, at most
MAX_EXTENT = 1e9  # |coordinate|, offset, distance and box half-width, at most [m]
MAX_SPEED = 1e9  # robot and obstacle speeds, at most [m/s]
MAX_RADIUS = 1e12  # conflict radius, at most [m] (the --radius option's bound)
SIGMA_RANGE = (1e-12, 1e12)  # a standard deviation of an axis with errors (the options')


def unit_vector(degrees: float) -> tuple[float, float]:
    """(cos, sin) of an angle in degrees, exact at multiples of 90 degrees."""
    quarter, rest = divmod(float(degrees), 90.0)
    if rest == 0.0:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[int(quarter) % 4]
    a = math.radians(degrees)
    return math.cos(a), math.sin(a)


def _pair(where: str, value, *, lo=None, hi=None, ordered=False) -> tuple[float, float]:
    """A pair of finite numbers in [lo, hi] as floats; `ordered`: a range [min, max]."""
    if not (isinstance(value, tuple | list) and len(value) == 2):
        raise ValueError(f"{where}: {value!r} is not a pair of numbers")
    for i, x in enumerate(value):
        check_value(f"{where}[{i}]", x, lo=lo, hi=hi)
    if ordered and value[1] < value[0]:
        raise ValueError(f"{where}: {list(value)!r} is not a range [min, max] with min <= max")
    return float(value[0]), float(value[1])


def _number(owner, where: str, name: str, **rng) -> None:
    """Check `owner.name` (a finite number in the range) and hold it as a float."""
    value = getattr(owner, name)
    check_value(f"{where}.{name}", value, **rng)
    object.__setattr__(owner, name, float(value))


@dataclass(frozen=True)
class Robot:
    """The robot: a straight route from `start` to `goal`, driven at `speed` when it goes.

    Attributes:
        start, goal: Points of the route [m].
        speed: Speed when it goes [m/s].
        dt: Control step [s].
        max_steps: Steps before a timeout.
        radius: Conflict radius r [m].
        commit: Past a crossing by this, the robot no longer stops for it [m].
        w: Box half-width [m].
        goal_tolerance: The goal counts as reached within this [m].

    Raises:
        ValueError: a field that is not a finite number (max_steps: an integer) or outside
            its range, or a goal that is not beyond the start; the message starts with the
            key path (``robot.speed``). Numbers are held as floats.
    """

    start: tuple[float, float] = (-3.0, 0.0)
    goal: tuple[float, float] = (3.0, 0.0)
    speed: float = 1.0
    dt: float = 0.2
    max_steps: int = 150
    radius: float = 0.50
    commit: float = 0.30
    w: float = 0.15
    goal_tolerance: float = 1e-9

    def __post_init__(self) -> None:
        extent = dict(lo=-MAX_EXTENT, hi=MAX_EXTENT)
        object.__setattr__(self, "start", _pair("robot.start", self.start, **extent))
        object.__setattr__(self, "goal", _pair("robot.goal", self.goal, **extent))
        positive = dict(lo=0.0, lo_open=True)
        _number(self, "robot", "speed", **positive, hi=MAX_SPEED)
        _number(self, "robot", "dt", **positive)
        _number(self, "robot", "radius", **positive, hi=MAX_RADIUS)
        _number(self, "robot", "w", **positive, hi=MAX_EXTENT)
        _number(self, "robot", "commit", lo=0.0, hi=MAX_EXTENT)
        _number(self, "robot", "goal_tolerance", lo=0.0, hi=MAX_EXTENT)
        check_value("robot.max_steps", self.max_steps, kind=int, lo=1, hi=MAX_STEPS)
        object.__setattr__(self, "max_steps", int(self.max_steps))
        if not math.isfinite(self.speed * self.dt):
            raise ValueError(
                f"robot.dt: {self.dt!r} s at robot.speed {self.speed!r} m/s is not a finite "
                "step length"
            )
        if self.length <= self.goal_tolerance:
            raise ValueError(
                f"robot.goal: {list(self.goal)!r} is not beyond robot.start "
                f"{list(self.start)!r} (the route needs a length)"
            )

    @property
    def length(self) -> float:
        """The route's length [m]."""
        return math.hypot(self.goal[0] - self.start[0], self.goal[1] - self.start[1])

    @property
    def direction(self) -> tuple[float, float]:
        """Unit vector from start to goal (exact along the axes)."""
        dx, dy = self.goal[0] - self.start[0], self.goal[1] - self.start[1]
        if dy == 0.0:
            return (1.0 if dx > 0 else -1.0, 0.0)
        if dx == 0.0:
            return (0.0, 1.0 if dy > 0 else -1.0)
        n = math.hypot(dx, dy)
        return dx / n, dy / n

    @property
    def angle(self) -> float:
        """The route's direction in the world, counterclockwise from +x [deg]."""
        d = self.direction
        return math.degrees(math.atan2(d[1], d[0]))

    def route_coordinate(self, point) -> float:
        """u = point . d: a world point's coordinate along the route [m]."""
        d = self.direction
        return point[0] * d[0] + point[1] * d[1]

    @property
    def u_start(self) -> float:
        """The start's route coordinate [m]."""
        return self.route_coordinate(self.start)

    @property
    def u_goal(self) -> float:
        """The goal's route coordinate [m]."""
        return self.route_coordinate(self.goal)

    @property
    def step_length(self) -> float:
        """Distance covered in one step when it goes [m]."""
        return self.speed * self.dt


@dataclass(frozen=True)
class Obstacle:
    """One obstacle on a straight lane crossing the route.

    Attributes:
        at: Where its lane crosses the route: arc length from the robot's start [m].
        heading: Lane angle, counterclockwise from the route's direction [deg].
        start: Start offset along the lane ~ U[a, b] (negative: before the crossing) [m].
        speed: Speed ~ U[c, d] [m/s].
        w: Box half-width [m].
        sigma_p: Position error standard deviations (along, across) [m].
        sigma_v: Velocity error standard deviations (along, across) [m/s].
        rho: Position-velocity error correlations (along, across), or None: both from the
            condition's rho.

    Raises:
        ValueError: a field that is not a finite number (or pair of them) or outside its
            range, a range [min, max] with min > max, an axis with one standard deviation 0
            and the other not, an exact along axis, or a lane within MIN_LANE_ANGLE of the
            route's direction; the message starts with the key path (``obstacle.heading``).
    """

    at: float = 3.0
    heading: float = 90.0
    start: tuple[float, float] = (-4.0, -0.5)
    speed: tuple[float, float] = (0.5, 1.0)
    w: float = 0.15
    sigma_p: tuple[float, float] = (0.30, 0.0)
    sigma_v: tuple[float, float] = (0.20, 0.0)
    rho: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        _number(self, "obstacle", "at", lo=-MAX_EXTENT, hi=MAX_EXTENT)  # Scene: on the route
        _number(self, "obstacle", "heading", lo=-360.0, hi=360.0)
        _number(self, "obstacle", "w", lo=0.0, lo_open=True, hi=MAX_EXTENT)
        extent, speed = dict(lo=-MAX_EXTENT, hi=MAX_EXTENT), dict(lo=0.0, hi=MAX_SPEED)
        start = _pair("obstacle.start", self.start, **extent, ordered=True)
        object.__setattr__(self, "start", start)
        object.__setattr__(
            self, "speed", _pair("obstacle.speed", self.speed, **speed, ordered=True)
        )
        sp = _pair("obstacle.sigma_p", self.sigma_p, lo=0.0, hi=SIGMA_RANGE[1])
        sv = _pair("obstacle.sigma_v", self.sigma_v, lo=0.0, hi=SIGMA_RANGE[1])
        object.__setattr__(self, "sigma_p", sp)
        object.__setattr__(self, "sigma_v", sv)
        self._check_axes()
        if self.rho is not None:
            rho = _pair("obstacle.rho", self.rho, lo=-1.0, hi=1.0)
            object.__setattr__(self, "rho", rho)
        if abs(unit_vector(self.heading)[1]) < math.sin(math.radians(MIN_LANE_ANGLE)):
            raise ValueError(
                f"obstacle.heading: {self.heading!r} deg lies within {MIN_LANE_ANGLE:g} deg of "
                "the route's direction (a lane must cross the route)"
            )

    def _check_axes(self) -> None:
        """Each axis is exact (both deviations 0) or has two in SIGMA_RANGE; along has."""
        for i, axis in enumerate(AXES):
            p, v = self.sigma_p[i], self.sigma_v[i]
            if p == 0.0 and v == 0.0:
                if i == 0:
                    raise ValueError(
                        "obstacle.sigma_p[0]: 0.0: the along-lane axis needs errors (> 0)"
                    )
                continue
            for name, x in (("sigma_p", p), ("sigma_v", v)):
                if x == 0.0:
                    other = "sigma_v" if name == "sigma_p" else "sigma_p"
                    raise ValueError(
                        f"obstacle.{name}[{i}]: 0.0 beside {other}[{i}] > 0: the {axis} axis "
                        "is exact (both 0) or has two positive standard deviations"
                    )
                if x < SIGMA_RANGE[0]:
                    raise ValueError(
                        f"obstacle.{name}[{i}]: {x!r} is outside the valid range "
                        f"[{SIGMA_RANGE[0]:g}, {SIGMA_RANGE[1]:g}] (or 0: an exact axis)"
                    )

    @property
    def direction(self) -> tuple[float, float]:
        """The lane's unit vector in the route frame (cos h, sin h), exact at 90 degrees."""
        return unit_vector(self.heading)

    def exact(self, axis: int) -> bool:
        """Whether lane axis `axis` (0 along, 1 across) has no error."""
        return self.sigma_p[axis] == 0.0

    def rho_of(self, axis: int, rho: float) -> float:
        """The correlation of axis `axis` under the condition's `rho`."""
        return rho if self.rho is None else self.rho[axis]

    def collision_half_width(self, robot: Robot) -> float:
        """Half-width of the route-aligned collision square, w_robot + w [m]."""
        return robot.w + self.w


@dataclass(frozen=True)
class Scene:
    """A robot and its obstacles (SPEC section 10).

    Raises:
        ValueError: no obstacle (or too many), a crossing at or beyond the route's ends,
            or a conflict square that does not hold the collision region; the message
            starts with the key path (``obstacle[2].at``, obstacles counted from 1).
    """

    name: str = "crossing"
    robot: Robot = field(default_factory=Robot)
    obstacles: tuple[Obstacle, ...] = (Obstacle(),)
    source: str = "built-in"  # a built-in name's file or the user's path

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name: {self.name!r} is not a scene name")
        if not isinstance(self.robot, Robot):
            raise ValueError(f"robot: {self.robot!r} is not a Robot")
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        n = len(self.obstacles)
        if not 1 <= n <= MAX_OBSTACLES:
            raise ValueError(f"obstacle: {n} obstacles; a scene has 1 to {MAX_OBSTACLES}")
        length = self.robot.length
        for i, o in enumerate(self.obstacles, start=1):
            if not isinstance(o, Obstacle):
                raise ValueError(f"obstacle[{i}]: {o!r} is not an Obstacle")
            if not 0.0 < o.at < length:
                raise ValueError(
                    f"obstacle[{i}].at: {o.at!r} m is not strictly inside the route "
                    f"(0, {length:g}) m"
                )
            c, s = o.direction
            extent = o.collision_half_width(self.robot) * (abs(c) + abs(s))
            if extent > self.robot.radius:
                raise ValueError(
                    f"obstacle[{i}]: the conflict square of robot.radius "
                    f"{self.robot.radius:g} m does not hold the collision region: "
                    f"(robot.w + w)(|cos heading| + |sin heading|) = {extent:.4g} m at heading "
                    f"{o.heading:g} deg"
                )

    @property
    def n_obstacles(self) -> int:
        return len(self.obstacles)

    def crossing(self, i: int) -> float:
        """c_i: the route coordinate of obstacle i's crossing [m]."""
        return self.robot.u_start + self.obstacles[i].at

    def with_max_steps(self, max_steps: int) -> Scene:
        """The same scene with another step limit."""
        return replace(self, robot=replace(self.robot, max_steps=max_steps))


CROSSING_SCENE = Scene()  # SPEC section 4 as a scene


# World geometry, as both engines compute it (world coordinates, each body moving by
# p + v dt per component as pymunk integrates a kinematic body). Written once here so the
# batch engine's arrays and the pymunk world's floats take the same operations.


def rotate(v, d):
    """A route-frame vector v in the world, for the route direction d."""
    return (v[0] * d[0] - v[1] * d[1], v[0] * d[1] + v[1] * d[0])


def crossing_point(scene: Scene, i: int) -> tuple[float, float]:
    """Where obstacle i's lane crosses the route, in the world [m]."""
    start, d, at = scene.robot.start, scene.robot.direction, scene.obstacles[i].at
    return (start[0] + at * d[0], start[1] + at * d[1])


def lane_direction(scene: Scene, i: int) -> tuple[float, float]:
    """Obstacle i's direction of travel, in the world (exact for axis-aligned lanes)."""
    return rotate(scene.obstacles[i].direction, scene.robot.direction)


def route_coordinate(x, y, d):
    """u = (x, y) . d: a world point's coordinate along the route [m]."""
    return x * d[0] + y * d[1]


def lane_offset(x, y, point, lane):
    """A world point's offset along a lane from its crossing point [m]."""
    return (x - point[0]) * lane[0] + (y - point[1]) * lane[1]


def in_route_frame(dx, dy, d):
    """A world vector (dx, dy) in the route frame: (along the route, to its left)."""
    return dx * d[0] + dy * d[1], dy * d[0] - dx * d[1]
