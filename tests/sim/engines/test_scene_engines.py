"""The scene engines (SPEC section 10): the pymunk world against the batch engine, the scene
`crossing` against the crossing engine, matched randomness, and how risks combine.

- The pymunk world (one body per obstacle) and the batch engine agree trial by trial on
  every `SceneOutcomes` field, on every built-in scene and on a route along neither axis.
- Outcomes do not depend on the chunk size or on the range of trials asked for.
- `crossing` through the scene path is section 4's engine bit for bit, for every
  registered interface, error law and temporal option.
- Adding an obstacle (or an axis with errors) changes no other draw, and a one-obstacle
  scene draws what `TrialDraws` draws.
- With one obstacle every combine is q_1; with several, union >= product >= max, so that
  from the same state a robot under union stops whenever one under product does.
"""

from __future__ import annotations

from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators.interfaces import INTERFACES
from planners.scene import COMBINE, combine_risks
from sim.engines import EngineModel, run_batch
from sim.engines.scene_batch import SceneArrayPhysics, run_scene_chunk
from sim.engines.scene_run import SceneModel, run_scene_batch, scene_rule
from sim.engines.scene_step import run_scene_trials
from sim.engines.scene_world import run_scene_world_trial
from sim.model.deployment import Condition
from sim.model.randomness import TRIAL_BLOCK, TrialDraws
from sim.model.scenario import PAPER_SCENARIO, CrossingScenario
from sim.model.scene import CROSSING_SCENE, Obstacle, Robot, Scene
from sim.model.scene_draws import OneSceneTrial, SceneDraws
from sim.model.scene_outcomes import NO_OBSTACLE, SCENE_FIELDS, SceneOutcomes
from sim.model.scenefile import builtin_scene_names, load_scene

SEED = 97531
EPS = np.finfo(float).eps

# A route along neither axis (start (0, -3), goal (1, 2)), lanes at odd angles, one of them
# with across-lane errors and correlations of its own.
ROTATED = Scene(
    name="rotated",
    robot=Robot(start=(0.0, -3.0), goal=(1.0, 2.0), max_steps=160),
    obstacles=(
        Obstacle(at=1.6, heading=120.0, start=(-4.0, -0.8), speed=(0.6, 1.3)),
        Obstacle(
            at=2.5, heading=90.0, start=(-4.0, -0.5), speed=(0.5, 1.0),
            sigma_p=(0.3, 0.12), sigma_v=(0.2, 0.08), rho=(0.8, -0.6),
        ),
        Obstacle(at=3.6, heading=-60.0, start=(-5.0, -1.0), speed=(0.6, 1.2), w=0.12),
    ),
)  # fmt: skip


def scene_named(name: str) -> Scene:
    return ROTATED if name == "rotated" else load_scene(name)


def every_interface() -> list[str]:
    """Every registered interface (a parameterised one at 0.5)."""
    return [f"{k}:0.5" if c.takes_parameter else k for k, c in INTERFACES.items() if c.in_all]


def differing(a, b) -> list:
    """The fields in which two `SceneOutcomes` differ, with the first trials that differ."""
    out = []
    for field in SCENE_FIELDS:
        x, y = getattr(a, field), getattr(b, field)
        if x.shape != y.shape:
            out.append((field, "shapes", x.shape, y.shape))
            continue
        bad = np.flatnonzero(np.any((x != y).reshape(len(x), -1), axis=1))
        if bad.size:
            j = int(bad[0])
            out.append((field, "trials", bad[:5].tolist(), x[j].tolist(), y[j].tolist()))
    return out


# ---------------------------------------------------------------- pymunk world vs batch engine

WORLD_CONDITIONS = (
    (Condition(0.9, "independence", 0.1), "product"),
    (Condition(-0.9, "oracle", 0.05), "union"),
)
# pymunk trials per condition: the world costs ~20-250 ms a trial (crosswalk the most)
WORLD_TRIALS = {"crosswalk": 8, "intersection": 14, "rotated": 20}  # else 24


