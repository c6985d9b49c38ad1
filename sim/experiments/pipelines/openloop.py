"""The open loop of one estimator pipeline: its errors measured against their closed forms.

An `AxisPipeline` is one lane axis's pipeline with its parameters (SPEC section 11). The
open loop runs it on its truth process many times over, independently: the truth x_k, u_k
(constant velocity, or white-noise acceleration for a Kalman filter's obstacle), the
detections z_k = x_k + c_k + n_k, the estimator of `estimators.pipelines`
(`DifferenceVelocity`, `KalmanTracker`, `CommonError`) or the injected errors of section 2,
and then the truth's own motion for the horizons ahead. At one fixed step it measures:

- each module's own coverage (e_p within +-z sigma_p, e_v within +-z sigma_v, the reports
  of `AxisSchedule` at that step): the level itself, every module being calibrated;
- the emergent correlation of (e_p, e_v) against the stationary law's
  (`AxisPipeline.stationary`: 1/sqrt(2) for a difference, the Riccati/Lyapunov posterior for
  a Kalman filter, `difference_covariance` or `injected_covariance` with a common error);
- each interface's coverage of the future position, p_hat + tau v_hat against
  x(t + tau), at each horizon tau, against 2 Phi(z s_I / s_true) - 1 with s_I^2 the
  interface's composed variance plus the motion term and s_true^2 the true one;
- the errors' autocorrelation across steps (lag 1, and lag m for a difference, where e_v's
  is -1/2), against `AxisPipeline.cross_covariance` (the closed form over lags);
- with a common error, the correlation of e_p with a second obstacle's on a lane in the
  opposite direction (the same error with the other sign), -sc^2 / var(e_p).

Each number comes with its Monte Carlo standard error, derived from the number of runs, and
its distance from the closed form in those errors. Every random number comes from
`Stream.PIPELINE_OPENLOOP`, keyed by (obstacle, axis, purpose), so the draws are a pure
function of the seed and the key.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from scipy.special import ndtr, ndtri

from estimators import (
    Evidence,
    GaussianPrediction,
    MarginalReport,
    make_error_law,
    make_interface,
)
from estimators.pipelines import (
    STEP_SLACK,
    AxisSchedule,
    CommonError,
    DifferenceVelocity,
    KalmanTracker,
    cv_transition,
    difference_covariance,
    difference_schedule,
    injected_covariance,
    injected_schedule,
    kalman_schedule,
    kalman_steady_state,
    project,
)
from sim.model.randomness import DEFAULT_SEED, Stream, generator

LANE = (0.0, 1.0)  # the measured lane's direction in the route frame (heading +90 deg)
MIRROR = (0.0, -1.0)  # the second obstacle's lane, the opposite direction
TRUTH_START = (-4.0, -0.5)  # x_0 ~ U[a, b] along the lane [m] (section 4's start offsets)
TRUTH_SPEED = (0.5, 1.0)  # u_0 ~ U[c, d] [m/s]
DEFAULT_HORIZONS = (0.5, 1.0, 2.0)  # [s]
DEFAULT_INTERFACES = ("independence", "empirical", "oracle", "robust", "tracker")


class Purpose(IntEnum):
    """What a stream of the open loop draws (the last part of its key)."""

    TRUTH = 0  # x_0, u_0 and the accelerations up to the measured step
    DETECTIONS = 1  # detection noise n_k, per step
    START = 2  # the estimator before step 0: earlier detections, the filter's initial error
    INJECTED = 3  # injected errors' normals, per step
    COMMON = 4  # the localisation error: c_0, then per step
    COMMON_PAST = 5  # c_{-1}, ..., c_{-m} (a difference window's)
    FUTURE = 6  # the truth's accelerations after the measured step
    CALIBRATION = 7  # the empirical interface's calibration set
    MIRROR_DETECTIONS = 8  # the second obstacle's detection noise
    MIRROR_START = 9  # its estimator before step 0
    MIRROR_INJECTED = 10  # its injected errors' normals


@dataclass(frozen=True)
class AxisPipeline:
    """One lane axis's estimator pipeline (SPEC section 11), stationary (no regimes).

    Attributes:
        pipeline: "injected", "difference" or "kalman".
        dt: Step [s].
        sigma_z: Detection noise [m] (difference, kalman).
        window: m [steps] (difference).
        q: The filter's acceleration noise [m/s^2] (kalman).
        q_true: The truth's [m/s^2] (kalman; None: q, a matched filter).
        sigma_p, sigma_v, rho: Injected errors [m, m/s, -] (injected).
        common_sigma: The localisation error's stationary sd on this axis [m] (0: none).
        common_phi: Its AR(1) coefficient per step.

    Raises:
        ValueError: a parameter out of range (through `estimators.pipelines`), or a common
            error with a Kalman filter (its exact reports are not implemented: the model
            refuses it too).
    """

    pipeline: str
    dt: float = 0.2
    sigma_z: float = 0.0
    window: int = 5
    q: float = 0.0
    q_true: float | None = None
    sigma_p: float = 0.0
    sigma_v: float = 0.0
    rho: float = 0.0
    common_sigma: float = 0.0
    common_phi: float = 0.0

    def __post_init__(self) -> None:
        if self.pipeline not in ("injected", "difference", "kalman"):
            raise ValueError(
                f"pipeline: {self.pipeline!r} is not one of injected, difference, kalman"
            )
        if self.pipeline == "kalman" and self.common_sigma > 0.0:
            raise ValueError(
                "a Kalman pipeline with a common error: its exact reports are not "
                "implemented (SPEC section 11 lets the model refuse it)"
            )
        self.stationary()  # checks every parameter

    @property
    def moving(self) -> bool:
        """Whether the truth accelerates (a Kalman filter's process)."""
        return self.pipeline == "kalman"

    @property
    def truth_q(self) -> float:
        """The truth's acceleration noise [m/s^2] (0: constant velocity)."""
        if not self.moving:
            return 0.0
        return self.q if self.q_true is None else self.q_true

    @property
    def has_filter(self) -> bool:
        return self.pipeline == "kalman"

    def serves(self, interface: str) -> bool:
        """Whether `interface` can be deployed on this pipeline (tracker: a filter's P)."""
        return interface.partition(":")[0] != "tracker" or self.has_filter

    def steady_state(self):
        """`kalman_steady_state` of a Kalman pipeline."""
        return kalman_steady_state(self.dt, self.q, self.sigma_z**2, self.truth_q)

    def stationary(self) -> np.ndarray:
        """The closed-form stationary law of (e_p, e_v) after a step's detection, (2, 2)."""
        if self.pipeline == "injected":
            return injected_covariance(self.sigma_p, self.sigma_v, self.rho, self.common_sigma)
        if self.pipeline == "difference":
            return difference_covariance(
                self.dt, self.window, self.sigma_z, self.sigma_z,
                self.common_sigma, self.common_phi,
            )  # fmt: skip
        return np.array(self.steady_state().true_posterior)

    def schedule(self, steps: int) -> AxisSchedule:
        """The pipeline's `AxisSchedule` over `steps` steps (one regime)."""
        regime = np.zeros(steps, dtype=np.int64)
        if self.pipeline == "injected":
            return injected_schedule(
                self.sigma_p, self.sigma_v, self.rho, regime, self.common_sigma
            )
        if self.pipeline == "difference":
            return difference_schedule(
                self.dt, self.window, self.sigma_z, regime, self.common_sigma, self.common_phi
            )
        return kalman_schedule(self.dt, self.sigma_z, self.q, self.truth_q, regime)

    def cross_covariance(self, lag: int) -> np.ndarray:
        """cov(e_k, e_{k-lag}) of the stationary errors e = (e_p, e_v), (2, 2) closed form.

        Injected: e_p's common error alone carries over steps (sc^2 phi^lag). Difference:
        with y = c + n (autocovariance C(l) = sc^2 phi^|l| + sz^2 [l = 0]), e_p = y_k and
        e_v = (y_k - y_{k-m}) / (m dt), so cov(e_p, e_p') = C(l),
        cov(e_v, e_v') = (2 C(l) - C(l + m) - C(l - m)) / (m dt)^2 and the cross terms
        (C(l) - C(l + m)) / (m dt), (C(l) - C(l - m)) / (m dt). Kalman: e_k = (I - K H) F
        e_{k-1} + (noise independent of the past), so (M F)^lag S.
        """
        if lag < 0:
            raise ValueError(f"lag must be >= 0, got {lag}")
        if lag == 0:
            return self.stationary()
        if self.pipeline == "injected":
            out = np.zeros((2, 2))
            out[0, 0] = self.common_sigma**2 * self.common_phi**lag
            return out
        if self.pipeline == "difference":
            sc2, sz2, phi, m = self.common_sigma**2, self.sigma_z**2, self.common_phi, self.window
            span = m * self.dt

            def c(shift: int) -> float:
                return sc2 * phi ** abs(shift) + (sz2 if shift == 0 else 0.0)

            return np.array(
                [
                    [c(lag), (c(lag) - c(lag + m)) / span],
                    [
                        (c(lag) - c(lag - m)) / span,
                        (2 * c(lag) - c(lag + m) - c(lag - m)) / span**2,
                    ],
                ]
            )
        steady = self.steady_state()
        gain = steady.gain
        m = np.array([[1.0 - gain[0], 0.0], [-gain[1], 1.0]])
        return np.linalg.matrix_power(m @ cv_transition(self.dt), lag) @ steady.true_posterior

    def autocorrelation(self, lag: int) -> tuple[float, float]:
        """(corr(e_p,k, e_p,k-lag), corr(e_v,k, e_v,k-lag)) of the stationary errors."""
        s, c = self.stationary(), self.cross_covariance(lag)
        return float(c[0, 0] / s[0, 0]), float(c[1, 1] / s[1, 1])

    def mirror_correlation(self) -> float:
        """corr(e_p, e_p') with a second obstacle on the opposite lane: -sc^2 / var(e_p)."""
        return -(self.common_sigma**2) / float(self.stationary()[0, 0])

    def lags(self) -> tuple[int, ...]:
        """The lags the open loop measures: 1, and m for a difference."""
        if self.pipeline == "difference" and self.window != 1:
            return (1, self.window)
        return (1,)

    def describe(self) -> dict:
        """Its parameters and its stationary reports, as plain values."""
        s = self.stationary()
        keys = {
            "injected": ("sigma_p", "sigma_v", "rho"),
            "difference": ("sigma_z", "window"),
            "kalman": ("sigma_z", "q"),
        }[self.pipeline]
        out = {"pipeline": self.pipeline, "dt": self.dt}
        out.update({k: getattr(self, k) for k in keys})
        if self.moving:
            out["q_true"] = self.truth_q
        if self.common_sigma > 0.0:
            out["common_sigma"], out["common_phi"] = self.common_sigma, self.common_phi
        out["reported_sigma_p"] = float(np.sqrt(s[0, 0]))
        out["reported_sigma_v"] = float(np.sqrt(s[1, 1]))
        out["hidden_rho"] = float(s[0, 1] / np.sqrt(s[0, 0] * s[1, 1]))
        if self.has_filter:
            p = self.steady_state().posterior
            out["filter_sigma_p"] = float(np.sqrt(p[0, 0]))
            out["filter_sigma_v"] = float(np.sqrt(p[1, 1]))
        return out


def scene_axis_pipeline(scene, i: int, axis: int, rho: float = 0.0) -> AxisPipeline:
    """Obstacle i's lane axis `axis` of a scene as an `AxisPipeline` (its own values; the
    scene's common error projected onto the axis: the same sd, an isotropic AR(1)).

    Raises:
        ValueError: an exact axis, or an obstacle with regimes (the open loop measures a
            stationary pipeline).
    """
    o = scene.obstacles[i]
    if o.exact(axis):
        raise ValueError(f"obstacle {i + 1}'s {('along', 'across')[axis]} axis is exact")
    if o.regimes:
        raise ValueError(f"obstacle {i + 1} has regimes; the open loop measures one regime")
    common = scene.common
    values = dict(
        pipeline=o.pipeline,
        dt=scene.robot.dt,
        common_sigma=0.0 if common is None else common.sigma,
        common_phi=0.0 if common is None else common.phi,
    )
    if o.pipeline == "injected":
        values.update(sigma_p=o.sigma_p[axis], sigma_v=o.sigma_v[axis], rho=o.rho_of(axis, rho))
    elif o.pipeline == "difference":
        values.update(sigma_z=o.sigma_z[axis], window=o.window)
    else:
        q_true = o.q[axis] if o.q_true is None else o.q_true[axis]
        values.update(sigma_z=o.sigma_z[axis], q=o.q[axis], q_true=q_true)
    return AxisPipeline(**values)


# --- the runs -----------------------------------------------------------------------------


@dataclass(frozen=True)
class OpenLoopRuns:
    """What independent runs of a pipeline measured at step `step`.

    Attributes:
        step: The measured step k.
        errors: (2, runs) e_p, e_v at step k [m, m/s].
        lagged: lag -> (2, runs) the errors at step k - lag.
        future: tau -> (runs,) the future position error p_hat + tau v_hat - x(t_k + tau)
            [m] (the truth's own motion to come included).
        mirror: (runs,) e_p of a second obstacle on the opposite lane (None: no common
            error).
        schedule: The pipeline's schedule up to step k (its reports and filter).
    """

    step: int
    errors: np.ndarray
    lagged: dict[int, np.ndarray]
    future: dict[float, np.ndarray]
    mirror: np.ndarray | None
    schedule: AxisSchedule

    @property
    def runs(self) -> int:
        return self.errors.shape[1]


class _Lane:
    """One obstacle's estimator on the shared truth: detections in, errors out."""

    def __init__(self, axis: AxisPipeline, schedule, streams, x0, u0, common_past, mirror):
        self.axis, self.schedule = axis, schedule
        which = (
            (Purpose.MIRROR_DETECTIONS, Purpose.MIRROR_START, Purpose.MIRROR_INJECTED)
            if mirror
            else (Purpose.DETECTIONS, Purpose.START, Purpose.INJECTED)
        )
        self.detections, start, self.injected = (streams(p) for p in which)
        self.direction = MIRROR if mirror else LANE
        n = len(x0)
        if axis.pipeline == "injected":
            self.law = make_error_law(axis.sigma_p, axis.sigma_v, axis.rho)
        elif axis.pipeline == "difference":
            m, dt = axis.window, axis.dt
            earlier = []
            noise = start.standard_normal((m, n))
            for j in range(m, 0, -1):  # z_{-m}, ..., z_{-1}: oldest first
                z = x0 - (j * dt) * u0 + axis.sigma_z * noise[j - 1]
                if common_past is not None:
                    z = z + self.on_lane(common_past[j - 1])
                earlier.append(z)
            self.estimator = DifferenceVelocity(dt, m, np.stack(earlier))
        else:
            z = start.standard_normal((2, n))
            chol = np.linalg.cholesky(schedule.initial_prior)
            e_p = chol[0, 0] * z[0]
            e_v = chol[1, 0] * z[0] + chol[1, 1] * z[1]
            self.estimator = KalmanTracker(axis.dt, schedule.gain, (x0 + e_p, u0 + e_v))

    def on_lane(self, c: np.ndarray) -> np.ndarray:
        """The route-frame localisation error c (2, n) along this lane."""
        return project(c, self.direction)[0]

    def observe(self, k: int, x: np.ndarray, u: np.ndarray, c) -> tuple[np.ndarray, np.ndarray]:
        """(p_hat, v_hat) at step k from the truth (x, u) and the common error c (or None)."""
        n = len(x)
        if self.axis.pipeline == "injected":
            z = self.injected.standard_normal((2, n))
            e_p, e_v = self.law.from_standard_normals(z[0], z[1])
            if c is not None:
                e_p = e_p + self.on_lane(c)
            return x + e_p, u + e_v
        z = x + self.axis.sigma_z * self.detections.standard_normal(n)
        if c is not None:
            z = z + self.on_lane(c)
        if self.axis.pipeline == "difference":
            return self.estimator.update(z)
        return self.estimator.update(k, z)


def simulate_pipeline(
    axis: AxisPipeline,
    runs: int,
    step: int = 40,
    horizons=DEFAULT_HORIZONS,
    seed: int = DEFAULT_SEED,
    key: tuple[int, int] = (0, 0),
) -> OpenLoopRuns:
    """`runs` independent runs of `axis` up to step `step`, then its truth's motion to the
    horizons [s] ahead. With a common error a second obstacle on the opposite lane runs on
    the same truth beside it (its own detections)."""
    if runs < 2:
        raise ValueError(f"runs must be at least 2, got {runs}")
    lags = axis.lags()
    if step < max(lags):
        raise ValueError(f"step must be at least {max(lags)} (the largest lag), got {step}")
    if any(not (np.isfinite(t) and t >= 0.0) for t in horizons):
        raise ValueError(f"horizons must be finite and >= 0, got {horizons}")

    def streams(purpose: Purpose) -> np.random.Generator:
        return generator(seed, Stream.PIPELINE_OPENLOOP, *key, int(purpose))

    dt, q_true = axis.dt, axis.truth_q
    schedule = axis.schedule(step + 1)
    truth = streams(Purpose.TRUTH)
    x = truth.uniform(*TRUTH_START, runs)
    u = truth.uniform(*TRUTH_SPEED, runs)
    common = common_past = None
    common_stream = streams(Purpose.COMMON)  # c_0, then each step's innovation
    if axis.common_sigma > 0.0:
        common = CommonError(
            axis.common_phi, axis.common_sigma, common_stream.standard_normal((2, runs))
        )
        if axis.pipeline == "difference":
            past = streams(Purpose.COMMON_PAST).standard_normal((axis.window, 2, runs))
            common_past = common.past(past)
    lanes = [_Lane(axis, schedule, streams, x, u, common_past, mirror=False)]
    if common is not None:
        lanes.append(_Lane(axis, schedule, streams, x, u, common_past, mirror=True))
    wanted = {step - lag: lag for lag in lags}
    lagged: dict[int, np.ndarray] = {}
    for k in range(step + 1):
        c = None
        if common is not None:
            c = common.value if k == 0 else common.advance(common_stream.standard_normal((2, runs)))
        estimates = [lane.observe(k, x, u, c) for lane in lanes]
        p_hat, v_hat = estimates[0]
        if k in wanted:
            lagged[wanted[k]] = np.stack([p_hat - x, v_hat - u])
        if k == step:
            break
        a = q_true * truth.standard_normal(runs) if q_true > 0.0 else 0.0
        x, u = x + dt * u + (0.5 * dt * dt) * a, u + dt * a
    errors = np.stack([p_hat - x, v_hat - u])
    mirror = None if len(lanes) == 1 else estimates[1][0] - x
    future = {
        float(tau): p_hat + tau * v_hat - x_tau
        for tau, x_tau in _future_positions(x, u, horizons, dt, q_true, streams(Purpose.FUTURE))
    }
    return OpenLoopRuns(step, errors, dict(sorted(lagged.items())), future, mirror, schedule)


def _future_positions(x, u, horizons, dt: float, q_true: float, rng):
    """(tau, x(t + tau)) along one simulated path of the truth per run: whole steps with
    their held accelerations, then the fraction f of the next (quadratic within it)."""
    order = sorted(float(t) for t in horizons)
    last = int(np.floor(order[-1] / dt + STEP_SLACK)) if order else 0
    out = []
    for j in range(last + 1):
        a = q_true * rng.standard_normal(len(x)) if q_true > 0.0 else 0.0
        for tau in order:
            n = int(np.floor(tau / dt + STEP_SLACK))
            if n == j:
                f = max(tau - n * dt, 0.0)
                out.append((tau, x + f * u + (0.5 * f * f) * a))
        x, u = x + dt * u + (0.5 * dt * dt) * a, u + dt * a
    return out


# --- the rows -----------------------------------------------------------------------------


def correlation_se(r: float, n: int) -> float:
    """The large-sample standard error of a Pearson correlation of n normal pairs whose
    correlation is r: (1 - r^2) / sqrt(n)."""
    return (1.0 - r * r) / np.sqrt(n)


def proportion_se(p: float, n: int) -> float:
    """sqrt(p (1 - p) / n): the standard error of a coverage whose value is p."""
    return float(np.sqrt(p * (1.0 - p) / n))


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1])


