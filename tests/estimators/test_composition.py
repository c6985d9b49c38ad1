"""The interfaces' composed variances of k modules (`estimators.composition`).

Each k-module function is checked against its closed form written out here; the two-module
case (sigmas with a horizon) against the scalar interfaces bit for bit and the loadings
(sigma_p, h sigma_v) to rounding; the audit's k-module values against the same functions.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from estimators.composition import (
    budget_sum_variance,
    correlated_sum_variance,
    covariance_sum_variance,
    independent_sum_variance,
    worst_case_sum_variance,
)
from estimators.interfaces import Budget, Empirical, Independence, Oracle, Robust
from estimators.modules import MarginalReport
from sim.audit import coverage
from sim.audit.config import AuditConfig

LOADINGS = [
    (0.3, 0.6),
    (1.2, -0.1, 0.4),
    (-0.5, 0.0, 2.0, 0.25),
    (0.01, -3.0, 0.7, 0.7, -1.1),
]
TWO_MODULES = [
    (0.3, 0.2, 3.0),
    (1.2, 0.05, -2.0),
    (0.37, 0.123, 0.0),
    (0.3, 0.2, 1.7),
    (2.5, 0.9, -0.35),
]


def closed_forms(a, bounds, c) -> dict[str, float]:
    """Each interface's composed variance, term by term in plain floats."""
    k = len(a)
    pairs = list(itertools.combinations(range(k), 2))
    squares = sum(x * x for x in a)
    return {
        "independence": squares,
        "robust": sum(abs(x) for x in a) ** 2,
        "budget": squares + sum(2 * bounds[i][j] * abs(a[i] * a[j]) for i, j in pairs),
        "oracle": sum(a[i] * c[i][j] * a[j] for i in range(k) for j in range(k)),
    }


def variances(a, bounds, c) -> dict[str, np.ndarray]:
    """Each interface's composed variance by `estimators.composition`, loadings a."""
    return {
        "independence": independent_sum_variance(a),
        "robust": worst_case_sum_variance(a),
        "budget": budget_sum_variance(a, bounds),
        "oracle": covariance_sum_variance(c, loadings=a),
    }


def random_covariance(rng, k: int) -> np.ndarray:
    m = rng.normal(size=(k, k + 2))
    return m @ m.T / (k + 2)


def random_bounds(rng, k: int) -> np.ndarray:
    b = rng.uniform(size=(k, k))
    b = 0.5 * (b + b.T)
    np.fill_diagonal(b, 1.0)
    return b


@pytest.mark.parametrize("a", LOADINGS)
def test_k_module_functions_match_their_closed_forms(a):
    rng = np.random.default_rng(len(a))
    k = len(a)
    bounds, c = random_bounds(rng, k), random_covariance(rng, k)
    want = closed_forms(a, bounds.tolist(), c.tolist())
    for name, value in variances(a, bounds, c).items():
        assert float(value) == pytest.approx(want[name], rel=1e-13, abs=1e-15), name
    # the budget's ends: RB = 0 is independence, RB = 1 the worst case
    assert budget_sum_variance(a, 0.0) == pytest.approx(want["independence"], rel=1e-13)
    assert budget_sum_variance(a, 1.0) == pytest.approx(want["robust"], rel=1e-13)


@pytest.mark.parametrize("k", [1, 2, 3, 6])
def test_k_module_functions_broadcast_over_leading_axes(k):
    rng = np.random.default_rng(100 + k)
    a = rng.normal(size=(4, 3, k))
    bounds, c = random_bounds(rng, k), random_covariance(rng, k)
    got = variances(a, bounds, c)
    for index in np.ndindex(4, 3):
        want = closed_forms(a[index].tolist(), bounds.tolist(), c.tolist())
        for name, value in got.items():
            assert value.shape == (4, 3)
            assert value[index] == pytest.approx(want[name], rel=1e-12), (name, index)
    # the worst case bounds every dependence: a' R a <= (sum |a|)^2 for a correlation R
    sd = np.sqrt(np.diag(c))
    correlation = c / np.outer(sd, sd)
    truth = covariance_sum_variance(correlation, loadings=a)
    assert np.all(truth <= got["robust"] * (1 + 1e-12))


def test_a_batch_of_covariances_meets_every_row():
    rng = np.random.default_rng(7)
    a = rng.normal(size=(5, 3))
    c = np.stack([random_covariance(rng, 3) for _ in range(4)])
    got = covariance_sum_variance(c, loadings=a)
    assert got.shape == (4, 5)
    np.testing.assert_allclose(got, np.einsum("si,bij,sj->bs", a, c, a), rtol=1e-13)


def test_covariance_sum_variance_takes_one_of_horizon_and_loadings():
    c = np.eye(2)
    with pytest.raises(ValueError, match="exactly one"):
        covariance_sum_variance(c)
    with pytest.raises(ValueError, match="exactly one"):
        covariance_sum_variance(c, 1.0, loadings=(1.0, 1.0))


