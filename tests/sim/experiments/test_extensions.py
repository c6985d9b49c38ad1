"""Dependence beyond Gaussian, the conformal interface, errors correlated in time, paired
statistics and the extension studies (issue: beyond the paper)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.stats import binomtest

from estimators import Evidence, MarginalReport, make_interface
from estimators.copulas import parse_copula, parse_marginal, reachable_rho
from estimators.laws import TemporalDependence, make_error_law
from sim.engines import EngineModel, run_batch
from sim.experiments.extensions import ExtensionsConfig, budget_guarantee, conformal_band
from sim.experiments.openloop import OpenLoopConfig, run_openloop
from sim.model.deployment import Condition
from sim.model.scenario import PAPER_SCENARIO
from sim.stats.paired import mcnemar_exact, paired_bootstrap_ci

MARGINALS = ("gaussian", "laplace", "t:6", "uniform")
COPULAS = ("gaussian", "t:4", "clayton", "gumbel", "frank")
N = 200_000
Z = np.random.default_rng(12345).standard_normal((2, N))


def _se_corr(a: np.ndarray, b: np.ndarray) -> float:
    """Delta-method (moment) standard error of a sample Pearson correlation, any law."""
    a = (a - a.mean()) / a.std()
    b = (b - b.mean()) / b.std()
    r = np.mean(a * b)
    # influence function of the correlation coefficient
    psi = a * b - 0.5 * r * (a * a + b * b)
    return float(np.std(psi) / np.sqrt(a.size))


@pytest.mark.parametrize(("marginals", "dependence"), list(itertools.product(MARGINALS, COPULAS)))
def test_marginals_stay_calibrated_and_rho_is_achieved(marginals, dependence):
    """Each module's own central interval covers at nominal (4 SE), and the Pearson rho of
    the errors is the requested one (4 SE of the sample correlation), for every law."""
    rho = 0.5
    law = make_error_law(0.3, 0.2, rho, marginals, dependence)
    e_p, e_v = law.from_standard_normals(Z[0], Z[1])
    for level in (0.5, 0.9):
        half_p, half_v = law.marginal_half_width(level)
        se = np.sqrt(level * (1 - level) / N)
        assert abs(np.mean(np.abs(e_p) <= half_p) - level) < 4 * se
        assert abs(np.mean(np.abs(e_v) <= half_v) - level) < 4 * se
    assert abs(np.std(e_p) / 0.3 - 1) < 0.02
    assert abs(np.std(e_v) / 0.2 - 1) < 0.02
    achieved = np.corrcoef(e_p, e_v)[0, 1]
    assert abs(achieved - rho) < 4 * _se_corr(e_p, e_v)


@pytest.mark.parametrize("dependence", ["gaussian", "t:4", "frank"])
def test_negative_rho_for_copulas_that_reach_it(dependence):
    """Copulas with negative dependence reach rho = -0.6 with any marginals."""
    law = make_error_law(0.3, 0.2, -0.6, "laplace", dependence)
    e_p, e_v = law.from_standard_normals(Z[0], Z[1])
    assert abs(np.corrcoef(e_p, e_v)[0, 1] + 0.6) < 4 * _se_corr(e_p, e_v)


@pytest.mark.parametrize("dependence", ["clayton", "gumbel"])
def test_unreachable_rho_is_refused_with_the_range(dependence):
    """Clayton and Gumbel cannot give negative dependence: refused, naming the range."""
    with pytest.raises(ValueError, match=r"reaches rho in \[") as info:
        make_error_law(0.3, 0.2, -0.3, "gaussian", dependence)
    lo, hi = reachable_rho(parse_marginal("gaussian"), parse_copula(dependence))
    assert f"{lo:.3f}" in str(info.value) or f"{abs(lo):.3f}" in str(info.value)
    assert hi > 0.9


def test_gaussian_law_is_the_paper_law_bit_for_bit():
    """gaussian x gaussian is the paper's e_p = s_p z1, e_v = s_v (rho z1 + sqrt(1-rho^2) z2)."""
    law = make_error_law(0.3, 0.2, 0.7)
    e_p, e_v = law.from_standard_normals(Z[0], Z[1])
    assert np.array_equal(e_p, 0.3 * Z[0])
    assert np.array_equal(e_v, 0.2 * (0.7 * Z[0] + np.sqrt(1 - 0.49) * Z[1]))


