"""Section 11's pipelines in the scene engines (SPEC sections 6, 10 and 11).

- The pymunk world and the batch engine agree trial by trial, bit for bit, on every
  `SceneOutcomes` field under every pipeline: the five examples, a diagonal lane whose
  Kalman filter runs on both axes (the obstacle leaves its lane: the quadratic swept test
  runs on both), and a route along neither axis with every pipeline, regimes and (without
  the Kalman obstacle) a common error; every interface, `tracker` where a filter runs.
- A pipeline trial is a pure function of (seed, trial, obstacle, step): chunks of 1, 7,
  1024 and 3000 trials, other first trials, the `trial` command's single-trial replay, and
  the serial and process executors give the same outcomes (and bytes); adding an obstacle
  changes no error of another.
- Statistics of the closed loop, each of which can fail: under a matched filter `tracker`
  is the oracle (same covariances, same outcomes trial by trial), under a mismatched one it
  is not; the truth's velocity and position random-walk with the process's variances; the
  per-step errors have the covariance of the independent closed forms written here (a
  Riccati / Joseph recursion, the difference window) at steps 0, 5, 20 and through a regime
  switch, the difference velocity's lag-m correlation is -1/2, and a common error makes the
  two lanes of common-two-lanes correlated with the closed form's sign and size (4 SE).
- Bad pipeline parameters get one line and exit 2 (the command line, scene files, a
  sweep's params, --max-steps below a regime's first step).
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from sim.engines.scene_batch import SceneArrayPhysics, run_scene_chunk
from sim.engines.scene_run import SceneModel, run_scene_batch, scene_rule
from sim.engines.scene_step import run_scene_trials
from sim.engines.scene_world import run_scene_world_trial
from sim.experiments.scene_trial import SceneTrialConfig, replay_scene_trial
from sim.model.deployment import Condition
from sim.model.randomness import TRIAL_BLOCK
from sim.model.scene import Common, Obstacle, Regime, Robot, Scene
from sim.model.scene_draws import OneSceneTrial, SceneDraws
from sim.model.scene_outcomes import SCENE_FIELDS, SceneOutcomes
from sim.model.scenefile import BUILTIN_SCENES_DIR, load_scene

SEED = 60611
N_SE = 4.0
PIPELINES_DIR = BUILTIN_SCENES_DIR.parent / "pipelines"
EXAMPLES = (
    "kalman-crossing",
    "mismatched-crossing",
    "regimes-crossing",
    "difference-crossing",
    "common-two-lanes",
)

# A lane at 60 degrees whose Kalman filter runs on both axes: the obstacle accelerates
# across its lane too and leaves it, so the swept test bends on both route axes.
DIAGONAL_KALMAN = Scene(
    name="diagonal-kalman",
    obstacles=(
        Obstacle(
            at=3.0, heading=60.0, start=(-4.0, -0.5), speed=(0.5, 1.0), pipeline="kalman",
            sigma_z=(0.3, 0.15), q=(0.6, 0.5),
        ),
    ),
)  # fmt: skip

# A route along neither axis: a mismatched Kalman obstacle with across errors at an odd
# angle, a difference obstacle with across detections and a regime, an injected obstacle
# with regimes of its own.
ROTATED_PIPELINES = Scene(
    name="rotated-pipelines",
    robot=Robot(start=(0.0, -3.0), goal=(1.0, 2.0), max_steps=160),
    obstacles=(
        Obstacle(
            at=1.6, heading=120.0, start=(-4.0, -0.8), speed=(0.6, 1.3), pipeline="kalman",
            sigma_z=(0.25, 0.1), q=(0.5, 0.3), q_true=(0.8, 0.3),
        ),
        Obstacle(
            at=2.5, heading=90.0, start=(-4.0, -0.5), speed=(0.5, 1.0), pipeline="difference",
            sigma_z=(0.2, 0.1), window=3,
            regimes=(Regime(from_step=20, name="fog", sigma_z=(0.4, 0.2)),),
        ),
        Obstacle(
            at=3.6, heading=-60.0, start=(-5.0, -1.0), speed=(0.6, 1.2), w=0.12,
            sigma_p=(0.3, 0.1), sigma_v=(0.2, 0.05),
            regimes=(Regime(from_step=15, name="night", sigma_p=(0.5, 0.2), rho=(0.5, -0.5)),),
        ),
    ),
)  # fmt: skip

# The same route with the robot's localisation error (no Kalman obstacle: `common` is
# refused beside one), the first obstacle a difference pipeline instead.
ROTATED_COMMON = replace(
    ROTATED_PIPELINES,
    name="rotated-common",
    obstacles=(
        replace(ROTATED_PIPELINES.obstacles[0], pipeline="difference", q=(0.0, 0.0),
                q_true=None, window=4),
        *ROTATED_PIPELINES.obstacles[1:],
    ),
    common=Common(phi=0.8, sigma=0.15),
)  # fmt: skip

OWN_SCENES = {s.name: s for s in (DIAGONAL_KALMAN, ROTATED_PIPELINES, ROTATED_COMMON)}


def scene_named(name: str) -> Scene:
    return OWN_SCENES[name] if name in OWN_SCENES else load_scene(name)


def all_kalman(scene: Scene) -> bool:
    return all(o.pipeline == "kalman" for o in scene.obstacles)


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

# Every interface is deployed on pipelines somewhere: `tracker` and `conformal` on each
# scene that can take them, the others in turn (rho applies to injected obstacles only).
# High thresholds as well as low ones: collisions (swept-only ones too) are common enough
# in a block of trials to be compared, not only their absence.
TRACKER = (Condition(0.0, "tracker", 0.3), "product")
CONFORMAL = (Condition(0.9, "conformal", 0.2), "union")
OTHERS = (
    (Condition(0.0, "independence", 0.4), "product"),
    (Condition(-0.6, "budget:0.5", 0.3), "max"),
    (Condition(0.0, "empirical", 0.3), "union"),
    (Condition(0.6, "oracle", 0.05), "product"),
    (Condition(0.0, "robust", 0.3), "product"),
)
# pymunk trials per condition (the world costs ~15-100 ms a trial, the longest waits most)
WORLD_TRIALS = {
    "kalman-crossing": 20, "mismatched-crossing": 20, "regimes-crossing": 15,
    "difference-crossing": 24, "common-two-lanes": 14, "diagonal-kalman": 15,
    "rotated-pipelines": 8, "rotated-common": 8,
}  # fmt: skip


WORLD_BLOCK = TRIAL_BLOCK // 2  # the trials the batch engine runs, to pick from


def world_conditions(name: str, scene: Scene) -> list:
    """Four conditions: tracker (where every obstacle has a filter), conformal and
    others in turn."""
    s = list(WORLD_TRIALS).index(name)
    first = [TRACKER, CONFORMAL] if all_kalman(scene) else [CONFORMAL]
    return first + [OTHERS[(s + j) % len(OTHERS)] for j in range(4 - len(first))]


def telling_trials(o: SceneOutcomes, budget: int) -> list[int]:
    """Up to `budget` trials of a batch: swept-only collisions, collisions with a later
    obstacle first, with several obstacles, the other collisions, timeouts and the longest
    waits first, then the first trials."""
    order = []
    for flags in (
        o.swept_collided & ~o.collided,
        o.collided & (o.first_obstacle > 0),
        o.obstacle_collided.sum(axis=1) > 1,
        o.collided,
        o.timed_out,
    ):
        order.extend(np.flatnonzero(flags)[: max(2, budget // 4)].tolist())
    order.extend(np.argsort(-o.stop_steps, kind="stable")[:3].tolist())
    order.extend(range(budget))
    return list(dict.fromkeys(int(j) for j in order))[:budget]


@pytest.mark.parametrize("name", [*EXAMPLES, *OWN_SCENES])
def test_pymunk_world_equals_batch_engine_trial_by_trial(name):
    """On the same draws, one trial at a time in the pymunk world gives the batch engine's
    outcomes on every field, bit for bit, under every pipeline and every interface
    (`tracker` where every obstacle has a filter): trials picked from a block of 1,024 to
    include swept-only collisions, collisions with several obstacles, timeouts and long
    waits wherever the block has them (512 trials, the world costs 15-100 ms a trial)."""
    scene = scene_named(name)
    model = SceneModel(seed=SEED, n_cal=300)
    conditions = world_conditions(name, scene)
    draws = SceneDraws(SEED, 0, WORLD_BLOCK, scene)
    compared, collided, swept_only = 0, 0, 0
    for condition, combine in conditions:
        rule = scene_rule(condition, scene, model, combine)
        batch = run_scene_chunk(draws, rule, scene)
        for j in telling_trials(batch, WORLD_TRIALS[name]):
            world = run_scene_world_trial(OneSceneTrial(draws, j), rule, scene)
            differ = differing(world, batch.take([j]))
            assert not differ, (name, condition, combine, j, differ)
            compared += 1
            collided += int(batch.collided[j])
            swept_only += int(batch.swept_collided[j] and not batch.collided[j])
    draws.release()
    assert collided >= 3, (name, collided)  # contact was compared, not only its absence
    if name != "rotated-common":
        assert swept_only > 0, name  # and contact during a step only
    assert compared >= 32, compared


def test_the_diagonal_obstacle_leaves_its_lane():
    """In the diagonal Kalman scene the obstacle's across offset wanders (the quadratic
    test bends on both route axes), and the two engines agree on it step by step."""
    scene = DIAGONAL_KALMAN
    draws = SceneDraws(SEED, 0, 64, scene)
    rule = scene_rule(Condition(0.0, "oracle", 0.1), scene, SceneModel(SEED, n_cal=200))
    across = {}

    def record(step):
        across[step.k] = step.truth[0][2].copy()

    physics = SceneArrayPhysics(scene, draws.start_offset, draws.speed)
    run_scene_trials(draws, rule, physics, scene, on_step=record)
    assert np.all(across[0] == 0.0) or np.max(np.abs(across[0])) < 1e-12
    assert np.std(across[20]) > 0.3  # q = 0.5 across: sd of ~1 m after 20 steps
    seen = {}

    def record_one(step):
        seen[step.k] = float(step.truth[0][2][0])

    for j in (3, 17):
        seen.clear()
        across.clear()
        one = OneSceneTrial(draws, j)
        run_scene_world_trial(one, rule, scene, on_step=record_one)
        one_physics = SceneArrayPhysics(scene, one.start_offset, one.speed)
        run_scene_trials(one, rule, one_physics, scene, on_step=record)
        assert seen == {k: float(v[0]) for k, v in across.items()}, j
    draws.release()


# ------------------------------------------------------------ pure functions of the indices


PURE_CONDITIONS = {
    "rotated-pipelines": [
        (Condition(0.9, "conformal", 0.1), "product"),
        (Condition(-0.6, "budget:0.5", 0.2), "max"),
    ],
    "rotated-common": [
        (Condition(0.9, "conformal", 0.1), "product"),
        (Condition(0.0, "oracle", 0.2), "union"),
    ],
    "regimes-crossing": [
        (Condition(0.0, "tracker", 0.2), "product"),
        (Condition(0.0, "conformal", 0.05), "product"),
    ],
}


@pytest.mark.parametrize("name", list(PURE_CONDITIONS))
def test_outcomes_do_not_depend_on_chunks_or_first_trials(name):
    """Trials [950, 2050) (across two block boundaries) in one chunk of 3000 and in chunks
    of 1024; trials [1017, 1038) in chunks of 7 and trials [1022, 1025) in chunks of 1, each
    range on its own: each trial's outcomes are the same wherever it ran."""
    scene = scene_named(name)
    model = SceneModel(seed=SEED, n_cal=200)
    conditions = PURE_CONDITIONS[name]
    first, n = 950, 1100
    whole = run_scene_batch(conditions, n, scene, model, first_trial=first, chunk_trials=3000)
    blocks = run_scene_batch(conditions, n, scene, model, first_trial=first, chunk_trials=1024)
    parts = {(1017, 21, 7): None, (1022, 3, 1): None}
    for start, count, chunk in parts:
        parts[start, count, chunk] = run_scene_batch(
            conditions, count, scene, model, first_trial=start, chunk_trials=chunk
        )
    for i, condition in enumerate(conditions):
        assert not differing(whole[i], blocks[i]), (name, condition)
        for (start, count, chunk), runs in parts.items():
            mine = whole[i].take(slice(start - first, start - first + count))
            assert not differing(mine, runs[i]), (name, condition, start, chunk)
    assert sum(int(o.collided.sum()) for o in whole) > 0


