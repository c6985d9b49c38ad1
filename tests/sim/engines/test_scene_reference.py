"""Scenes checked against a deliberately plain implementation of SPEC section 10.

`play` below is one scene trial, one step at a time, in Python floats: its own route and
lane geometry, error law, composed variances, Gaussian conflict risk (`scipy.special.ndtr`),
empirical and conformal calibration, combination of the per-obstacle risks, go rule, moves,
box and swept collision tests and bookkeeping. It imports nothing from the engines, the
planners or the estimators. From composim it takes only the randomness: each trial's world
and per-step normals (`SceneDraws`) and the calibration normals of each obstacle axis
(`calibration_normals`), so that on the engine's own draws it plays the very trials the
engine plays and must give the same outcomes, trial by trial and field by field. Played
instead on worlds and normals of its own (NumPy's default generator), it must give the
engine's collision, swept-collision and timeout rates and mean stop steps within 4 standard
errors of their difference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.special import ndtr

from sim.engines.scene_run import SceneModel, run_scene_batch
from sim.model.deployment import Condition
from sim.model.randomness import calibration_normals
from sim.model.scene import Obstacle, Robot, Scene
from sim.model.scene_draws import SceneDraws
from sim.model.scene_outcomes import SCENE_FIELDS, SceneOutcomes
from sim.model.scenefile import load_scene

N_SE = 4.0
SEED = 4242
N_CAL = 500

# A route that runs along neither axis, with a lane at an odd angle and one obstacle that
# sets its own correlations (and has across-lane errors).
ROTATED = Scene(
    name="rotated",
    robot=Robot(start=(0.0, -3.0), goal=(1.0, 2.0), max_steps=160),
    obstacles=(
        Obstacle(
            at=2.5, heading=90.0, start=(-4.0, -0.5), speed=(0.5, 1.0),
            sigma_p=(0.3, 0.12), sigma_v=(0.2, 0.08), rho=(0.8, -0.6),
        ),
        Obstacle(at=3.6, heading=-60.0, start=(-5.0, -1.0), speed=(0.6, 1.2), w=0.12),
    ),
)  # fmt: skip


def scene_named(name: str) -> Scene:
    if name == "rotated":
        return ROTATED
    if name == "two-lanes-short":  # a step limit that many trials reach: timeouts
        return load_scene("two-lanes").with_max_steps(40)
    return load_scene(name)


SCENES = (
    "crossing", "two-lanes", "diagonal", "crosswalk", "intersection", "platoon", "shallow",
    "rotated", "two-lanes-short",
)  # fmt: skip
# (rho, interface, alpha, combine): each scene runs every one on the same trials
CONDITIONS = (
    (0.9, "independence", 0.05, "product"),
    (-0.9, "oracle", 0.05, "union"),
    (0.6, "robust", 0.1, "max"),
    (-0.3, "budget:0.5", 0.05, "product"),
    (0.9, "empirical", 0.02, "union"),
    (-0.6, "conformal", 0.05, "max"),
    (-0.9, "independence", 0.2, "union"),
)


# ----------------------------------------------------------------------------- the plain loop


def unit(degrees: float) -> tuple[float, float]:
    """(cos, sin) of an angle, exact at multiples of 90 degrees."""
    if degrees % 90.0 == 0.0:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[int(degrees // 90.0) % 4]
    return math.cos(math.radians(degrees)), math.sin(math.radians(degrees))


@dataclass(frozen=True)
class Lane:
    """One obstacle's lane in the world and its error model."""

    point: tuple[float, float]  # where the lane crosses the route [m]
    direction: tuple[float, float]  # unit vector of travel, world frame
    crossing: float  # the crossing's coordinate along the route [m]
    w: float  # half-width of the collision square, robot's plus obstacle's [m]
    sigma_p: tuple[float, float]  # along, across [m]
    sigma_v: tuple[float, float]  # along, across [m/s]
    rho: tuple[float, float]


