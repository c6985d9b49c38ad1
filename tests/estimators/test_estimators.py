"""Estimators: the joint error law, the interface registry and each interface's closed form.

Every interface is checked against the variance table of SPEC section 2; statistical checks
use tolerances of 4 Monte Carlo standard errors.
"""

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy import stats

from estimators import (
    INTERFACES,
    Evidence,
    GaussianErrorLaw,
    GaussianPrediction,
    MarginalReport,
    available_interfaces,
    canonical_interface_name,
    make_interface,
    parse_interface_name,
)
from estimators.interfaces import sample_covariance
from sim.model.deployment import calibration_errors, deploy_interface

N_SE = 4.0  # tolerance of every statistical check [Monte Carlo standard errors]

# The interfaces of the SPEC section 2 table, one concrete name each ("budget:RB" gets a
# bound). Interfaces added by later issues have no entry in that table.
SPEC_TABLE = ("independence", "oracle", "empirical", "robust", "budget:RB")
REGISTERED = [name.replace(":RB", ":0.35") for name in SPEC_TABLE]

rhos = st.floats(-1.0, 1.0)
sigmas = st.floats(0.01, 10.0)
horizons = st.floats(-20.0, 20.0)
bounds = st.floats(0.0, 1.0)


def closed_form_variance(name, rho, sp, sv, h, calibration=None):
    """The SPEC section 2 variance of interface `name`, written out independently."""
    kind, _, arg = name.partition(":")
    if kind == "independence":
        return sp**2 + h**2 * sv**2
    if kind == "oracle":
        return sp**2 + h**2 * sv**2 + 2 * h * rho * sp * sv
    if kind == "robust":
        return (sp + abs(h) * sv) ** 2
    if kind == "budget":
        return sp**2 + h**2 * sv**2 + 2 * abs(h) * float(arg) * sp * sv
    if kind == "empirical":
        c = np.cov(calibration, rowvar=False, ddof=1)
        return c[0, 0] + h**2 * c[1, 1] + 2 * h * c[0, 1]
    raise AssertionError(f"no closed form for {name}")


def build(name, rho, sp, sv, n_cal=1000, seed=11):
    law = GaussianErrorLaw(sp, sv, rho)
    return deploy_interface(name, law, seed, n_cal), calibration_errors(law, seed, n_cal)


def test_registry_covers_the_spec_table():
    """Every interface of the SPEC table is registered under its name; budget takes RB."""
    assert set(SPEC_TABLE) <= set(available_interfaces())
    assert INTERFACES["budget"].takes_parameter


# ----------------------------------------------------------------------------- error law


@pytest.mark.parametrize("rho", [-1.0, -0.9, -0.3, 0.0, 0.5, 1.0])
def test_from_standard_normals_is_the_spec_form(rho):
    """e_p = sigma_p z1 and e_v = sigma_v (rho z1 + sqrt(1 - rho^2) z2), bit for bit."""
    z = np.random.default_rng(1).standard_normal((2, 1000))
    law = GaussianErrorLaw(0.4, 0.15, rho)
    e_p, e_v = law.from_standard_normals(z[0], z[1])
    np.testing.assert_array_equal(e_p, 0.4 * z[0])
    np.testing.assert_array_equal(e_v, 0.15 * (rho * z[0] + np.sqrt(1.0 - rho * rho) * z[1]))


