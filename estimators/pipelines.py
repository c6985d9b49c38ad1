"""Estimator pipelines: the dependence that real estimators create (SPEC section 11).

Per lane axis an obstacle's position x_k and velocity u_k are estimated from detections
z_k = x_k + n_k, n_k ~ N(0, sigma_z^2), at steps of dt [s]; the robot's localisation error
c_k (`CommonError`, projected onto the lane by `project`) may be added to every detection.

- `difference` (window m): p_hat = z_k, v_hat = (z_k - z_{k-m}) / (m dt), on a truth of
  constant velocity (`DifferenceVelocity`, law `difference_covariance`).
- `kalman`: a constant-velocity Kalman filter, F = [[1, dt], [0, 1]], H = [1, 0],
  R = sigma_z^2, Q(q) = q^2 [[dt^4/4, dt^3/2], [dt^3/2, dt^2]], on a truth driven by white
  accelerations a_k ~ N(0, q_true^2) held over each step (`KalmanTracker`, steady state
  `kalman_steady_state`). q_true != q is a mismatched filter: its own P is then not the
  law of its error, which follows the Joseph form with the filter's gain.
- `injected`: the errors of sections 2 and 10 (`injected_covariance`).

An `AxisSchedule` is what one axis's pipeline is at each step: the exact joint law of its
errors (e_p, e_v) after the step's detection (so every module reports its calibrated
sigma), the regime in force, the stationary law of each regime and, for a Kalman
obstacle, the filter's own P and gain. Schedules depend on no data; the estimators run on
data. Nothing here draws random numbers: every random input is passed in as standard
normals, so results are bitwise reproducible.

The motion between step k and step k + 1 belongs to step k: a_k has q_true[k], and the
filter's predict into step k + 1 uses Q(q[k]). A regime that starts at step s therefore
sets the detection noise of step s and the motion after it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov

# Slack of n = floor(tau / dt) against rounding (tau = 3.0, dt = 0.2 is 15 whole steps)
STEP_SLACK = 1e-9
# How far a lane direction may be from unit length [fraction]
UNIT_TOLERANCE = 1e-9


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not (value > 0.0 and np.isfinite(value)):
        raise ValueError(f"{name} must be a positive finite number, got {value}")
    return value


def _nonnegative(name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(array) & (array >= 0.0)):
        raise ValueError(f"{name} must be finite and >= 0, got {value}")
    return array


def _window(window: int) -> int:
    if isinstance(window, bool) or int(window) != window or window < 1:
        raise ValueError(f"window must be an integer >= 1, got {window}")
    return int(window)


def _phi(phi: float) -> float:
    phi = float(phi)
    if not (0.0 <= phi < 1.0):
        raise ValueError(f"common_phi must lie in [0, 1), got {phi}")
    return phi


def _frozen(array) -> np.ndarray:
    """A read-only float64 copy."""
    out = np.array(array, dtype=float, copy=True)
    out.setflags(write=False)
    return out


def _symmetric(a, b, c) -> np.ndarray:
    """The symmetric matrix [[a, b], [b, c]] (arrays broadcast: (..., 2, 2))."""
    a, b, c = np.broadcast_arrays(
        np.asarray(a, dtype=float), np.asarray(b, dtype=float), np.asarray(c, dtype=float)
    )
    out = np.empty((*a.shape, 2, 2))
    out[..., 0, 0] = a
    out[..., 0, 1] = b
    out[..., 1, 0] = b
    out[..., 1, 1] = c
    return out


def _correlation(covariance: np.ndarray) -> np.ndarray:
    """C_pv / sqrt(C_pp C_vv), 0 where either variance is 0."""
    scale = np.sqrt(covariance[..., 0, 0] * covariance[..., 1, 1])
    return np.divide(covariance[..., 0, 1], scale, out=np.zeros_like(scale), where=scale > 0.0)


# --- the constant-velocity Kalman filter --------------------------------------------------


def cv_transition(dt: float) -> np.ndarray:
    """F = [[1, dt], [0, 1]]: the constant-velocity transition over one step dt [s]."""
    dt = _positive("dt", dt)
    return np.array([[1.0, dt], [0.0, 1.0]])


def cv_process_noise(dt: float, q: float) -> np.ndarray:
    """Q(q) = q^2 [[dt^4/4, dt^3/2], [dt^3/2, dt^2]] [m^2, m^2/s, m^2/s^2].

    The covariance one step adds to (x, u) when the acceleration q [m/s^2 sd] is held
    constant over the step.
    """
    dt = _positive("dt", dt)
    q2 = float(_nonnegative("q", q)) ** 2
    return _symmetric(q2 * dt**4 / 4.0, q2 * dt**3 / 2.0, q2 * dt * dt)


def _predict(covariance: np.ndarray, dt: float, q: float) -> np.ndarray:
    """F C F^T + Q(q), symmetric by construction."""
    a, b, c = covariance[0, 0], covariance[0, 1], covariance[1, 1]
    q2 = q * q
    return _symmetric(
        a + 2.0 * dt * b + dt * dt * c + q2 * dt**4 / 4.0,
        b + dt * c + q2 * dt**3 / 2.0,
        c + q2 * dt * dt,
    )


def _filter_update(prior: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """The filter's gain K = P- H^T / (H P- H^T + R) and P = (I - K H) P- (symmetric)."""
    a, b, c = prior[0, 0], prior[0, 1], prior[1, 1]
    s = a + r
    gain = np.array([a / s, b / s])
    return gain, _symmetric(a * r / s, b * r / s, c - b * b / s)


