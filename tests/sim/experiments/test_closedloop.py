"""Closed-loop crossing (SPEC section 4): engines agree bit for bit, results are pure functions
of (seed, trial index, condition), the kinematics are exact, and the run directory is complete.
"""

import dataclasses
import hashlib
import json
from collections import Counter

import numpy as np
import pyarrow.parquet as pq
import pytest

from estimators import GaussianErrorLaw, GaussianPrediction, available_interfaces
from estimators.interfaces import INTERFACES as REGISTRY
from planners import CrossingController, conflict_risk, time_to_crossing
from sim.engines import EngineModel, run_batch, run_world_batch, step_rule
from sim.engines.world import run_world_trials
from sim.model.deployment import Condition, deploy_interface
from sim.model.outcomes import FIELDS, NO_COLLISION, TrialOutcomes, aggregate
from sim.model.randomness import TRIAL_BLOCK, TrialDraws
from sim.model.scenario import PAPER_SCENARIO

ALL = ("independence", "empirical", "oracle", "robust", "budget:0.5")
N_SE = 4.0  # statistical checks are 4-standard-error tests
MODEL = dict(sigma_p=0.30, sigma_v=0.20, radius=0.50, n_cal=1000)


def model(seed=20260719, scenario=PAPER_SCENARIO, **kwargs) -> EngineModel:
    return EngineModel(seed=seed, scenario=scenario, **{**MODEL, **kwargs})


def batch(conditions, trials, *, seed=20260719, scenario=PAPER_SCENARIO, **kwargs):
    return run_batch(conditions, trials, model=model(seed, scenario), **kwargs)


def world(conditions, trials, *, seed=20260719, scenario=PAPER_SCENARIO, first_trial=0):
    return run_world_batch(conditions, trials, model=model(seed, scenario), first_trial=first_trial)


def assert_same(a: TrialOutcomes, b: TrialOutcomes, what=""):
    """Outcomes equal trial by trial; on failure name the first differing trial and field."""
    if a.equals(b):
        return
    for field in FIELDS:
        x, y = getattr(a, field), getattr(b, field)
        if x.shape != y.shape or not np.array_equal(x, y):
            i = int(np.flatnonzero(x != y)[0]) if x.shape == y.shape else -1
            pytest.fail(f"{what}: {field} differs first at trial {i}")
    pytest.fail(f"{what}: outcomes differ")


# ----------------------------------------------------------------------------- engines agree

# Every registered interface (a parameterised one with parameter 0.5).
INTERFACES = tuple(  # every interface of the crossing (tracker needs a Kalman pipeline)
    name.replace(":RB", ":0.5")
    for name in available_interfaces()
    if REGISTRY[name.partition(":")[0]].in_all
)
# Obstacles fast enough to jump over the box within a step: swept-only collisions abound.
FAST = dataclasses.replace(
    PAPER_SCENARIO,
    obstacle_speed_min=2.0,
    obstacle_speed_max=5.0,
    obstacle_y_min=-16.0,
    obstacle_y_max=-0.5,
)
# (world, seed, alpha, trials of the batch pass): the paper's world, where collisions are
# common at rho = -0.9, and the fast one, where swept-only collisions are.
AGREEMENT_CASES = ((PAPER_SCENARIO, 20260719, 0.05, 10_000), (FAST, 4242, 0.2, 3_000))
AGREEMENT_RHO = (-0.9, -0.3, 0.3, 0.9)
REPLAYED = {"collided": 12, "swept-only": 12, "ordinary": 4}  # trials per condition, at most