def _row(quantity: str, measured: float, closed_form: float, se: float, **extra) -> dict:
    z = (measured - closed_form) / se if se > 0 else (0.0 if measured == closed_form else np.inf)
    return {
        "quantity": quantity,
        "interface": extra.pop("interface", ""),
        "tau": extra.pop("tau", None),
        "lag": extra.pop("lag", None),
        "measured": float(measured),
        "closed_form": float(closed_form),
        "se": float(se),
        "z": float(z),
        **extra,
    }


def calibration_set(axis: AxisPipeline, n_cal: int, seed: int, key=(0, 0)) -> np.ndarray:
    """n_cal independent draws (n_cal, 2) of the pipeline's stationary error law, from the
    open loop's calibration stream (never consecutive steps of one run)."""
    s = axis.stationary()
    sp, sv = float(np.sqrt(s[0, 0])), float(np.sqrt(s[1, 1]))
    law = make_error_law(sp, sv, float(np.clip(s[0, 1] / (sp * sv), -1.0, 1.0)))
    z = generator(seed, Stream.PIPELINE_OPENLOOP, *key, int(Purpose.CALIBRATION))
    z = z.standard_normal((n_cal, 2))
    return np.column_stack(law.from_standard_normals(z[:, 0], z[:, 1]))


def pipeline_interfaces(axis, schedule: AxisSchedule, k: int, names, calibration) -> list:
    """The interfaces of `names` that the pipeline serves and that predict a Gaussian law
    (whose coverage has the closed form; conformal's has none), deployed at step k."""
    reports = MarginalReport(float(schedule.sigma_p[k]), float(schedule.sigma_v[k]))
    p = None if schedule.filter_covariance is None else schedule.filter_covariance[k]
    evidence = Evidence(
        rho=float(schedule.rho[k]), calibration_errors=calibration, filter_covariance=p
    )
    deployed = [make_interface(name, reports, evidence) for name in names if axis.serves(name)]
    zero = np.zeros(1)
    return [i for i in deployed if isinstance(i.predict(zero, zero, 1.0), GaussianPrediction)]