@pytest.mark.parametrize("marginals", ["laplace", "uniform"])
@pytest.mark.parametrize("dependence", ["gaussian", "clayton", "frank"])
@pytest.mark.parametrize("n_cal", [99, 999])
def test_conformal_coverage_within_the_finite_sample_bound(marginals, dependence, n_cal):
    """Averaged over calibration sets, split-conformal coverage lies in [c, c + 1/(n+1)].

    Repetitions draw fresh calibration sets; the mean coverage over them is compared
    with the bound widened by 4 standard errors of that mean."""
    law = make_error_law(0.3, 0.2, 0.6, marginals, dependence)
    rng = np.random.default_rng(n_cal)
    test_p, test_v = law.from_standard_normals(Z[0, :50_000], Z[1, :50_000])
    e_h = test_p + 3.0 * test_v
    reps, level = 200, 0.8
    covered = []
    for _ in range(reps):
        cal = np.column_stack(law.sample(rng, n_cal))
        conformal = make_interface(
            "conformal", MarginalReport(0.3, 0.2), Evidence(calibration_errors=cal)
        )
        half = float(conformal.predict(np.zeros(1), np.zeros(1), 3.0).half_width(level)[0])
        covered.append(np.mean(np.abs(e_h) <= half))
    mean, se = np.mean(covered), np.std(covered, ddof=1) / np.sqrt(reps)
    assert level - 4 * se <= mean <= level + 1 / (n_cal + 1) + 4 * se


def test_oracle_miscalibrated_for_non_gaussian_while_conformal_is_not():
    """The paper's proposition beyond Gaussians: with uniform marginals the true variance
    (oracle) gives a wrong 50% interval, while conformal stays inside its band."""
    rows = run_openloop(
        OpenLoopConfig(
            rho=(0.6,),
            interfaces=("oracle", "conformal"),
            samples=N,
            levels=("0.5",),
            marginals="uniform",
            dependence="gaussian",
        )
    )
    oracle, conformal = rows
    se = np.sqrt(0.25 / N)
    assert abs(oracle["coverage"]["0.5"] - 0.5) > 10 * se
    lo, hi = conformal_band(0.5, 1000, mass=0.999)
    assert lo - 4 * se <= conformal["coverage"]["0.5"] <= hi + 4 * se
    assert oracle["analytic_coverage"]["0.5"] is None  # the Gaussian formula does not apply


def test_conformal_risk_is_the_empirical_law():
    """Conformal conflict risk = fraction of calibration composed errors inside the zone."""
    cal = np.random.default_rng(3).standard_normal((500, 2)) * [0.3, 0.2]
    conformal = make_interface(
        "conformal", MarginalReport(0.3, 0.2), Evidence(calibration_errors=cal)
    )
    means = np.array([-1.0, 0.0, 0.4, 2.0])
    h = np.array([3.0, 2.0, 0.0, 3.0])
    risk = conformal.predict(means, np.zeros(4), h).probability_within(0.5)
    for m, hk, q in zip(means, h, risk, strict=True):
        e_h = cal[:, 0] + hk * cal[:, 1]
        assert q == np.mean(np.abs(m - e_h) <= 0.5)