@pytest.mark.parametrize("rho", [-1.0, 1.0])
def test_unit_correlation_is_valid_and_finite(rho):
    """|rho| = 1 is a degenerate but valid law: finite draws with e_v = rho (sv/sp) e_p."""
    law = GaussianErrorLaw(0.3, 0.2, rho)
    e_p, e_v = law.sample(np.random.default_rng(2), 10_000)
    assert np.all(np.isfinite(e_p)) and np.all(np.isfinite(e_v))
    np.testing.assert_allclose(e_v, rho * (0.2 / 0.3) * e_p, rtol=1e-12, atol=1e-15)
    assert np.all(np.isfinite(law.covariance))
    assert np.linalg.det(law.covariance) == pytest.approx(0.0, abs=1e-15)
    # The composed error cancels exactly where h = -rho sigma_p / sigma_v.
    assert float(law.composed_variance(-rho * 1.5)) == pytest.approx(0.0, abs=1e-15)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"rho": 1.0000001},
        {"rho": -1.5},
        {"rho": float("nan")},
        {"sigma_p": 0.0},
        {"sigma_p": -0.3},
        {"sigma_v": float("inf")},
        {"sigma_v": float("nan")},
    ],
)
def test_error_law_rejects_invalid_parameters(kwargs):
    """|rho| > 1, NaN and non-positive or non-finite spreads are refused."""
    with pytest.raises(ValueError):
        GaussianErrorLaw(**kwargs)


@pytest.mark.parametrize("rho", [-0.9, 0.0, 0.6, 1.0])
def test_sample_covariance_of_draws_matches_the_law(rho):
    """The sample covariance of many draws equals `covariance` within 4 standard errors.

    For a bivariate normal, Var(e_p^2) = 2 sp^4, Var(e_v^2) = 2 sv^4 and
    Var(e_p e_v) = sp^2 sv^2 (1 + rho^2); the sample covariance's SE is sqrt(Var / n).
    """
    sp, sv, n = 0.5, 0.1, 400_000
    law = GaussianErrorLaw(sp, sv, rho)
    e_p, e_v = law.sample(np.random.default_rng(3), n)
    c = sample_covariance(np.column_stack([e_p, e_v]))
    cross = sp**2 * sv**2 * (1 + rho**2)
    se = np.sqrt(np.array([[2 * sp**4, cross], [cross, 2 * sv**4]]) / n)
    assert np.all(np.abs(c - law.covariance) <= N_SE * se)


@given(rho=rhos, sp=sigmas, sv=sigmas, h=horizons)
@settings(max_examples=50, deadline=None)
def test_true_composed_variance_is_eq3(rho, sp, sv, h):
    """The law's true variance of e_p + h e_v is [1, h] Cov [1, h]^T (paper Eq. 3)."""
    law = GaussianErrorLaw(sp, sv, rho)
    w = np.array([1.0, h])
    expected = w @ law.covariance @ w
    scale = (sp + abs(h) * sv) ** 2  # the largest term: sets the rounding error
    assert float(law.composed_variance(h)) == pytest.approx(expected, abs=1e-12 * scale)


def test_sample_covariance_is_batched_unbiased_covariance():
    """sample_covariance equals numpy's ddof=1 covariance, batch by batch."""
    x = np.random.default_rng(4).standard_normal((3, 50, 2)) * [2.0, 0.5]
    c = sample_covariance(x)
    assert c.shape == (3, 2, 2)
    for b in range(3):
        np.testing.assert_allclose(c[b], np.cov(x[b], rowvar=False), rtol=1e-12)


# ----------------------------------------------------------------------------- variances


@pytest.mark.parametrize("name", REGISTERED)
@given(rho=rhos, sp=sigmas, sv=sigmas, h=horizons)
@example(rho=0.9, sp=0.3, sv=0.2, h=0.0)
@example(rho=-0.9, sp=0.3, sv=0.2, h=-3.0)
@example(rho=0.5, sp=0.5, sv=0.1, h=2.0)
@example(rho=1.0, sp=0.3, sv=0.2, h=3.0)
@settings(max_examples=30, deadline=None)
def test_variance_matches_the_spec_closed_form(name, rho, sp, sv, h):
    """Each registered interface's variance equals its SPEC formula, for h = 0 and h < 0 too."""
    interface, calibration = build(name, rho, sp, sv, n_cal=50)
    expected = closed_form_variance(name, rho, sp, sv, h, calibration)
    scale = (sp + abs(h) * sv) ** 2  # the largest term of any of the formulas
    assert float(interface.composed_variance(h)) == pytest.approx(expected, abs=1e-12 * scale)


