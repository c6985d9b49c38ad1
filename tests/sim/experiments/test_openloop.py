"""Open-loop evaluation (SPEC section 3) against closed forms, away from the paper's point.

Every statistical check is a 4-standard-error test: coverages through an exact binomial
test at the two-sided 4-sigma level, NLL and Brier through their closed-form standard
errors.
"""

import json

import numpy as np
import pytest
from scipy import integrate, stats

from estimators import GaussianErrorLaw
from sim.experiments.openloop import OpenLoopConfig, run_openloop
from sim.model.deployment import calibration_errors

N_SE = 4.0
P_4SIGMA = 2 * stats.norm.sf(N_SE)  # two-sided tail probability of 4 standard errors
N = 200_000
LEVELS = ("0.5", "0.8", "0.9", "0.95", "0.99")
INTERFACES = ("independence", "empirical", "oracle", "robust", "budget:0.5")

# (sigma_p [m], sigma_v [m/s], horizon [s], rho values): none is the paper's point.
POINTS = {
    "wide-position": (0.5, 0.1, 2.0, (0.5, -0.7)),
    "negative-horizon": (0.3, 0.2, -1.5, (0.9, -0.3)),
}


def binomial_consistent(fraction: float, p: float, n: int) -> bool:
    """Whether `fraction` of n is within 4 standard errors of p (exact binomial test)."""
    k = round(fraction * n)
    if p >= 1.0:
        return k == n
    return stats.binomtest(k, n, p).pvalue >= P_4SIGMA


def interface_variance(name, law, h, seed, n_cal):
    """SPEC section 2 variance of `name`, written out independently of the package."""
    sp, sv, rho = law.sigma_p, law.sigma_v, law.rho
    if name == "independence":
        return sp**2 + h**2 * sv**2
    if name == "oracle":
        return sp**2 + h**2 * sv**2 + 2 * h * rho * sp * sv
    if name == "robust":
        return (sp + abs(h) * sv) ** 2
    if name.startswith("budget:"):
        return sp**2 + h**2 * sv**2 + 2 * abs(h) * float(name[7:]) * sp * sv
    if name == "empirical":
        cal = calibration_errors(law, seed, n_cal)
        return float(np.var(cal[:, 0] + h * cal[:, 1], ddof=1))
    raise AssertionError(name)


@pytest.fixture(scope="module", params=list(POINTS))
def point(request):
    """Rows of one parameter point with its config: (config, law by rho, rows)."""
    sp, sv, h, rhos = POINTS[request.param]
    config = OpenLoopConfig(
        rho=rhos,
        interfaces=INTERFACES,
        sigma_p=sp,
        sigma_v=sv,
        horizon=h,
        samples=N,
        levels=LEVELS,
        seed=97,
    )
    return config, h, run_openloop(config)


def test_variance_column_is_the_closed_form(point):
    """The reported variance of each interface is its SPEC formula at this point."""
    config, h, rows = point
    for row in rows:
        law = GaussianErrorLaw(config.sigma_p, config.sigma_v, row["rho"])
        expected = interface_variance(row["interface"], law, h, config.seed, config.n_cal)
        assert row["variance"] == pytest.approx(expected, rel=1e-12)


def test_oracle_coverage_is_nominal(point):
    """The oracle's Monte Carlo coverage is within 4 SE of nominal at every level."""
    _, _, rows = point
    for row in (r for r in rows if r["interface"] == "oracle"):
        for level in LEVELS:
            assert binomial_consistent(row["coverage"][level], float(level), N), (row, level)


def test_coverage_matches_analytic_coverage(point):
    """Every interface's coverage is within 4 SE of 2 Phi(z_c s_I / s_true) - 1."""
    config, h, rows = point
    for row in rows:
        law = GaussianErrorLaw(config.sigma_p, config.sigma_v, row["rho"])
        ratio = np.sqrt(row["variance"] / float(law.composed_variance(h)))
        for level in LEVELS:
            analytic = 2 * stats.norm.cdf(stats.norm.ppf(0.5 + float(level) / 2) * ratio) - 1
            assert row["analytic_coverage"][level] == pytest.approx(analytic, abs=1e-12)
            assert binomial_consistent(row["coverage"][level], analytic, N), (row, level)