def telling_trials(outcomes, budget: int) -> list[int]:
    """Up to `budget` trials of a batch, those that collided (swept only, or with a later
    obstacle first), timed out or stopped most first, then the first trials."""
    order = []
    for o in outcomes:
        for flags in (
            o.swept_collided & ~o.collided,
            o.collided & (o.first_obstacle > 0),
            o.obstacle_collided.sum(axis=1) > 1,
            o.collided,
            o.timed_out,
        ):
            order.extend(np.flatnonzero(flags)[:4].tolist())
        order.extend(np.argsort(-o.stop_steps, kind="stable")[:2].tolist())
    order.extend(range(budget))
    return list(dict.fromkeys(int(j) for j in order))[:budget]


@pytest.mark.parametrize("name", [*builtin_scene_names(), "rotated"])
def test_pymunk_world_equals_batch_engine_trial_by_trial(name):
    """On the same draws, one trial at a time in the pymunk world (one kinematic body per
    obstacle, contact from its collision callbacks and shape queries) gives the batch
    engine's outcomes on every field, bit for bit, go-risk sums included. The trials are
    picked from a block of 1,024 to include collisions (swept-only, with a later obstacle,
    with several obstacles), timeouts and long waits wherever the block has them."""
    scene = scene_named(name)
    model = SceneModel(seed=SEED, n_cal=400)
    draws = SceneDraws(SEED, 0, TRIAL_BLOCK, scene)
    rules = [scene_rule(c, scene, model, combine) for c, combine in WORLD_CONDITIONS]
    batch = [run_scene_chunk(draws, rule, scene) for rule in rules]
    trials = telling_trials(batch, WORLD_TRIALS.get(name, 24))
    collided = 0
    for rule, outcomes in zip(rules, batch, strict=True):
        for j in trials:
            world = run_scene_world_trial(OneSceneTrial(draws, j), rule, scene)
            differ = differing(world, outcomes.take([j]))
            assert not differ, (name, rule.planner.combine, j, differ)
            collided += int(outcomes.collided[j])
    draws.release()
    assert collided > 0  # contact was compared, not only its absence


def test_pymunk_engine_of_run_scene_batch_equals_batch_engine():
    """`run_scene_batch(engine="pymunk")` (its own draws, chunked) is the batch engine's."""
    scene = load_scene("two-lanes")
    model = SceneModel(seed=SEED)
    conditions = [(Condition(0.6, "empirical", 0.05), "max")]
    (world,) = run_scene_batch(conditions, 12, scene, model, engine="pymunk", first_trial=1020)
    (batch,) = run_scene_batch(conditions, 12, scene, model, first_trial=1020)
    assert not differing(world, batch)


# ------------------------------------------------------------------ chunks and trial ranges


def test_outcomes_do_not_depend_on_chunks_or_trial_ranges():
    """Trials [1000, 1100) (across a block boundary) of a scene with three obstacles, one
    with across-lane errors, errors correlated in time and every kind of interface: the same
    outcomes in one chunk, in chunks of 37, as two ranges split at the boundary, and as the
    tail of the run of trials [990, 1100)."""
    scene = ROTATED
    model = SceneModel(seed=SEED, n_cal=200, temporal_phi=0.5)
    conditions = [
        (Condition(0.9, "conformal", 0.1), "product"),
        (Condition(-0.6, "empirical", 0.05), "union"),
        (Condition(0.3, "budget:0.5", 0.05), "max"),
    ]
    first, n = 1000, 100
    whole = run_scene_batch(conditions, n, scene, model, first_trial=first)
    small = run_scene_batch(conditions, n, scene, model, first_trial=first, chunk_trials=37)
    cut = TRIAL_BLOCK - first
    head = run_scene_batch(conditions, cut, scene, model, first_trial=first)
    tail = run_scene_batch(conditions, n - cut, scene, model, first_trial=TRIAL_BLOCK)
    longer = run_scene_batch(conditions, n + 10, scene, model, first_trial=first - 10)
    for i in range(len(conditions)):
        joined = SceneOutcomes.concatenate([head[i], tail[i]])
        suffix = longer[i].take(slice(10, 10 + n))
        for other in (small[i], joined, suffix):
            assert not differing(whole[i], other), (conditions[i], differing(whole[i], other))