def test_pymunk_world_agrees_with_batch_engine_on_every_trial():
    """The pymunk world and the batch engine agree on every outcome of every replayed trial.

    A batch pass over every interface at rho = -0.9, -0.3, +0.3, +0.9 in both worlds finds
    the interesting trials; per condition the world replays up to 12 that collided, up to 12
    with a swept-only collision and 4 ordinary ones drawn at random. Coverage: hundreds of
    collided and of swept-only trial-conditions, at negative and at positive rho, for every
    interface (about 900 world trials, a few seconds).
    """
    covered: Counter = Counter()
    for scenario, seed, alpha, trials in AGREEMENT_CASES:
        conditions = [Condition(rho, name, alpha) for rho in AGREEMENT_RHO for name in INTERFACES]
        reference = batch(conditions, trials, seed=seed, scenario=scenario, engine="numpy")
        compiled = batch(conditions, trials, seed=seed, scenario=scenario, engine="compiled")
        for condition, a, b in zip(conditions, reference, compiled, strict=True):
            assert_same(a, b, f"seed {seed}, {condition}: the batch engine's two paths")
        draws = TrialDraws(seed, 0, trials, scenario)
        rng = np.random.default_rng(seed)
        for condition, o in zip(conditions, reference, strict=True):
            picks = {
                "collided": np.flatnonzero(o.collided)[: REPLAYED["collided"]],
                "swept-only": np.flatnonzero(o.swept_collided & ~o.collided)[
                    : REPLAYED["swept-only"]
                ],
                "ordinary": rng.choice(
                    np.flatnonzero(~o.swept_collided), REPLAYED["ordinary"], replace=False
                ),
            }
            picked = np.sort(np.concatenate(list(picks.values())))
            rule = step_rule(condition, model(seed, scenario))
            replayed = run_world_trials(draws, rule, scenario, picked.tolist())
            assert_same(o.take(picked), replayed, f"seed {seed}, {condition}, trials {picked}")
            side = "rho < 0" if condition.rho < 0 else "rho > 0"
            for kind, k in picks.items():
                covered[kind] += k.size
                covered[kind, side, condition.interface] += k.size
    assert covered["collided"] >= 300 and covered["swept-only"] >= 200, covered
    for name in INTERFACES:
        for side in ("rho < 0", "rho > 0"):
            assert covered["collided", side, name] > 0, (name, side)
            assert covered["swept-only", side, name] > 0, (name, side)


def test_engines_agree_on_timeouts():
    """With max_steps = 33 most stopping trials time out: both engines agree on those too."""
    scenario = dataclasses.replace(PAPER_SCENARIO, max_steps=33)
    conditions = [Condition(0.9, "independence", 0.05), Condition(-0.9, "robust", 0.05)]
    pymunk_run = world(conditions, 300, seed=8, scenario=scenario)
    for path in ("numpy", "compiled"):
        reference = batch(conditions, 300, seed=8, scenario=scenario, engine=path)
        assert reference[1].timed_out.any()
        for a, b in zip(reference, pymunk_run, strict=True):
            assert_same(a, b, f"timeouts, {path}")


# ----------------------------------------------------------------------------- randomness


def test_trial_draws_are_a_pure_function_of_the_index():
    """Draws of trials [a, b) equal the same trials' slice of a larger range, at every step."""
    big = TrialDraws(77, 0, 3 * TRIAL_BLOCK + 100, PAPER_SCENARIO)
    a, b = TRIAL_BLOCK - 3, 2 * TRIAL_BLOCK + 50  # straddles two block boundaries
    small = TrialDraws(77, a, b, PAPER_SCENARIO)
    np.testing.assert_array_equal(small.obstacle_y0, big.obstacle_y0[a:b])
    np.testing.assert_array_equal(small.obstacle_speed, big.obstacle_speed[a:b])
    # Ask the small range in another order, across the 16-step slab boundary.
    for k in (40, 0, 15, 16, 17, 33):
        np.testing.assert_array_equal(small.normals(k), big.normals(k)[:, a:b])
    one = TrialDraws(77, 2000, 2001, PAPER_SCENARIO)
    np.testing.assert_array_equal(one.normals(5)[:, 0], big.normals(5)[:, 2000])


def test_trial_draws_follow_the_scenario_ranges():
    """Worlds are drawn in y0 ~ U[-4, -0.5], v ~ U[0.5, 1.0]; normals are standard."""
    draws = TrialDraws(1, 0, 5000, PAPER_SCENARIO)
    assert draws.obstacle_y0.min() >= -4.0 and draws.obstacle_y0.max() <= -0.5
    assert draws.obstacle_speed.min() >= 0.5 and draws.obstacle_speed.max() <= 1.0
    z = draws.normals(0)
    assert z.shape == (2, 5000)
    assert abs(z.mean()) < 4 / np.sqrt(z.size) and abs(z.var() - 1) < 4 * np.sqrt(2 / z.size)


CHUNK_CONDITIONS = [
    Condition(0.9, "independence", 0.05),
    Condition(-0.9, "empirical", 0.01),
    Condition(0.6, "budget:0.5", 0.10),
]