def _joseph(prior: np.ndarray, gain: np.ndarray, r: float) -> np.ndarray:
    """(I - K H) S- (I - K H)^T + K R K^T: the error law after a detection with gain K."""
    m = np.array([[1.0 - gain[0], 0.0], [-gain[1], 1.0]])
    out = m @ prior @ m.T + r * np.outer(gain, gain)
    return 0.5 * (out + out.T)


@dataclass(frozen=True)
class KalmanSteadyState:
    """The stationary constant-velocity filter of one axis and the true law of its error.

    Attributes:
        gain: K of the stationary filter, (2,) [1, 1/s].
        prior: The filter's P- before a detection, (2, 2) [m^2, m^2/s, m^2/s^2].
        posterior: The filter's P after it.
        true_prior: The true error covariance before a detection (truth with q_true).
        true_posterior: The true error covariance after it (the reported law).
    """

    gain: np.ndarray
    prior: np.ndarray
    posterior: np.ndarray
    true_prior: np.ndarray
    true_posterior: np.ndarray

    @property
    def rho(self) -> float:
        """The correlation of the true posterior errors (e_p, e_v)."""
        return float(_correlation(self.true_posterior))


def kalman_steady_state(
    dt: float, q: float, r: float, q_true: float | None = None
) -> KalmanSteadyState:
    """The stationary filter (DARE on the prior) and its true error law (Lyapunov).

    Args:
        dt: Step [s].
        q: The filter's acceleration noise [m/s^2], > 0.
        r: The detection noise VARIANCE R = sigma_z^2 [m^2], > 0.
        q_true: The truth's acceleration noise [m/s^2] (None: q, a matched filter, whose
            true law is then its own P exactly).
    """
    dt = _positive("dt", dt)
    q = _positive("q", q)
    r = _positive("r", r)
    q_true = q if q_true is None else float(_nonnegative("q_true", q_true))
    F = cv_transition(dt)
    H = np.array([[1.0], [0.0]])
    solution = solve_discrete_are(F.T, H, cv_process_noise(dt, q), np.array([[r]]))
    prior = _symmetric(solution[0, 0], 0.5 * (solution[0, 1] + solution[1, 0]), solution[1, 1])
    gain, posterior = _filter_update(prior, r)
    if q_true == q:
        true_prior, true_posterior = prior, posterior
    else:
        m = np.array([[1.0 - gain[0], 0.0], [-gain[1], 1.0]])
        noise = m @ cv_process_noise(dt, q_true) @ m.T + r * np.outer(gain, gain)
        s = solve_discrete_lyapunov(m @ F, 0.5 * (noise + noise.T))
        true_posterior = 0.5 * (s + s.T)
        true_prior = _predict(true_posterior, dt, q_true)
    return KalmanSteadyState(
        gain=_frozen(gain),
        prior=_frozen(prior),
        posterior=_frozen(posterior),
        true_prior=_frozen(true_prior),
        true_posterior=_frozen(true_posterior),
    )


