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
import re
from dataclasses import dataclass, field, replace

from sim.model.scenario import MAX_STEPS
from sim.options import check_value

PIPELINES = ("injected", "difference", "kalman")  # estimator pipelines (SPEC section 11)
MAX_WINDOW = 500  # a difference pipeline's window, at most [steps] (earlier detections held)
Q_RANGE = (1e-12, 1e12)  # a Kalman axis's acceleration noise [m/s^2]
MIN_LANE_ANGLE = 5.0  # lanes within this of the route's direction are refused [deg]
AXES = ("along", "across")  # an obstacle's lane-frame axes, in order
MAX_OBSTACLES = 64  # obstacles in one scene, at most
MAX_EXTENT = 1e9  # |coordinate|, offset, distance and box half-width, at most [m]
MAX_SPEED = 1e9  # robot and obstacle speeds, at most [m/s]
MAX_RADIUS = 1e12  # conflict radius, at most [m] (the --radius option's bound)
SIGMA_RANGE = (1e-12, 1e12)  # a standard deviation of an axis with errors (the options')
REGIME_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,31}")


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


REGIME_VALUES = ("sigma_p", "sigma_v", "rho", "sigma_z", "q", "q_true")  # what a regime sets


@dataclass(frozen=True)
class Regime:
    """From step `from_step` on, the values of an obstacle that change (None: unchanged).

    Attributes:
        from_step: The first step of the regime (>= 1; the obstacle's own values hold
            before its first regime).
        name: The regime's name, as the residual logs and recordings write it.
        sigma_p, sigma_v, rho: Injected errors' (along, across) values.
        sigma_z, q, q_true: A pipeline's detection noise and acceleration noises.
    """

    from_step: int
    name: str
    sigma_p: tuple[float, float] | None = None
    sigma_v: tuple[float, float] | None = None
    rho: tuple[float, float] | None = None
    sigma_z: tuple[float, float] | None = None
    q: tuple[float, float] | None = None
    q_true: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        check_value("regime.from_step", self.from_step, kind=int, lo=1, hi=MAX_STEPS)
        object.__setattr__(self, "from_step", int(self.from_step))
        if not isinstance(self.name, str) or not REGIME_NAME.fullmatch(self.name):
            raise ValueError(
                f"regime.name: {self.name!r} is not a regime name (1 to 32 letters, digits, "
                "'.', '_' or '-', starting with a letter or digit)"
            )
        for key in REGIME_VALUES:
            value = getattr(self, key)
            if value is not None:
                lo, hi = (-1.0, 1.0) if key == "rho" else (0.0, SIGMA_RANGE[1])
                object.__setattr__(self, key, _pair(f"regime.{key}", value, lo=lo, hi=hi))
        if all(getattr(self, key) is None for key in REGIME_VALUES):
            raise ValueError(
                f"regime.name: regime '{self.name}' changes nothing (set one of "
                f"{', '.join(REGIME_VALUES)})"
            )


@dataclass(frozen=True)
class Common:
    """The robot's localisation error: a route-frame vector, AR(1) per axis (SPEC 11).

    Attributes:
        phi: AR(1) coefficient per step, in [0, 1).
        sigma: Stationary standard deviation of each route-frame component [m] (> 0).
    """

    phi: float = 0.0
    sigma: float = 0.1

    def __post_init__(self) -> None:
        _number(self, "common", "phi", lo=0.0, hi=1.0, hi_open=True)
        _number(self, "common", "sigma", lo=SIGMA_RANGE[0], hi=SIGMA_RANGE[1])