@pytest.mark.parametrize(("sp", "sv", "h"), TWO_MODULES)
def test_two_modules_are_the_scalar_interfaces_bit_for_bit(sp, sv, h):
    reports = MarginalReport(sp, sv)
    rb = 0.35
    for horizon in (h, np.array([h, -h, 0.5 * h])):
        pairs = [
            (independent_sum_variance((sp, sv), horizon), Independence(reports)),
            (worst_case_sum_variance((sp, sv), horizon), Robust(reports)),
            (budget_sum_variance((sp, sv), rb, horizon), Budget(reports, rb)),
        ]
        for value, interface in pairs:
            np.testing.assert_array_equal(value, interface.composed_variance(horizon))
        # the scalar model's operations, in their order (SPEC section 2)
        hh = np.asarray(horizon, dtype=float)
        np.testing.assert_array_equal(pairs[0][0], sp * sp + hh * hh * sv * sv)
        s = sp + np.abs(hh) * sv
        np.testing.assert_array_equal(pairs[1][0], s * s)
        scalar_budget = sp * sp + hh * hh * sv * sv + 2.0 * np.abs(hh) * rb * sp * sv
        np.testing.assert_array_equal(pairs[2][0], scalar_budget)


@pytest.mark.parametrize(("sp", "sv", "h"), TWO_MODULES)
def test_two_modules_equal_the_loadings_sp_h_sv_to_rounding(sp, sv, h):
    a = np.array([sp, h * sv])
    rb, rho = 0.35, -0.6
    correlation = np.array([[1.0, rho], [rho, 1.0]])
    pairs = [
        (independent_sum_variance(a), independent_sum_variance((sp, sv), h)),
        (worst_case_sum_variance(a), worst_case_sum_variance((sp, sv), h)),
        (budget_sum_variance(a, rb), budget_sum_variance((sp, sv), rb, h)),
        (covariance_sum_variance(correlation, loadings=a), correlated_sum_variance(sp, sv, rho, h)),
    ]
    for k_modules, two_modules in pairs:
        assert float(k_modules) == pytest.approx(float(two_modules), rel=1e-14, abs=1e-16)
    # the robust bound's operations coincide: |h sv| is |h| sv exactly
    assert worst_case_sum_variance(a) == worst_case_sum_variance((sp, sv), h)


@pytest.mark.parametrize(("sp", "sv", "h"), TWO_MODULES)
def test_covariance_horizon_form_is_the_empirical_interface(sp, sv, h):
    rng = np.random.default_rng(3)
    errors = rng.normal(size=(50, 2)) * (sp, sv)
    interface = Empirical(MarginalReport(sp, sv), errors)
    c = interface.covariance
    np.testing.assert_array_equal(covariance_sum_variance(c, h), interface.composed_variance(h))
    loadings = covariance_sum_variance(c, loadings=(1.0, h))
    assert float(loadings) == pytest.approx(float(covariance_sum_variance(c, h)), rel=1e-13)
    oracle = Oracle(MarginalReport(sp, sv), 0.4).composed_variance(h)
    want = covariance_sum_variance(np.array([[1.0, 0.4], [0.4, 1.0]]), loadings=(sp, h * sv))
    assert float(oracle) == pytest.approx(float(want), rel=1e-13, abs=1e-16)


@pytest.mark.parametrize("k", [2, 3, 4])
def test_the_audit_composes_with_the_same_functions(k):
    rng = np.random.default_rng(20 + k)
    n = 64
    e = rng.normal(size=(n, k))
    sigma = np.exp(rng.normal(size=(n, k)))
    cz, bounds = random_covariance(rng, k), random_bounds(rng, k)
    weights = tuple(tuple(float(w) for w in rng.normal(size=k)) for _ in range(3))
    modules = tuple(f"e{i}" for i in range(k))
    config = AuditConfig(file="log.csv", modules=modules, horizon=None, weights=weights)
    split = rng.permutation(n)
    for per_row in (False, True):
        data = coverage.composed_errors(config, e, sigma, cz, bounds, per_row, split)
        a = sigma[:, None, :] * np.array(weights)[None] if per_row else sigma[0] * np.array(weights)
        np.testing.assert_array_equal(data.a, a)
        expected = variances(a, bounds, cz)
        for name, value in expected.items():
            np.testing.assert_array_equal(data.variances[name], value)
        np.testing.assert_array_equal(data.true_var, expected["oracle"])
    rows = a[:, 0, :]
    batch = np.stack([random_covariance(rng, k) for _ in range(5)])
    np.testing.assert_array_equal(
        coverage._quad(rows, batch), covariance_sum_variance(batch, loadings=rows)
    )
    for name, value in coverage.interface_variances(rows, bounds).items():
        np.testing.assert_array_equal(value, expected[name][:, 0])