# --- closed-form laws -------------------------------------------------------------------


def difference_covariance(
    dt: float,
    window: int,
    sigma_z_now,
    sigma_z_then,
    common_sigma: float = 0.0,
    common_phi: float = 0.0,
) -> np.ndarray:
    """The joint law of the difference pipeline's errors (e_p, e_v) [m^2, m^2/s, m^2/s^2].

    e_p = c_k + n_k and e_v = ((c_k - c_{k-m}) + (n_k - n_{k-m})) / (m dt), with n_k of sd
    sigma_z_now [m], n_{k-m} of sd sigma_z_then and c the AR(1) common error (stationary sd
    common_sigma [m], coefficient common_phi per step):
    var e_p = sc^2 + sz_now^2, var e_v = (2 sc^2 (1 - phi^m) + sz_now^2 + sz_then^2) / (m dt)^2,
    cov = (sc^2 (1 - phi^m) + sz_now^2) / (m dt). The sigmas broadcast: (..., 2, 2).
    """
    dt = _positive("dt", dt)
    m = _window(window)
    now = _nonnegative("sigma_z_now", sigma_z_now)
    then = _nonnegative("sigma_z_then", sigma_z_then)
    sc = float(_nonnegative("common_sigma", common_sigma))
    phi = _phi(common_phi)
    span = m * dt
    shared = sc * sc * (1.0 - phi**m)
    return _symmetric(
        sc * sc + now * now,
        (shared + now * now) / span,
        (2.0 * shared + now * now + then * then) / (span * span),
    )


def injected_covariance(sigma_p, sigma_v, rho, common_sigma: float = 0.0) -> np.ndarray:
    """[[sp^2 + sc^2, rho sp sv], [rho sp sv, sv^2]]: injected errors plus the common error.

    sigma_p [m], sigma_v [m/s], rho in [-1, 1] broadcast: (..., 2, 2).
    """
    sp = _nonnegative("sigma_p", sigma_p)
    sv = _nonnegative("sigma_v", sigma_v)
    rho = np.asarray(rho, dtype=float)
    if not np.all((rho >= -1.0) & (rho <= 1.0)):
        raise ValueError(f"rho must lie in [-1, 1], got {rho}")
    sc = float(_nonnegative("common_sigma", common_sigma))
    return _symmetric(sp * sp + sc * sc, rho * sp * sv, sv * sv)


def _motion_sum(n: np.ndarray, f: np.ndarray, dt: float) -> np.ndarray:
    """sum_{i<n} (dt^2 (i + 1/2) + dt f)^2 = dt^2 [dt^2 n (4 n^2 - 1)/12 + f dt n^2 + n f^2]."""
    return dt * dt * (dt * dt * n * (4.0 * n * n - 1.0) / 12.0 + f * dt * n * n + n * f * f)


