"""The closed loop checked against a deliberately plain implementation of SPEC section 4.

`play` below is one trial, one step at a time, in Python floats, with its own error law,
composed variances, conflict risk, go rule, moves, collision tests and bookkeeping: it
imports nothing from the engines, the planner or the estimators. From composim it takes only
the randomness (`sim.model.randomness`: each trial's world and per-step normals, and the
calibration normals), so it plays the very trials the engine plays and must give the same
outcomes trial by trial. Played instead on worlds of its own (NumPy's default generator),
it must give the engine's collision rates and mean stop steps within 4 standard errors of
their difference. The parameter points are none of the paper's.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest

from sim.engines import EngineModel, run_batch
from sim.model.deployment import Condition
from sim.model.outcomes import TrialOutcomes
from sim.model.randomness import TrialDraws, calibration_normals
from sim.model.scenario import CrossingScenario

N_SE = 4.0
SEED = 8675309


@dataclass(frozen=True)
class Point:
    """A parameter point of the closed loop: errors, planner and world."""

    sigma_p: float  # [m]
    sigma_v: float  # [m/s]
    rho: float
    alpha: float
    radius: float  # conflict radius [m]
    interfaces: tuple[str, ...]
    world: CrossingScenario
    n_cal: int = 400


POINTS = {
    # wide position error, weak velocity error, a 0.25 s step, a smaller box
    "wide-position": Point(
        0.5,
        0.1,
        -0.5,
        0.2,
        0.7,
        ("independence", "empirical", "robust"),
        CrossingScenario(
            dt=0.25,
            collision_half_width=0.2,
            commit_x=0.2,
            obstacle_y_min=-3.0,
            obstacle_y_max=-0.5,
            obstacle_speed_min=0.3,
            obstacle_speed_max=0.8,
            max_steps=80,
        ),
    ),
    # a fast robot, strong positive dependence, a short timeout
    "fast-robot": Point(
        0.2,
        0.35,
        0.7,
        0.1,
        0.4,
        ("oracle", "budget:0.3", "conformal"),
        CrossingScenario(speed=1.5, collision_half_width=0.35, max_steps=45),
    ),
    # fast obstacles that jump over the box within a step: swept-only collisions
    "fast-obstacle": Point(
        0.3,
        0.2,
        -0.8,
        0.1,
        0.5,
        ("independence", "oracle"),
        CrossingScenario(obstacle_y_min=-16.0, obstacle_speed_min=2.0, obstacle_speed_max=5.0),
    ),
}


# ----------------------------------------------------------------------------- the plain loop


def errors(p: Point, z1: float, z2: float) -> tuple[float, float]:
    """SPEC section 2: e_p = sigma_p z1, e_v = sigma_v (rho z1 + sqrt(1 - rho^2) z2)."""
    return p.sigma_p * z1, p.sigma_v * (p.rho * z1 + math.sqrt(1.0 - p.rho * p.rho) * z2)


@dataclass(frozen=True)
class Calibration:
    """The n_cal calibration errors behind the empirical and conformal interfaces."""

    errors: np.ndarray  # (n_cal, 2): (e_p, e_v)
    covariance: tuple[float, float, float]  # C_pp, C_vv, C_pv (ddof = 1)


def calibration_set(p: Point, seed: int) -> Calibration:
    z = calibration_normals(seed, p.n_cal)
    e = np.array([errors(p, a, b) for a, b in z])
    c = np.cov(e, rowvar=False, ddof=1)
    return Calibration(e, (float(c[0, 0]), float(c[1, 1]), float(c[0, 1])))


def variance(name: str, tau: float, p: Point, cal: Calibration | None) -> float:
    """The composed variance each interface predicts at horizon tau (SPEC section 2)."""
    sp, sv = p.sigma_p, p.sigma_v
    if name == "independence":
        return sp * sp + tau * tau * sv * sv
    if name == "oracle":
        return sp * sp + tau * tau * sv * sv + 2 * tau * p.rho * sp * sv
    if name == "robust":
        return (sp + abs(tau) * sv) ** 2
    if name.startswith("budget:"):
        return sp * sp + tau * tau * sv * sv + 2 * abs(tau) * float(name[7:]) * sp * sv
    if name == "empirical":
        c_pp, c_vv, c_pv = cal.covariance
        return c_pp + tau * tau * c_vv + 2 * tau * c_pv
    raise AssertionError(name)


def phi(u: float) -> float:
    return 0.5 * math.erfc(-u / math.sqrt(2.0))


def risk(name: str, mean: float, tau: float, p: Point, cal: Calibration | None) -> float:
    """q = P(|Y| <= r) for the interface's law of the obstacle at the crossing."""
    r = p.radius
    if name == "conformal":  # the empirical law of the composed calibration errors
        e = cal.errors[:, 0] + tau * cal.errors[:, 1]
        return float(np.mean(np.abs(mean - e) <= r))
    s = math.sqrt(variance(name, tau, p, cal))
    return phi((r - mean) / s) - phi((-r - mean) / s)