# -------------------------------------------------------------- crossing = section 4's engine


CROSSING_VARIANTS = {
    "gaussian": (SceneModel(seed=SEED), every_interface(), (-0.9, 0.0, 0.9), (0.05, 0.1)),
    "laplace": (
        SceneModel(seed=SEED, marginals="laplace", n_cal=300),
        ["independence", "empirical", "oracle", "conformal"],
        (-0.9, 0.0, 0.9),
        (0.05,),
    ),
    "clayton": (  # a copula of positive dependence only
        SceneModel(seed=SEED, dependence="clayton"),
        ["independence", "empirical", "robust"],
        (0.0, 0.5, 0.9),
        (0.05,),
    ),
    "temporal": (
        SceneModel(seed=SEED, temporal_phi=0.5),
        ["independence", "oracle", "budget:0.5", "conformal"],
        (-0.9, 0.0, 0.9),
        (0.1,),
    ),
}


@pytest.mark.parametrize("variant", list(CROSSING_VARIANTS))
def test_crossing_scene_is_the_crossing_engine_bit_for_bit(variant):
    """`CROSSING_SCENE` through the scene path gives section 4's NumPy engine's outcomes
    for every trial and condition (trials [700, 2000), across a block boundary), and its own fields
    say the same: obstacle 1 is the first hit exactly when a trial collided."""
    model, interfaces, rhos, alphas = CROSSING_VARIANTS[variant]
    conditions = [
        Condition(rho, name, alpha) for rho in rhos for name in interfaces for alpha in alphas
    ]
    first, n = 700, 1300
    scenes = run_scene_batch(
        [(c, "product") for c in conditions], n, CROSSING_SCENE, model, first_trial=first
    )
    engine_model = EngineModel(
        seed=model.seed, sigma_p=0.30, sigma_v=0.20, radius=0.50, n_cal=model.n_cal,
        scenario=PAPER_SCENARIO, marginals=model.marginals, dependence=model.dependence,
        temporal_phi=model.temporal_phi,
    )  # fmt: skip
    crossing = run_batch(conditions, n, model=engine_model, engine="numpy", first_trial=first)
    for c, s, o in zip(conditions, scenes, crossing, strict=True):
        mine = s.crossing()
        for field in ("collided", "swept_collided", "first_collision_step", "stop_steps"):
            differ = np.flatnonzero(getattr(mine, field) != getattr(o, field))
            assert differ.size == 0, (variant, c, field, differ[:5])
        assert np.array_equal(mine.steps, o.steps) and np.array_equal(mine.timed_out, o.timed_out)
        assert np.array_equal(s.first_obstacle, np.where(o.collided, 0, NO_OBSTACLE))
        assert np.array_equal(s.obstacle_collided[:, 0], o.collided)
        assert np.array_equal(s.obstacle_swept[:, 0], o.swept_collided)
    assert sum(int(o.collided.sum()) for o in crossing) > 0


# ------------------------------------------------------------------------ matched randomness

TWO_LANES = load_scene("two-lanes")
EXTRA = Obstacle(
    at=1.2, heading=60.0, start=(-3.0, -1.0), speed=(0.4, 0.9),
    sigma_p=(0.25, 0.1), sigma_v=(0.15, 0.05),
)  # fmt: skip
STEPS = (0, 1, 7, 8, 40, 99)


def same_draws(a: SceneDraws, b: SceneDraws, i: int, trials=None) -> bool:
    """Whether obstacle i draws the same in `a` and `b` (world, along and across normals)."""
    rows = slice(None) if trials is None else trials
    if not np.array_equal(a.start_offset[rows, i], b.start_offset[rows, i]):
        return False
    if not np.array_equal(a.speed[rows, i], b.speed[rows, i]):
        return False
    for k in STEPS:
        if not np.array_equal(a.along(i, k, trials), b.along(i, k, trials)):
            return False
        has_a, has_b = a.across_draws[i] is not None, b.across_draws[i] is not None
        if has_a and has_b and not np.array_equal(a.across(i, k, trials), b.across(i, k, trials)):
            return False
    return True