def motion_variance(tau, dt: float, q_true_ahead) -> np.ndarray:
    """Variance of the position at tau [s] ahead from the accelerations still to come [m^2].

    With tau = n dt + f (0 <= f < dt) and q_j = q_true_ahead[j] (the last value holds
    beyond its end): sum_{j<n} q_j^2 (dt^2/2 + dt (tau - (j+1) dt))^2 + q_n^2 f^4/4 (the
    path is quadratic within a step). Closed form over the constant tail of q_true_ahead,
    a loop over the steps before it. tau: any shape, >= 0; the result has its shape.
    """
    dt = _positive("dt", dt)
    tau = np.asarray(tau, dtype=float)
    if not np.all(np.isfinite(tau) & (tau >= 0.0)):
        raise ValueError("tau must be finite and >= 0")
    ahead = _nonnegative("q_true_ahead", q_true_ahead).ravel()
    if ahead.size == 0:
        raise ValueError("q_true_ahead must hold at least one value")
    n = np.floor(tau / dt + STEP_SLACK)
    f = np.maximum(tau - n * dt, 0.0)
    last = ahead[-1]
    # the tail from `start` on is constant (= last)
    varies = np.nonzero(ahead != last)[0]
    start = int(varies[-1]) + 1 if varies.size else 0
    tail = np.maximum(n - start, 0.0)
    variance = last * last * _motion_sum(tail, f, dt)
    if start:
        steps = min(start, int(np.max(n, initial=0.0)))
        for j in range(steps):
            w = dt * dt / 2.0 + dt * (tau - (j + 1) * dt)
            variance = variance + np.where(j < n, ahead[j] * ahead[j] * w * w, 0.0)
        q_n = ahead[np.minimum(n, ahead.size - 1).astype(np.intp)]
    else:
        q_n = last
    return variance + q_n * q_n * f**4 / 4.0


# --- schedules --------------------------------------------------------------------------


@dataclass(frozen=True)
class AxisSchedule:
    """What one lane axis's pipeline is at each step k in [0, steps): data-independent.

    Attributes:
        covariance: (steps, 2, 2) true joint law of (e_p, e_v) after step k's detection
            [m^2, m^2/s, m^2/s^2].
        regime: (steps,) int: the regime index in force at step k.
        stationary: Per regime index 0..max(regime): the (2, 2) stationary true error law
            under that regime's parameters (what a calibration set is drawn from).
        q_true: (steps,) the truth's acceleration noise [m/s^2] (zeros: constant velocity).
        filter_covariance: (steps, 2, 2) kalman: the filter's own P_k.
        gain: (steps, 2) kalman: K_k.
        initial_prior: (2, 2) kalman: the true error covariance before step 0's detection
            (the initial error is drawn from it).
        dt: Step [s] (needed by `motion_variance` when q_true is not all 0).
    """

    covariance: np.ndarray
    regime: np.ndarray
    stationary: tuple[np.ndarray, ...]
    q_true: np.ndarray
    filter_covariance: np.ndarray | None = None
    gain: np.ndarray | None = None
    initial_prior: np.ndarray | None = None
    dt: float = 0.0

    def __post_init__(self) -> None:
        covariance = _frozen(self.covariance)
        if covariance.ndim != 3 or covariance.shape[1:] != (2, 2) or not len(covariance):
            raise ValueError(f"covariance must be (steps, 2, 2), got {covariance.shape}")
        steps = len(covariance)
        regime = _regime(self.regime)
        if regime.shape != (steps,):
            raise ValueError(f"regime must be ({steps},), got {regime.shape}")
        stationary = tuple(_frozen(s) for s in self.stationary)
        if len(stationary) != int(regime.max()) + 1 or any(s.shape != (2, 2) for s in stationary):
            raise ValueError("stationary must hold one (2, 2) law per regime 0..max(regime)")
        q_true = _frozen(_nonnegative("q_true", self.q_true))
        if q_true.shape != (steps,):
            raise ValueError(f"q_true must be ({steps},), got {q_true.shape}")
        if np.any(q_true > 0.0):
            _positive("dt (q_true is not all 0)", self.dt)
        object.__setattr__(self, "covariance", covariance)
        object.__setattr__(self, "regime", regime)
        object.__setattr__(self, "stationary", stationary)
        object.__setattr__(self, "q_true", q_true)
        object.__setattr__(self, "dt", float(self.dt))
        for name, shape in (
            ("filter_covariance", (steps, 2, 2)),
            ("gain", (steps, 2)),
            ("initial_prior", (2, 2)),
        ):
            value = getattr(self, name)
            if value is not None:
                value = _frozen(value)
                if value.shape != shape:
                    raise ValueError(f"{name} must be {shape}, got {value.shape}")
                object.__setattr__(self, name, value)

    @property
    def steps(self) -> int:
        return len(self.covariance)

    @property
    def sigma_p(self) -> np.ndarray:
        """sqrt(covariance[:, 0, 0]): the position module's calibrated report [m]."""
        return np.sqrt(self.covariance[:, 0, 0])

    @property
    def sigma_v(self) -> np.ndarray:
        """sqrt(covariance[:, 1, 1]): the velocity module's calibrated report [m/s]."""
        return np.sqrt(self.covariance[:, 1, 1])

    @property
    def rho(self) -> np.ndarray:
        """The correlation of (e_p, e_v) per step (0 where a variance is 0)."""
        return _correlation(self.covariance)

    def motion_variance(self, k: int, tau) -> np.ndarray:
        """`motion_variance(tau, dt, q_true[k:])` [m^2]: zeros when q_true[k:] is all 0.

        Beyond the last step its q_true holds.
        """
        if k < 0:
            raise ValueError(f"k must be >= 0, got {k}")
        ahead = self.q_true[min(k, self.steps - 1) :]
        if not np.any(ahead > 0.0):
            tau = np.asarray(tau, dtype=float)
            if not np.all(np.isfinite(tau) & (tau >= 0.0)):
                raise ValueError("tau must be finite and >= 0")
            return np.zeros(tau.shape)
        last = ahead[-1]
        if ahead[0] == last and not np.any(ahead != last):  # constant ahead: the closed form
            tau = np.asarray(tau, dtype=float)  # (the planner's horizons: finite, >= 0)
            n = np.floor(tau / self.dt + STEP_SLACK)
            f = np.maximum(tau - n * self.dt, 0.0)
            return last * last * _motion_sum(n, f, self.dt) + last * last * f**4 / 4.0
        return motion_variance(tau, self.dt, ahead)