def touches(x0: float, x1: float, y0: float, y1: float, w: float) -> bool:
    """Whether (x, y), moving linearly from (x0, y0) to (x1, y1), is ever in |x|, |y| <= w.

    max(|x(s)|, |y(s)|) is convex and piecewise linear in s: its least value on [0, 1] is
    at an end or where x = 0, y = 0 or |x| = |y|.
    """
    dx, dy = x1 - x0, y1 - y0
    candidates = [0.0, 1.0]
    for num, den in ((-x0, dx), (-y0, dy), (y0 - x0, dx - dy), (-(x0 + y0), dx + dy)):
        if den != 0.0 and 0.0 <= num / den <= 1.0:
            candidates.append(num / den)
    return min(max(abs(x0 + dx * s), abs(y0 + dy * s)) for s in candidates) <= w


def play(name: str, p: Point, y0: float, v: float, normals, cal: Calibration | None) -> tuple:
    """One trial of SPEC section 4; `normals(k)` gives step k's (z1, z2).

    Returns:
        (collided, swept_collided, first_collision_step, stop_steps, steps, timed_out).
    """
    world = p.world
    w = world.collision_half_width
    x, y = world.robot_start_x, y0
    collided, swept, first, stops = False, False, -1, 0
    for k in range(world.max_steps):
        e_p, e_v = errors(p, *normals(k))  # 1. fresh errors each step
        y_hat, v_hat = y + e_p, v + e_v
        tau = max(0.0, -x) / world.speed  # 2.
        mean = y_hat + tau * v_hat  # 3.
        q = risk(name, mean, tau, p, cal)  # 4.
        go = x > world.commit_x or q < p.alpha  # 5.
        x_after = x + world.speed * world.dt if go else x  # 6.
        y_after = y + v * world.dt
        if abs(x_after) <= w and abs(y_after) <= w:
            if not collided:
                first = k
            collided = True
        swept = swept or touches(x, x_after, y, y_after, w)
        stops += not go
        x, y = x_after, y_after
        if x >= world.goal_x - world.goal_tolerance:  # 7.
            return collided, swept, first, stops, k + 1, False
    return collided, swept, first, stops, world.max_steps, True


def play_all(name: str, p: Point, y0, v, normals_of, cal) -> TrialOutcomes:
    """Every trial, one `play` each; `normals_of(j)` is trial j's `normals`."""
    rows = [play(name, p, y0[j], v[j], normals_of(j), cal) for j in range(len(y0))]
    columns = list(zip(*rows, strict=True))
    types = (bool, bool, np.int32, np.int32, np.int32, bool)
    return TrialOutcomes(*(np.array(c, dtype=t) for c, t in zip(columns, types, strict=True)))


# ----------------------------------------------------------------------------- the checks


def engine(p: Point, trials: int, seed: int) -> list[TrialOutcomes]:
    conditions = [Condition(p.rho, name, p.alpha) for name in p.interfaces]
    model = EngineModel(
        seed=seed, sigma_p=p.sigma_p, sigma_v=p.sigma_v, radius=p.radius, n_cal=p.n_cal,
        scenario=p.world,
    )  # fmt: skip
    return run_batch(conditions, trials, model=model)


