"""The pymunk crossing world and the exact swept collision test.

Swept collision: the relative position (x_robot, y_obstacle) moves linearly during a step;
it collides if it lies in the box |x| <= w, |y| <= w at any instant of the step. Two
implementations decide it, NumPy's `swept_overlap` (the batch engine) and pymunk's segment
query (the world); both are checked here against exact rational arithmetic.
"""

import dataclasses
import itertools
import math
from fractions import Fraction

import numpy as np
import pymunk
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.engines import EngineModel, run_batch, run_world_batch
from sim.engines.world import CrossingWorld
from sim.experiments.trial import TrialConfig, replay_trial
from sim.model.collision import may_overlap_in_step, swept_overlap
from sim.model.deployment import Condition
from sim.model.randomness import TrialDraws, calibration_normals
from sim.model.scenario import PAPER_SCENARIO

W = PAPER_SCENARIO.collision_half_width  # 0.30 m
TIE = 1e-15  # [m] a path this close to the box's boundary is a tie that rounding decides
MODEL = dict(sigma_p=0.30, sigma_v=0.20, radius=0.50, n_cal=1000)
# Obstacles fast enough to jump over the box within a step: many swept-only collisions.
FAST = dataclasses.replace(
    PAPER_SCENARIO,
    obstacle_speed_min=2.0,
    obstacle_speed_max=5.0,
    obstacle_y_min=-16.0,
    obstacle_y_max=-0.5,
)
WORLD = CrossingWorld(PAPER_SCENARIO, -1.0, 0.5)


def swept(x0, x1, y0, y1, w=W) -> bool:
    """NumPy's swept test (the batch engine's)."""
    return bool(swept_overlap(np.array([x0]), np.array([x1]), np.array([y0]), np.array([y1]), w)[0])


def swept_pymunk(x0, x1, y0, y1) -> bool:
    """The world's swept test: pymunk's query of the relative motion (obstacle minus robot)."""
    return WORLD.swept_contact(pymunk.Vec2d(-x0, y0), pymunk.Vec2d(-x1, y1))


def exact_gap(x0, x1, y0, y1, w=W) -> Fraction:
    """min over the step of max(|x|, |y|), minus w, in exact rational arithmetic.

    The path collides iff the gap is <= 0. max(|x(s)|, |y(s)|) is convex and piecewise
    linear in s, so its minimum on [0, 1] is at an end or where x = 0, y = 0 or |x| = |y|.
    """
    a, b, c, d = map(Fraction, (x0, x1, y0, y1))
    dx, dy = b - a, d - c
    candidates = {Fraction(0), Fraction(1)}
    for num, den in ((-a, dx), (-c, dy), (c - a, dx - dy), (-(a + c), dx + dy)):
        if den != 0 and 0 <= num / den <= 1:
            candidates.add(num / den)
    return min(max(abs(a + dx * s), abs(c + dy * s)) for s in candidates) - Fraction(w)


# ----------------------------------------------------------------------------- swept test

BOTH = pytest.mark.parametrize("test", [swept, swept_pymunk], ids=["numpy", "pymunk"])


@BOTH
def test_corner_clip_is_caught_by_the_swept_test_only(test):
    """Robot -0.4 -> -0.2, obstacle 0.15 -> 0.35: inside for s in [0.5, 0.75], outside at both ends.

    x is inside for s >= 0.5 and y for s <= 0.75, so the path clips the box's corner, while
    neither the start (-0.4, 0.15) nor the end (-0.2, 0.35) is inside: the discrete test misses.
    """
    assert not PAPER_SCENARIO.overlaps(-0.2, 0.35) and not PAPER_SCENARIO.overlaps(-0.4, 0.15)
    assert test(-0.4, -0.2, 0.15, 0.35)


@BOTH
def test_tunnelling_through_the_box_is_caught(test):
    """A step long enough to jump over the box (x -0.5 -> 0.5 at y = 0) still collides."""
    assert test(-0.5, 0.5, 0.0, 0.0)