def _regime(regime) -> np.ndarray:
    """The regime indices as a read-only int64 array (integers >= 0)."""
    values = np.asarray(regime)
    if values.ndim != 1 or values.size == 0:
        raise ValueError(f"regime must be a non-empty 1-D array, got shape {values.shape}")
    as_int = values.astype(np.int64)
    if not np.array_equal(as_int, values) or np.any(as_int < 0):
        raise ValueError("regime must hold integers >= 0")
    as_int = as_int.copy()
    as_int.setflags(write=False)
    return as_int


def _per_step(regime: np.ndarray, **values) -> dict[str, np.ndarray]:
    """Each value broadcast to (steps,) as float64."""
    out = {}
    for name, value in values.items():
        array = np.asarray(value, dtype=float)
        if array.ndim > 1 or (array.ndim == 1 and array.shape != regime.shape):
            raise ValueError(f"{name} must be a scalar or {regime.shape}, got {array.shape}")
        out[name] = np.broadcast_to(array, regime.shape).astype(float)
    return out


def _regime_values(regime: np.ndarray, values: dict[str, np.ndarray]) -> list[dict]:
    """Each regime index's parameters (constant within the regime; every index in force)."""
    out = []
    for j in range(int(regime.max()) + 1):
        steps = np.nonzero(regime == j)[0]
        if not steps.size:
            raise ValueError(f"regime {j} is never in force: regimes must be numbered 0, 1, ...")
        params = {}
        for name, array in values.items():
            if np.any(array[steps] != array[steps[0]]):
                raise ValueError(f"{name} varies within regime {j}")
            params[name] = float(array[steps[0]])
        out.append(params)
    return out