@pytest.fixture(scope="module")
def full_run():
    """5000 trials of three conditions with the default chunk size."""
    return batch(CHUNK_CONDITIONS, 5000, seed=31)


@pytest.mark.parametrize("chunk", [1000, 1024, 4096, 50000, 333])
def test_results_do_not_depend_on_chunk_size(full_run, chunk):
    """Chunks of 1000, 1024 (one block), 4096, 50000 and 333 trials give identical outcomes."""
    for a, b in zip(
        full_run, batch(CHUNK_CONDITIONS, 5000, seed=31, chunk_trials=chunk), strict=True
    ):
        assert_same(a, b, f"chunk {chunk}")


@pytest.mark.parametrize(("first", "chunk"), [(1500, 32768), (1024, 1024), (3001, 700)])
def test_sub_range_equals_slice_of_full_run(full_run, first, chunk):
    """run_batch(first_trial=a) on [a, b) equals trials a..b of the full run."""
    part = batch(CHUNK_CONDITIONS, 1999, seed=31, first_trial=first, chunk_trials=chunk)
    for a, b in zip(full_run, part, strict=True):
        assert_same(a.take(slice(first, first + 1999)), b, f"first_trial {first}")


def test_matched_trials_independence_equals_oracle_at_zero_rho():
    """At rho = 0 the oracle is independence: identical per-trial outcomes on matched trials."""
    ind, ora, b0 = batch(
        [
            Condition(0.0, "independence", 0.05),
            Condition(0.0, "oracle", 0.05),
            Condition(0.0, "budget:0", 0.05),
        ],
        4000,
        seed=5,
    )
    assert_same(ind, ora, "oracle at rho 0")
    assert_same(ind, b0, "budget:0")


def test_seed_changes_the_worlds():
    """Another seed gives other trials (the seed is not ignored)."""
    c = [Condition(0.9, "independence", 0.05)]
    assert not batch(c, 2000, seed=1)[0].equals(batch(c, 2000, seed=2)[0])


# ----------------------------------------------------------------------------- kinematics


@pytest.mark.parametrize("rho", [-0.9, 0.0, 0.9])
def test_robot_that_never_stops_takes_exactly_30_steps(rho):
    """With a 1 um conflict radius the risk is always < alpha: 6 m at 1 m/s is 30 steps, 6 s."""
    conditions = [Condition(rho, name, 0.05) for name in ALL]
    tiny = model(seed=3, radius=1e-6)
    for o in run_batch(conditions, 3000, model=tiny):
        assert np.all(o.steps == 30) and np.all(o.stop_steps == 0)
        assert np.all(o.completion_time_s(PAPER_SCENARIO.dt) == 6.0)
        assert not o.timed_out.any()
    one = run_world_batch(conditions[:1], 20, model=tiny)[0]
    assert np.all(one.steps == 30) and np.all(one.completion_time_s(0.2) == 6.0)


def test_obstacle_far_away_never_collides():
    """An obstacle starting at y in [-100, -90] moves at most 30 m in 150 steps: no collision."""
    far = dataclasses.replace(PAPER_SCENARIO, obstacle_y_min=-100.0, obstacle_y_max=-90.0)
    conditions = [Condition(rho, name, 0.05) for rho in (-0.9, 0.9) for name in ALL]
    for o in batch(conditions, 2000, seed=9, scenario=far):
        assert not o.collided.any() and not o.swept_collided.any()
        assert np.all(o.first_collision_step == NO_COLLISION)
        assert np.all(o.steps == 30)  # the risk is ~0, the robot never waits
    w = world(conditions[:2], 20, seed=9, scenario=far)
    assert not any(o.collided.any() or o.swept_collided.any() for o in w)


@pytest.fixture(scope="module")
def paper_batch():
    """3000 trials of every interface at rho = +-0.9 and 0, paper scenario."""
    conditions = [Condition(rho, name, 0.05) for rho in (-0.9, 0.0, 0.9) for name in ALL]
    return conditions, batch(conditions, 3000, seed=12)