@BOTH
@pytest.mark.parametrize(
    ("x0", "x1", "y0", "y1"),
    [
        (-0.4, -0.2, 0.25, 0.45),  # passes the corner on the far side: y leaves before x enters
        (-0.4, -0.4, -1.0, 1.0),  # robot waits outside while the obstacle crosses its path
        (0.0, 0.0, -0.5, -0.31),  # robot on the path, obstacle stops short of the box
        (-3.0, -2.8, -4.0, -3.8),  # far away
        (0.4, 0.6, -0.1, 0.1),  # robot already past the box
    ],
)
def test_paths_that_miss_the_box(test, x0, x1, y0, y1):
    """Paths that never enter the box are not swept collisions."""
    assert not test(x0, x1, y0, y1)


@BOTH
def test_box_boundary_is_inside(test):
    """|y| = w exactly counts as a collision, as in the discrete test (<=)."""
    assert PAPER_SCENARIO.overlaps(0.0, -0.3)
    assert test(0.0, 0.0, -0.5, -0.3)


coords = st.floats(-1.5, 1.5)
EPS = float(np.spacing(W))
NEAR_BOUNDARY = [-0.6, -W - EPS, -W, -W + EPS, 0.0, W - EPS, W, W + EPS, 0.6]


@given(x0=coords, x1=coords, y0=coords, y1=coords)
@settings(max_examples=300, deadline=None)
def test_swept_is_at_least_discrete_and_at_least_any_instant(x0, x1, y0, y1):
    """swept >= discrete at the end and at the start; any sampled instant inside implies swept;
    swept implies the cheap necessary condition may_overlap_in_step."""
    s = swept(x0, x1, y0, y1)
    assert s >= bool(PAPER_SCENARIO.overlaps(x1, y1))
    assert s >= bool(PAPER_SCENARIO.overlaps(x0, y0))
    t = np.linspace(0.0, 1.0, 201)
    x, y = x0 + (x1 - x0) * t, y0 + (y1 - y0) * t
    margin = 1e-9  # away from the boundary, where rounding decides
    if np.any((np.abs(x) <= W - margin) & (np.abs(y) <= W - margin)):
        assert s
    if s:
        assert may_overlap_in_step(x1, y1, x1 - x0, y1 - y0, W)


near = st.one_of(coords, st.sampled_from(NEAR_BOUNDARY))


@given(x0=near, x1=near, y0=near, y1=near)
@settings(max_examples=500, deadline=None)
def test_both_swept_tests_are_exact_away_from_ties(x0, x1, y0, y1):
    """NumPy's and pymunk's swept tests give the exact answer unless the path passes within
    1e-15 m of the box's boundary (paths through corners and along edges included)."""
    gap = exact_gap(x0, x1, y0, y1)
    if abs(gap) > TIE:
        assert swept(x0, x1, y0, y1) == swept_pymunk(x0, x1, y0, y1) == (gap <= 0)


def test_ties_at_the_boundary_are_decided_by_rounding():
    """The rule at the boundary, on every path between the points of NEAR_BOUNDARY:

    - the box is closed: the batch engine's NumPy test counts a path that touches the
      boundary without entering it (gap exactly 0) as a collision, and gives the results;
    - such a touch, and a path within rounding of the boundary (|gap| <= 1e-15 m), is a tie
      that pymunk's collision test decides its own way, so the engines class some ties
      differently: e.g. a path from (0.3 + 1 ulp, -0.3 + 1 ulp) to (0.3 - 1 ulp, -0.3 - 1
      ulp) passes exactly through the box's corner (NumPy: contact; pymunk: none);
    - everything else is exact in both.
    """
    paths = np.array(list(itertools.product(NEAR_BOUNDARY, repeat=4)))
    numpy_says = swept_overlap(*paths.T, W)
    pymunk_says = np.array([swept_pymunk(*p) for p in paths])
    gaps = [exact_gap(*p) for p in paths]
    exact = np.array([g <= 0 for g in gaps])
    touch = np.array([g == 0 for g in gaps])
    tie = np.array([abs(g) <= TIE for g in gaps])
    assert touch.sum() > 100 and np.array_equal(numpy_says[~tie | touch], exact[~tie | touch])
    assert np.array_equal(pymunk_says[~tie], exact[~tie])
    differ = numpy_says != pymunk_says
    assert differ.any() and tie[differ].all()
    example = (-W - EPS, -W + EPS, -W + EPS, -W - EPS)  # robot x, robot x', y, y'

    assert exact_gap(*example) == 0 and swept(*example) and not swept_pymunk(*example)