@pytest.mark.parametrize("base", ["two-lanes", "crosswalk", "diagonal"])
def test_adding_an_obstacle_changes_no_other_draw(base):
    """Appending an obstacle leaves every other obstacle's start, speed, along-lane and
    across-lane normals as they were (whole ranges and subsets of trials, lazily drawn in
    any order); the new obstacle draws numbers of its own."""
    scene = load_scene(base)
    more = replace(scene, obstacles=(*scene.obstacles, EXTRA))
    a = SceneDraws(SEED, 500, 2100, scene)
    b = SceneDraws(SEED, 500, 2100, more)
    b.along(more.n_obstacles - 1, 50)  # the new obstacle drawn first, far ahead
    some = np.array([0, 3, 523, 524, 1599])
    for i in range(scene.n_obstacles):
        assert same_draws(a, b, i), (base, i)
        assert same_draws(a, b, i, some), (base, i)
    new = more.n_obstacles - 1
    for i in range(scene.n_obstacles):
        assert not np.array_equal(b.start_offset[:, new], b.start_offset[:, i])
        assert not np.array_equal(b.along(new, 3), b.along(i, 3))
    a.release()
    b.release()


def test_an_axis_with_errors_changes_no_other_draw():
    """Giving obstacle 2 of two-lanes across-lane errors changes no along-lane draw."""
    o2 = replace(TWO_LANES.obstacles[1], sigma_p=(0.3, 0.1), sigma_v=(0.2, 0.1))
    across = replace(TWO_LANES, obstacles=(TWO_LANES.obstacles[0], o2))
    a, b = SceneDraws(SEED, 0, 1500, TWO_LANES), SceneDraws(SEED, 0, 1500, across)
    for i in (0, 1):
        assert same_draws(a, b, i)
    assert a.across_draws[1] is None and b.across(1, 0).shape == (2, 1500)


@pytest.mark.parametrize("name", ["crossing", "shallow", "diagonal"])
def test_one_obstacle_scene_draws_what_trial_draws_draws(name):
    """A one-obstacle scene's obstacle takes section 6's block streams: its start offsets,
    speeds and along-lane normals are `TrialDraws`'s for a crossing with its ranges."""
    scene = load_scene(name)
    o = scene.obstacles[0]
    world = CrossingScenario(
        obstacle_y_min=o.start[0], obstacle_y_max=o.start[1],
        obstacle_speed_min=o.speed[0], obstacle_speed_max=o.speed[1],
    )  # fmt: skip
    if name == "crossing":
        assert world == PAPER_SCENARIO
    a, b = SceneDraws(SEED, 900, 2500, scene), TrialDraws(SEED, 900, 2500, world)
    assert np.array_equal(a.start_offset[:, 0], b.obstacle_y0)
    assert np.array_equal(a.speed[:, 0], b.obstacle_speed)
    some = np.array([1, 123, 124, 1599])
    for k in STEPS:
        assert np.array_equal(a.along(0, k), b.normals(k))
        assert np.array_equal(a.along(0, k, some), b.normals(k, some))


# ------------------------------------------------------------------------------- combine


@pytest.mark.parametrize("name", ["crossing", "diagonal", "shallow"])
def test_one_obstacle_every_combine_is_the_same(name):
    """With one obstacle the combined risk is q_1 itself: product, union and max give the
    same outcomes on every field, bit for bit (go-risk sums too)."""
    scene = load_scene(name)
    condition = Condition(0.9, "independence", 0.1)
    runs = run_scene_batch([(condition, c) for c in COMBINE], 2000, scene, SceneModel(SEED))
    for other in runs[1:]:
        assert not differing(runs[0], other), (name, differing(runs[0], other))


RISKS = st.lists(
    st.one_of(
        st.floats(0.0, 1.0),
        st.floats(0.0, 1e-15),  # below an ulp of 1: where 1 - (1 - q) is not q
        st.sampled_from([0.0, 1.0, 0.5, EPS / 2, EPS, 1.0 - EPS / 2]),
    ),
    min_size=2,
    max_size=8,
)