def test_temporal_ar1_keeps_marginals_and_dependence_and_sets_lag1():
    """phi > 0: per-step sd and within-step correlation unchanged, lag-1 autocorrelation
    of each error equal to phi (4 SE); phi = 0 returns the fresh normals themselves."""
    phi, steps, n = 0.7, 40, 20_000
    temporal = TemporalDependence(phi)
    law = make_error_law(0.3, 0.2, 0.5)
    rng = np.random.default_rng(8)
    latent, errors = None, []
    for _ in range(steps):
        latent = temporal.advance(latent, rng.standard_normal((2, n)))
        errors.append(law.from_standard_normals(latent[0], latent[1]))
    e_p = np.array([e[0] for e in errors])  # (steps, n)
    e_v = np.array([e[1] for e in errors])
    se_sd = 1 / np.sqrt(2 * n)
    for k in (0, steps // 2, steps - 1):
        assert abs(np.std(e_p[k]) / 0.3 - 1) < 4 * se_sd
        assert abs(np.std(e_v[k]) / 0.2 - 1) < 4 * se_sd
        assert abs(np.corrcoef(e_p[k], e_v[k])[0, 1] - 0.5) < 4 * (1 - 0.25) / np.sqrt(n)
    lag1 = np.corrcoef(e_p[10], e_p[11])[0, 1]
    assert abs(lag1 - phi) < 4 * (1 - phi * phi) / np.sqrt(n)
    z = rng.standard_normal((2, 5))
    assert TemporalDependence(0.0).advance(z + 1, z) is z


def test_temporal_phi_zero_is_the_paper_protocol_bit_for_bit():
    """temporal_phi = 0 gives the same outcomes as no temporal model at all."""
    kw = dict(seed=5, sigma_p=0.3, sigma_v=0.2, radius=0.5, n_cal=1000, scenario=PAPER_SCENARIO)
    conditions = [Condition(0.9, "independence", 0.05)]
    (a,) = run_batch(conditions, 3000, model=EngineModel(**kw))
    (b,) = run_batch(conditions, 3000, model=EngineModel(temporal_phi=0.0, **kw))
    (c,) = run_batch(conditions, 3000, model=EngineModel(temporal_phi=0.5, **kw))
    assert a.equals(b)
    assert not a.equals(c)


def test_temporal_engines_agree():
    """The pymunk world and the batch engine agree with errors correlated in time and
    non-Gaussian errors (the shared step rule)."""
    from sim.engines import run_world_batch

    kw = dict(seed=9, sigma_p=0.3, sigma_v=0.2, radius=0.5, n_cal=200, scenario=PAPER_SCENARIO)
    extra = dict(temporal_phi=0.6, marginals="laplace", dependence="frank")
    conditions = [Condition(0.6, "conformal", 0.05), Condition(0.6, "independence", 0.1)]
    batch = run_batch(conditions, 150, model=EngineModel(**kw, **extra))
    world = run_world_batch(conditions, 150, model=EngineModel(**kw, **extra))
    assert all(a.equals(b) for a, b in zip(batch, world, strict=True))


@pytest.mark.parametrize(("a", "b"), [(0, 0), (1, 0), (5, 1), (30, 10), (100, 130), (7, 7)])
def test_mcnemar_matches_scipy_binomial_test(a, b):
    """The exact McNemar p-value equals scipy's two-sided binomial test on the discordant counts."""
    expected = binomtest(a, a + b, 0.5).pvalue if a + b else 1.0
    assert mcnemar_exact(a, b) == pytest.approx(expected, rel=1e-9)


def test_paired_bootstrap_reproducible_and_centred():
    """Same seed, same interval; it contains the observed mean; it matches the normal
    approximation mean +- 1.96 SE within a few percent of its width."""
    d = np.random.default_rng(0).integers(-5, 6, 30_000)
    ci1 = paired_bootstrap_ci(d, np.random.default_rng(1))
    ci2 = paired_bootstrap_ci(d, np.random.default_rng(1))
    assert ci1 == ci2
    mean, se = d.mean(), d.std(ddof=1) / np.sqrt(d.size)
    assert ci1[0] < mean < ci1[1]
    width = ci1[1] - ci1[0]
    assert abs(width - 2 * 1.96 * se) < 0.1 * width


def test_closedloop_comparisons_in_json(cli):
    """closedloop JSON has a comparisons list, one entry per interface pair and condition."""
    import json

    code, out, err = cli(
        "closedloop", "--trials", "2000", "--rho=-0.9,0.9", "--interface",
        "independence,oracle,robust", "--format", "json",
    )  # fmt: skip
    assert code == 0, err
    comparisons = json.loads(out)["comparisons"]
    assert len(comparisons) == 2 * 3
    keys = {
        "rho", "alpha", "interface_a", "interface_b", "only_a_collided", "only_b_collided",
        "mcnemar_p", "stop_steps_diff", "stop_steps_diff_ci",
    }  # fmt: skip
    assert all(set(c) == keys for c in comparisons)
    for c in comparisons:
        lo, hi = c["stop_steps_diff_ci"]
        assert lo <= c["stop_steps_diff"] <= hi
        assert c["mcnemar_p"] == pytest.approx(
            mcnemar_exact(c["only_a_collided"], c["only_b_collided"])
        )


def test_budget_guarantee_holds_exactly_where_the_bound_covers_rho():
    """budget:RB covers at least nominally exactly when h rho <= |h| RB (closed form)."""
    rows = budget_guarantee(ExtensionsConfig())
    assert rows and all(r["bound_covers_rho"] == r["at_least_nominal"] for r in rows)


def test_openloop_horizon_list_and_achieved_rho(cli):
    """--horizon takes a list; rows carry their horizon and the achieved rho."""
    import json

    code, out, err = cli(
        "openloop", "--rho=-0.5,0.5", "--horizon=-2,0,3", "--samples", "20000",
        "--interface", "independence", "--marginals", "laplace", "--dependence", "frank",
        "--format", "json",
    )  # fmt: skip
    assert code == 0, err
    rows = json.loads(out)["rows"]
    assert [(r["rho"], r["horizon"]) for r in rows] == [
        (rho, h) for rho in (-0.5, 0.5) for h in (-2.0, 0.0, 3.0)
    ]
    for r in rows:
        assert abs(r["achieved_rho"] - r["rho"]) < 0.03


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--marginals", "cauchy"], "--marginals"),
        (["--marginals", "t:3"], "--marginals"),
        (["--dependence", "clayton", "--rho=-0.5"], "--rho"),
        (["--dependence", "t:0"], "--dependence"),
        (["--temporal-phi", "1"], "--temporal-phi"),
    ],
)
def test_bad_extension_options(cli, args, needle):
    """Bad marginals, copulas, unreachable rho and phi: exit 2 with one line naming the option."""
    command = "closedloop" if "--temporal-phi" in args else "openloop"
    code, _, err = cli(command, "--samples" if command == "openloop" else "--trials", "100", *args)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("composim: error: ") and needle in lines[0]