@pytest.mark.parametrize("name", REGISTERED)
@given(rho=rhos, h=horizons)
@settings(max_examples=20, deadline=None)
def test_variance_is_the_assumed_covariance_quadratic_form(name, rho, h):
    """s_I(h)^2 = [1, h] C_I [1, h]^T for the covariance C_I the interface says it assumes."""
    interface, _ = build(name, rho, 0.3, 0.2)
    w = np.array([1.0, h])
    expected = w @ interface.assumed_covariance(h) @ w
    assert float(interface.composed_variance(h)) == pytest.approx(expected, rel=1e-9, abs=1e-12)


@given(h=horizons, rho=rhos)
@settings(max_examples=30, deadline=None)
def test_empirical_variance_is_sample_variance_of_composed_calibration_errors(h, rho):
    """C_pp + h^2 C_vv + 2h C_pv is exactly the ddof=1 sample variance of e_p + h e_v."""
    interface, cal = build("empirical", rho, 0.3, 0.2, n_cal=200)
    expected = np.var(cal[:, 0] + h * cal[:, 1], ddof=1)
    scale = (0.3 + abs(h) * 0.2) ** 2
    assert float(interface.composed_variance(h)) == pytest.approx(expected, abs=1e-12 * scale)


@given(rho=rhos, sp=sigmas, sv=sigmas, h=horizons)
@example(rho=1.0, sp=0.3, sv=0.2, h=3.0)
@example(rho=-1.0, sp=0.3, sv=0.2, h=-3.0)
@settings(max_examples=50, deadline=None)
def test_robust_bounds_the_oracle(rho, sp, sv, h):
    """robust >= oracle for every rho (Cauchy-Schwarz), equality only at rho h = |h|."""
    robust, _ = build("robust", rho, sp, sv)
    oracle, _ = build("oracle", rho, sp, sv)
    r, o = float(robust.composed_variance(h)), float(oracle.composed_variance(h))
    assert r >= o * (1.0 - 1e-12)


@given(rho=rhos, sp=sigmas, sv=sigmas, h=horizons)
@example(rho=0.9, sp=0.3, sv=0.2, h=0.0)
@example(rho=0.9, sp=0.3, sv=0.2, h=-3.0)
@settings(max_examples=50, deadline=None)
def test_budget_ends_are_independence_and_robust(rho, sp, sv, h):
    """budget:0 equals independence exactly; budget:1 equals robust (to rounding)."""
    b0, _ = build("budget:0", rho, sp, sv)
    b1, _ = build("budget:1", rho, sp, sv)
    ind, _ = build("independence", rho, sp, sv)
    rob, _ = build("robust", rho, sp, sv)
    assert float(b0.composed_variance(h)) == float(ind.composed_variance(h))
    assert float(b1.composed_variance(h)) == pytest.approx(
        float(rob.composed_variance(h)), rel=1e-12
    )


@given(rho=rhos, slack=bounds, h=horizons, lo=bounds, hi=bounds)
@settings(max_examples=50, deadline=None)
def test_budget_is_monotone_and_covers_a_true_bound(rho, slack, h, lo, hi):
    """budget:RB grows with RB, and a valid declared bound (|rho| <= RB) is conservative."""
    reports = MarginalReport(0.3, 0.2)

    def budget(bound):
        return float(INTERFACES["budget"](reports, bound).composed_variance(h))

    lo, hi = min(lo, hi), max(lo, hi)
    assert budget(lo) <= budget(hi)
    rb = abs(rho) + slack * (1.0 - abs(rho))  # some RB in [|rho|, 1]
    oracle = float(build("oracle", rho, 0.3, 0.2)[0].composed_variance(h))
    assert budget(rb) >= oracle * (1.0 - 1e-12) - 1e-15