def test_swept_overlap_is_vectorised():
    """Arrays in, one flag per element out, equal to the scalar calls."""
    rng = np.random.default_rng(0)
    x0, x1, y0, y1 = rng.uniform(-1, 1, (4, 500))
    flags = swept_overlap(x0, x1, y0, y1, W)
    assert flags.shape == (500,)
    assert flags.tolist() == [swept(*v) for v in zip(x0, x1, y0, y1, strict=True)]


# ----------------------------------------------------------------------------- pymunk world


def test_world_kinematics_are_exact():
    """Kinematic bodies move by exactly speed dt per go step and v dt per step, bit for bit."""
    world = CrossingWorld(PAPER_SCENARIO, -2.0, 0.7)
    x, y = -3.0, -2.0
    for k in range(20):
        go = k % 3 != 0
        world.step(go)
        x = x + 1.0 * 0.2 if go else x
        y = y + 0.7 * 0.2
        assert world.robot.position.x == x and world.robot.position.y == 0.0
        assert world.obstacle.position.y == y and world.obstacle.position.x == 0.0


@pytest.mark.parametrize("y0", [0.1, -0.29, 0.31, 0.0, 0.3, -0.3])
def test_world_contact_is_the_box_overlap(y0):
    """With the obstacle parked at y0, pymunk reports contact exactly when |x|, |y0| <= w."""
    world = CrossingWorld(PAPER_SCENARIO, y0, 0.0)
    seen = []
    for _ in range(30):
        world.step(True)
        expected = abs(world.robot.position.x) <= W and abs(y0) <= W
        assert world.in_contact == expected, world.robot.position.x
        seen.append(expected)
    assert any(seen) == (abs(y0) <= W)


def test_world_contacts_come_from_pymunk(monkeypatch):
    """With pymunk's contact reports switched off (no collision callbacks, no query hits) the
    world sees no contact at all, discrete or swept, where the batch engine sees many: the
    world's contact flags are pymunk's, not a copy of the batch engine's arithmetic."""
    conditions = [Condition(0.9, "independence", 0.5), Condition(-0.9, "oracle", 0.5)]
    kw = dict(model=EngineModel(seed=4242, scenario=FAST, **MODEL))
    batch = run_batch(conditions, 200, **kw)
    assert sum(o.collided.sum() for o in batch) >= 10
    assert sum((o.swept_collided & ~o.collided).sum() for o in batch) >= 10
    monkeypatch.setattr(pymunk.Space, "on_collision", lambda self, *a, **k: None)
    monkeypatch.setattr(pymunk.Shape, "segment_query", lambda self, *a, **k: None)
    monkeypatch.setattr(pymunk.Shape, "point_query", lambda self, *a, **k: None)
    monkeypatch.setattr(pymunk.Space, "segment_query", lambda self, *a, **k: [])
    monkeypatch.setattr(pymunk.Space, "segment_query_first", lambda self, *a, **k: None)
    monkeypatch.setattr(pymunk.Space, "shape_query", lambda self, *a, **k: [])
    for o in run_world_batch(conditions, 200, **kw):
        assert not o.collided.any() and not o.swept_collided.any()