def injected_schedule(sigma_p, sigma_v, rho, regime, common_sigma: float = 0.0) -> AxisSchedule:
    """Injected errors per step (sections 2 and 10), with the common error on the position.

    sigma_p [m], sigma_v [m/s], rho: (steps,) (or scalars); regime: (steps,) int.
    """
    regime = _regime(regime)
    values = _per_step(regime, sigma_p=sigma_p, sigma_v=sigma_v, rho=rho)
    covariance = injected_covariance(**values, common_sigma=common_sigma)
    stationary = tuple(
        injected_covariance(**params, common_sigma=common_sigma)
        for params in _regime_values(regime, values)
    )
    return AxisSchedule(
        covariance=covariance,
        regime=regime,
        stationary=stationary,
        q_true=np.zeros(regime.shape),
    )


def difference_schedule(
    dt: float,
    window: int,
    sigma_z,
    regime,
    common_sigma: float = 0.0,
    common_phi: float = 0.0,
) -> AxisSchedule:
    """The difference pipeline per step: the window mixes sigma_z[k] and sigma_z[k - m].

    The m detections before step 0 have sigma_z[0]. stationary[j] is the law with both
    detections at regime j's sigma_z. sigma_z [m]: (steps,) (or a scalar).
    """
    m = _window(window)
    regime = _regime(regime)
    values = _per_step(regime, sigma_z=_nonnegative("sigma_z", sigma_z))
    now = values["sigma_z"]
    then = np.concatenate([np.full(m, now[0]), now])[: len(now)]
    covariance = difference_covariance(dt, m, now, then, common_sigma, common_phi)
    stationary = tuple(
        difference_covariance(dt, m, p["sigma_z"], p["sigma_z"], common_sigma, common_phi)
        for p in _regime_values(regime, values)
    )
    return AxisSchedule(
        covariance=covariance,
        regime=regime,
        stationary=stationary,
        q_true=np.zeros(regime.shape),
        dt=float(dt),
    )


def kalman_schedule(dt: float, sigma_z, q, q_true, regime) -> AxisSchedule:
    """The constant-velocity filter per step, from its steady state, through regimes.

    Before step 0 the filter and its error are in the steady state of step 0's parameters,
    so step 0 is that steady state's posterior (exactly: gain, P and the true law).
    From there P_k and K_k follow the Riccati recursion with R_k = sigma_z[k]^2 and the
    predict into step k with Q(q[k-1]); the true law follows the same predict with
    Q(q_true[k-1]) and the Joseph form with K_k. When q_true == q at every step the true
    law is the filter's P exactly. sigma_z [m], q, q_true [m/s^2]: (steps,) (or scalars).
    """
    dt = _positive("dt", dt)
    regime = _regime(regime)
    values = _per_step(regime, sigma_z=sigma_z, q=q, q_true=q_true)
    sigma_z, q, q_true = values["sigma_z"], values["q"], values["q_true"]
    for k in range(len(regime)):
        _positive("sigma_z", sigma_z[k])
        _positive("q", q[k])
    _nonnegative("q_true", q_true)
    matched = bool(np.array_equal(q, q_true))
    stationary = [
        kalman_steady_state(dt, p["q"], p["sigma_z"] ** 2, p["q_true"])
        for p in _regime_values(regime, values)
    ]
    first = stationary[regime[0]]  # step 0's parameters are its regime's
    steps = len(regime)
    filter_covariance = np.empty((steps, 2, 2))
    covariance = np.empty((steps, 2, 2))
    gain = np.empty((steps, 2))
    # step 0 is the steady state itself (its posterior, not a rounding of it)
    gain[0], filter_covariance[0], covariance[0] = first.gain, first.posterior, first.true_posterior
    for k in range(1, steps):
        prior = _predict(filter_covariance[k - 1], dt, q[k - 1])
        r = sigma_z[k] ** 2
        gain[k], filter_covariance[k] = _filter_update(prior, r)
        if matched:
            covariance[k] = filter_covariance[k]
        else:
            true_prior = _predict(covariance[k - 1], dt, q_true[k - 1])
            covariance[k] = _joseph(true_prior, gain[k], r)
    return AxisSchedule(
        covariance=covariance,
        regime=regime,
        stationary=tuple(s.true_posterior for s in stationary),
        q_true=q_true,
        filter_covariance=filter_covariance,
        gain=gain,
        initial_prior=first.true_prior,
        dt=dt,
    )


