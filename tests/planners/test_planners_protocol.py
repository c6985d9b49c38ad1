"""The planner protocol (planners.base), its registry and the built-in planners.

- `go-stop` through the protocol is the former `ScenePlanner.plan`, bit for bit, on random
  estimates under every interface and combination (the former code is kept here).
- `speed` picks the fastest admissible speed of `SPEED_FRACTIONS`, against closed-form
  Gaussian risks (scipy.stats.norm).
- Under `speed` the outcomes are deterministic and do not depend on the chunk size, and
  the pymunk world equals the batch engine trial by trial.
- `check_plan` refuses each kind of bad plan; a plug-in's bad plan is one line naming the
  planner, the step and the trial; the registry refuses what is not a planner class.
- `--planner` is checked in one line with a hint; closedloop runs `speed` without --scene.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
from scipy.stats import norm

from estimators.interfaces import INTERFACES, Evidence, MarginalReport, make_interface
from estimators.predictions import GaussianPrediction
from estimators.registry import PluginError
from planners.base import (
    PLANNERS,
    ObstaclePlan,
    Planner,
    RobotState,
    ScenePlan,
    _accept,
    available_planners,
    check_plan,
    combine_risks,
    forecasts_of,
    make_planner,
)
from planners.scene import COMBINE, SPEED_FRACTIONS, GoStopPlanner, SpeedPlanner
from sim.engines.scene_batch import run_scene_chunk
from sim.engines.scene_run import SceneModel, run_scene_batch, scene_rule
from sim.engines.scene_world import run_scene_world_trial
from sim.model.deployment import Condition
from sim.model.scene import CROSSING_SCENE, Obstacle, Robot, Scene
from sim.model.scene_draws import OneSceneTrial, SceneDraws
from sim.model.scene_outcomes import SCENE_FIELDS
from sim.model.scenefile import load_scene

SEED = 24680

# Two crossings, the second with across-lane errors: both factors of q_i are exercised.
TWO = Scene(
    name="two",
    robot=Robot(start=(-3.0, 0.0), goal=(3.0, 0.0)),
    obstacles=(
        Obstacle(at=2.0, heading=90.0, start=(-4.0, -0.5), speed=(0.5, 1.0)),
        Obstacle(
            at=4.0, heading=-90.0, start=(-4.0, -0.5), speed=(0.5, 1.0),
            sigma_p=(0.3, 0.1), sigma_v=(0.2, 0.05), rho=(0.7, -0.4),
        ),
    ),
)  # fmt: skip


def old_scene_plan(planner, interfaces, u, estimates, motions=None):
    """`ScenePlanner.plan` as it was before the protocol (the reference)."""
    u = np.asarray(u, dtype=float)
    plans, open_risks = [], []
    committed_all = np.ones(u.shape, dtype=bool)
    if motions is None:
        motions = ((None, None),) * len(planner.crossings)
    for c, (along, across), (pa, va, pc, vc), (m_a, m_c) in zip(
        planner.crossings, interfaces, estimates, motions, strict=True
    ):
        tau = np.maximum(0.0, c - u) / planner.speed
        law_a = along.predict(pa, va, tau, m_a)
        risk = law_a.probability_within(planner.radius)
        law_c = None
        if across is not None:
            law_c = across.predict(pc, vc, tau, m_c)
            risk = risk * law_c.probability_within(planner.radius)
        committed = u > c + planner.commit
        committed_all &= committed
        plans.append(ObstaclePlan(tau, law_a, law_c, risk, committed))
        open_risks.append(np.where(committed, 0.0, risk) if len(planner.crossings) > 1 else risk)
    combined = combine_risks(open_risks, planner.combine)
    go = committed_all | (combined < planner.alpha)
    return ScenePlan(tuple(plans), combined, go, committed_all)


def new_plan(planner, interfaces, u, estimates, motions=None):
    forecasts = forecasts_of(
        planner.crossings, planner.commit, planner.radius, interfaces, u, estimates, motions
    )
    return planner.plan(RobotState(u, planner.speed, 0.2), forecasts)


def random_estimates(rng, n, interfaces):
    out = []
    for _, across in interfaces:
        pa, va = rng.normal(-1.5, 1.5, n), rng.uniform(0.3, 1.2, n)
        if across is None:
            out.append((pa, va, None, None))
        else:
            out.append((pa, va, rng.normal(0, 0.2, n), rng.normal(0, 0.1, n)))
    return out


def same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


def law_values(law):
    if law is None:
        return None
    return [np.asarray(law.probability_within(r)) for r in (0.2, 0.5, 1.3)]


INTERFACE_NAMES = [
    f"{k}:0.5" if c.takes_parameter else k for k, c in INTERFACES.items() if c.in_all
]


@pytest.mark.parametrize("name", INTERFACE_NAMES)
@pytest.mark.parametrize("scene", ["crossing", "two"])
def test_go_stop_is_the_former_scene_planner_bit_for_bit(name, scene):
    sc = TWO if scene == "two" else CROSSING_SCENE
    rng = np.random.default_rng(abs(hash((name, scene))) % 2**32)
    model = SceneModel(seed=SEED, n_cal=300)
    for combine in COMBINE:
        rule = scene_rule(Condition(0.6, name, 0.05), sc, model, combine)
        assert type(rule.planner) is GoStopPlanner
        n = 257
        u = np.concatenate([rng.uniform(-3.5, 3.5, n - 3), [2.3, 4.3, -3.0]])
        estimates = random_estimates(rng, n, rule.interfaces)
        old = old_scene_plan(rule.planner, rule.interfaces, u, estimates)
        new = new_plan(rule.planner, rule.interfaces, u, estimates)
        assert new.speed is None
        for field in ("risk", "go", "committed"):
            assert same(getattr(old, field), getattr(new, field)), (name, combine, field)
        for a, b in zip(old.obstacles, new.obstacles, strict=True):
            assert same(a.tau, b.tau) and same(a.risk, b.risk) and same(a.committed, b.committed)
            for la, lb in ((a.along, b.along), (a.across, b.across)):
                va, vb = law_values(la), law_values(lb)
                assert (va is None) == (vb is None)
                if va is not None:
                    assert all(same(x, y) for x, y in zip(va, vb, strict=True))
        assert 0 < int(old.go.sum()) < n  # both decisions were compared


# ------------------------------------------------------------------ speed, closed form


def gaussian_risk(p, v, tau, sp, sv, r):
    """q = P(|Y| <= r), Y ~ N(p + tau v, sp^2 + tau^2 sv^2) (independence)."""
    m, s = p + tau * v, np.sqrt(sp**2 + tau**2 * sv**2)
    return norm.cdf((r - m) / s) - norm.cdf((-r - m) / s)


def test_speed_picks_the_fastest_admissible_speed():
    sp, sv, r, alpha, full, commit = 0.3, 0.2, 0.5, 0.05, 1.0, 0.3
    crossings = (2.0, 3.5)
    reports = MarginalReport(sp, sv)
    interface = make_interface("independence", reports, Evidence())
    interfaces = ((interface, None), (interface, None))
    rng = np.random.default_rng(7)
    n = 4000
    u = rng.uniform(-1.0, 4.0, n)
    estimates = [
        (rng.uniform(-4.0, 1.0, n), rng.uniform(0.3, 1.2, n), None, None) for _ in crossings
    ]
    planner = make_planner(
        "speed", alpha=alpha, radius=r, speed=full, commit=commit, crossings=crossings
    )
    assert isinstance(planner, SpeedPlanner)
    plan = new_plan(planner, interfaces, u, estimates)

    committed = [u > c + commit for c in crossings]
    expected = np.zeros(n)
    margin = np.full(n, np.inf)  # distance of a deciding risk from alpha
    for j in range(n):
        if all(c[j] for c in committed):
            expected[j] = full
            continue
        for fraction in SPEED_FRACTIONS:
            s = full * fraction
            clear = 1.0
            for c, (p, v, _, _), done in zip(crossings, estimates, committed, strict=True):
                q = 0.0 if done[j] else gaussian_risk(p[j], v[j], max(0.0, c - u[j]) / s, sp, sv, r)
                clear *= 1.0 - q
            risk = 1.0 - clear
            margin[j] = min(margin[j], abs(risk - alpha))
            if risk < alpha:
                expected[j] = s
                break
    clear = margin > 1e-9  # away from ties between float paths
    assert clear.mean() > 0.99
    assert np.array_equal(plan.speed[clear], expected[clear])
    for level in (*(full * f for f in SPEED_FRACTIONS), 0.0):
        assert np.count_nonzero(plan.speed == level) > 20, level  # every choice occurs
    assert np.array_equal(plan.go, plan.speed > 0)
    # the plan's risk is the combined risk at the speed chosen (full speed where it stops)
    at = np.where(plan.speed > 0, plan.speed, full)
    qs = [
        np.where(done, 0.0, gaussian_risk(p, v, np.maximum(0.0, c - u) / at, sp, sv, r))
        for c, (p, v, _, _), done in zip(crossings, estimates, committed, strict=True)
    ]
    assert np.allclose(plan.risk, 1 - (1 - qs[0]) * (1 - qs[1]), rtol=0, atol=1e-12)
    assert np.all(plan.risk[(plan.speed > 0) & ~plan.committed] < alpha)


# ---------------------------------------------------------- speed in the engines


def differing(a, b) -> list[str]:
    return [f for f in SCENE_FIELDS if not np.array_equal(getattr(a, f), getattr(b, f))]


SPEED = SceneModel(seed=SEED, n_cal=400, planner="speed")
CONDITIONS = [
    (Condition(0.9, "independence", 0.05), "product"),
    (Condition(-0.9, "oracle", 0.1), "union"),
]


def test_speed_is_deterministic_and_does_not_depend_on_the_chunk():
    scene = load_scene("two-lanes")
    runs = [
        run_scene_batch(CONDITIONS, 300, scene, SPEED, chunk_trials=chunk, first_trial=5)
        for chunk in (256, 7, 256)
    ]
    ones = run_scene_batch(CONDITIONS, 40, scene, SPEED, chunk_trials=1, first_trial=5)
    for a, b in zip(runs[0], runs[2], strict=True):
        assert not differing(a, b)  # two runs, identical
    for a, b, c in zip(runs[0], runs[1], ones, strict=True):
        assert not differing(a, b)
        assert not differing(a.take(list(range(40))), c)
    # the speed planner is not go-stop on these trials
    plain = run_scene_batch(
        CONDITIONS, 300, scene, replace(SPEED, planner="go-stop"), first_trial=5
    )
    assert any(differing(a, b) for a, b in zip(runs[0], plain, strict=True))


@pytest.mark.parametrize(
    ("name", "trials"), [("crossing", 300), ("two-lanes", 200), ("diagonal", 200)]
)
def test_pymunk_world_equals_batch_under_speed(name, trials):
    scene = load_scene(name)
    draws = SceneDraws(SEED, 0, trials, scene)
    speeds: set[float] = set()

    def seen(step):
        speeds.update(np.unique(step.plan.speed).tolist())

    collided = 0
    for condition, combine in CONDITIONS[:1]:
        rule = scene_rule(condition, scene, SPEED, combine)
        batch = run_scene_chunk(draws, rule, scene, seen)
        for j in range(trials):
            world = run_scene_world_trial(OneSceneTrial(draws, j), rule, scene)
            assert not differing(world, batch.take([j])), (name, j)
        collided += int(batch.collided.sum())
    draws.release()
    assert {0.25, 0.5, 0.75} <= speeds  # slower speeds were driven, not only go/stop


# ------------------------------------------------------------------ checks and registry


def good_plan(n=3):
    law = GaussianPrediction(mean=np.zeros(n), variance=np.ones(n))
    obstacle = ObstaclePlan(np.ones(n), law, None, np.zeros(n), np.zeros(n, dtype=bool))
    return ScenePlan((obstacle,), np.zeros(n), np.ones(n, dtype=bool), np.zeros(n, dtype=bool))


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (lambda p: "not a plan", "not a ScenePlan"),
        (lambda p: replace(p, go=np.ones(3)), "bool array"),
        (lambda p: replace(p, go=np.ones(4, dtype=bool)), "shape (3,)"),
        (lambda p: replace(p, go=[True, True, True]), "bool array"),
        (lambda p: replace(p, risk=np.array([0.0, np.nan, 0.0])), "risk nan"),
        (lambda p: replace(p, risk=np.array([0.0, 1.5, 0.0])), "risk 1.5"),
        (lambda p: replace(p, risk=np.array([-0.1, 0.0, 0.0])), "risk -0.1"),
        (lambda p: replace(p, risk=np.array([0.0, np.inf, 0.0])), "risk inf"),
        (lambda p: replace(p, risk=np.zeros(2)), "risk has shape"),
        (lambda p: replace(p, speed=np.array([0.5, -0.1, 0.0])), "speed -0.1"),
        (lambda p: replace(p, speed=np.array([0.5, 1.2, 0.0])), "speed 1.2"),
        (lambda p: replace(p, speed=np.array([0.5, np.nan, 0.0])), "speed nan"),
        (lambda p: replace(p, speed=np.zeros(2)), "speed has shape"),
        (lambda p: replace(p, committed=np.zeros(3)), "committed"),
        (lambda p: replace(p, obstacles=()), "sequence of 1 ObstaclePlan"),
        (lambda p: replace(p, obstacles=("x",)), "obstacles[1] is a str"),
        (lambda p: replace(p, obstacles=(replace(p.obstacles[0], along=None),)), "not a law"),
        (lambda p: replace(p, obstacles=(replace(p.obstacles[0], risk=np.zeros(2)),)), "shape"),
    ],
)
def test_check_plan_rejects_each_kind_of_bad_plan(change, words):
    check_plan(good_plan(), 3, 1.0, 1)
    check_plan(replace(good_plan(), speed=np.array([0.0, 0.5, 1.0])), 3, 1.0, 1)
    with pytest.raises(PluginError) as info:
        check_plan(change(good_plan()), 3, 1.0, 1)
    message = str(info.value)
    assert words in message and "\n" not in message, message


@dataclass(frozen=True)
class NaNPlanner(Planner):
    """A broken plug-in: its risk is NaN from step 3 on."""

    kind = "nan-risk"

    def plan(self, robot, forecasts):
        plans = [f.at(self.time_to(f, robot.u, self.speed)) for f in forecasts]
        risk = self.combined([p.risk for p in plans], [f.committed for f in forecasts])
        if getattr(self, "_k", 0) >= 3:
            risk = np.full(robot.u.shape, np.nan)
        object.__setattr__(self, "_k", getattr(self, "_k", 0) + 1)
        return ScenePlan(tuple(plans), risk, np.ones(robot.u.shape, bool), plans[0].committed)


def test_a_plugin_planners_bad_plan_is_one_line_naming_planner_step_and_trial():
    scene = CROSSING_SCENE
    rule = scene_rule(Condition(0.0, "independence", 0.05), scene, SceneModel(seed=SEED))
    bad = NaNPlanner(
        **{f: getattr(rule.planner, f) for f in ("alpha", "radius", "speed", "commit", "crossings")}
    )
    draws = SceneDraws(SEED, 17, 20, scene)
    with pytest.raises(PluginError) as info:
        run_scene_chunk(draws, replace(rule, planner=bad), scene)
    message = str(info.value)
    assert message == "planner 'nan-risk' at step 3 of trial 17: risk nan is not in [0, 1]"


def test_registry_accepts_only_concrete_planner_classes_of_their_name():
    assert _accept("nan-risk", NaNPlanner) is NaNPlanner

    @dataclass(frozen=True)
    class Abstract(Planner):
        kind = "abstract"

    for obj, words in [
        (NaNPlanner(0.05, 0.5, 1.0, 0.3, (3.0,)), "is not a subclass"),
        (int, "not a subclass"),
        (Abstract, "Abstract does not implement plan"),
    ]:
        with pytest.raises((TypeError, ValueError), match=words):
            _accept(obj.kind if isinstance(obj, type) and obj is not int else "x", obj)
    with pytest.raises(ValueError, match="kind is 'nan-risk', not its name 'other'"):
        _accept("other", NaNPlanner)
    assert available_planners()[:2] == ["go-stop", "speed"]
    assert not PLANNERS.is_plugin("speed") and PLANNERS["speed"] is SpeedPlanner
    with pytest.raises(ValueError, match="did you mean 'speed'"):
        make_planner("sped", alpha=0.05, radius=0.5, speed=1.0, commit=0.3, crossings=(3.0,))


# ------------------------------------------------------------------ command line


@pytest.mark.parametrize("command", ["closedloop", "trial", "scenes"])
def test_unknown_planner_is_one_line_with_a_hint(cli_here, command, assert_usage_error):
    status, out, err = cli_here(command, "--planner", "nosuch")
    assert_usage_error(status, out, err)
    assert "--planner" in err and "go-stop" in err and "speed" in err
    status, out, err = cli_here(command, "--planner", "sped")
    assert_usage_error(status, out, err)
    assert "did you mean 'speed'" in err


def test_closedloop_runs_speed_without_a_scene(cli_here):
    import json

    from sim.experiments.closedloop import ClosedLoopConfig, run_closedloop
    from sim.experiments.residuals import crossing_scene

    status, out, err = cli_here(
        "closedloop", "--planner", "speed", "--trials", "300", "--rho", "0.9",
        "--interface", "independence,oracle", "--format", "json",
    )  # fmt: skip
    assert status == 0, err
    document = json.loads(out)
    assert document["config"]["planner"] == "speed"
    assert all("planner" not in r for r in document["rows"])
    config = ClosedLoopConfig(
        rho=(0.9,), interfaces=("independence", "oracle"), trials=300, planner="speed"
    )
    result = run_closedloop(config)
    scene = run_scene_batch(
        [(c, "product") for c in config.conditions()], 300, crossing_scene(config),
        SceneModel.of(config.engine_model(), "speed"),
    )  # fmt: skip
    for o, s in zip(result.outcomes, scene, strict=True):
        assert np.array_equal(o.stop_steps, s.crossing().stop_steps)
    # the default's config has no planner key, as before planners
    assert "planner" not in ClosedLoopConfig(trials=10).as_dict()
    default = run_closedloop(replace(config, planner="go-stop"))
    assert any(
        not np.array_equal(a.stop_steps, b.stop_steps)
        for a, b in zip(result.outcomes, default.outcomes, strict=True)
    )