@dataclass(frozen=True)
class World:
    """A scene's route and lanes, as this file computes them."""

    start: tuple[float, float]
    d: tuple[float, float]  # the route's unit vector
    u_goal: float
    lanes: tuple[Lane, ...]


def world_of(scene: Scene, rho: float) -> World:
    r = scene.robot
    dx, dy = r.goal[0] - r.start[0], r.goal[1] - r.start[1]
    n = math.hypot(dx, dy)
    d = (dx / n, dy / n)
    u_start = r.start[0] * d[0] + r.start[1] * d[1]
    lanes = []
    for o in scene.obstacles:
        c, s = unit(o.heading)
        lane = (c * d[0] - s * d[1], c * d[1] + s * d[0])  # the lane angle turned by the route's
        point = (r.start[0] + o.at * d[0], r.start[1] + o.at * d[1])
        rhos = (rho, rho) if o.rho is None else o.rho
        lanes.append(Lane(point, lane, u_start + o.at, r.w + o.w, o.sigma_p, o.sigma_v, rhos))
    u_goal = r.goal[0] * d[0] + r.goal[1] * d[1]
    return World(r.start, d, u_goal, tuple(lanes))


def errors(sp: float, sv: float, rho: float, z1: float, z2: float) -> tuple[float, float]:
    """SPEC section 2 on one axis: e_p = sigma_p z1, e_v = sigma_v (rho z1 + s z2)."""
    return sp * z1, sv * (rho * z1 + math.sqrt(1.0 - rho * rho) * z2)


class Axis:
    """One lane axis with errors: its interface's risk factor P(|prediction| <= r)."""

    def __init__(self, interface: str, sp: float, sv: float, rho: float, cal_key, seed: int):
        self.name, self.sp, self.sv, self.rho = interface, sp, sv, rho
        self.cal = None
        if interface in ("empirical", "conformal"):
            z = calibration_normals(seed, N_CAL, cal_key)
            self.cal = np.array([errors(sp, sv, rho, a, b) for a, b in z.tolist()])
            c = np.cov(self.cal, rowvar=False, ddof=1)
            self.cov = (float(c[0, 0]), float(c[1, 1]), float(c[0, 1]))

    def variance(self, h: float) -> float:
        sp, sv, name = self.sp, self.sv, self.name
        if name == "independence":
            return sp * sp + h * h * sv * sv
        if name == "oracle":
            return sp * sp + h * h * sv * sv + 2.0 * h * self.rho * sp * sv
        if name == "robust":
            return (sp + abs(h) * sv) ** 2
        if name.startswith("budget:"):
            return sp * sp + h * h * sv * sv + 2.0 * abs(h) * float(name[7:]) * sp * sv
        if name == "empirical":
            c_pp, c_vv, c_pv = self.cov
            return max(c_pp + h * h * c_vv + 2.0 * h * c_pv, 0.0)
        raise AssertionError(name)

    def risk(self, mean: float, h: float, r: float) -> float:
        if self.name == "conformal":  # the empirical law of the composed calibration errors
            e = self.cal[:, 0] + h * self.cal[:, 1]
            return float(np.count_nonzero(np.abs(mean - e) <= r)) / e.size
        s = math.sqrt(self.variance(h))
        return float(ndtr((r - mean) / s) - ndtr((-r - mean) / s))


def combined(q: list[float], combine: str) -> float:
    if len(q) == 1:
        return q[0]
    if combine == "product":
        clear = 1.0
        for qi in q:
            clear *= 1.0 - qi
        return 1.0 - clear
    if combine == "union":
        return min(1.0, sum(q))
    if combine == "max":
        return max(q)
    raise AssertionError(combine)