def test_miscalibration_is_visible(point):
    """The test has power: independence misses nominal coverage where rho h is far from 0."""
    _, _, rows = point
    row = next(r for r in rows if r["interface"] == "independence" and r["rho"] in (0.9, -0.7))
    assert not binomial_consistent(row["coverage"]["0.95"], 0.95, N)


def test_nll_matches_closed_form(point):
    """NLL = 0.5 [log(2 pi s^2) + s_t^2 / s^2] within 4 SE = 4 sqrt(2) s_t^2 / (2 s^2 sqrt n)."""
    config, h, rows = point
    for row in rows:
        law = GaussianErrorLaw(config.sigma_p, config.sigma_v, row["rho"])
        s2, t2 = row["variance"], float(law.composed_variance(h))
        expected = 0.5 * (np.log(2 * np.pi * s2) + t2 / s2)
        se = 0.5 * np.sqrt(2.0) * t2 / s2 / np.sqrt(N)
        assert abs(row["nll"] - expected) <= N_SE * se, row


def test_component_coverage_is_nominal_for_every_rho():
    """Each module's own 95% coverage stays at nominal whatever the dependence, |rho| = 1 too."""
    rhos = (-1.0, -0.9, -0.6, -0.3, 0.0, 0.3, 0.6, 0.9, 1.0)
    rows = run_openloop(OpenLoopConfig(rho=rhos, interfaces=("oracle",), samples=N, seed=98))
    assert [r["rho"] for r in rows] == list(rhos)
    for row in rows:
        for module in ("position", "velocity"):
            assert binomial_consistent(row["component_coverage"][module], 0.95, N), row
    # Matched samples: e_p = sigma_p z1 does not depend on rho.
    assert len({r["component_coverage"]["position"] for r in rows}) == 1


def _risk(m, s, r):
    return stats.norm.cdf((r - m) / s) - stats.norm.cdf((-r - m) / s)


def brier_closed_form(s_i, s_t, radius, half_range):
    """E and Var of (q - c)^2 with m ~ U[-R, R], q = P_I(|Y| <= r), c ~ Bernoulli(P_true)."""

    def moment(f):
        return integrate.quad(f, -half_range, half_range, limit=200)[0] / (2 * half_range)

    def second(m):
        q, p = _risk(m, s_i, radius), _risk(m, s_t, radius)
        return q * q - 2 * q * p + p

    def fourth(m):
        q, p = _risk(m, s_i, radius), _risk(m, s_t, radius)
        return q**4 * (1 - p) + (1 - q) ** 4 * p

    mean = moment(second)
    return mean, moment(fourth) - mean * mean


def test_brier_matches_closed_form(point):
    """Brier = E_m[q^2 - 2 q p + p] (p the true conflict probability) within 4 SE."""
    config, h, rows = point
    for row in rows:
        law = GaussianErrorLaw(config.sigma_p, config.sigma_v, row["rho"])
        s_t = np.sqrt(float(law.composed_variance(h)))
        mean, var = brier_closed_form(
            np.sqrt(row["variance"]), s_t, config.radius, config.query_half_range
        )
        assert abs(row["brier"] - mean) <= N_SE * np.sqrt(var / N), row


def ece_noise_bound(true_std: float, radius: float, half_range: float, n: int, bins: int):
    """Mean + 4 sd of the ECE of the true conflict risk, from its closed form.

    With m ~ U[-R, R], q(m) = P(|m - e_h| <= r) is the true conflict probability, so in bin b
    D_b = sum (c_i - q_i) has mean 0 and variance V_b = sum q_i (1 - q_i), whose expectation
    n E[q (1 - q); q in b] is a quadrature over m; ECE = sum_b |D_b| / n. Each |D_b| is a
    folded normal (central limit), of mean sqrt(2 V_b / pi) and variance (1 - 2 / pi) V_b,
    and the bins hold disjoint samples, so they add independently.
    """
    m = np.linspace(-half_range, half_range, 400_001)
    q = stats.norm.cdf((radius - m) / true_std) - stats.norm.cdf((-radius - m) / true_std)
    index = np.minimum((q * bins).astype(int), bins - 1)
    v = n * np.bincount(index, weights=q * (1 - q), minlength=bins) / m.size
    mean = np.sum(np.sqrt(2 * v / np.pi)) / n
    sd = np.sqrt((1 - 2 / np.pi) * v.sum()) / n
    return mean + N_SE * sd