@pytest.mark.parametrize(
    ("scene", "interfaces"),
    [
        ("kalman-crossing", ("tracker", "conformal", "independence")),
        ("common-two-lanes", ("empirical", "robust")),
    ],
)
def test_the_trial_replay_is_the_batch_trial(scene, interfaces):
    """`composim trial`'s single-trial path (`replay_scene_trial`, the pymunk world on a set
    of one trial) gives the batch's outcomes for that trial, under each interface."""
    model_scene = load_scene(scene)
    model = SceneModel(seed=SEED)
    conditions = [(Condition(0.0, name, 0.3), "product") for name in interfaces]
    batch = run_scene_batch(conditions, 600, model_scene, model, first_trial=1000)
    pick = set()
    for o in batch:
        pick.update(np.flatnonzero(o.collided)[:1].tolist())
    pick.update([0, 599])
    for j in sorted(pick):
        config = SceneTrialConfig(
            scene=scene, index=1000 + j, rho=0.0, alpha=0.3, interfaces=interfaces,
            seed=SEED,
        )  # fmt: skip
        replay = replay_scene_trial(config)
        for name, o in zip(interfaces, batch, strict=True):
            assert not differing(replay.runs[name].outcome, o.take([j])), (scene, name, j)


def test_rows_do_not_depend_on_the_executor(cli_many, tmp_path):
    """`closedloop --scene kalman-crossing` and a sweep of that scene in tasks of 200
    trials, run serially and on two worker processes: the same rows, the sweeps' JSON byte
    for byte."""
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(
        'experiment = "closedloop"\n[params]\ntrials = 500\nrho = 0.0\nalpha = 0.2\n'
        'seed = 5\nn_cal = 300\n[grid]\nscene = ["kalman-crossing"]\n'
        'interface = ["tracker", "conformal"]\n',
        encoding="utf-8",
    )
    common = ("--format", "json", "--chunk-trials", "200")
    runs = [
        ("sweep", str(sweep), "--out", str(tmp_path / "serial"), *common),
        ("sweep", str(sweep), "--out", str(tmp_path / "procs"), *common,
         "--executor", "processes", "--workers", "2"),
        ("closedloop", "--scene", "kalman-crossing", "--trials", "500", "--rho", "0",
         "--alpha", "0.2", "--seed", "5", "--n-cal", "300", "--interface",
         "tracker,conformal", "--format", "json", "--chunk-trials", "77"),
    ]  # fmt: skip
    (s1, serial, e1), (s2, procs, e2), (s3, alone, e3) = cli_many(runs, workers=3)
    assert s1 == s2 == s3 == 0, (e1, e2, e3)
    assert serial == procs
    swept, rows = json.loads(serial)["rows"], json.loads(alone)["rows"]
    assert [r["interface"] for r in swept] == [r["interface"] for r in rows]
    for a, b in zip(swept, rows, strict=True):
        for key, value in b.items():
            assert a[key] == value, key
    assert sum(r["collisions"] for r in rows) > 0