@settings(max_examples=200, deadline=None)
@given(RISKS)
def test_union_product_max_ordered(q):
    """union >= product >= max in exact arithmetic: sum q_i >= 1 - prod(1 - q_i) >= max q_i
    (with min(1, .) as union), on the float inputs computed as fractions. In floating point
    union >= max holds exactly (a rounded sum of non-negative terms is at least each term);
    the product's `1 - (1 - q)` loses what lies below an ulp of 1, so it holds within a few
    ulps of 1 against either, and every combined risk lies in [0, 1]."""
    exact = [Fraction(x) for x in q]
    clear = Fraction(1)
    for x in exact:
        clear *= 1 - x
    assert min(Fraction(1), sum(exact)) >= 1 - clear >= max(exact)
    risks = [np.array(x) for x in q]
    union, product, top = (float(combine_risks(risks, c)) for c in ("union", "product", "max"))
    assert top == max(q)
    assert union >= top
    slack = 2 * len(q) * EPS
    assert union >= product - slack and product >= top - slack
    for value in (union, product, top):
        assert 0.0 <= value <= 1.0


def test_one_risk_is_itself_under_every_combine():
    q = np.array([0.0, 1e-20, 0.3, 1.0 - EPS / 2, 1.0])
    for combine in COMBINE:
        assert combine_risks([q], combine) is q


def go_by_step(scene: Scene, draws: SceneDraws, rule):
    """The outcomes of the batch engine and the go decision of every trial at every step
    it ran (-1 after its end)."""
    go = np.full((draws.n_trials, scene.robot.max_steps), -1, dtype=np.int8)

    def record(step) -> None:
        go[step.trials, step.k] = step.go

    physics = SceneArrayPhysics(scene, draws.start_offset, draws.speed)
    outcomes = run_scene_trials(draws, rule, physics, scene, on_step=record)
    return outcomes, go


@pytest.mark.parametrize("name", ["two-lanes", "crosswalk", "intersection", "rotated"])
def test_union_stops_whenever_product_does_from_the_same_state(name):
    """On the same draws, trials under union, product and max decide alike until their
    first different decision, and there union stops where product goes (and product where
    max goes): from the same state the per-obstacle risks are the same, and union >=
    product >= max. Hence, per trial: a trial that stops under product stops under union
    (and under product when it stops under max), and a trial that never stops under union
    has under product the same outcomes, its go-risk sum at most union's. Totals of stop
    steps are not ordered by construction (a robot held back meets other states), so they
    are not tested."""
    scene = scene_named(name)
    model = SceneModel(seed=SEED, n_cal=300)
    condition = Condition(0.6, "independence", 0.05)
    draws = SceneDraws(SEED, 0, 1000, scene)
    rules = {c: scene_rule(condition, scene, model, c) for c in COMBINE}
    runs = {c: go_by_step(scene, draws, rule) for c, rule in rules.items()}
    outcomes, go = {c: r[0] for c, r in runs.items()}, {c: r[1] for c, r in runs.items()}
    draws.release()
    diverged = 0
    for looser, stricter in (("product", "union"), ("max", "product")):
        a, b = go[looser], go[stricter]
        for j in np.flatnonzero(np.any(a != b, axis=1)):
            k = int(np.argmax(a[j] != b[j]))
            assert (a[j, k], b[j, k]) == (1, 0), (name, looser, stricter, int(j), k)
            diverged += 1
        sa, sb = outcomes[looser].stop_steps, outcomes[stricter].stop_steps
        assert np.all((sa == 0) | (sb > 0)), (name, looser, stricter)
        never = np.flatnonzero(sb == 0)
        fields = [f for f in SCENE_FIELDS if f != "go_risk_sum"]
        same_a = outcomes[looser].take(never)
        same_b = outcomes[stricter].take(never)
        for f in fields:
            assert np.array_equal(getattr(same_a, f), getattr(same_b, f)), (name, f)
        slack = same_a.go_decisions * (2 * scene.n_obstacles * EPS)  # product's rounding
        assert np.all(same_a.go_risk_sum <= same_b.go_risk_sum + slack), (name, looser)
    assert diverged > 0  # the combines made different decisions somewhere