def test_oracle_conflict_risk_is_calibrated(point):
    """The oracle's risk is the true conflict probability: its ECE is sampling noise only
    (at most the closed-form mean + 4 sd of a calibrated risk's ECE, here about 0.003)."""
    config, h, rows = point
    for row in (r for r in rows if r["interface"] == "oracle"):
        law = GaussianErrorLaw(config.sigma_p, config.sigma_v, row["rho"])
        s_t = float(np.sqrt(law.composed_variance(h)))
        bound = ece_noise_bound(s_t, config.radius, config.query_half_range, N, config.ece_bins)
        assert row["ece"] <= bound, (row, bound)


def test_independence_risk_is_miscalibrated_at_the_paper_point():
    """At rho = 0.9 (paper point) the independence risk's ECE is far above what a calibrated
    risk's ECE reaches (mean + 4 sd), which bounds the oracle's."""
    config = OpenLoopConfig(rho=(0.9,), interfaces=("independence", "oracle"), samples=N)
    ind, ora = run_openloop(config)
    s_t = float(np.sqrt(GaussianErrorLaw(0.3, 0.2, 0.9).composed_variance(3.0)))
    bound = ece_noise_bound(s_t, config.radius, config.query_half_range, N, config.ece_bins)
    assert ind["ece"] > bound >= ora["ece"]


def test_run_is_deterministic_and_seeded():
    """Same config: identical rows; another seed: different rows."""
    config = OpenLoopConfig(rho=(-0.5, 0.5), samples=2000, seed=3)
    again = run_openloop(config)
    assert json.dumps(run_openloop(config)) == json.dumps(again)
    other = run_openloop(OpenLoopConfig(rho=(-0.5, 0.5), samples=2000, seed=4))
    assert json.dumps(other) != json.dumps(again)


# ----------------------------------------------------------------------------- command line

OPENLOOP_KEYS = {
    "rho",
    "interface",
    "variance",
    "coverage",
    "analytic_coverage",
    "nll",
    "brier",
    "ece",
    "component_coverage",
}


def test_cli_json_is_bit_identical_for_a_seed(cli):
    """`composim openloop --format json`: same seed, same bytes; another seed, other rows."""
    args = ("openloop", "--samples", "3000", "--format", "json")
    a, b = cli(*args, "--seed", "11"), cli(*args, "--seed", "11")
    c = cli(*args, "--seed", "12")
    assert a[0] == b[0] == c[0] == 0
    assert a[1] == b[1]
    assert json.loads(a[1])["rows"] != json.loads(c[1])["rows"]


def test_cli_json_row_keys(cli):
    """Rows carry the SPEC keys; coverage is keyed by the levels as written."""
    status, out, err = cli(
        "openloop",
        "--samples",
        "500",
        "--levels",
        "0.5,0.950",
        "--rho=-0.9,0",
        "--interface",
        "oracle,budget:0.50",
        "--format",
        "json",
    )
    assert status == 0, err
    rows = json.loads(out)["rows"]
    assert [(r["rho"], r["interface"]) for r in rows] == [
        (-0.9, "oracle"),
        (-0.9, "budget:0.5"),
        (0.0, "oracle"),
        (0.0, "budget:0.5"),
    ]
    for row in rows:
        assert set(row) >= OPENLOOP_KEYS, set(row)
        assert list(row["coverage"]) == ["0.5", "0.950"]
        assert list(row["analytic_coverage"]) == ["0.5", "0.950"]
        assert set(row["component_coverage"]) == {"position", "velocity"}
        for key in ("variance", "nll", "brier", "ece"):
            assert isinstance(row[key], float)
        assert all(0.0 <= v <= 1.0 for v in row["coverage"].values())


def test_cli_unit_correlation_degenerate_horizon_runs(cli):
    """|rho| = 1 is valid: at h = sigma_p / sigma_v the composed error cancels (e_h = 0), so
    every interval covers; it runs with finite risk scores (regression: it used to crash)."""
    status, out, err = cli(
        "openloop",
        "--samples",
        "1000",
        "--rho=-1",
        "--horizon",
        "1.5",
        "--interface",
        "independence,empirical,oracle,robust",
        "--format",
        "json",
    )
    assert status == 0, err
    for row in json.loads(out)["rows"]:
        assert row["variance"] >= 0.0
        assert set(row["coverage"].values()) == {1.0}
        assert row["brier"] is not None and row["ece"] is not None