def test_another_obstacle_changes_no_error_of_the_first():
    """Appending obstacles (a difference pipeline, injected errors) to kalman-crossing
    leaves the first obstacle's truth and errors as they were, step by step and trial by
    trial (its streams are its own), while every trial runs."""
    base = load_scene("kalman-crossing")
    more = replace(
        base,
        obstacles=(
            *base.obstacles,
            Obstacle(at=1.5, heading=-90.0, pipeline="difference", sigma_z=(0.2, 0.1)),
            Obstacle(at=4.5, heading=90.0, sigma_p=(0.3, 0.1), sigma_v=(0.2, 0.1)),
        ),
    )
    model = SceneModel(seed=SEED, n_cal=100)
    seen = []
    for scene in (base, more):
        draws = SceneDraws(SEED, 900, 1300, scene)
        rule = scene_rule(Condition(0.0, "oracle", 0.05), scene, model)
        record = {}

        def on_step(step, record=record, n=draws.n_trials):
            if step.trials.size == n:
                record[step.k] = (*step.truth[0][:2], *step.errors[0][:2])

        physics = SceneArrayPhysics(scene, draws.start_offset, draws.speed)
        run_scene_trials(draws, rule, physics, scene, on_step=on_step)
        seen.append(record)
        draws.release()
    assert len(seen[0]) >= 25
    for k in seen[0]:
        if k in seen[1]:
            for a, b in zip(seen[0][k], seen[1][k], strict=True):
                assert np.array_equal(a, b), k


