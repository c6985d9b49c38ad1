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

from estimators.composition import composed_error, covariance_sum_variance
from estimators.interfaces import sample_covariance
from sim.experiments import parameters as p
from sim.experiments.rows import is_count, is_fraction, is_number, is_share, row_problem
from sim.model.randomness import Stream, generator
from sim.options import Option, check_fields, check_value, config_fields
from sim.stats import metrics

QUANTILES = ("0.05", "0.5", "0.95")

OPTIONS: tuple[Option, ...] = (
    p.RHO.with_default("-0.9,0.9"),
    Option(
        "n_cal",
        "25,50,100,250,500,1000",
        "calibration set sizes",
        kind=int,
        many=True,
        lo=3,
        hi=p.MAX_N_CAL,
    ),
    Option("reps", "400", "repetitions", kind=int, lo=1, hi=p.MAX_REPS),
    Option("tolerance", "0.02", "coverage tolerance", lo=0.0, hi=1.0, lo_open=True),
    p.SIGMA_P,
    p.SIGMA_V,
    Option("horizon", "3.0", "prediction horizon h [s]", lo=-p.MAX_HORIZON, hi=p.MAX_HORIZON),
    Option(
        "test_samples",
        "10000",
        "test samples per repetition",
        kind=int,
        lo=1,
        hi=p.MAX_SAMPLES,
    ),
    p.SEED,
    p.MARGINALS,
    p.DEPENDENCE,
)
_DEFAULT = {o.key: o.value for o in OPTIONS}


@dataclass(frozen=True)
class CalibrationStudyConfig(p.ErrorModel):
    """Parameters of the finite joint calibration study (defaults: `OPTIONS`)."""

    rho: tuple[float, ...] = _DEFAULT["rho"]
    n_cal: tuple[int, ...] = _DEFAULT["n_cal"]
    reps: int = _DEFAULT["reps"]
    tolerance: float = _DEFAULT["tolerance"]  # |analytic coverage - level| within [fraction]
    level: float = 0.95
    sigma_p: float = _DEFAULT["sigma_p"]  # [m]
    sigma_v: float = _DEFAULT["sigma_v"]  # [m/s]
    horizon: float = _DEFAULT["horizon"]  # [s]
    test_samples: int = _DEFAULT["test_samples"]  # test samples per repetition
    seed: int = _DEFAULT["seed"]
    marginals: str = _DEFAULT["marginals"]  # marginal law of each module's error
    dependence: str = _DEFAULT["dependence"]  # copula coupling the two errors

    def __post_init__(self) -> None:
        """Refuse a value the options would refuse (ValueError naming the field and its
        valid range): a config made in Python is checked as the command line's is."""
        check_fields(self, OPTIONS)
        level = self.level
        check_value(
            "CalibrationStudyConfig.level", level, lo=0.0, hi=1.0, lo_open=True, hi_open=True
        )


def config_from(values: dict) -> CalibrationStudyConfig:
    """The config of checked option values (`sim.options.read_all(OPTIONS, ...)`)."""
    p.check_error_model(values)
    return CalibrationStudyConfig(**config_fields(OPTIONS, values))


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
        law = config.error_law(rho)
        true_std = float(np.sqrt(max(float(law.composed_variance(h)), 0.0)))
        e_p, e_v = law.from_standard_normals(cal_z[..., 0], cal_z[..., 1])
        calibration = np.stack([e_p, e_v], axis=-1)  # (reps, n_max, 2)
        stds = [
            np.sqrt(covariance_sum_variance(sample_covariance(calibration[:, :n_cal]), h))
            for n_cal in config.n_cal
        ]
        test_coverage = held_out_coverage(law, test_z, h, np.stack([z_c * s for s in stds]))
        for n_cal, std, tested in zip(config.n_cal, stds, test_coverage, strict=True):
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


TEST_CHUNK = 1 << 16  # test errors handled at a time [samples]: the temporaries stay in cache


def held_out_coverage(law, test_z: np.ndarray, h: float, half_widths: np.ndarray) -> np.ndarray:
    """Fraction of each repetition's test errors inside each of its intervals.

    Args:
        law: The error law (maps the test normals to errors).
        test_z: The test normals, shape (2, reps, test_samples).
        h: The horizon [s].
        half_widths: Interval half-widths [m], shape (k, reps).

    Returns:
        covered[k, r] = mean over rep r's test samples of |e_h| <= half_widths[k, r],
        shape (k, reps).

    Repetitions are taken a few at a time so that the composed errors and comparisons
    never leave the cache; each repetition's fraction is computed from its own row as in
    one pass over all of them, so the values do not depend on the chunk. Only the Gaussian
    law maps the normals chunk by chunk: a copula law's map need not be elementwise (the
    Gumbel copula's Newton solve stops on the whole array), so it maps them all at once.
    """
    reps = test_z.shape[1]
    covered = np.empty(half_widths.shape)
    errors = None if law.is_gaussian else law.from_standard_normals(test_z[0], test_z[1])
    step = max(1, TEST_CHUNK // max(test_z.shape[2], 1))
    for r0 in range(0, reps, step):
        rows = slice(r0, min(r0 + step, reps))
        if errors is None:
            t_p, t_v = law.from_standard_normals(test_z[0, rows], test_z[1, rows])
        else:
            t_p, t_v = errors[0][rows], errors[1][rows]
        abs_test = np.abs(composed_error(t_p, t_v, h))
        for k, half in enumerate(half_widths[:, rows]):
            covered[k, rows] = np.mean(abs_test <= half[:, None], axis=1)
    return covered


def check_row(config: CalibrationStudyConfig, row: dict) -> str | None:
    """Why `row` cannot be a calibration row of `config`, or None: the fraction of `reps`
    repetitions within tolerance, and quantiles of coverages (`run_calibration_study`)."""
    reps = config.reps
    number = (is_number, "a number", None)
    return row_problem(
        row,
        {
            "rho": number,
            "n_cal": (is_count, "an integer", None),
            "reps": (is_count, "an integer", None),
            "tolerance": number,
            "fraction_within_tolerance": (
                lambda v: is_share(v, reps),
                f"a share of the {reps} repetitions",
                None,
            ),
            "analytic_coverage_quantiles": (
                lambda v: v is None or is_fraction(v),
                "a number in [0, 1] or null",
                QUANTILES,
            ),
            "test_coverage_quantiles": (is_fraction, "a number in [0, 1]", QUANTILES),
        },
    )