# --- the estimators, vectorised over n trials -------------------------------------------


def _mask(running, n: int) -> np.ndarray:
    running = np.asarray(running)
    if running.dtype != np.bool_ or running.shape != (n,):
        raise ValueError(f"running must be a boolean mask of shape ({n},), got {running.shape}")
    return running


def _trials(name: str, value, n: int) -> np.ndarray:
    value = np.asarray(value, dtype=float)
    if value.shape != (n,):
        raise ValueError(f"{name} must be ({n},), got {value.shape}")
    return value


class DifferenceVelocity:
    """p_hat = z_k, v_hat = (z_k - z_{k-m}) / (m dt) over n trials at once.

    Args:
        dt: Step [s].
        window: m >= 1 steps.
        earlier: (m, n) the detections z_{-m}, ..., z_{-1} [m], oldest first.
    """

    def __init__(self, dt: float, window: int, earlier: np.ndarray) -> None:
        self._dt = _positive("dt", dt)
        self._m = _window(window)
        earlier = np.array(earlier, dtype=float, copy=True)
        if earlier.ndim != 2 or earlier.shape[0] != self._m:
            raise ValueError(f"earlier must be ({self._m}, n), got {earlier.shape}")
        self._past = earlier  # a ring: row self._oldest holds z_{k-m}
        self._oldest = 0

    @property
    def trials(self) -> int:
        return self._past.shape[1]

    def update(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """This step's detections z (n,) [m] -> (p_hat [m], v_hat [m/s])."""
        z = _trials("z", z, self.trials)
        v_hat = (z - self._past[self._oldest]) / (self._m * self._dt)
        self._past[self._oldest] = z
        self._oldest = (self._oldest + 1) % self._m
        return z.copy(), v_hat

    def keep(self, running: np.ndarray) -> None:
        """Drop the trials where `running` (n,) is False."""
        self._past = self._past[:, _mask(running, self.trials)]


class KalmanTracker:
    """The constant-velocity filter with a scheduled gain over n trials at once.

    Args:
        dt: Step [s].
        gain: (steps, 2) K_k (`AxisSchedule.gain`).
        prior_mean: (x_hat-, u_hat-) each (n,): the estimate before step 0's detection.
    """

    def __init__(
        self, dt: float, gain: np.ndarray, prior_mean: tuple[np.ndarray, np.ndarray]
    ) -> None:
        self._dt = _positive("dt", dt)
        gain = np.array(gain, dtype=float, copy=True)
        if gain.ndim != 2 or gain.shape[1] != 2:
            raise ValueError(f"gain must be (steps, 2), got {gain.shape}")
        self._gain = gain
        x, u = prior_mean
        self._x = np.array(x, dtype=float, copy=True)
        if self._x.ndim != 1:
            raise ValueError(f"prior_mean must be two (n,) arrays, got {self._x.shape}")
        self._u = _trials("prior velocity", u, len(self._x)).copy()
        self._k = -1

    @property
    def trials(self) -> int:
        return len(self._x)

    def update(self, k: int, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Step k's detections z (n,) [m] -> (x_hat [m], u_hat [m/s]) after the update.

        k = 0 on the first call and k increases by 1 on each call; for k > 0 the estimate
        is predicted first (x- = x + dt u, u- = u).
        """
        if k != self._k + 1:
            raise ValueError(f"step {k} after step {self._k}: steps go 0, 1, 2, ...")
        if k >= len(self._gain):
            raise ValueError(f"step {k} beyond the {len(self._gain)} scheduled gains")
        z = _trials("z", z, self.trials)
        x, u = self._x, self._u
        if k:
            x = x + self._dt * u
        innovation = z - x
        self._x = x + self._gain[k, 0] * innovation
        self._u = u + self._gain[k, 1] * innovation
        self._k = k
        return self._x.copy(), self._u.copy()

    def keep(self, running: np.ndarray) -> None:
        """Drop the trials where `running` (n,) is False."""
        running = _mask(running, self.trials)
        self._x = self._x[running]
        self._u = self._u[running]


class CommonError:
    """The robot's localisation error: a route-frame vector (2, n), AR(1) per component,
    stationary.

    Args:
        phi: AR(1) coefficient per step, in [0, 1).
        sigma: Stationary standard deviation of each component [m].
        z0: (2, n) standard normals: c_0 = sigma z0.
    """

    def __init__(self, phi: float, sigma: float, z0: np.ndarray) -> None:
        self._phi = _phi(phi)
        self._sigma = float(_nonnegative("sigma", sigma))
        self._innovation = self._sigma * np.sqrt(1.0 - self._phi * self._phi)
        z0 = np.asarray(z0, dtype=float)
        if z0.ndim != 2 or z0.shape[0] != 2:
            raise ValueError(f"z0 must be (2, n), got {z0.shape}")
        self._c = self._sigma * z0
        self._c0 = self._c

    @property
    def value(self) -> np.ndarray:
        """c_k (2, n) [m]."""
        return self._c.copy()

    def advance(self, z: np.ndarray) -> np.ndarray:
        """c_k = phi c_{k-1} + sigma sqrt(1 - phi^2) z, z (2, n) standard normals -> c_k."""
        z = np.asarray(z, dtype=float)
        if z.shape != self._c.shape:
            raise ValueError(f"z must be {self._c.shape}, got {z.shape}")
        self._c = self._phi * self._c + self._innovation * z
        return self._c.copy()

    def past(self, normals: np.ndarray) -> np.ndarray:
        """c_{-1}, c_{-2}, ..., c_{-m} (m, 2, n), most recent first, from c_0 [m].

        The stationary AR(1) reversed in time is the same AR(1):
        c_{-j} = phi c_{-j+1} + sigma sqrt(1 - phi^2) normals[j - 1].
        """
        normals = np.asarray(normals, dtype=float)
        if normals.ndim != 3 or normals.shape[1:] != self._c0.shape:
            raise ValueError(f"normals must be (m, {self._c0.shape}), got {normals.shape}")
        out = np.empty(normals.shape)
        c = self._c0
        for j in range(len(normals)):
            c = self._phi * c + self._innovation * normals[j]
            out[j] = c
        return out

    def keep(self, running: np.ndarray) -> None:
        """Drop the trials where `running` (n,) is False."""
        running = _mask(running, self._c.shape[1])
        self._c = self._c[:, running]
        self._c0 = self._c0[:, running]


def project(c: np.ndarray, direction: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """A route-frame vector c (2, n) [m] on a lane's axes -> (along, across) [m].

    direction is the lane's unit vector (cos h, sin h) in the route frame; along = c . d,
    across = c . (-sin h, cos h). Lanes in opposite directions see opposite signs.
    """
    cos_h, sin_h = (float(x) for x in direction)
    if abs(np.hypot(cos_h, sin_h) - 1.0) > UNIT_TOLERANCE:
        raise ValueError(f"direction must be a unit vector, got {direction}")
    c = np.asarray(c, dtype=float)
    if c.ndim < 1 or c.shape[0] != 2:
        raise ValueError(f"c must be (2, n), got {c.shape}")
    return c[0] * cos_h + c[1] * sin_h, c[1] * cos_h - c[0] * sin_h