# ------------------------------------------------------------------- tracker and the oracle


def reports_and_covariances(rule, i: int, axis: int, k: int):
    interface = rule.axes[i][axis].interfaces[k]
    return interface.reports, np.asarray(interface.assumed_covariance(0.0))


@pytest.mark.parametrize("name", ["kalman-crossing", "regimes-crossing", "diagonal-kalman"])
def test_matched_tracker_is_the_oracle_trial_by_trial(name):
    """Under a matched filter the filter's P is the true law: at every step and axis the
    tracker and the oracle are given the same reports and the same 2x2 covariance (to
    rounding), and they give the same outcomes trial by trial on 3,000 trials (every go and
    stop; the go-risk sums to rounding)."""
    scene = scene_named(name)
    model = SceneModel(seed=SEED, n_cal=200)
    alphas = (0.05, 0.3)
    conditions = [(Condition(0.0, i, a), "product") for a in alphas for i in ("tracker", "oracle")]
    rules = [scene_rule(c, scene, model, combine) for c, combine in conditions]
    for k in range(scene.robot.max_steps):
        for axis in (0, 1):
            if rules[0].axes[0][axis] is None:
                continue
            (r1, c1), (r2, c2) = (reports_and_covariances(r, 0, axis, k) for r in rules[:2])
            assert r1 == r2, (name, k, axis)
            np.testing.assert_allclose(c1, c2, rtol=1e-12, atol=0.0)
    runs = run_scene_batch(conditions, 3000, scene, model)
    for j in range(0, len(runs), 2):
        tracker, oracle = runs[j], runs[j + 1]
        differ = [d for d in differing(tracker, oracle) if d[0] != "go_risk_sum"]
        assert not differ, (name, conditions[j], differ)
        # the same decisions; the risks of p + tau v composed as P_pp + 2 tau P_pv + tau^2
        # P_vv or as sp^2 + 2 tau rho sp sv + tau^2 sv^2 differ by rounding only
        np.testing.assert_allclose(tracker.go_risk_sum, oracle.go_risk_sum, rtol=1e-12)
    assert sum(int(o.collided.sum()) for o in runs) > 0


def test_mismatched_tracker_is_not_the_oracle():
    """Under mismatched-crossing (q_true = 2 q) the filter's P understates the true law:
    the tracker's covariance is smaller than the oracle's at every step, so it goes where
    the oracle waits: their outcomes differ on some trials, and the tracker collides at
    least as often over 3,000 trials."""
    scene = load_scene("mismatched-crossing")
    model = SceneModel(seed=SEED, n_cal=200)
    tracker = scene_rule(Condition(0.0, "tracker", 0.05), scene, model)
    oracle = scene_rule(Condition(0.0, "oracle", 0.05), scene, model)
    for k in (0, 10, 100):
        _, p = reports_and_covariances(tracker, 0, 0, k)
        _, s = reports_and_covariances(oracle, 0, 0, k)
        assert p[0, 0] < s[0, 0] and p[1, 1] < s[1, 1], k
        for tau in (0.5, 2.0):
            a = tracker.axes[0][0].interfaces[k].composed_variance(tau)
            b = oracle.axes[0][0].interfaces[k].composed_variance(tau)
            assert a < 0.9 * b, (k, tau)
    conditions = [(Condition(0.0, i, 0.05), "product") for i in ("tracker", "oracle")]
    t, o = run_scene_batch(conditions, 3000, scene, model)
    assert differing(t, o)
    assert int(t.collided.sum()) >= int(o.collided.sum())
    assert t.stop_steps.sum() < o.stop_steps.sum()


# ------------------------------------------------------------------ the truth and the errors


