"""The pymunk crossing world and the exact swept collision test.

Swept collision: the relative position (x_robot, y_obstacle) moves linearly during a step;
it collides if it lies in the box |x| <= w, |y| <= w at any instant of the step.
"""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from sim.engines.world import CrossingWorld
from sim.experiments.trial import TrialConfig, replay_trial
from sim.model.collision import may_overlap_in_step, swept_overlap
from sim.model.scenario import PAPER_SCENARIO

W = PAPER_SCENARIO.collision_half_width  # 0.30 m


def swept(x0, x1, y0, y1, w=W) -> bool:
    return bool(swept_overlap(np.array([x0]), np.array([x1]), np.array([y0]), np.array([y1]), w)[0])


# ----------------------------------------------------------------------------- swept test


def test_corner_clip_is_caught_by_the_swept_test_only():
    """Robot -0.4 -> -0.2, obstacle 0.15 -> 0.35: inside for s in [0.5, 0.75], outside at both ends.

    x is inside for s >= 0.5 and y for s <= 0.75, so the path clips the box's corner, while
    neither the start (-0.4, 0.15) nor the end (-0.2, 0.35) is inside: the discrete test misses.
    """
    assert not PAPER_SCENARIO.overlaps(-0.2, 0.35) and not PAPER_SCENARIO.overlaps(-0.4, 0.15)
    assert swept(-0.4, -0.2, 0.15, 0.35)


def test_tunnelling_through_the_box_is_caught():
    """A step long enough to jump over the box (x -0.5 -> 0.5 at y = 0) still collides."""
    assert swept(-0.5, 0.5, 0.0, 0.0)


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
def test_paths_that_miss_the_box(x0, x1, y0, y1):
    """Paths that never enter the box are not swept collisions."""
    assert not swept(x0, x1, y0, y1)


def test_box_boundary_is_inside():
    """|y| = w exactly counts as a collision, as in the discrete test (<=)."""
    assert PAPER_SCENARIO.overlaps(0.0, -0.3)
    assert swept(0.0, 0.0, -0.5, -0.3)


coords = st.floats(-1.5, 1.5)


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


@pytest.mark.parametrize("y0", [0.1, -0.29, 0.31, 0.0])
def test_world_contact_is_the_box_overlap(y0):
    """With the obstacle parked at y0, pymunk reports contact exactly when |x|, |y0| <= w."""
    world = CrossingWorld(PAPER_SCENARIO, y0, 0.0)
    seen = []
    for _ in range(30):
        world.step(True)
        expected = bool(PAPER_SCENARIO.overlaps(world.robot.position.x, y0))
        assert world.in_contact == expected, world.robot.position.x
        seen.append(expected)
    assert any(seen) == (abs(y0) <= W)


@pytest.fixture(scope="module")
def replay():
    """Trial 9 at rho = 0.9 under every paper interface (matched world)."""
    return replay_trial(
        TrialConfig(index=9, rho=0.9, interfaces=("independence", "empirical", "oracle", "robust"))
    )


def test_step_records_follow_the_protocol(replay):
    """Each step: tau = max(0, -x), prediction N(y_hat + tau v_hat, s_I(tau)^2), risk =
    P(|Y| <= r), go = x > 0.3 or risk < alpha, moves of 0.2 m and v dt, overlaps after it."""
    dt, v = PAPER_SCENARIO.dt, replay.obstacle_speed
    for name, run in replay.runs.items():
        interface = replay.interfaces[name]
        prev = None
        for k, s in enumerate(run.steps):
            assert s.step == k and s.t == pytest.approx(k * dt, abs=1e-12)
            if prev is not None:
                assert (s.robot_x, s.obstacle_y) == (prev.robot_x_after, prev.obstacle_y_after)
            assert s.y_hat - s.obstacle_y == pytest.approx(s.e_p, abs=1e-12)
            assert s.v_hat - v == pytest.approx(s.e_v, abs=1e-12)
            assert s.tau == max(0.0, -s.robot_x)
            assert s.pred_mean == pytest.approx(s.y_hat + s.tau * s.v_hat, abs=1e-12)
            std = float(np.sqrt(interface.composed_variance(s.tau)))
            assert s.pred_std == pytest.approx(std, rel=1e-12)
            risk = stats.norm.cdf(0.5, s.pred_mean, std) - stats.norm.cdf(-0.5, s.pred_mean, std)
            assert s.risk == pytest.approx(risk, abs=1e-9)
            assert s.go == (s.robot_x > 0.3 or s.risk < 0.05)
            assert s.robot_x_after == s.robot_x + (0.2 if s.go else 0.0)
            assert s.obstacle_y_after == s.obstacle_y + v * dt
            assert s.collided == bool(PAPER_SCENARIO.overlaps(s.robot_x_after, s.obstacle_y_after))
            prev = s


def test_outcome_summarises_the_steps(replay):
    """Outcome = the steps: stop count, first collided step, goal reached at the last step."""
    for run in replay.runs.values():
        o, steps = run.outcome, run.steps
        assert o.steps[0] == len(steps) and not o.timed_out[0]
        assert steps[-1].robot_x_after >= PAPER_SCENARIO.goal_x - 1e-9
        assert o.stop_steps[0] == sum(not s.go for s in steps)
        hits = [s.step for s in steps if s.collided]
        assert o.collided[0] == bool(hits)
        assert o.first_collision_step[0] == (hits[0] if hits else -1)
        assert o.swept_collided[0] == any(s.swept_collided or s.collided for s in steps)


def test_matched_world_across_interfaces(replay):
    """Every interface sees the same obstacle and the same errors at each step."""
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
