"""Finite joint calibration study (SPEC section 5) against its chi-square closed form.

The empirical composed variance C_pp + h^2 C_vv + 2h C_pv is the ddof=1 sample variance of
the composed calibration errors, so (n_cal - 1) s_I^2 / s_true^2 ~ chi2(n_cal - 1) for every
rho with s_true > 0. The analytic coverage 2 Phi(z_c s_I / s_true) - 1 is a monotone map of
that chi-square, which gives the fraction within tolerance and the coverage quantiles in
closed form.
"""

import itertools
import json

import numpy as np
import pytest
from scipy import stats

from sim.experiments.calibration import CalibrationStudyConfig, run_calibration_study

N_SE = 4.0
P_4SIGMA = 2 * stats.norm.sf(N_SE)

ROW_KEYS = {
    "rho",
    "n_cal",
    "reps",
    "tolerance",
    "fraction_within_tolerance",
    "analytic_coverage_quantiles",
    "test_coverage_quantiles",
}


def ratio_squared(coverage, level):
    """(s_I / s_true)^2 at which the analytic coverage equals `coverage`."""
    return (stats.norm.ppf(0.5 + coverage / 2) / stats.norm.ppf(0.5 + level / 2)) ** 2


def analytic_coverage_cdf(coverage, n_cal, level):
    """P(analytic coverage <= coverage) when (n - 1) ratio^2 ~ chi2(n - 1)."""
    return stats.chi2.cdf((n_cal - 1) * ratio_squared(coverage, level), n_cal - 1)


def fraction_within_closed_form(n_cal, level, tolerance):
    """P(|analytic coverage - level| <= tolerance) under the chi-square law."""
    hi = min(level + tolerance, 1.0 - 1e-16)
    return analytic_coverage_cdf(hi, n_cal, level) - analytic_coverage_cdf(
        level - tolerance, n_cal, level
    )


@pytest.fixture(scope="module")
def study():
    """The paper's study (400 reps, rho = +-0.9, every n_cal) with a non-default seed."""
    config = CalibrationStudyConfig(seed=424242)
    return config, run_calibration_study(config)


def test_rows_and_keys(study):
    """One row per (rho, n_cal), rho-major, with exactly the SPEC keys."""
    config, rows = study
    assert [(r["rho"], r["n_cal"]) for r in rows] == [
        (rho, n) for rho in config.rho for n in config.n_cal
    ]
    for row in rows:
        assert set(row) == ROW_KEYS
        assert set(row["analytic_coverage_quantiles"]) == {"0.05", "0.5", "0.95"}
        assert set(row["test_coverage_quantiles"]) == {"0.05", "0.5", "0.95"}
        assert row["reps"] == config.reps and row["tolerance"] == config.tolerance


def test_fraction_within_tolerance_matches_chi_square(study):
    """Each row's fraction is Binomial(reps, p_chi2) / reps: exact binomial test at 4 sigma."""
    config, rows = study
    for row in rows:
        p = fraction_within_closed_form(row["n_cal"], config.level, config.tolerance)
        k = round(row["fraction_within_tolerance"] * config.reps)
        assert stats.binomtest(k, config.reps, p).pvalue >= P_4SIGMA, (row, p)


def test_fraction_within_tolerance_grows_with_n_cal(study):
    """More calibration data, better calibrated, by the chi-square law's amount: each step
    in n_cal moves the fraction by the closed-form difference within 4 SE, and from 25 to
    1000 it grows by more than 4 SE. SE = sqrt(p1 (1 - p1) / reps + p2 (1 - p2) / reps), the
    error of two independent fractions: the calibration sets are nested in n_cal, which
    correlates the fractions positively, so the true SE is smaller and the test conservative.
    """
    config, rows = study
    reps = config.reps

    def se(p1, p2):
        return np.sqrt(p1 * (1 - p1) / reps + p2 * (1 - p2) / reps)

    for rho in config.rho:
        by_n = {r["n_cal"]: r["fraction_within_tolerance"] for r in rows if r["rho"] == rho}
        p = {n: fraction_within_closed_form(n, config.level, config.tolerance) for n in by_n}
        ns = sorted(by_n)
        for a, b in itertools.pairwise(ns):
            moved, expected = by_n[b] - by_n[a], p[b] - p[a]
            assert abs(moved - expected) <= N_SE * max(se(p[a], p[b]), 1 / reps), (rho, a, b)
        first, last = ns[0], ns[-1]
        assert by_n[last] - by_n[first] > N_SE * se(p[first], p[last]), (rho, by_n)


def test_analytic_coverage_quantiles_match_chi_square(study):
    """F(sample q-quantile) is within 4 SE sqrt(q (1 - q) / reps) of q, F the closed-form CDF.

    This also puts the median analytic coverage near 0.95 for every n_cal.
    """
    config, rows = study
    for row in rows:
        for q_text, value in row["analytic_coverage_quantiles"].items():
            q = float(q_text)
            f = analytic_coverage_cdf(value, row["n_cal"], config.level)
            assert abs(f - q) <= N_SE * np.sqrt(q * (1 - q) / config.reps), (row, q_text)
        assert abs(row["analytic_coverage_quantiles"]["0.5"] - config.level) < 0.01