def record_steps(scene: Scene, condition: Condition, n: int, steps):
    """Per step of `steps`: per obstacle, (truth, errors, estimates) arrays of n trials
    (all running there), from the batch engine (the trials cut short after the last)."""
    scene = scene.with_max_steps(max(steps) + 1)
    draws = SceneDraws(SEED, 0, n, scene)
    rule = scene_rule(condition, scene, SceneModel(SEED, n_cal=200))
    out = {}

    def on_step(step):
        if step.k in steps:
            assert step.trials.size == n, step.k  # no trial has ended yet
            out[step.k] = [
                (step.truth[i], step.errors[i], step.estimates[i]) for i in range(scene.n_obstacles)
            ]

    physics = SceneArrayPhysics(scene, draws.start_offset, draws.speed)
    run_scene_trials(draws, rule, physics, scene, on_step=on_step)
    draws.release()
    return out, rule


def assert_moments(samples: dict[str, np.ndarray], covariance: dict, what) -> None:
    """Zero means and the given (co)variances of Gaussian samples, each within N_SE
    standard errors (known zero mean: var(x y) = C_xy^2 + C_xx C_yy)."""
    names = list(samples)
    n = len(samples[names[0]])
    var = {a: covariance[a, a] for a in names}
    for a in names:
        mean = float(np.mean(samples[a]))
        assert abs(mean) <= N_SE * np.sqrt(var[a] / n), (what, a, mean)
    for (a, b), c in covariance.items():
        got = float(np.mean(samples[a] * samples[b]))
        se = np.sqrt((c * c + var[a] * var[b]) / n)
        assert abs(got - c) <= N_SE * se, (what, a, b, got, c, se)


def kalman_reference(dt, sigma_z, q, q_true, steps):
    """Per step, the filter's P and the true error law after the step's detection: a plain
    Riccati / Joseph iteration (no scipy), iterated to the steady state of step 0's values
    (until nothing changes by more than 1e-15 relative) and then through the given per-step
    values (the motion into step k is step k-1's)."""

    def predict(c, qq):
        f = np.array([[1.0, dt], [0.0, 1.0]])
        g = np.array([dt * dt / 2.0, dt])
        return f @ c @ f.T + qq * qq * np.outer(g, g)

    def update(p_prior, s_prior, r):
        gain = p_prior[:, 0] / (p_prior[0, 0] + r)
        m = np.eye(2) - np.outer(gain, [1.0, 0.0])
        return m @ p_prior @ m.T + r * np.outer(gain, gain), m @ s_prior @ m.T + r * np.outer(
            gain, gain
        )

    p = s = np.eye(2)
    for _ in range(100_000):
        p_new, s_new = update(predict(p, q[0]), predict(s, q_true[0]), sigma_z[0] ** 2)
        still = np.allclose(p_new, p, rtol=1e-15, atol=0) and np.allclose(
            s_new, s, rtol=1e-15, atol=0
        )
        p, s = p_new, s_new
        if still:
            break
    else:
        raise AssertionError("the reference iteration did not converge")
    ps, ss = [p], [s]
    for k in range(1, steps):
        p, s = update(predict(p, q[k - 1]), predict(s, q_true[k - 1]), sigma_z[k] ** 2)
        ps.append(p)
        ss.append(s)
    return ps, ss


def difference_reference(dt, m, sz, k, sc=0.0, phi=0.0):
    """The difference pipeline's (e_p, e_v) law at step k: e_p = n_k + c, e_v = (n_k -
    n_{k-m} + c_k - c_{k-m}) / (m dt), sz(j) the detection sd at step j (step 0's before)."""
    now, then = sz(k), sz(k - m if k >= m else 0)
    span, shared = m * dt, sc * sc * (1.0 - phi**m)
    return np.array(
        [
            [now**2 + sc**2, (now**2 + shared) / span],
            [(now**2 + shared) / span, (now**2 + then**2 + 2 * shared) / span**2],
        ]
    )


def axis_errors(record, k, i=0, axis=0):
    truth, errors, estimates = record[k][i]
    e_p, e_v = errors[2 * axis], errors[2 * axis + 1]
    # the errors are the estimates minus the truth, exactly
    assert np.array_equal(e_p, estimates[2 * axis] - truth[2 * axis])
    assert np.array_equal(e_v, estimates[2 * axis + 1] - truth[2 * axis + 1])
    return e_p, e_v


def assert_axis_law(record, k, cov, what, i=0, axis=0):
    e_p, e_v = axis_errors(record, k, i, axis)
    assert_moments(
        {"p": e_p, "v": e_v},
        {("p", "p"): cov[0, 0], ("v", "v"): cov[1, 1], ("p", "v"): cov[0, 1]},
        what,
    )


N_STAT = 20_000


