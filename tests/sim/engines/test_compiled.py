"""The compiled batch engine equals the NumPy statement of the step rule, trial by trial.

Every outcome of every trial is compared between `run_batch(engine="compiled")` and
`run_batch(engine="numpy")` (the general path, `run_trials` on `ArrayPhysics`) over many
parameter points, the edges included; the rule's `GoTable` is compared with `plan`
decision by decision, at its bounds and beyond.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import subprocess
import sys

import numba
import numpy as np
import pytest

import sim.engines.compiled as compiled
import sim.engines.gotable as gotable
from estimators import GaussianErrorLaw
from planners import CrossingController
from sim.engines import EngineModel, run_batch, step_rule
from sim.engines.compiled import CompiledConditions, robot_positions
from sim.engines.gotable import go_table
from sim.model.deployment import Condition, deploy_interface
from sim.model.outcomes import FIELDS
from sim.model.scenario import PAPER_SCENARIO

INTERFACES = (
    "independence",
    "empirical",
    "oracle",
    "robust",
    "budget:0",
    "budget:0.5",
    "budget:1",
    "conformal",
)
MODEL = dict(sigma_p=0.30, sigma_v=0.20, radius=0.50, n_cal=1000)


def assert_equal_outcomes(conditions, trials, *, seed=20260719, **kwargs):
    """Both paths of the batch engine give the same outcome for every trial."""
    model = EngineModel(**{**MODEL, "seed": seed, "scenario": PAPER_SCENARIO, **kwargs})
    general = run_batch(conditions, trials, model=model, engine="numpy")
    fast = run_batch(conditions, trials, model=model, engine="compiled")
    for condition, a, b in zip(conditions, general, fast, strict=True):
        for field in FIELDS:
            x, y = getattr(a, field), getattr(b, field)
            if not np.array_equal(x, y):
                i = int(np.flatnonzero(x != y)[0])
                pytest.fail(f"{condition}, {kwargs}: {field} differs first at trial {i}")
    return fast


def runs_compiled(conditions, **kwargs) -> bool:
    """Whether every condition takes the compiled path."""
    model = EngineModel(**{**MODEL, "seed": 1, "scenario": PAPER_SCENARIO, **kwargs})
    rules = [step_rule(c, model) for c in conditions]
    return not CompiledConditions(rules, model.scenario).general


# ----------------------------------------------------------------------------- outcomes


@pytest.mark.parametrize("rho", [-1.0, -0.9, 0.0, 0.6, 1.0])
def test_every_interface_at_every_rho(rho):
    conditions = [Condition(rho, name, 0.05) for name in INTERFACES]
    assert runs_compiled(conditions)
    fast = assert_equal_outcomes(conditions, 1500)
    assert any(o.collided.any() for o in fast) or rho == 0.0


@pytest.mark.parametrize("alpha", [1e-9, 1e-4, 0.01, 0.5, 0.9, 1 - 1e-9])
def test_thresholds_near_0_and_1(alpha):
    conditions = [Condition(rho, name, alpha) for rho in (-0.9, 0.9) for name in INTERFACES]
    assert_equal_outcomes(conditions, 800, seed=3)


@pytest.mark.parametrize(
    "model",
    [
        dict(radius=1e-9),
        dict(radius=0.0),
        dict(radius=5.0),
        dict(radius=1e6),
        dict(sigma_p=1e-12, sigma_v=1e-12),
        dict(sigma_p=1e-6, sigma_v=0.2),
        dict(sigma_p=1e6, sigma_v=1e6),
        dict(sigma_p=1e12, sigma_v=1e12),
        dict(sigma_p=0.28, sigma_v=0.20),  # |rho| = 1: a point mass at tau = 1.4 s
        dict(n_cal=3),
        dict(n_cal=17),
    ],
)
def test_radius_sigma_and_calibration_edges(model):
    conditions = [Condition(rho, name, 0.05) for rho in (-1.0, 0.3, 1.0) for name in INTERFACES]
    assert_equal_outcomes(conditions, 600, seed=11, **model)


@pytest.mark.parametrize("phi", [0.3, 0.9, 0.999])
def test_errors_correlated_in_time(phi):
    conditions = [Condition(rho, name, 0.05) for rho in (-0.9, 0.9) for name in INTERFACES]
    assert runs_compiled(conditions, temporal_phi=phi)
    assert_equal_outcomes(conditions, 1000, seed=5, temporal_phi=phi)


@pytest.mark.parametrize("max_steps", [1, 29, 30, 33, 400])
def test_timeouts(max_steps):
    scenario = dataclasses.replace(PAPER_SCENARIO, max_steps=max_steps)
    conditions = [Condition(rho, name, a) for rho in (-0.9, 0.9) for name in INTERFACES
                  for a in (0.001, 0.05)]  # fmt: skip
    fast = assert_equal_outcomes(conditions, 700, seed=8, scenario=scenario)
    if max_steps <= 33:
        assert any(o.timed_out.any() for o in fast)


def test_scenario_variants():
    """Another geometry and speed: the tables follow the scenario."""
    scenario = dataclasses.replace(
        PAPER_SCENARIO, robot_start_x=-4.0, goal_x=2.5, speed=1.3, dt=0.1, commit_x=-0.2
    )
    conditions = [Condition(rho, name, 0.05) for rho in (-0.6, 0.9) for name in INTERFACES]
    assert_equal_outcomes(conditions, 600, seed=2, scenario=scenario)


def test_ranges_and_chunks_do_not_matter():
    """Sub-ranges across block boundaries and odd chunk sizes, trial for trial."""
    conditions = [Condition(0.9, "independence", 0.05), Condition(-0.9, "conformal", 0.1)]
    model = EngineModel(seed=31, scenario=PAPER_SCENARIO, **MODEL)
    full = run_batch(conditions, 4000, model=model, engine="compiled")
    for first, chunk in ((0, 333), (1000, 1024), (1500, 700), (3001, 4096)):
        part = run_batch(conditions, 999, first_trial=first, chunk_trials=chunk, model=model,
                         engine="compiled")  # fmt: skip
        for a, b in zip(full, part, strict=True):
            assert a.take(slice(first, first + 999)).equals(b), (first, chunk)


@pytest.mark.parametrize("threads", ["1", "3"])
def test_thread_count_does_not_matter(monkeypatch, threads):
    conditions = [Condition(0.6, name, 0.05) for name in ("oracle", "conformal")]
    model = EngineModel(seed=4, scenario=PAPER_SCENARIO, **MODEL)
    reference = run_batch(conditions, 3000, model=model, engine="numpy")
    monkeypatch.setenv("COMPOSIM_THREADS", threads)
    fast = run_batch(conditions, 3000, model=model, engine="compiled")
    assert all(a.equals(b) for a, b in zip(reference, fast, strict=True))


def test_undecided_steps_run_again_in_numpy(monkeypatch):
    """With a band as wide as alpha, many steps are left undecided by the table: those
    trials run through the NumPy path, and every outcome still agrees."""
    monkeypatch.setattr(gotable, "RISK_ROUNDING", 0.02)
    calls = []
    original = compiled.run_subset

    def counting(draws, trials, rule, scenario):
        calls.append(len(trials))
        return original(draws, trials, rule, scenario)

    monkeypatch.setattr(compiled, "run_subset", counting)
    conditions = [Condition(rho, name, 0.05) for rho in (-0.9, 0.9) for name in INTERFACES[:4]]
    assert_equal_outcomes(conditions, 1000, seed=9)
    assert sum(calls) > 100


def test_other_laws_take_the_numpy_path():
    """Non-Gaussian marginals or copulas run in NumPy, and give the same outcomes."""
    conditions = [Condition(0.6, "oracle", 0.05), Condition(0.3, "conformal", 0.05)]
    for marginals, dependence in (("laplace", "gaussian"), ("gaussian", "clayton")):
        model = dict(marginals=marginals, dependence=dependence)
        assert not runs_compiled(conditions[:1], **model)
        assert_equal_outcomes(conditions, 400, seed=6, **model)


def test_small_batches_skip_compiling():
    """The default engine compiles only when it pays (the outcomes never depend on it)."""
    model = EngineModel(seed=1, scenario=PAPER_SCENARIO, **MODEL)
    rules = [step_rule(Condition(0.9, "oracle", 0.05), model)]
    assert CompiledConditions(rules, PAPER_SCENARIO, compiled=False).general == [0]
    assert CompiledConditions(rules, PAPER_SCENARIO).fast == [0]


# ----------------------------------------------------------------------------- the table


def _table_cases():
    law_cases = [(0.3, 0.2, rho) for rho in (-1.0, -0.9, 0.0, 0.9, 1.0)] + [(0.28, 0.2, -1.0)]
    for sp, sv, rho in law_cases:
        law = GaussianErrorLaw(sp, sv, rho)
        for name in INTERFACES:
            for alpha, radius in ((0.05, 0.5), (1e-6, 0.5), (0.999, 0.5), (0.05, 1e-9)):
                yield law, name, alpha, radius


@pytest.mark.parametrize(("law", "name", "alpha", "radius"), list(_table_cases()))
def test_table_decides_as_plan_does(law, name, alpha, radius):
    """Wherever the table decides, its go equals plan's go, at its bounds and at random."""
    interface = deploy_interface(name, law, 7, 200)
    ctl = CrossingController(alpha=alpha, radius=radius, speed=1.0, commit_x=0.3)
    x = robot_positions(PAPER_SCENARIO)
    table = go_table(ctl, interface, x)
    assert table is not None
    rng = np.random.default_rng(0)
    rows, means = [], []
    for row in range(x.size):
        edges = [table.stop_below[row], table.go_above[row]]
        for e in edges:
            if np.isfinite(e):
                down, up = [e], [e]
                for _ in range(3):
                    down.append(np.nextafter(down[-1], -np.inf))
                    up.append(np.nextafter(up[-1], np.inf))
                near = down + up[1:]
                means += [*near, *(-np.array(near))]
                rows += [row] * (2 * len(near))
        random = rng.uniform(-6, 6, 200)
        means += list(random)
        rows += [row] * random.size
    rows, means = np.array(rows), np.array(means)
    go, decided = table.decide(rows, means)
    *_, plan_go = ctl.plan(interface, x[rows], means, np.zeros_like(means))
    assert np.array_equal(go[decided], plan_go[decided])
    undecided = ~decided & ~table.commit[rows]
    if table.kind == gotable.GAUSSIAN:
        # the table leaves only the closed band [stop_below, go_above] to plan ...
        a = np.abs(means[undecided])
        assert np.all(
            (a >= table.stop_below[rows[undecided]]) & (a <= table.go_above[rows[undecided]])
        )
        # ... which is narrow at the paper's threshold
        if alpha == 0.05 and radius == 0.5:
            s = np.sqrt(interface.composed_variance(table.tau))
            width = (table.go_above - table.stop_below)[s > 1e-3]
            assert np.all(width < 1e-9), width.max()
    else:
        assert decided.all()