def touches(x0: float, x1: float, y0: float, y1: float, w: float) -> bool:
    """Whether (x, y), moving linearly from (x0, y0) to (x1, y1), is ever in |x|, |y| <= w.

    max(|x(s)|, |y(s)|) is convex and piecewise linear in s: its least value on [0, 1] is
    at an end or where x = 0, y = 0 or |x| = |y|.
    """
    if max(abs(x0), abs(y0)) <= w or max(abs(x1), abs(y1)) <= w:
        return True
    dx, dy = x1 - x0, y1 - y0
    ss = []
    for num, den in ((-x0, dx), (-y0, dy), (y0 - x0, dx - dy), (-(x0 + y0), dx + dy)):
        if den != 0.0 and 0.0 < num / den < 1.0:
            ss.append(num / den)
    return any(max(abs(x0 + dx * s), abs(y0 + dy * s)) <= w for s in ss)


def relative(world: World, ox: float, oy: float, rx: float, ry: float) -> tuple[float, float]:
    """The obstacle's position relative to the robot: (along the route, to its left)."""
    d, dx, dy = world.d, ox - rx, oy - ry
    return dx * d[0] + dy * d[1], dy * d[0] - dx * d[1]


@dataclass
class Played:
    collided: bool = False
    swept_collided: bool = False
    first_collision_step: int = -1
    stop_steps: int = 0
    steps: int = 0
    timed_out: bool = True
    first_obstacle: int = -1
    obstacle_collided: list | None = None
    obstacle_swept: list | None = None
    go_risk_sum: float = 0.0
    go_decisions: int = 0


def play(scene, world, axes, alpha, combine, l0, v, normals) -> Played:
    """One trial of SPEC section 10. `axes[i]` is obstacle i's (along, across) `Axis`
    (across None: an exact axis); `normals(i, axis, k)` gives step k's (z1, z2)."""
    robot, n_obs = scene.robot, len(world.lanes)
    out = Played(obstacle_collided=[False] * n_obs, obstacle_swept=[False] * n_obs)
    d, r = world.d, robot.radius
    rx, ry = world.start
    rstep = (robot.speed * d[0] * robot.dt, robot.speed * d[1] * robot.dt)
    ox = [lane.point[0] + l0[i] * lane.direction[0] for i, lane in enumerate(world.lanes)]
    oy = [lane.point[1] + l0[i] * lane.direction[1] for i, lane in enumerate(world.lanes)]
    ostep = [
        (v[i] * lane.direction[0] * robot.dt, v[i] * lane.direction[1] * robot.dt)
        for i, lane in enumerate(world.lanes)
    ]
    for k in range(robot.max_steps):
        u = rx * d[0] + ry * d[1]
        q, all_committed = [], True
        q = []  # the risks of the crossings not yet committed
        for i, lane in enumerate(world.lanes):
            if u > lane.crossing + robot.commit:
                continue
            along, across = axes[i]
            offset = (ox[i] - lane.point[0]) * lane.direction[0] + (
                oy[i] - lane.point[1]
            ) * lane.direction[1]
            e_p, e_v = errors(lane.sigma_p[0], lane.sigma_v[0], lane.rho[0], *normals(i, 0, k))
            tau = max(0.0, lane.crossing - u) / robot.speed
            qi = along.risk((offset + e_p) + tau * (v[i] + e_v), tau, r)
            if across is not None:
                e_pc, e_vc = errors(
                    lane.sigma_p[1], lane.sigma_v[1], lane.rho[1], *normals(i, 1, k)
                )
                qi *= across.risk(e_pc + tau * e_vc, tau, r)
            q.append(qi)
        all_committed = not q
        risk = 0.0 if all_committed else combined(q, combine)
        go = all_committed or risk < alpha
        out.stop_steps += not go
        if go and not all_committed:
            out.go_risk_sum += risk
            out.go_decisions += 1
        rx1, ry1 = (rx + rstep[0], ry + rstep[1]) if go else (rx, ry)
        first_hit = -1
        for i, lane in enumerate(world.lanes):
            x0, y0 = relative(world, ox[i], oy[i], rx, ry)
            ox[i], oy[i] = ox[i] + ostep[i][0], oy[i] + ostep[i][1]
            x1, y1 = relative(world, ox[i], oy[i], rx1, ry1)
            if abs(x1) <= lane.w and abs(y1) <= lane.w:
                out.obstacle_collided[i] = True
                first_hit = i if first_hit < 0 else first_hit
            w = lane.w
            near = abs(x1) <= w + abs(x1 - x0) and abs(y1) <= w + abs(y1 - y0)  # else no touch
            if near and touches(x0, x1, y0, y1, w):
                out.obstacle_swept[i] = out.swept_collided = True
        if first_hit >= 0 and not out.collided:
            out.collided, out.first_collision_step, out.first_obstacle = True, k, first_hit
        rx, ry = rx1, ry1
        if rx * d[0] + ry * d[1] >= world.u_goal - robot.goal_tolerance:
            out.steps, out.timed_out = k + 1, False
            return out
    out.steps = robot.max_steps
    return out