@pytest.mark.parametrize(
    ("name", "steps"),
    [
        ("kalman-crossing", (0, 5, 20)),
        ("mismatched-crossing", (0, 5, 20)),
        ("regimes-crossing", (0, 11, 12, 13, 16, 23)),
        ("diagonal-kalman", (0, 5, 20)),
    ],
)
def test_kalman_errors_have_the_reference_law_at_each_step(name, steps):
    """The errors of the tracked obstacle, recorded through the step rule on 20,000 trials,
    have at each step the covariance of a plain Riccati / Joseph iteration written here
    (the true law, also under mismatch and through the switch to rain at step 12), and the
    reported sigmas are its square roots; the same on the across axis where it has a
    filter. Every moment within 4 SE."""
    scene = scene_named(name)
    record, rule = record_steps(scene, Condition(0.0, "independence", 0.05), N_STAT, set(steps))
    o, dt = scene.obstacles[0], scene.robot.dt
    for axis in (0, 1):
        if o.exact(axis):
            continue
        values = [o.values_at(k) for k in range(24)]
        p, s = kalman_reference(
            dt,
            [v.sigma_z[axis] for v in values],
            [v.q[axis] for v in values],
            [v.q_true[axis] for v in values],
            24,
        )
        for k in steps:
            # the filter's own P (the tracker's) and the reports (the true law's sigmas)
            schedule = rule.axes[0][axis].schedule
            np.testing.assert_allclose(schedule.covariance[k], s[k], rtol=1e-9, atol=1e-15)
            own = schedule.filter_covariance[k]
            np.testing.assert_allclose(own, p[k], rtol=1e-9, err_msg=str((k, axis)))
            reports = rule.axes[0][axis].interfaces[k].reports
            assert reports.sigma_p == pytest.approx(np.sqrt(s[k][0, 0]), rel=1e-9), (k, axis)
            assert reports.sigma_v == pytest.approx(np.sqrt(s[k][1, 1]), rel=1e-9), (k, axis)
            assert_axis_law(record, k, s[k], (name, k, axis), axis=axis)
    if name == "regimes-crossing":  # the switch shows: the law at 13 is not clear's
        assert s[13][0, 0] > 1.3 * s[11][0, 0]


@pytest.mark.parametrize("name", ["kalman-crossing", "mismatched-crossing", "diagonal-kalman"])
def test_the_truth_random_walks_with_the_process_variance(name):
    """A Kalman obstacle's true velocity after k steps is its start plus a random walk of
    variance k dt^2 q_true^2, and its position moves by the process's
    q_true^2 dt^4 sum_{i<k} (i + 1/2)^2 beyond x_0 + k dt u_0 (each axis that has a filter;
    the positions are the engine's, so its moves are checked too); 4 SE."""
    scene = scene_named(name)
    steps = (0, 5, 20)
    record, _ = record_steps(scene, Condition(0.0, "oracle", 0.05), N_STAT, set(steps))
    o, dt = scene.obstacles[0], scene.robot.dt
    for axis in (0, 1):
        if o.exact(axis):
            continue
        q = o.values_at(0).q_true[axis]
        x0, u0 = record[0][0][0][2 * axis], record[0][0][0][2 * axis + 1]
        for k in steps[1:]:
            x, u = record[k][0][0][2 * axis], record[k][0][0][2 * axis + 1]
            walk = u - u0
            drift = x - x0 - k * dt * u0
            var_u = k * dt * dt * q * q
            var_x = q * q * dt**4 * sum((i + 0.5) ** 2 for i in range(k))
            cov_xu = q * q * dt**3 * sum(i + 0.5 for i in range(k))
            assert_moments(
                {"u": walk, "x": drift},
                {("u", "u"): var_u, ("x", "x"): var_x, ("x", "u"): cov_xu},
                (name, axis, k),
            )


@pytest.mark.parametrize(
    ("name", "steps"),
    [("difference-crossing", (0, 4, 5, 20)), ("fog-difference", (0, 7, 8, 10, 12, 13, 20))],
)
def test_difference_errors_have_the_closed_form_law(name, steps):
    """The difference pipeline's errors have at each step the law of the window written
    here (through a regime switch at step 8 the window mixes the two sigma_z for m = 5
    steps), and its velocity errors m steps apart correlate by -1/2 (the window shares a
    detection); 4 SE."""
    base = load_scene("difference-crossing")
    if name == "fog-difference":
        o = replace(base.obstacles[0], regimes=(Regime(8, "fog", sigma_z=(0.5, 0.0)),))
        base = replace(base, name=name, obstacles=(o,))
    all_steps = set(steps) | {15}
    record, rule = record_steps(base, Condition(0.0, "independence", 0.05), N_STAT, all_steps)
    o, dt = base.obstacles[0], base.robot.dt
    m = o.window

    def sz(j):
        return o.values_at(j).sigma_z[0]

    for k in steps:
        cov = difference_reference(dt, m, sz, k)
        np.testing.assert_allclose(rule.axes[0][0].schedule.covariance[k], cov, rtol=1e-12)
        reports = rule.axes[0][0].interfaces[k].reports
        assert reports.sigma_p == pytest.approx(np.sqrt(cov[0, 0]), rel=1e-12)
        assert reports.sigma_v == pytest.approx(np.sqrt(cov[1, 1]), rel=1e-12)
        assert_axis_law(record, k, cov, (name, k))
    # lag m: e_v_k and e_v_{k+m} share n_k with opposite signs; e_p_k and e_v_{k+m} too
    e_p, e_v = axis_errors(record, 15)
    _, e_v_m = axis_errors(record, 20)
    span = m * dt
    assert sz(10) == sz(15) == sz(20)
    assert_moments(
        {"v": e_v, "vm": e_v_m, "p": e_p},
        {
            ("v", "v"): (sz(15) ** 2 + sz(10) ** 2) / span**2,
            ("vm", "vm"): (sz(20) ** 2 + sz(15) ** 2) / span**2,
            ("p", "p"): sz(15) ** 2,
            ("p", "v"): sz(15) ** 2 / span,
            ("v", "vm"): -(sz(15) ** 2) / span**2,
            ("p", "vm"): -(sz(15) ** 2) / span,
        },
        (name, "lag"),
    )
    corr = np.corrcoef(e_v, e_v_m)[0, 1]
    assert abs(corr + 0.5) < N_SE * (1 - 0.25) / np.sqrt(N_STAT), corr


