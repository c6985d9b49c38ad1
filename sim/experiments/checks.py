"""Closed-form checks of the paper's equations, and the finite-calibration study's exact law.

Eq. 5 (the analytic coverage of the independence interval), Eq. 6/7 (the budget band and
the robust bound), and the chi-square law of a fitted covariance behind the empirical
interface's spread and the finite joint calibration study.
"""

from __future__ import annotations

import numpy as np

from estimators import GaussianErrorLaw, MarginalReport, make_interface
from estimators.interfaces import Evidence
from sim.experiments.calibration import CalibrationStudyConfig, run_calibration_study
from sim.experiments.openloop import OpenLoopConfig
from sim.stats import metrics
from sim.stats.calibration import probability_within_tolerance


def analytic_coverage_check(ol: OpenLoopConfig, check_rho: tuple[float, ...]) -> list[dict]:
    """Eq. 5: coverage of the independence interval at the nominal 95% level, at check_rho."""
    rows = []
    for rho in check_rho:
        law = GaussianErrorLaw(ol.sigma_p, ol.sigma_v, rho)
        reports = MarginalReport(ol.sigma_p, ol.sigma_v)
        interface = make_interface("independence", reports, Evidence())
        s_i = float(np.sqrt(interface.composed_variance(ol.horizon[0])))
        s_t = float(np.sqrt(law.composed_variance(ol.horizon[0])))
        rows.append(
            {
                "rho": rho,
                "interface": "independence",
                "level": ol.component_level,
                "std_interface": s_i,
                "std_true": s_t,
                "coverage": float(metrics.analytic_coverage(s_i, s_t, ol.component_level)),
            }
        )
    return rows


def budget_identity_check(ol: OpenLoopConfig) -> dict:
    """Eq. 6 with rho-bar = 1 is the robust bound (Eq. 7); the truth lies in the Eq. 6 band."""
    reports = MarginalReport(ol.sigma_p, ol.sigma_v)
    h = np.linspace(-6.0, 6.0, 121)  # [s]
    robust = make_interface("robust", reports, Evidence()).composed_variance(h)
    budget = make_interface("budget:1", reports, Evidence()).composed_variance(h)
    base = ol.sigma_p**2 + h * h * ol.sigma_v**2
    in_band = True
    for rho_bar in (0.5, 1.0):
        half = 2 * np.abs(h) * rho_bar * ol.sigma_p * ol.sigma_v
        for rho in np.linspace(-rho_bar, rho_bar, 21):
            true = GaussianErrorLaw(ol.sigma_p, ol.sigma_v, float(rho)).composed_variance(h)
            in_band &= bool(np.all((true >= base - half - 1e-12) & (true <= base + half + 1e-12)))
    at_h = float(make_interface("budget:1", reports, Evidence()).composed_variance(ol.horizon[0]))
    return {
        "max_abs_difference_robust_budget1": float(np.max(np.abs(robust - budget))),
        "budget1_variance_at_horizon": at_h,
        "true_variance_in_band": in_band,
    }


def empirical_calibration_spread(n_cal: int, level: float) -> dict:
    """Spread of the empirical interface's coverage over calibration draws (exact law).

    The fitted composed variance is s_true^2 X / (n_cal - 1) with X ~ chi2(n_cal - 1), so
    its coverage is 2 Phi(z_c sqrt(X / (n_cal - 1))) - 1 whatever rho is.
    """
    from scipy import stats  # slow to import (~0.4 s): only the checks that need it load it

    df = n_cal - 1
    z = metrics.central_quantile(level)
    law = stats.chi2(df)

    def cov(x):
        return float(metrics.analytic_coverage(np.sqrt(x / df), 1.0, level))

    mean = law.expect(cov)
    second = law.expect(lambda x: cov(x) ** 2)
    return {
        "n_cal": n_cal,
        "level": level,
        "z": z,
        "coverage_mean": float(mean),
        "coverage_sd": float(np.sqrt(max(second - mean * mean, 0.0))),
    }


def calibration_stage(config: CalibrationStudyConfig) -> list[dict]:
    """The rows of `composim calibration`, plus a binomial SE and the exact fraction."""
    rows = run_calibration_study(config)
    for row in rows:
        p = row["fraction_within_tolerance"]
        row["fraction_within_tolerance_se"] = metrics.binomial_se(p, row["reps"])
        row["exact_fraction_within_tolerance"] = probability_within_tolerance(
            row["n_cal"], config.level, config.tolerance
        )
    return rows