# ----------------------------------------------------------------------------- one trial's steps


def _picked_replays():
    """Trial 9 at rho = 0.9, plus trials a batch pass finds interesting: one that collided
    (rho = -0.9, paper world) and one with a swept-only collision (fast obstacles)."""
    names = ("independence", "empirical", "oracle", "robust")
    out = [(replay_trial(TrialConfig(index=9, rho=0.9, interfaces=names)), PAPER_SCENARIO)]
    for rho, alpha, scenario, wanted in (
        (-0.9, 0.05, PAPER_SCENARIO, "collided"),
        (0.9, 0.2, FAST, "swept-only"),
    ):
        model = EngineModel(seed=20260719, scenario=scenario, **MODEL)
        o = run_batch([Condition(rho, "oracle", alpha)], 3000, model=model)[0]
        flags = o.collided if wanted == "collided" else o.swept_collided & ~o.collided
        k = int(np.flatnonzero(flags)[0])
        config = TrialConfig(index=k, rho=rho, interfaces=names, alpha=alpha)
        out.append((replay_trial(config, scenario), scenario))
    return out


@pytest.fixture(scope="module")
def replays():
    return _picked_replays()


def spec_variance(name: str, tau: float, replay) -> float:
    """SPEC section 2's composed variance of `name` at horizon tau, written out here."""
    sp, sv, rho = replay.config.sigma_p, replay.config.sigma_v, replay.config.rho
    if name == "independence":
        return sp**2 + tau**2 * sv**2
    if name == "oracle":
        return sp**2 + tau**2 * sv**2 + 2 * tau * rho * sp * sv
    if name == "robust":
        return (sp + abs(tau) * sv) ** 2
    if name == "empirical":
        z = calibration_normals(replay.seed, replay.config.n_cal)
        e = np.column_stack([sp * z[:, 0], sv * (rho * z[:, 0] + math.sqrt(1 - rho**2) * z[:, 1])])
        c = np.cov(e, rowvar=False, ddof=1)
        return c[0, 0] + tau**2 * c[1, 1] + 2 * tau * c[0, 1]
    raise AssertionError(name)


def test_step_records_follow_the_protocol(replays):
    """Each step: errors from this step's normals, tau = max(0, -x), prediction
    N(y_hat + tau v_hat, s_I(tau)^2) with SPEC's s_I, risk = P(|Y| <= r), go = x > 0.3 or
    risk < alpha, moves of 0.2 m and v dt, discrete and exact swept contact of the move."""
    for replay, scenario in replays:
        dt, v, rho = scenario.dt, replay.obstacle_speed, replay.config.rho
        sp, sv = replay.config.sigma_p, replay.config.sigma_v
        draws = TrialDraws(replay.seed, replay.index, replay.index + 1, scenario)
        for name, run in replay.runs.items():
            prev = None
            for k, s in enumerate(run.steps):
                assert s.step == k and s.t == pytest.approx(k * dt, abs=1e-12)
                if prev is not None:
                    assert (s.robot_x, s.obstacle_y) == (prev.robot_x_after, prev.obstacle_y_after)
                z1, z2 = draws.normals(k)[:, 0]
                assert s.e_p == pytest.approx(sp * z1, rel=1e-12, abs=1e-15)
                assert s.e_v == pytest.approx(
                    sv * (rho * z1 + math.sqrt(1 - rho**2) * z2), rel=1e-12, abs=1e-15
                )
                assert s.y_hat == s.obstacle_y + s.e_p and s.v_hat == v + s.e_v
                assert s.tau == max(0.0, -s.robot_x)
                assert s.pred_mean == pytest.approx(s.y_hat + s.tau * s.v_hat, abs=1e-12)
                std = math.sqrt(spec_variance(name, s.tau, replay))
                assert s.pred_std == pytest.approx(std, rel=1e-12)
                phi = lambda u: 0.5 * math.erfc(-u / math.sqrt(2))  # noqa: E731
                risk = phi((0.5 - s.pred_mean) / std) - phi((-0.5 - s.pred_mean) / std)
                assert s.risk == pytest.approx(risk, abs=1e-12)
                assert s.go == (s.robot_x > 0.3 or s.risk < replay.alpha)
                assert s.robot_x_after == s.robot_x + (0.2 if s.go else 0.0)
                assert s.obstacle_y_after == s.obstacle_y + v * dt
                assert s.collided == (abs(s.robot_x_after) <= W and abs(s.obstacle_y_after) <= W)
                gap = exact_gap(s.robot_x, s.robot_x_after, s.obstacle_y, s.obstacle_y_after)
                assert abs(gap) > TIE  # no tie in these trials
                assert s.swept_collided == (gap <= 0)
                prev = s