def test_small_calibration_sets_follow_chi_square_closely():
    """20,000 reps at n_cal in {3, 5, 25}: quantiles and fractions match the chi-square law
    to 4 SE of 0.0035, which resolves e.g. a ddof = 0 covariance (a 4% variance bias at 25)."""
    config = CalibrationStudyConfig(
        rho=(0.6,), n_cal=(3, 5, 25), reps=20_000, test_samples=10, seed=8
    )
    for row in run_calibration_study(config):
        for q_text, value in row["analytic_coverage_quantiles"].items():
            q = float(q_text)
            f = analytic_coverage_cdf(value, row["n_cal"], config.level)
            assert abs(f - q) <= N_SE * np.sqrt(q * (1 - q) / config.reps), (row, q_text)
        p = fraction_within_closed_form(row["n_cal"], config.level, config.tolerance)
        k = round(row["fraction_within_tolerance"] * config.reps)
        assert stats.binomtest(k, config.reps, p).pvalue >= P_4SIGMA, (row, p)


def held_out_coverage_cdf(coverage, n_cal, level, test_samples, points=4000):
    """P(test coverage <= coverage): the binomial noise of the test set over the chi-square
    law of the fit.

    Given its fit, a repetition's test coverage is Binomial(test_samples, A) / test_samples
    with A its analytic coverage, a monotone map of (n_cal - 1) s_I^2 / s_true^2 ~
    chi2(n_cal - 1); the mixture is a midpoint rule over that law's quantiles. At an atom
    k / test_samples the mid-distribution value (half the atom) is returned.
    """
    u = stats.chi2.ppf((np.arange(points) + 0.5) / points, n_cal - 1)
    a = 2 * stats.norm.cdf(stats.norm.ppf(0.5 + level / 2) * np.sqrt(u / (n_cal - 1))) - 1
    k = coverage * test_samples
    if abs(k - round(k)) < 1e-6:
        k = round(k)
        return float(
            np.mean(stats.binom.cdf(k, test_samples, a) - 0.5 * stats.binom.pmf(k, test_samples, a))
        )
    return float(np.mean(stats.binom.cdf(np.floor(k), test_samples, a)))


def test_test_coverage_tracks_analytic_coverage(study):
    """The test coverage quantiles follow the closed-form law of the test coverage (the
    chi-square law of the fit plus the binomial noise of a 10,000-sample test set, about
    0.22 pp): F(sample q-quantile) is within 4 SE sqrt(q (1 - q) / reps) of q, F the law's
    CDF, as for the analytic quantiles."""
    config, rows = study
    for row in rows:
        for q_text, value in row["test_coverage_quantiles"].items():
            q = float(q_text)
            f = held_out_coverage_cdf(value, row["n_cal"], config.level, config.test_samples)
            assert abs(f - q) <= N_SE * np.sqrt(q * (1 - q) / config.reps), (row, q_text, f)


def test_study_is_deterministic():
    """Same seed, identical rows."""
    config = CalibrationStudyConfig(reps=20, n_cal=(25, 100), test_samples=500, seed=5)
    assert run_calibration_study(config) == run_calibration_study(config)


def test_cli_calibration_json(cli):
    """`composim calibration --format json` rows carry exactly the SPEC keys."""
    status, out, err = cli(
        "calibration",
        "--reps",
        "30",
        "--n-cal",
        "25,100",
        "--rho=-0.9",
        "--test-samples",
        "1000",
        "--format",
        "json",
    )
    assert status == 0, err
    rows = json.loads(out)["rows"]
    assert [(r["rho"], r["n_cal"]) for r in rows] == [(-0.9, 25), (-0.9, 100)]
    assert all(set(r) == ROW_KEYS for r in rows)


@pytest.mark.parametrize(("marginals", "dependence"), [("gaussian", "gaussian"), ("t:5", "gumbel")])
@pytest.mark.parametrize("chunk", [1, 700, 1 << 16, 1 << 30])
def test_held_out_coverage_is_the_whole_array_computation_bit_for_bit(
    monkeypatch, marginals, dependence, chunk
):
    """Taken a few repetitions at a time (any chunk size, down to one repetition), each
    repetition's coverage is the one of a single pass over all of them. The half-widths are
    test errors themselves, so an error that moved by one ulp would move its coverage (the
    Gumbel copula's map, taken per chunk, moves about 7% of them at rho = 0.6)."""
    import sim.experiments.calibration as calibration
    from estimators.composition import composed_error

    config = CalibrationStudyConfig(
        reps=23, test_samples=301, marginals=marginals, dependence=dependence
    )
    law = config.error_law(0.6)
    z = np.random.default_rng(5).standard_normal((2, config.reps, config.test_samples))
    abs_e = np.abs(composed_error(*law.from_standard_normals(z[0], z[1]), config.horizon))
    picks = np.random.default_rng(6).integers(0, config.test_samples, (8, config.reps))
    half = np.take_along_axis(abs_e.T, picks, axis=0)  # (8, reps): errors of each rep
    whole = np.stack([np.mean(abs_e <= hw[:, None], axis=1) for hw in half])
    monkeypatch.setattr(calibration, "TEST_CHUNK", chunk)
    got = calibration.held_out_coverage(law, z, config.horizon, half)
    assert np.array_equal(got, whole)