def test_budget_bound_keeps_its_declared_precision():
    """The bound RB named on the command line is the bound used, to full precision."""
    assert canonical_interface_name("budget:0.1234564") == "budget:0.1234564"
    interface, _ = build(canonical_interface_name("budget:0.1234564"), 0.0, 0.3, 0.2)
    expected = 0.09 + 9 * 0.04 + 2 * 3 * 0.1234564 * 0.3 * 0.2
    assert float(interface.composed_variance(3.0)) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("name", REGISTERED)
def test_variance_is_never_negative_at_unit_correlation(name):
    """A variance is >= 0, also for the degenerate law rho = -1 at h = sigma_p / sigma_v
    (regression: the empirical variance used to round to -1.4e-16 there)."""
    law = GaussianErrorLaw(0.3, 0.2, -1.0)
    interface = deploy_interface(name, law, 20260719, 1000)
    assert float(interface.composed_variance(1.5)) >= 0.0


# ----------------------------------------------------------------------------- registry


@pytest.mark.parametrize(
    ("name", "canonical"),
    [
        ("oracle", "oracle"),
        (" robust ", "robust"),
        ("budget:0.50", "budget:0.5"),
        ("budget:1", "budget:1"),
        ("budget:0", "budget:0"),
    ],
)
def test_canonical_names(name, canonical):
    """Names are canonicalised the way result rows write them; deployed names agree."""
    assert canonical_interface_name(name) == canonical
    interface, _ = build(name, 0.3, 0.3, 0.2)
    assert interface.name == canonical


@pytest.mark.parametrize(
    ("name", "fragments"),
    [
        ("oracel", ["unknown interface 'oracel'", "did you mean 'oracle'", "budget:RB"]),
        ("robustt", ["did you mean 'robust'", "independence, oracle, empirical, robust"]),
        ("budget:1.5", ["[0, 1]"]),
        ("budget:-0.1", ["[0, 1]"]),
        ("budget:nan", ["[0, 1]"]),
        ("budget:abc", ["not a number"]),
        ("budget", ["needs a parameter"]),
        ("oracle:0.5", ["takes no parameter"]),
    ],
)
def test_bad_interface_names_are_explained(name, fragments):
    """Unknown names list the valid ones and the closest match; bad RB is refused."""
    with pytest.raises(ValueError) as info:
        parse_interface_name(name)
    for fragment in fragments:
        assert fragment in str(info.value)


def test_interfaces_refuse_missing_or_bad_evidence():
    """The oracle needs rho, the empirical needs n_cal >= 3 pairs, RB must lie in [0, 1]."""
    reports = MarginalReport(0.3, 0.2)
    with pytest.raises(ValueError, match="rho"):
        make_interface("oracle", reports, Evidence())
    with pytest.raises(ValueError, match="calibration_errors"):
        make_interface("empirical", reports, Evidence(rho=0.5))
    with pytest.raises(ValueError, match="n_cal >= 3"):
        make_interface("empirical", reports, Evidence(calibration_errors=np.zeros((2, 2))))
    with pytest.raises(ValueError):
        INTERFACES["budget"](reports, 1.5)


# ----------------------------------------------------------------------------- prediction


@given(
    mean=st.floats(-5, 5),
    sd=st.floats(0.01, 5),
    radius=st.floats(0.01, 3),
    level=st.floats(0.01, 0.99),
)
@settings(max_examples=50, deadline=None)
def test_gaussian_prediction_matches_scipy(mean, sd, radius, level):
    """Interval and P(|Y| <= r) of N(mean, sd^2) equal scipy.stats.norm's closed forms."""
    pred = GaussianPrediction(mean=np.array([mean]), variance=np.array([sd * sd]))
    lo, hi = pred.central_interval(level)
    ref_lo, ref_hi = stats.norm.interval(level, loc=mean, scale=sd)
    assert lo[0] == pytest.approx(ref_lo, abs=1e-9) and hi[0] == pytest.approx(ref_hi, abs=1e-9)
    ref_p = stats.norm.cdf(radius, mean, sd) - stats.norm.cdf(-radius, mean, sd)
    assert pred.probability_within(radius)[0] == pytest.approx(ref_p, abs=1e-12)