def test_outcomes_are_consistent(paper_batch):
    """Each finished trial took 30 moving steps plus its stops; timeouts hit max_steps;
    the first collision step lies inside the trial; swept collisions include discrete ones."""
    for condition, o in zip(*paper_batch, strict=True):
        done = ~o.timed_out
        np.testing.assert_array_equal(o.steps[done], 30 + o.stop_steps[done])
        assert np.all(o.steps[o.timed_out] == PAPER_SCENARIO.max_steps)
        hit = o.collided
        assert np.all(
            (o.first_collision_step[hit] >= 0) & (o.first_collision_step[hit] < o.steps[hit])
        )
        assert np.all(o.first_collision_step[~hit] == NO_COLLISION)
        assert np.all(o.swept_collided >= o.collided), condition
        assert o.swept_collided.sum() >= o.collided.sum()


def test_dependence_matters_in_closed_loop():
    """Sanity of the experiment: at rho = 0.9 independence collides more often than robust,
    and robust stops more, each by more than 4 standard errors of the paired difference on
    30,000 matched trials (McNemar's sqrt(discordant trials) for the collision counts, the
    sd of the per-trial differences over sqrt(n) for the stop steps)."""
    n = 30_000
    ind, rob = batch([Condition(0.9, "independence", 0.05), Condition(0.9, "robust", 0.05)], n)
    excess = int(ind.collided.sum()) - int(rob.collided.sum())
    discordant = int((ind.collided != rob.collided).sum())
    assert excess > N_SE * np.sqrt(discordant), (excess, discordant)
    extra = rob.stop_steps.astype(float) - ind.stop_steps
    assert extra.mean() > N_SE * extra.std(ddof=1) / np.sqrt(n), extra.mean()


# ----------------------------------------------------------------------------- planner


def test_time_to_crossing():
    """tau = max(0, -x) / speed [s]."""
    np.testing.assert_allclose(
        time_to_crossing(np.array([-3.0, -0.5, 0.0, 1.0]), 2.0), [1.5, 0.25, 0.0, 0.0]
    )


def test_controller_go_rule():
    """go = (x > commit_x) or (q < alpha), with q = P(|N(y_hat + tau v_hat, s^2)| <= r)."""
    law = GaussianErrorLaw(0.3, 0.2, 0.0)
    interface = deploy_interface("independence", law, 1, 10)
    ctl = CrossingController(alpha=0.05, radius=0.5, speed=1.0, commit_x=0.3)
    x = np.array([-2.0, -2.0, 0.4, 0.2])
    y_hat = np.array([-2.0, -10.0, 0.0, 0.0])  # near the path, far away, on it, on it
    v_hat = np.array([1.0, 1.0, 0.0, 0.0])
    tau, pred, risk, go = ctl.plan(interface, x, y_hat, v_hat)
    np.testing.assert_allclose(tau, [2.0, 2.0, 0.0, 0.0])
    np.testing.assert_allclose(pred.mean, [0.0, -8.0, 0.0, 0.0])
    expected = conflict_risk(GaussianPrediction(pred.mean, 0.09 + tau**2 * 0.04), 0.5)
    np.testing.assert_allclose(risk, expected)
    np.testing.assert_array_equal(go, [False, True, True, False])


def test_aggregate_closed_forms():
    """Counts, rates per 10k with binomial SE, means with ddof=1 SE, from a hand-made set."""
    o = TrialOutcomes(
        collided=np.array([True, False, False, False]),
        swept_collided=np.array([True, True, False, False]),
        first_collision_step=np.array([5, -1, -1, -1], dtype=np.int32),
        stop_steps=np.array([0, 2, 4, 6], dtype=np.int32),
        steps=np.array([30, 32, 34, 36], dtype=np.int32),
        timed_out=np.zeros(4, dtype=bool),
    )
    s = aggregate(o, 0.2)
    assert s["trials"] == 4 and s["collisions"] == 1 and s["swept_collisions"] == 2
    assert s["collisions_per_10k"] == pytest.approx(2500.0)
    assert s["collisions_per_10k_se"] == pytest.approx(1e4 * np.sqrt(0.25 * 0.75 / 4))
    assert s["mean_stop_steps"] == pytest.approx(3.0)
    assert s["mean_stop_steps_se"] == pytest.approx(np.std([0, 2, 4, 6], ddof=1) / 2)
    assert s["mean_completion_time_s"] == pytest.approx(6.6)
    assert s["timeouts"] == 0


# ----------------------------------------------------------------------------- command line

