"""Finite joint calibration (paper, Sec. IV-C): how many calibration samples the joint
covariance needs before the composed interval is calibrated.

For each rho and n_cal, `reps` repetitions each fit the empirical covariance on a fresh
calibration set and evaluate it on a disjoint test set. A repetition is within tolerance
when its analytic coverage (Eq. 5) is; for non-Gaussian error laws, where Eq. 5 does not
hold, when its coverage on its test set is (the analytic quantiles are then null).
Calibration and test normals are drawn once and shared by every rho (matched); the
calibration set of size n_cal is the first n_cal draws of a repetition's calibration
stream, so the sets are nested in n_cal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators.dependence import ROUNDING, make_error_law
from estimators.interfaces import sample_covariance
from sim.model.randomness import Stream, generator
from sim.stats import metrics

QUANTILES = ("0.05", "0.5", "0.95")


@dataclass(frozen=True)
class CalibrationStudyConfig:
    """Parameters of the finite joint calibration study."""

    rho: tuple[float, ...] = (-0.9, 0.9)
    n_cal: tuple[int, ...] = (25, 50, 100, 250, 500, 1000)
    reps: int = 400
    tolerance: float = 0.02  # |analytic coverage - level| counted as within [fraction]
    level: float = 0.95
    sigma_p: float = 0.30  # [m]
    sigma_v: float = 0.20  # [m/s]
    horizon: float = 3.0  # [s]
    test_samples: int = 10_000  # test samples per repetition
    seed: int = 20260719
    marginals: str = "gaussian"  # marginal law of each module's error
    dependence: str = "gaussian"  # copula coupling the two errors


def run_calibration_study(config: CalibrationStudyConfig) -> list[dict]:
    """Rows (rho, n_cal) with the fraction within tolerance and coverage quantiles."""
    n_max = max(config.n_cal)
    cal_z = generator(config.seed, Stream.CALIBRATION_STUDY, 0).standard_normal(
        (config.reps, n_max, 2)
    )
    test_z = generator(config.seed, Stream.CALIBRATION_STUDY, 1).standard_normal(
        (2, config.reps, config.test_samples)
    )
    h = config.horizon
    z_c = metrics.central_quantile(config.level)
    q = [float(x) for x in QUANTILES]
    rows = []
    for rho in config.rho:
        law = make_error_law(
            config.sigma_p, config.sigma_v, rho, config.marginals, config.dependence
        )
        true_std = float(np.sqrt(max(float(law.composed_variance(h)), 0.0)))
        e_p, e_v = law.from_standard_normals(cal_z[..., 0], cal_z[..., 1])
        calibration = np.stack([e_p, e_v], axis=-1)  # (reps, n_max, 2)
        t_p, t_v = law.from_standard_normals(test_z[0], test_z[1])
        abs_test = np.abs(t_p + h * t_v)  # (reps, test_samples)
        # a degenerate law (|rho| = 1 at h = -rho sigma_p / sigma_v) has e_h = 0 exactly: set
        # the sum's rounding back to 0, as the open loop does (else coverage is a coin flip)
        abs_test[abs_test <= ROUNDING * (np.abs(t_p) + np.abs(h * t_v))] = 0.0
        for n_cal in config.n_cal:
            c = sample_covariance(calibration[:, :n_cal])
            std = np.sqrt(np.maximum(c[:, 0, 0] + h * h * c[:, 1, 1] + 2.0 * h * c[:, 0, 1], 0.0))
            tested = np.mean(abs_test <= (z_c * std)[:, None], axis=1)
            if law.is_gaussian:
                analytic = metrics.analytic_coverage(std, true_std, config.level)
                within = np.abs(analytic - config.level) <= config.tolerance
            else:
                # the closed form (Eq. 5) assumes a Gaussian composed error: judge each
                # repetition by its coverage on its own held-out test set instead
                analytic = None
                within = np.abs(tested - config.level) <= config.tolerance
            rows.append(
                {
                    "rho": rho,
                    "n_cal": n_cal,
                    "reps": config.reps,
                    "tolerance": config.tolerance,
                    "fraction_within_tolerance": float(np.mean(within)),
                    "analytic_coverage_quantiles": (
                        dict(zip(QUANTILES, np.quantile(analytic, q).tolist(), strict=True))
                        if analytic is not None
                        else dict.fromkeys(QUANTILES)
                    ),
                    "test_coverage_quantiles": dict(
                        zip(QUANTILES, np.quantile(tested, q).tolist(), strict=True)
                    ),
                }
            )
    return rows