@pytest.mark.parametrize("point", list(POINTS))
def test_plain_loop_gives_the_engine_outcomes_trial_by_trial(point):
    """On the engine's own worlds and normals, the plain loop's outcomes equal the batch
    engine's for every trial and every field (collisions, first step, stops, timeouts)."""
    p, trials = POINTS[point], 1200
    draws = TrialDraws(SEED, 0, trials, p.world)
    z = np.stack([draws.normals(k) for k in range(p.world.max_steps)])  # (steps, 2, trials)
    y0, v = draws.obstacle_y0.tolist(), draws.obstacle_speed.tolist()
    cal = calibration_set(p, SEED)
    seen = {"collided": 0, "swept-only": 0, "stopped": 0, "timed out": 0}
    for name, o in zip(p.interfaces, engine(p, trials, SEED), strict=True):
        mine = play_all(name, p, y0, v, lambda j: lambda k, j=j: z[k, :, j].tolist(), cal)
        for field in ("collided", "swept_collided", "first_collision_step", "stop_steps"):
            differ = np.flatnonzero(getattr(mine, field) != getattr(o, field))
            assert differ.size == 0, (point, name, field, differ[:5])
        assert np.array_equal(mine.steps, o.steps) and np.array_equal(mine.timed_out, o.timed_out)
        seen["collided"] += int(o.collided.sum())
        seen["swept-only"] += int((o.swept_collided & ~o.collided).sum())
        seen["stopped"] += int((o.stop_steps > 0).sum())
        seen["timed out"] += int(o.timed_out.sum())
    # what the comparison exercised at this point
    assert seen["collided"] > 0 and seen["stopped"] > 0, seen
    if point == "fast-obstacle":
        assert seen["swept-only"] > 0, seen
    if point == "fast-robot":
        assert seen["timed out"] > 0, seen


OWN_TRIALS = 3000  # plain-loop trials on its own worlds
ENGINE_TRIALS = 30_000


@pytest.mark.parametrize("point", ["wide-position", "fast-obstacle"])
def test_plain_loop_on_its_own_worlds_gives_the_engine_rates(point):
    """On worlds and normals of its own, the plain loop's collision and swept-collision rates
    and mean stop steps match the engine's within 4 SE of the difference of two independent
    estimates: sqrt(p (1 - p) (1/n1 + 1/n2)) for a rate (p pooled), sqrt(s1^2/n1 + s2^2/n2)
    for a mean. This checks the engine's worlds and normals too (their laws, their
    independence across steps), which the trial-by-trial test takes as given."""
    p = POINTS[point]
    p = dataclasses.replace(p, interfaces=p.interfaces[:1])  # no calibration set
    name = p.interfaces[0]
    world = p.world
    rng = np.random.default_rng([SEED, 1])
    y0 = rng.uniform(world.obstacle_y_min, world.obstacle_y_max, OWN_TRIALS).tolist()
    v = rng.uniform(world.obstacle_speed_min, world.obstacle_speed_max, OWN_TRIALS).tolist()
    z = rng.standard_normal((OWN_TRIALS, world.max_steps, 2)).tolist()
    mine = play_all(name, p, y0, v, lambda j: lambda k, j=j: z[j][k], None)
    (theirs,) = engine(p, ENGINE_TRIALS, SEED)
    n1, n2 = OWN_TRIALS, ENGINE_TRIALS
    for flag in ("collided", "swept_collided"):
        a, b = getattr(mine, flag), getattr(theirs, flag)
        pooled = (a.sum() + b.sum()) / (n1 + n2)
        se = math.sqrt(max(pooled * (1 - pooled), 1.0 / (n1 + n2)) * (1 / n1 + 1 / n2))
        assert abs(a.mean() - b.mean()) <= N_SE * se, (flag, a.mean(), b.mean(), se)
        assert b.sum() > 0  # a rate that can be compared
    a, b = mine.stop_steps, theirs.stop_steps
    se = math.sqrt(a.var(ddof=1) / n1 + b.var(ddof=1) / n2)
    assert abs(a.mean() - b.mean()) <= N_SE * se, (a.mean(), b.mean(), se)
    assert b.std() > 0