def test_point_mass_rows_are_in_the_table():
    """At |rho| = 1 the oracle's law is a point mass where the composed error cancels."""
    interface = deploy_interface("oracle", GaussianErrorLaw(0.28, 0.2, -1.0), 7, 200)
    x = robot_positions(PAPER_SCENARIO)
    table = go_table(CrossingController(), interface, x)
    point = interface.composed_variance(table.tau) == 0.0
    assert point.sum() == 1
    assert table.stop_below[point] == table.go_above[point] == 0.5


def test_non_finite_means_are_left_to_plan():
    interface = deploy_interface("conformal", GaussianErrorLaw(0.3, 0.2, 0.5), 7, 200)
    for name in ("oracle", "conformal"):
        interface = deploy_interface(name, GaussianErrorLaw(0.3, 0.2, 0.5), 7, 200)
        table = go_table(CrossingController(), interface, robot_positions(PAPER_SCENARIO))
        _, decided = table.decide(np.zeros(3, dtype=int), np.array([np.nan, np.inf, -np.inf]))
        assert not decided.any()


def test_kernel_compiles_in_memory_without_a_cache_directory():
    """numba refuses to cache a function it finds no writable place for (here: a function
    without a source file); the kernel's compiler then compiles it in memory."""
    from sim.engines.kernel import compile_cached

    namespace = {}
    exec(compile("def twice(x):\n    return 2.0 * x\n", "<no file>", "exec"), namespace)
    assert compile_cached(namespace["twice"], "float64(float64)")(1.5) == 3.0