def test_the_common_error_correlates_the_two_lanes():
    """common-two-lanes: each obstacle's errors have the window's law with the common error
    (sc^2 on the position, 2 sc^2 (1 - phi^m) in the window), and since the lanes drive +y
    and -y the common error enters their along axes with opposite signs: cov(e_p1, e_p2) =
    -sc^2 (correlation -sc^2 / (sc^2 + sz^2) = -0.39), cov(e_v1, e_v2) = -2 sc^2 (1 -
    phi^m) / (m dt)^2 and cov(e_p1, e_v2) = -sc^2 (1 - phi^m) / (m dt); 4 SE at steps 0, 5
    and 20."""
    scene = load_scene("common-two-lanes")
    steps = (0, 5, 20)
    record, rule = record_steps(scene, Condition(0.0, "oracle", 0.05), N_STAT, set(steps))
    dt, sc, phi = scene.robot.dt, scene.common.sigma, scene.common.phi
    m = scene.obstacles[0].window
    span, shared = m * dt, sc * sc * (1.0 - phi**m)
    for k in steps:
        samples, cov = {}, {}
        for i, o in enumerate(scene.obstacles):
            law = difference_reference(dt, o.window, lambda j, o=o: o.sigma_z[0], k, sc, phi)
            np.testing.assert_allclose(rule.axes[i][0].schedule.covariance[k], law, rtol=1e-12)
            reports = rule.axes[i][0].interfaces[k].reports
            assert reports.sigma_p == pytest.approx(np.sqrt(law[0, 0]), rel=1e-12)
            assert reports.sigma_v == pytest.approx(np.sqrt(law[1, 1]), rel=1e-12)
            samples[f"p{i}"], samples[f"v{i}"] = axis_errors(record, k, i)
            cov[f"p{i}", f"p{i}"], cov[f"v{i}", f"v{i}"] = law[0, 0], law[1, 1]
            cov[f"p{i}", f"v{i}"] = law[0, 1]
        cov["p0", "p1"] = -sc * sc
        cov["v0", "v1"] = -2.0 * shared / span**2
        cov["p0", "v1"] = cov["p1", "v0"] = -shared / span
        assert_moments(samples, cov, ("common-two-lanes", k))
        corr = float(np.corrcoef(samples["p0"], samples["p1"])[0, 1])
        expected = -sc * sc / (sc * sc + scene.obstacles[0].sigma_z[0] ** 2)
        assert expected == pytest.approx(-0.39, abs=0.005)
        assert abs(corr - expected) < N_SE * (1 - expected**2) / np.sqrt(N_STAT), (k, corr)


# -------------------------------------------------------------------- bad parameters: exit 2


def edited(example: str, old: str, new: str) -> str:
    text = (PIPELINES_DIR / f"{example}.toml").read_text(encoding="utf-8")
    assert old in text, (example, old)
    return text.replace(old, new, 1)


MIXED = """name = "mixed"
[[obstacle]]
at = 2.0
pipeline = "kalman"
sigma_z = [0.3, 0.0]
q = [0.5, 0.0]
[[obstacle]]
at = 4.0
heading = -90.0
"""

BAD_FILES = {  # a scene file -> words the error line must contain
    "q 0": (edited("kalman-crossing", "q = [0.5, 0.0]", "q = [0.0, 0.0]"), ("q[0]", "0.0")),
    "q < 0": (edited("kalman-crossing", "q = [0.5, 0.0]", "q = [-0.5, 0.0]"), ("q[0]",)),
    "q 0 across": (
        edited("kalman-crossing", "sigma_z = [0.3, 0.0]", "sigma_z = [0.3, 0.2]"),
        ("q[1]", "across"),
    ),
    "q 0 in a regime": (
        edited("regimes-crossing", "sigma_z = [0.6, 0.0]", "q = [0.0, 0.0]"),
        ("regime[2].q[0]",),
    ),
    "q_true < 0": (
        edited("mismatched-crossing", "q_true = [1.0, 0.0]", "q_true = [-1.0, 0.0]"),
        ("q_true[0]",),
    ),
    "window 0": (edited("difference-crossing", "window = 5 ", "window = 0 "), ("window", "0")),
    "window < 0": (edited("difference-crossing", "window = 5 ", "window = -2 "), ("window",)),
    "window 2.5": (edited("difference-crossing", "window = 5 ", "window = 2.5 "), ("window",)),
    "phi 1": (edited("common-two-lanes", "phi = 0.9 ", "phi = 1.0 "), ("common.phi", "[0, 1)")),
    "phi < 0": (edited("common-two-lanes", "phi = 0.9 ", "phi = -0.1 "), ("common.phi",)),
    "phi 1.5": (edited("common-two-lanes", "phi = 0.9 ", "phi = 1.5 "), ("common.phi",)),
    "regime at max_steps": (
        edited("regimes-crossing", "from_step = 12 ", "from_step = 150 "),
        ("from_step", "150", "max_steps"),
    ),
    "regime beyond max_steps": (
        edited("regimes-crossing", "from_step = 12 ", "from_step = 400 "),
        ("from_step", "400"),
    ),
    "unknown pipeline": (
        edited("kalman-crossing", 'pipeline = "kalman"', 'pipeline = "kalmann"'),
        ("kalmann", "kalman"),
    ),
    "pipeline common": (
        edited("kalman-crossing", 'pipeline = "kalman"', 'pipeline = "common"'),
        ("common", "pipeline"),
    ),
    "kalman with common": (
        edited("kalman-crossing", "[[obstacle]]", "[common]\nphi = 0.5\nsigma = 0.1\n[[obstacle]]"),
        ("common", "kalman"),
    ),
}  # fmt: skip