def play_all(scene, condition, seed, l0, v, normals_of) -> SceneOutcomes:
    """Every trial, one `play` each; `normals_of(j)` is trial j's `normals`."""
    rho, interface, alpha, combine = condition
    world = world_of(scene, rho)
    axes = []
    for i, lane in enumerate(world.lanes):
        pair = []
        for a in (0, 1):
            if lane.sigma_p[a] == 0.0:
                pair.append(None)
                continue
            key = () if (i, a) == (0, 0) else (i, a)
            sp, sv, r = lane.sigma_p[a], lane.sigma_v[a], lane.rho[a]
            pair.append(Axis(interface, sp, sv, r, key, seed))
        axes.append(tuple(pair))
    rows = [
        play(scene, world, axes, alpha, combine, l0[j], v[j], normals_of(j)) for j in range(len(l0))
    ]
    types = {
        "collided": bool, "swept_collided": bool, "timed_out": bool, "go_risk_sum": float,
        "obstacle_collided": bool, "obstacle_swept": bool,
    }  # fmt: skip
    return SceneOutcomes(
        **{
            k: np.array([getattr(row, k) for row in rows], dtype=types.get(k, np.int32))
            for k in SCENE_FIELDS
        }
    )


def engine(scene, condition, trials, seed) -> SceneOutcomes:
    rho, interface, alpha, combine = condition
    model = SceneModel(seed=seed, n_cal=N_CAL)
    (out,) = run_scene_batch([(Condition(rho, interface, alpha), combine)], trials, scene, model)
    return out


# ----------------------------------------------------------------------------- the checks

SHARED_TRIALS = {"crosswalk": 100, "intersection": 180}  # else 300


@pytest.mark.parametrize("name", SCENES)
def test_plain_loop_gives_the_engine_outcomes_trial_by_trial(name):
    """On the engine's own worlds and normals, every outcome of the plain loop equals the
    batch engine's for every trial: collisions (discrete, swept, per obstacle, the first
    step and obstacle), stop steps, steps, timeouts, and the go decisions with the sum of
    their combined risks (the one float outcome, equal within rounding)."""
    scene = scene_named(name)
    steps, trials = scene.robot.max_steps, SHARED_TRIALS.get(name, 300)
    draws = SceneDraws(SEED, 0, trials, scene)
    z = []  # z[i][a]: (trials, steps, 2) normals of obstacle i's axis a, as lists
    for i, o in enumerate(scene.obstacles):
        along = (
            np.stack([draws.along(i, k) for k in range(steps)], axis=1).transpose(2, 1, 0).tolist()
        )
        across = None
        if not o.exact(1):
            across = (
                np.stack([draws.across(i, k) for k in range(steps)], axis=1)
                .transpose(2, 1, 0)
                .tolist()
            )
        z.append((along, across))
    l0, v = draws.start_offset.tolist(), draws.speed.tolist()
    draws.release()

    def normals_of(j):
        return lambda i, a, k: z[i][a][j][k]

    seen = {"collided": 0, "swept-only": 0, "stopped": 0, "later obstacle hit": 0}
    for condition in CONDITIONS:
        mine = play_all(scene, condition, SEED, l0, v, normals_of)
        theirs = engine(scene, condition, trials, SEED)
        for field in SCENE_FIELDS:
            a, b = getattr(mine, field), getattr(theirs, field)
            if field == "go_risk_sum":
                differ = np.flatnonzero(~np.isclose(a, b, rtol=1e-9, atol=1e-12))
            else:
                differ = np.flatnonzero(np.any((a != b).reshape(len(a), -1), axis=1))
            where = [(int(j), a[j].tolist(), b[j].tolist()) for j in differ[:3]]
            assert differ.size == 0, (name, condition, field, "trial, plain, engine:", where)
        seen["collided"] += int(theirs.collided.sum())
        seen["swept-only"] += int((theirs.swept_collided & ~theirs.collided).sum())
        seen["stopped"] += int((theirs.stop_steps > 0).sum())
        seen["later obstacle hit"] += int((theirs.first_obstacle > 0).sum())
        if name == "two-lanes-short":
            assert theirs.timed_out.any() and not theirs.timed_out.all(), condition
    # what the comparison exercised on this scene
    assert seen["collided"] > 0 and seen["stopped"] > 0, seen
    if scene.n_obstacles > 1 and name not in ("platoon", "two-lanes-short"):
        assert seen["later obstacle hit"] > 0, seen