def openloop_rows(
    axis: AxisPipeline,
    runs: int = 100_000,
    step: int = 40,
    horizons=DEFAULT_HORIZONS,
    interfaces=DEFAULT_INTERFACES,
    level: float = 0.95,
    n_cal: int = 1000,
    seed: int = DEFAULT_SEED,
    key: tuple[int, int] = (0, 0),
) -> list[dict]:
    """The open loop's numbers, one row each, against their closed forms (module docstring).

    Row keys: quantity (position_coverage, velocity_coverage, correlation,
    position_autocorrelation, velocity_autocorrelation, mirror_correlation,
    composed_coverage), interface and tau (composed coverage), lag (autocorrelations),
    measured, closed_form, se (from the number of runs), z = (measured - closed_form) / se,
    and for composed coverage the interface's and the true sd of the future position [m].
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    data = simulate_pipeline(axis, runs, step, horizons, seed, key)
    n, k, schedule = data.runs, data.step, data.schedule
    zc = float(ndtri(0.5 * (1.0 + level)))
    e_p, e_v = data.errors
    rows = [
        _row("position_coverage", np.mean(np.abs(e_p) <= zc * schedule.sigma_p[k]), level,
             proportion_se(level, n)),
        _row("velocity_coverage", np.mean(np.abs(e_v) <= zc * schedule.sigma_v[k]), level,
             proportion_se(level, n)),
    ]  # fmt: skip
    stationary = axis.stationary()
    rho = float(stationary[0, 1] / np.sqrt(stationary[0, 0] * stationary[1, 1]))
    rows.append(_row("correlation", _corr(e_p, e_v), rho, correlation_se(rho, n)))
    for lag, then in data.lagged.items():
        closed = axis.autocorrelation(lag)
        for j, quantity in enumerate(("position_autocorrelation", "velocity_autocorrelation")):
            rows.append(
                _row(quantity, _corr(data.errors[j], then[j]), closed[j],
                     correlation_se(closed[j], n), lag=lag)
            )  # fmt: skip
    if data.mirror is not None:
        closed = axis.mirror_correlation()
        rows.append(
            _row("mirror_correlation", _corr(e_p, data.mirror), closed, correlation_se(closed, n))
        )
    deployed = pipeline_interfaces(
        axis, schedule, k, interfaces, calibration_set(axis, n_cal, seed, key)
    )
    p_hat = v_hat = np.zeros(n)  # the prediction's error is what matters: truth = -error
    for tau, error in data.future.items():
        motion = float(schedule.motion_variance(k, tau))
        true_var = float(np.array([1.0, tau]) @ stationary @ np.array([1.0, tau])) + motion
        for interface in deployed:
            prediction = interface.predict(
                p_hat, v_hat, tau, motion=lambda h: schedule.motion_variance(k, h)
            )
            lo, hi = prediction.central_interval(level)
            covered = float(np.mean((lo <= -error) & (-error <= hi)))
            s_i = float(np.sqrt(interface.composed_variance(tau) + motion))
            analytic = float(2.0 * ndtr(zc * s_i / np.sqrt(true_var)) - 1.0)
            rows.append(
                _row("composed_coverage", covered, analytic, proportion_se(analytic, n),
                     interface=interface.name, tau=tau, interface_sd=s_i,
                     true_sd=float(np.sqrt(true_var)))
            )  # fmt: skip
    return rows