BAD_OPTIONS = {  # options -> words the error line must contain
    "tracker on difference": (
        ("closedloop", "--scene", "difference-crossing", "--interface", "tracker"),
        ("tracker", "difference"),
    ),
    "tracker on common": (
        ("closedloop", "--scene", "common-two-lanes", "--interface", "oracle,tracker"),
        ("tracker",),
    ),
    "tracker on injected": (
        ("closedloop", "--scene", "crossing", "--interface", "tracker"),
        ("tracker", "injected"),
    ),
    "tracker without a scene": (("closedloop", "--interface", "tracker"), ("tracker",)),
    "tracker on a mixed scene": (
        ("closedloop", "--scene", "MIXED", "--interface", "tracker"),
        ("tracker", "obstacle 2"),
    ),
    "tracker in trial": (
        ("trial", "--scene", "difference-crossing", "--interface", "tracker", "--index", "1"),
        ("tracker",),
    ),
    "max-steps below a regime": (
        ("closedloop", "--scene", "regimes-crossing", "--max-steps", "10"),
        ("--max-steps", "rain", "12"),
    ),
    "max-steps at a regime": (
        ("closedloop", "--scene", "regimes-crossing", "--max-steps", "12"),
        ("--max-steps", "rain"),
    ),
    "max-steps below a regime in trial": (
        ("trial", "--scene", "regimes-crossing", "--max-steps", "5", "--index", "2"),
        ("--max-steps", "rain"),
    ),
    "max-steps below a regime with pymunk": (
        ("closedloop", "--scene", "regimes-crossing", "--max-steps", "3", "--engine", "pymunk"),
        ("--max-steps",),
    ),
}  # fmt: skip


def bad_file_args(case: str, tmp_path) -> tuple[str, ...]:
    path = tmp_path / "bad.toml"
    path.write_text(BAD_FILES[case][0], encoding="utf-8")
    return ("closedloop", "--scene", str(path), "--trials", "10")


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_pipeline_file_is_one_line_and_exit_2(case, cli_here, tmp_path, assert_usage_error):
    status, out, err = cli_here(*bad_file_args(case, tmp_path))
    assert_usage_error(status, out, err)
    for word in BAD_FILES[case][1]:
        assert word in err, (case, err)


@pytest.mark.parametrize("case", list(BAD_OPTIONS))
def test_bad_pipeline_options_are_one_line_and_exit_2(case, cli_here, tmp_path, assert_usage_error):
    mixed = tmp_path / "mixed.toml"
    mixed.write_text(MIXED, encoding="utf-8")
    args, words = BAD_OPTIONS[case]
    args = [str(mixed) if a == "MIXED" else a for a in args]
    if args[0] == "closedloop":
        args += ["--trials", "10"]
    status, out, err = cli_here(*args)
    assert_usage_error(status, out, err)
    for word in words:
        assert word in err, (case, err)


def test_a_sweep_with_a_step_limit_below_a_regime_is_one_line(
    cli_here, tmp_path, assert_usage_error
):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(
        'experiment = "closedloop"\n[params]\ntrials = 20\nmax_steps = 10\n'
        '[grid]\nscene = ["kalman-crossing", "regimes-crossing"]\n',
        encoding="utf-8",
    )
    status, out, err = cli_here("sweep", str(sweep), "--out", str(tmp_path / "s"))
    assert_usage_error(status, out, err)
    assert "max_steps" in err and "rain" in err, err


def test_bad_pipeline_input_in_a_real_process(cli_many, tmp_path, assert_usage_error):
    """Through `python -m sim.cli`: the same one line and exit 2."""
    runs = [
        bad_file_args("window 0", tmp_path),
        ("closedloop", "--scene", "regimes-crossing", "--max-steps", "10", "--trials", "5"),
    ]
    for status, out, err in cli_many(runs, workers=2):
        assert_usage_error(status, out, err)


def test_a_step_limit_after_every_regime_runs(cli_here):
    """--max-steps just beyond the last regime's first step is fine."""
    status, out, err = cli_here(
        "closedloop", "--scene", "regimes-crossing", "--max-steps", "13", "--trials", "20",
        "--interface", "tracker", "--format", "json",
    )  # fmt: skip
    assert status == 0, err
    assert json.loads(out)["rows"][0]["trials"] == 20