# Worlds of its own: (scene, condition, plain-loop trials, engine trials). Step limits near
# the mean number of steps make timeouts common, so their rate is compared too.
OWN = {
    "diagonal": (
        load_scene("diagonal").with_max_steps(40), (0.9, "independence", 0.1, "product"),
        2000, 30_000,
    ),
    "crosswalk": (
        load_scene("crosswalk").with_max_steps(62), (0.9, "independence", 0.4, "union"),
        600, 12_000,
    ),
}  # fmt: skip


def own_draws(scene: Scene, trials: int, rng: np.random.Generator):
    """Start offsets, speeds and per-step normals of every obstacle axis, from `rng`."""
    steps = scene.robot.max_steps
    l0 = np.column_stack([rng.uniform(*o.start, trials) for o in scene.obstacles]).tolist()
    v = np.column_stack([rng.uniform(*o.speed, trials) for o in scene.obstacles]).tolist()
    z = [[rng.standard_normal((trials, steps, 2)).tolist() for _ in (0, 1)] for _ in l0[0]]
    return l0, v, lambda j: lambda i, a, k: z[i][a][j][k]


@pytest.mark.parametrize("name", list(OWN))
def test_plain_loop_on_its_own_worlds_gives_the_engine_rates(name):
    """On worlds and normals of its own, the plain loop's collision, swept-collision and
    timeout rates match the engine's within 4 SE of the difference of two independent
    binomial estimates, sqrt(p (1 - p) (1/n1 + 1/n2)) (p pooled), and its mean stop steps
    within 4 SE of theirs, sqrt(s1^2/n1 + s2^2/n2). This checks the engine's own worlds and
    normals (their laws, their independence across steps, obstacles and axes), which the
    trial-by-trial test takes as given."""
    scene, condition, n1, n2 = OWN[name]
    l0, v, normals_of = own_draws(scene, n1, np.random.default_rng([SEED, 7]))
    mine = play_all(scene, condition, SEED, l0, v, normals_of)
    theirs = engine(scene, condition, n2, SEED + 1)
    for flag in ("collided", "swept_collided", "timed_out"):
        a, b = getattr(mine, flag), getattr(theirs, flag)
        pooled = (a.sum() + b.sum()) / (n1 + n2)
        se = math.sqrt(max(pooled * (1 - pooled), 1.0 / (n1 + n2)) * (1 / n1 + 1 / n2))
        assert abs(a.mean() - b.mean()) <= N_SE * se, (name, flag, a.mean(), b.mean(), se)
        assert b.sum() > 0 and a.sum() > 0, (name, flag)  # a rate that can be compared
    a, b = mine.stop_steps, theirs.stop_steps
    se = math.sqrt(a.var(ddof=1) / n1 + b.var(ddof=1) / n2)
    assert abs(a.mean() - b.mean()) <= N_SE * se, (name, a.mean(), b.mean(), se)