PARQUET_COLUMNS = [
    "rho",
    "interface",
    "alpha",
    "trial",
    "collided",
    "swept_collided",
    "first_collision_step",
    "stop_steps",
    "completion_time_s",
    "timed_out",
]
CLOSEDLOOP_KEYS = {
    "rho",
    "interface",
    "alpha",
    "trials",
    "collisions",
    "collisions_per_10k",
    "swept_collisions",
    "swept_collisions_per_10k",
    "mean_stop_steps",
    "mean_completion_time_s",
    "timeouts",
}


def snapshot(path):
    """Every file under `path` with its bytes and modification time."""
    return {
        p.relative_to(path): (p.read_bytes(), p.stat().st_mtime_ns)
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }


def test_cli_run_directory(cli, tmp_path):
    """--out DIR writes config, a complete manifest with true hashes, summaries and the
    per-trial table; an existing DIR without --force is refused and left untouched."""
    out = tmp_path / "run"
    args = (
        "closedloop",
        "--trials",
        "500",
        "--rho=-0.9,0.9",
        "--interface",
        "independence,budget:0.5",
        "--alpha",
        "0.05,0.1",
        "--seed",
        "3",
    )
    status, _, err = cli(*args, "--out", str(out))
    assert status == 0, err
    for name in ("config.toml", "manifest.json", "summary.csv", "summary.md", "trials.parquet"):
        assert (out / name).is_file(), name
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["seed"] == 3
    for name, digest in manifest["files"].items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == digest, name
    table = pq.read_table(out / "trials.parquet")
    assert table.column_names == PARQUET_COLUMNS
    assert table.num_rows == 500 * 2 * 2 * 2
    assert len((out / "summary.csv").read_text().strip().splitlines()) == 1 + 8

    before = snapshot(out)
    status, stdout, err = cli(*args, "--out", str(out))
    assert status == 2 and stdout == ""
    assert err.count("\n") == 1 and err.startswith("composim: error: ")
    assert snapshot(out) == before


def test_cli_parquet_matches_batch_engine(cli, tmp_path):
    """trials.parquet holds run_batch's outcomes, row per trial x condition, in order."""
    out = tmp_path / "run"
    status, _, err = cli(
        "closedloop",
        "--trials",
        "800",
        "--rho",
        "0.9",
        "--interface",
        "independence,robust",
        "--out",
        str(out),
    )
    assert status == 0, err
    table = pq.read_table(out / "trials.parquet").to_pydict()
    conditions = [Condition(0.9, "independence", 0.05), Condition(0.9, "robust", 0.05)]
    for i, (c, o) in enumerate(zip(conditions, batch(conditions, 800), strict=True)):
        rows = slice(800 * i, 800 * (i + 1))
        assert set(table["interface"][rows]) == {c.interface}
        assert table["trial"][rows] == list(range(800))
        assert table["collided"][rows] == o.collided.tolist()
        assert table["swept_collided"][rows] == o.swept_collided.tolist()
        assert table["first_collision_step"][rows] == o.first_collision_step.tolist()
        assert table["stop_steps"][rows] == o.stop_steps.tolist()
        assert table["completion_time_s"][rows] == o.completion_time_s(0.2).tolist()


def test_cli_json_is_bit_identical_and_chunk_invariant(cli):
    """Same seed: the same bytes; another chunk size: the same rows; rows have the SPEC keys."""
    args = ("closedloop", "--trials", "2000", "--format", "json")
    a, b = cli(*args), cli(*args)
    c = cli(*args, "--rho", "0.9", "--chunk-trials", "700")
    assert a[0] == b[0] == c[0] == 0, a[2]
    assert a[1] == b[1]
    rows = json.loads(a[1])["rows"]
    assert json.loads(c[1])["rows"] == [r for r in rows if r["rho"] == 0.9]
    assert len(rows) == 7 * 4
    for row in rows:
        assert set(row) >= CLOSEDLOOP_KEYS
        assert row["swept_collisions"] >= row["collisions"]


def test_cli_pymunk_engine_gives_the_same_rows(cli_here):
    """--engine pymunk and --engine batch print the same rows."""
    args = (
        "closedloop",
        "--trials",
        "120",
        "--rho",
        "0.9",
        "--interface",
        "independence,oracle",
        "--seed",
        "17",
        "--format",
        "json",
    )
    a, b = cli_here(*args, "--engine", "batch"), cli_here(*args, "--engine", "pymunk")
    assert a[0] == b[0] == 0, b[2]
    assert json.loads(a[1])["rows"] == json.loads(b[1])["rows"]