NAMES = ("oracle", "conformal", "robust", "empirical")
CLOSEDLOOP = ("closedloop", "--trials", "25000", "--rho=-0.9,0.9", "--interface", ",".join(NAMES))


def composim(cache, *args, timeout=120):
    """`composim ARGS` in a subprocess whose numba cache is `cache` (numba's first choice
    when $NUMBA_CACHE_DIR is set): (exit status, stdout, stderr)."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    command = [sys.executable, "-m", "sim.cli", *args]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env)
    return proc.returncode, proc.stdout, proc.stderr


@pytest.fixture(scope="module")
def cold_run(tmp_path_factory):
    """`composim closedloop --format json` on an empty numba cache, which it compiles the
    kernel and the normals into (a few seconds): (cache, exit status, stdout, stderr)."""
    cache = tmp_path_factory.mktemp("numba-cache")
    return (cache, *composim(cache, *CLOSEDLOOP, "--format", "json"))


def test_cold_first_run_compiles_and_agrees(cold_run):
    """With an empty numba cache, `composim closedloop` compiles the kernel (a few seconds,
    within the timeout) and gives the rows of the NumPy path."""
    import json

    from sim.experiments.closedloop import ClosedLoopConfig, closedloop_rows, run_closedloop

    cache, code, out, err = cold_run
    assert code == 0, err
    assert any(cache.rglob("kernel._advance_block-*.nbi")), "the kernel was not compiled"
    config = ClosedLoopConfig(rho=(-0.9, 0.9), interfaces=NAMES, trials=25000, engine="numpy")
    expected = json.loads(json.dumps(closedloop_rows(config, run_closedloop(config))))
    assert json.loads(out)["rows"] == expected


def test_an_unreadable_cache_is_rebuilt_with_one_line_and_the_same_rows(cold_run):
    """The kernel's index overwritten with junk and the normals' data file truncated: the
    run says so in one line, rebuilds both and prints the cold run's rows byte for byte."""
    cache, code, out, err = cold_run
    assert code == 0, err
    (index,) = cache.rglob("kernel._advance_block-*.nbi")
    (data,) = cache.rglob("normals._fill-*.nbc")
    index.write_bytes(b"junk" * 100)
    data.write_bytes(data.read_bytes()[:100])
    code, rebuilt, err_rebuilt = composim(cache, *CLOSEDLOOP, "--format", "json")
    assert code == 0, err_rebuilt
    assert rebuilt == out
    assert "Traceback" not in err_rebuilt
    said = [line for line in err_rebuilt.splitlines() if "cache" in line]
    assert len(said) == 1 and said[0].startswith("composim: the compiled engine's cache")
    assert said[0].endswith("was unreadable (UnpicklingError); rebuilt it")
    assert len(err_rebuilt.splitlines()) == len(err.splitlines()) + 1
    with open(index, "rb") as f:  # written again: it starts with numba's version
        assert pickle.load(f) == numba.__version__
    assert data.stat().st_size > 100