@dataclass(frozen=True)
class AxisValues:
    """The values of one obstacle in force at a step (one regime), per (along, across)."""

    regime: int  # 0: the obstacle's own values; j: its j-th regime
    name: str
    sigma_p: tuple[float, float]
    sigma_v: tuple[float, float]
    rho: tuple[float, float] | None
    sigma_z: tuple[float, float]
    q: tuple[float, float]
    q_true: tuple[float, float]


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
        pipeline: Its estimator pipeline (`PIPELINES`, SPEC section 11); "injected" takes
            the errors above, the others their detections' `sigma_z`.
        sigma_z: Detection noise standard deviations (along, across) of a pipeline [m]; an
            axis with 0 is exact.
        window: The difference pipeline's window m [steps].
        q: The Kalman filter's acceleration noise (along, across) [m/s^2]; also the truth's
            unless `q_true` sets another (a mismatched filter).
        q_true: The truth's acceleration noise (along, across), or None: `q`.
        regime: The name of the obstacle's own values (before its first `regimes`).
        regimes: Values that change from a step on, in step order.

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
    pipeline: str = "injected"
    sigma_z: tuple[float, float] = (0.0, 0.0)
    window: int = 5
    q: tuple[float, float] = (0.0, 0.0)
    q_true: tuple[float, float] | None = None
    regime: str = "base"
    regimes: tuple[Regime, ...] = ()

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
        if not isinstance(self.pipeline, str) or self.pipeline not in PIPELINES:
            raise ValueError(
                f"obstacle.pipeline: {self.pipeline!r} is not a pipeline; valid: "
                f"{', '.join(PIPELINES)}"
            )
        object.__setattr__(
            self, "sigma_z", _pair("obstacle.sigma_z", self.sigma_z, lo=0.0, hi=SIGMA_RANGE[1])
        )
        object.__setattr__(self, "q", _pair("obstacle.q", self.q, lo=0.0, hi=Q_RANGE[1]))
        if self.q_true is not None:
            q_true = _pair("obstacle.q_true", self.q_true, lo=0.0, hi=Q_RANGE[1])
            object.__setattr__(self, "q_true", q_true)
        check_value("obstacle.window", self.window, kind=int, lo=1, hi=MAX_WINDOW)
        object.__setattr__(self, "window", int(self.window))
        if not isinstance(self.regime, str) or not REGIME_NAME.fullmatch(self.regime):
            raise ValueError(
                f"obstacle.regime: {self.regime!r} is not a regime name (1 to 32 letters, "
                "digits, '.', '_' or '-', starting with a letter or digit)"
            )
        object.__setattr__(self, "regimes", tuple(self.regimes))
        self._check_regimes()
        for j in range(len(self.regimes) + 1):
            self._check_values(self._values(j), "obstacle" if j == 0 else f"obstacle.regime[{j}]")
        if self.rho is not None:
            rho = _pair("obstacle.rho", self.rho, lo=-1.0, hi=1.0)
            object.__setattr__(self, "rho", rho)
        if abs(unit_vector(self.heading)[1]) < math.sin(math.radians(MIN_LANE_ANGLE)):
            raise ValueError(
                f"obstacle.heading: {self.heading!r} deg lies within {MIN_LANE_ANGLE:g} deg of "
                "the route's direction (a lane must cross the route)"
            )

    def _check_regimes(self) -> None:
        """Regimes in increasing step order with distinct names, each setting only what
        its obstacle's pipeline has."""
        names, last = {self.regime}, 0
        for j, r in enumerate(self.regimes, start=1):
            where = f"obstacle.regime[{j}]"
            if not isinstance(r, Regime):
                raise ValueError(f"{where}: {r!r} is not a Regime")
            if r.from_step <= last:
                raise ValueError(
                    f"{where}.from_step: {r.from_step} is not after the step before it "
                    f"({last}); regimes are listed in increasing step order"
                )
            if r.name == self.regime:
                raise ValueError(
                    f"{where}.name: '{r.name}' is also the name of the obstacle's own values "
                    "(its regime, 'base' unless set)"
                )
            if r.name in names:
                raise ValueError(f"{where}.name: '{r.name}' names an earlier regime too")
            names.add(r.name)
            last = r.from_step
            wrong = (
                ("sigma_z", "q", "q_true")
                if self.pipeline == "injected"
                else ("sigma_p", "sigma_v", "rho")
            )
            for key in wrong:
                if getattr(r, key) is not None:
                    raise ValueError(
                        f"{where}.{key}: does not apply to the pipeline '{self.pipeline}'"
                    )
            if self.pipeline == "difference" and (r.q is not None or r.q_true is not None):
                key = "q" if r.q is not None else "q_true"
                raise ValueError(f"{where}.{key}: does not apply to the pipeline 'difference'")

    def _values(self, j: int) -> AxisValues:
        """The values in force in regime j (0: the obstacle's own)."""
        values = {
            "sigma_p": self.sigma_p, "sigma_v": self.sigma_v, "rho": self.rho,
            "sigma_z": self.sigma_z, "q": self.q, "q_true": self.q_true,
        }  # fmt: skip
        name = self.regime
        for r in self.regimes[:j]:
            name = r.name
            for key in REGIME_VALUES:
                if getattr(r, key) is not None:
                    values[key] = getattr(r, key)
        if values["q_true"] is None:
            values["q_true"] = values["q"]
        return AxisValues(regime=j, name=name, **values)

    def values_at(self, step: int) -> AxisValues:
        """The values in force at `step` (the last regime that has begun)."""
        j = 0
        for r in self.regimes:
            if r.from_step > step:
                break
            j += 1
        return self._values(j)

    @property
    def regime_values(self) -> tuple[AxisValues, ...]:
        """The values of every regime, the obstacle's own first."""
        return tuple(self._values(j) for j in range(len(self.regimes) + 1))

    def _check_values(self, values: AxisValues, where: str) -> None:
        """A regime's values as a whole: each axis exact or with errors, as in the first."""
        if self.pipeline == "injected":
            if where != "obstacle":
                for key in ("sigma_p", "sigma_v"):
                    if self.exact(1) != (getattr(values, key)[1] == 0.0):
                        raise ValueError(
                            f"{where}.{key}[1]: {getattr(values, key)[1]!r}: the across axis "
                            f"is {'exact' if self.exact(1) else 'noisy'} in the obstacle's own "
                            "values and stays so in every regime"
                        )
            self._check_axes(values.sigma_p, values.sigma_v, where)
            return
        sz = values.sigma_z
        if sz[0] == 0.0:
            raise ValueError(f"{where}.sigma_z[0]: 0.0: the along-lane axis needs errors (> 0)")
        for i in (0, 1):
            if 0.0 < sz[i] < SIGMA_RANGE[0]:
                raise ValueError(
                    f"{where}.sigma_z[{i}]: {sz[i]!r} is outside the valid range "
                    f"[{SIGMA_RANGE[0]:g}, {SIGMA_RANGE[1]:g}] (or 0: an exact axis)"
                )
        if where != "obstacle" and (sz[1] == 0.0) != (self.sigma_z[1] == 0.0):
            raise ValueError(
                f"{where}.sigma_z[1]: {sz[1]!r}: the across axis is "
                f"{'exact' if self.sigma_z[1] == 0.0 else 'noisy'} in the obstacle's own "
                "values and stays so in every regime"
            )
        if self.pipeline == "kalman":
            for i in (0, 1):
                if sz[i] > 0.0 and not Q_RANGE[0] <= values.q[i] <= Q_RANGE[1]:
                    raise ValueError(
                        f"{where}.q[{i}]: {values.q[i]!r} m/s^2: the Kalman filter of the "
                        f"{AXES[i]} axis needs an acceleration noise in "
                        f"[{Q_RANGE[0]:g}, {Q_RANGE[1]:g}]"
                    )
                for key in ("q", "q_true"):  # no filter runs on an exact axis
                    if sz[i] == 0.0 and getattr(values, key)[i] != 0.0:
                        raise ValueError(
                            f"{where}.{key}[{i}]: {getattr(values, key)[i]!r} m/s^2 on the "
                            f"{AXES[i]} axis, which is exact (sigma_z[{i}] = 0): no filter runs "
                            "and nothing accelerates there (set 0)"
                        )

    def _check_axes(self, sigma_p=None, sigma_v=None, where: str = "obstacle") -> None:
        """Each axis is exact (both deviations 0) or has two in SIGMA_RANGE; along has."""
        sigma_p = self.sigma_p if sigma_p is None else sigma_p
        sigma_v = self.sigma_v if sigma_v is None else sigma_v
        for i, axis in enumerate(AXES):
            p, v = sigma_p[i], sigma_v[i]
            if p == 0.0 and v == 0.0:
                if i == 0:
                    raise ValueError(
                        f"{where}.sigma_p[0]: 0.0: the along-lane axis needs errors (> 0)"
                    )
                continue
            for name, x in (("sigma_p", p), ("sigma_v", v)):
                if x == 0.0:
                    other = "sigma_v" if name == "sigma_p" else "sigma_p"
                    raise ValueError(
                        f"{where}.{name}[{i}]: 0.0 beside {other}[{i}] > 0: the {axis} axis "
                        "is exact (both 0) or has two positive standard deviations"
                    )
                if x < SIGMA_RANGE[0]:
                    raise ValueError(
                        f"{where}.{name}[{i}]: {x!r} is outside the valid range "
                        f"[{SIGMA_RANGE[0]:g}, {SIGMA_RANGE[1]:g}] (or 0: an exact axis)"
                    )

    @property
    def direction(self) -> tuple[float, float]:
        """The lane's unit vector in the route frame (cos h, sin h), exact at 90 degrees."""
        return unit_vector(self.heading)

    def exact(self, axis: int) -> bool:
        """Whether lane axis `axis` (0 along, 1 across) has no error."""
        if self.pipeline == "injected":
            return self.sigma_p[axis] == 0.0
        return self.sigma_z[axis] == 0.0

    @property
    def accelerates(self) -> bool:
        """Whether its truth moves with white-noise acceleration (a Kalman pipeline's)."""
        return self.pipeline == "kalman"

    def moving_axes(self) -> tuple[bool, bool]:
        """Per axis, whether the truth accelerates on it (a Kalman filter runs there)."""
        return tuple(self.accelerates and not self.exact(a) for a in (0, 1))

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
    common: Common | None = None  # the robot's localisation error, entering every obstacle

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name: {self.name!r} is not a scene name")
        if not isinstance(self.robot, Robot):
            raise ValueError(f"robot: {self.robot!r} is not a Robot")
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        n = len(self.obstacles)
        if not 1 <= n <= MAX_OBSTACLES:
            raise ValueError(f"obstacle: {n} obstacles; a scene has 1 to {MAX_OBSTACLES}")
        if self.common is not None and not isinstance(self.common, Common):
            raise ValueError(f"common: {self.common!r} is not a Common")
        length = self.robot.length
        for i, o in enumerate(self.obstacles, start=1):
            if not isinstance(o, Obstacle):
                raise ValueError(f"obstacle[{i}]: {o!r} is not an Obstacle")
            if not 0.0 < o.at < length:
                raise ValueError(
                    f"obstacle[{i}].at: {o.at!r} m is not strictly inside the route "
                    f"(0, {length:g}) m"
                )
            for j, r in enumerate(o.regimes, start=1):
                if r.from_step >= self.robot.max_steps:
                    raise ValueError(
                        f"obstacle[{i}].regime[{j}].from_step: {r.from_step} is not before "
                        f"robot.max_steps {self.robot.max_steps} (the regime would never begin)"
                    )
            if self.common is not None and o.pipeline == "kalman":
                raise ValueError(
                    f"obstacle[{i}].pipeline: 'kalman' with [common]: the Kalman filter's "
                    "exact reports under a common error are not implemented (use "
                    "'difference' or 'injected' with [common])"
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

    @property
    def has_pipelines(self) -> bool:
        """Whether anything of section 11 is in the scene (else it is section 10's)."""
        return self.common is not None or any(
            o.pipeline != "injected" or o.regimes for o in self.obstacles
        )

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


def lane_normal(lane):
    """The across-lane unit vector (to the lane's left) of a lane direction in the world."""
    return (-lane[1], lane[0])


def lane_velocity(along, across, lane):
    """A lane-frame velocity (along, across) in the world, (vx, vy) [m/s]."""
    normal = lane_normal(lane)
    return along * lane[0] + across * normal[0], along * lane[1] + across * normal[1]


def step_curvature(along, across, lane, d, dt):
    """A lane-frame acceleration's bend of a step's path in the route frame: (b_x, b_y) =
    a dt^2, the relative position being r0 + s (r1 - r0) + s (s - 1) / 2 b for s in [0, 1]
    (the robot does not accelerate) [m]."""
    ax, ay = lane_velocity(along, across, lane)
    bx, by = in_route_frame(ax, ay, d)
    return bx * (dt * dt), by * (dt * dt)


def in_route_frame(dx, dy, d):
    """A world vector (dx, dy) in the route frame: (along the route, to its left)."""
    return dx * d[0] + dy * d[1], dy * d[0] - dx * d[1]