def test_predict_is_mean_plus_horizon_velocity():
    """predict() gives N(p_hat + h v_hat, s_I(h)^2), elementwise over horizons."""
    interface, _ = build("oracle", 0.5, 0.3, 0.2)
    h = np.array([0.0, 1.0, 3.0])
    pred = interface.predict(np.array([1.0, 1.0, 1.0]), np.array([2.0, 2.0, 2.0]), h)
    np.testing.assert_allclose(pred.mean, 1.0 + 2.0 * h)
    np.testing.assert_allclose(pred.variance, 0.09 + h * h * 0.04 + 2 * h * 0.5 * 0.06)


@pytest.mark.parametrize(
    ("kind", "thetas"),
    [
        ("clayton", (1e-6, 0.3, 2.0, 14.0)),
        ("gumbel", (1.0, 1.0000001, 2.5, 20.0)),
        ("frank", (-50.0, -30.0, -2.5, -1e-10, 1e-10, 0.7, 4.0, 38.0, 50.0)),
    ],
)
def test_copula_cdf_on_a_grid_is_the_cellwise_cdf_bit_for_bit(kind, thetas):
    from estimators.copulas import Copula, Marginal, _hoeffding_grid

    u = _hoeffding_grid(Marginal("t", 5.0))[0]
    v = np.linspace(1e-12, 1.0 - 1e-12, 57)
    copula = Copula(kind)
    for theta in thetas:
        uu, vv = np.meshgrid(u, v, indexing="ij")
        with np.errstate(all="ignore"):
            grid, cells = copula.cdf_grid(theta, u, v), copula.cdf(theta, uu, vv)
        assert grid.shape == (u.size, v.size)
        assert np.array_equal(grid, cells, equal_nan=True), (kind, theta)


@pytest.mark.parametrize(
    ("kind", "thetas"),
    [
        ("clayton", (1e-6, 0.3, 2.0, 14.0, 40.0)),
        ("gumbel", (1.0, 1.0000001, 2.5, 20.0, 25.0)),
        ("frank", (-50.0, -2.5, -1e-10, 0.0, 1e-10, 0.7, 38.0, 50.0)),
    ],
)
def test_the_square_grid_from_its_upper_blocks_is_the_whole_grid_bit_for_bit(kind, thetas):
    from estimators.copulas import Copula, Marginal, _cdf_on_square, _hoeffding_grid

    copula = Copula(kind)
    for marginal in (Marginal("t", 5.0), Marginal("uniform")):
        u = _hoeffding_grid(marginal)[0]
        for theta in thetas:
            with np.errstate(all="ignore"):
                square, whole = _cdf_on_square(copula, theta, u), copula.cdf_grid(theta, u, u)
            assert np.array_equal(square, whole, equal_nan=True), (kind, marginal, theta)


@pytest.mark.parametrize("copula_name", ["gaussian", "t:4"])
@pytest.mark.parametrize("marginal_name", ["laplace", "t:5"])
def test_the_quadrature_correlation_from_kept_terms_is_the_direct_one_bit_for_bit(
    copula_name, marginal_name
):
    """pearson_rho keeps the terms of the map that do not depend on theta; the quadrature
    of `_standardised` at the same nodes gives the same float."""
    from estimators.copulas import (
        _gauss_hermite,
        _standardised,
        parse_copula,
        parse_marginal,
        pearson_rho,
    )

    copula, marginal = parse_copula(copula_name), parse_marginal(marginal_name)
    z, w = _gauss_hermite()
    for theta in (-0.95, -0.4, 0.0, 0.3, 0.85, 1.0):
        a, b = _standardised(marginal, copula, theta, z[0], z[1])
        direct = float(np.sum(w * a * b) - np.sum(w * a) * np.sum(w * b))
        assert pearson_rho(marginal, copula, theta) == direct, theta