def test_outcome_follows_from_the_positions_and_equals_the_batch_engine(replays):
    """Each replay's outcome is what its positions imply (box overlap after a move, exact
    swept contact, the robot standing still, the goal) and what the batch engine gives for
    the same trial; the replays include a discrete and a swept-only collision."""
    kinds = set()
    for replay, scenario in replays:
        c = replay.config
        names = list(replay.runs)
        conditions = [Condition(c.rho, n, c.alpha) for n in names]
        model = EngineModel(seed=c.seed, scenario=scenario, **MODEL)
        batch = run_batch(conditions, 1, model=model, first_trial=c.index)
        for name, b in zip(names, batch, strict=True):
            o, steps = replay.runs[name].outcome, replay.runs[name].steps
            assert o.equals(b), (c.index, name)
            hits = [
                s.step for s in steps if abs(s.robot_x_after) <= W and abs(s.obstacle_y_after) <= W
            ]
            grazes = [
                exact_gap(s.robot_x, s.robot_x_after, s.obstacle_y, s.obstacle_y_after) <= 0
                for s in steps
            ]
            assert o.collided[0] == bool(hits)
            assert o.first_collision_step[0] == (hits[0] if hits else -1)
            assert o.swept_collided[0] == any(grazes)
            assert o.stop_steps[0] == sum(s.robot_x_after == s.robot_x for s in steps)
            assert o.steps[0] == len(steps)
            reached = steps[-1].robot_x_after >= scenario.goal_x - 1e-9
            assert o.timed_out[0] == (not reached)
            kinds.add("collided" if hits else "swept-only" if any(grazes) else "clear")
    assert kinds == {"collided", "swept-only", "clear"}


def test_matched_world_across_interfaces(replays):
    """Every interface sees the same obstacle and the same errors at each step."""
    for replay, _ in replays:
        runs = list(replay.runs.values())
        for a in runs[1:]:
            n = min(len(a.steps), len(runs[0].steps))
            for s, t in zip(a.steps[:n], runs[0].steps[:n], strict=True):
                assert (s.obstacle_y, s.e_p, s.e_v) == (t.obstacle_y, t.e_p, t.e_v)


def test_timeout_when_the_robot_always_waits():
    """A robot facing a parked obstacle with alpha = 1e-12 never goes: it times out after
    max_steps with every step a stop, and its completion time is the timeout time."""
    scenario = dataclasses.replace(
        PAPER_SCENARIO,
        obstacle_y_min=-0.01,
        obstacle_y_max=0.0,
        obstacle_speed_min=0.0,
        obstacle_speed_max=1e-9,
        max_steps=40,
    )
    r = replay_trial(
        TrialConfig(index=0, rho=0.0, interfaces=("robust",), alpha=1e-12, seed=1, n_cal=10),
        scenario,
    )
    o = r.runs["robust"].outcome
    assert o.timed_out[0] and o.steps[0] == 40 and o.stop_steps[0] == 40
    assert o.completion_time_s(scenario.dt)[0] == 8.0
