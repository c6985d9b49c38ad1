"""Metrics as pure functions: hand-computed arrays and statistical checks under calibration."""

import numpy as np
import pytest
from scipy import stats

from sim.stats import metrics

N_SE = 4.0  # tolerance of every statistical check [Monte Carlo standard errors]


def test_central_quantile_known_values():
    """z_c = Phi^-1((1 + c) / 2): 1.95996... at 95%, 0.67449 at 50%."""
    assert metrics.central_quantile(0.95) == pytest.approx(1.959963984540054, abs=1e-12)
    assert metrics.central_quantile(0.5) == pytest.approx(0.6744897501960817, abs=1e-12)


def test_coverage_counts_errors_inside_the_interval():
    """Coverage is the fraction of |e| <= z_c s: here 3 of 6 at 95% with s = 1."""
    errors = np.array([-2.0, -1.0, 0.0, 1.0, 2.0, 3.0])
    assert metrics.coverage(errors, 1.0, 0.95) == 0.5
    assert metrics.coverage(errors, np.full(6, 1.5), 0.95) == pytest.approx(5 / 6)


def test_analytic_coverage_closed_form():
    """C(c) = 2 Phi(z_c s_I / s_true) - 1; = c when matched; = 1 for a zero true spread."""
    assert metrics.analytic_coverage(0.7, 0.7, 0.95) == pytest.approx(0.95, abs=1e-12)
    expected = 2 * stats.norm.cdf(stats.norm.ppf(0.975) * 0.5) - 1
    assert metrics.analytic_coverage(1.0, 2.0, 0.95) == pytest.approx(expected, abs=1e-12)
    assert metrics.analytic_coverage(0.3, 0.0, 0.5) == 1.0
    np.testing.assert_allclose(
        metrics.analytic_coverage(np.array([1.0, 2.0]), 1.0, 0.9),
        2 * stats.norm.cdf(stats.norm.ppf(0.95) * np.array([1.0, 2.0])) - 1,
        atol=1e-12,
    )


def test_gaussian_nll_hand_computed():
    """NLL of errors (0, 1) under N(0, 1) is 0.5 log(2 pi) + 0.25 nats."""
    value = metrics.gaussian_nll(np.array([0.0, 1.0]), 1.0)
    assert value == pytest.approx(0.5 * np.log(2 * np.pi) + 0.25, abs=1e-14)
    assert metrics.expected_gaussian_nll(4.0, 2.0) == pytest.approx(
        0.5 * (np.log(2 * np.pi * 4.0) + 0.5), abs=1e-14
    )


def test_brier_hand_computed():
    """Brier = mean (q - c)^2 on a small array."""
    q = np.array([0.0, 0.1, 0.3, 1.0, 0.9, 0.75])
    c = np.array([0, 0, 1, 1, 1, 0])
    assert metrics.brier_score(q, c) == pytest.approx(1.0725 / 6, abs=1e-14)


def test_reliability_curve_bins_by_hand():
    """Four bins of width 0.25: q = 1 lands in the last bin; empty bins have count 0, NaN."""
    q = np.array([0.0, 0.1, 0.3, 1.0, 0.9, 0.75])
    c = np.array([0, 0, 1, 1, 1, 0])
    counts, mean_q, rate = metrics.reliability_curve(q, c, bins=4)
    np.testing.assert_array_equal(counts, [2, 1, 0, 3])
    np.testing.assert_allclose(mean_q[[0, 1, 3]], [0.05, 0.3, 2.65 / 3])
    np.testing.assert_allclose(rate[[0, 1, 3]], [0.0, 1.0, 2 / 3])
    assert np.isnan(mean_q[2]) and np.isnan(rate[2])
    # ECE = (2 * 0.05 + 1 * 0.7 + 3 * |2.65/3 - 2/3|) / 6
    assert metrics.expected_calibration_error(q, c, bins=4) == pytest.approx(1.45 / 6, abs=1e-14)


def test_ece_of_exact_risks_is_zero_and_risk_one_goes_last():
    """Risks of exactly 0 and 1 that are always right score ECE 0 with 15 bins."""
    q = np.array([0.0, 0.0, 1.0, 1.0])
    c = np.array([0, 0, 1, 1])
    counts, _, _ = metrics.reliability_curve(q, c)
    assert counts[0] == 2 and counts[-1] == 2 and counts.sum() == 4
    assert metrics.expected_calibration_error(q, c) == 0.0


def test_metrics_do_not_mutate_inputs():
    """Metrics are pure: their inputs are unchanged after the call."""
    q = np.array([0.2, 0.9, 1.0])
    c = np.array([0.0, 1.0, 1.0])
    q0, c0 = q.copy(), c.copy()
    metrics.expected_calibration_error(q, c)
    metrics.brier_score(q, c)
    np.testing.assert_array_equal(q, q0)
    np.testing.assert_array_equal(c, c0)


def ece_noise_bound(q: np.ndarray, bins: int) -> float:
    """Bound on the ECE that sampling noise alone produces, given the risks q.

    With events independent given q, each bin's event rate deviates from its mean event
    probability by X_b with Var(X_b) = v_b / n_b <= 1 / (4 n_b). Jensen gives
    E|X_b| <= sqrt(Var X_b), so E[noise] <= sum_b (n_b / n) / (2 sqrt(n_b)) <= sqrt(B / n) / 2,
    and the bins are independent, so sd[noise] <= sqrt(sum_b (n_b / n)^2 / (4 n_b))
    = 1 / (2 sqrt(n)). The bound is mean + 4 sd.
    """
    n = q.size
    n_b = np.bincount(np.minimum((q * bins).astype(int), bins - 1), minlength=bins)
    mean = np.sum(np.sqrt(n_b)) / (2.0 * n)
    sd = 1.0 / (2.0 * np.sqrt(n))
    return mean + N_SE * sd


def test_ece_of_calibrated_risk_is_noise_only():
    """Events drawn as Bernoulli(q) give an ECE below the sampling-noise bound O(sqrt(B/n))."""
    rng = np.random.default_rng(5)
    n, bins = 200_000, 15
    q = rng.uniform(0.0, 1.0, n)
    event = rng.uniform(size=n) < q
    bound = ece_noise_bound(q, bins)
    assert bound < 0.02  # the test has power: a 0.02 miscalibration would be caught
    assert metrics.expected_calibration_error(q, event, bins) <= bound


def test_ece_measures_a_known_miscalibration():
    """Risks overstated by 0.1 everywhere (events ~ Bernoulli(q - 0.1)) give ECE = 0.1 +- noise."""
    rng = np.random.default_rng(6)
    n, bins = 200_000, 15
    q = rng.uniform(0.1, 1.0, n)
    event = rng.uniform(size=n) < q - 0.1
    ece = metrics.expected_calibration_error(q, event, bins)
    assert abs(ece - 0.1) <= ece_noise_bound(q, bins)


def test_brier_of_calibrated_risk_matches_closed_form():
    """Given q, E[(q - c)^2] = q(1 - q) and Var = q(1 - q)(1 - 2q)^2 for c ~ Bernoulli(q)."""
    rng = np.random.default_rng(7)
    n = 200_000
    q = rng.uniform(0.0, 1.0, n)
    event = rng.uniform(size=n) < q
    expected = np.mean(q * (1 - q))
    se = np.sqrt(np.sum(q * (1 - q) * (1 - 2 * q) ** 2)) / n
    assert abs(metrics.brier_score(q, event) - expected) <= N_SE * se


def test_binomial_se():
    """sqrt(p (1 - p) / n), NaN for n = 0."""
    assert metrics.binomial_se(0.5, 100) == pytest.approx(0.05)
    assert metrics.binomial_se(0.0, 10) == 0.0
    assert np.isnan(metrics.binomial_se(0.5, 0))
