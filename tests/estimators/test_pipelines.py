"""The estimator pipelines (`estimators.pipelines`, SPEC section 11).

The laws are checked against what they claim to be: the Kalman steady state against a
Riccati iteration written out here, every true error law against a Monte Carlo of the
actual estimators run on simulated truth and detections (within 4 standard errors), the
motion term against a simulation of the accelerations still to come. Seeds are fixed, so
every check is deterministic; each would fail if the law it checks were wrong by more
than a few standard errors.
"""

from __future__ import annotations

import numpy as np
import pytest

from estimators.pipelines import (
    AxisSchedule,
    CommonError,
    DifferenceVelocity,
    KalmanTracker,
    cv_process_noise,
    cv_transition,
    difference_covariance,
    difference_schedule,
    injected_covariance,
    injected_schedule,
    kalman_schedule,
    kalman_steady_state,
    motion_variance,
    project,
)

Z = 4.0  # standard errors allowed to a Monte Carlo estimate


def moments(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """The sample covariance of (x, y) and its standard error."""
    product = (x - x.mean()) * (y - y.mean())
    return float(product.mean()), float(product.std() / np.sqrt(len(x)))


def assert_law(e_p: np.ndarray, e_v: np.ndarray, law: np.ndarray, what: str = "") -> None:
    """Each entry of the sample covariance of (e_p, e_v) within Z SE of `law`."""
    for (i, j), (a, b) in {(0, 0): (e_p, e_p), (0, 1): (e_p, e_v), (1, 1): (e_v, e_v)}.items():
        estimate, se = moments(a, b)
        assert abs(estimate - law[i, j]) <= Z * se, (
            f"{what} C[{i},{j}]: Monte Carlo {estimate:.6g} +- {se:.2g}, law {law[i, j]:.6g}"
        )


def assert_correlation(x: np.ndarray, y: np.ndarray, rho: float, what: str = "") -> None:
    """The sample correlation within Z SE ((1 - rho^2) / sqrt(n)) of rho."""
    r = float(np.corrcoef(x, y)[0, 1])
    se = (1.0 - rho * rho) / np.sqrt(len(x))
    assert abs(r - rho) <= Z * se, f"{what}: correlation {r:.5f}, law {rho:.5f} (SE {se:.2g})"


def riccati_prior(dt: float, q: float, r: float) -> np.ndarray:
    """The stationary P- by iterating the Riccati recursion in plain floats to convergence."""
    a, b, c = r, 0.0, r / (dt * dt)
    q2 = q * q
    for _ in range(1_000_000):
        s = a + r
        pa, pb, pc = a * r / s, b * r / s, c - b * b / s
        na = pa + 2.0 * dt * pb + dt * dt * pc + q2 * dt**4 / 4.0
        nb = pb + dt * pc + q2 * dt**3 / 2.0
        nc = pc + q2 * dt * dt
        if abs(na - a) <= 1e-15 * na and abs(nb - b) <= 1e-15 * nb and abs(nc - c) <= 1e-15 * nc:
            return np.array([[na, nb], [nb, nc]])
        a, b, c = na, nb, nc
    raise AssertionError("the Riccati iteration did not converge")


def scaled_error(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| with each entry scaled by sqrt(b_ii b_jj) (a relative error per entry)."""
    d = np.sqrt(np.diag(b))
    return float(np.max(np.abs(a - b) / np.outer(d, d)))


def joseph(prior: np.ndarray, gain: np.ndarray, r: float) -> np.ndarray:
    m = np.eye(2) - np.outer(gain, [1.0, 0.0])
    return m @ prior @ m.T + r * np.outer(gain, gain)


# --- 1. the steady state ------------------------------------------------------------------


def test_transition_and_process_noise():
    assert np.array_equal(cv_transition(0.2), [[1.0, 0.2], [0.0, 1.0]])
    dt, q = 0.2, 1.5
    g = np.array([dt * dt / 2.0, dt])
    np.testing.assert_allclose(cv_process_noise(dt, q), q * q * np.outer(g, g), rtol=1e-15)


@pytest.mark.parametrize(
    ("dt", "q", "sigma_z"),
    [
        (0.1, 1.0, 0.25),
        (0.2, 1.0, 0.25),
        (0.1, 1e-4, 0.25),
        (0.2, 1e-4, 1.0),
        (0.1, 1e3, 0.25),
        (0.2, 1e3, 1.0),
        (0.1, 1.0, 1e-3),
        (0.2, 1e-4, 1e-3),
        (0.2, 2.0, 0.5),
    ],
)
def test_steady_state_is_the_riccati_fixed_point(dt, q, sigma_z):
    r = sigma_z * sigma_z
    ss = kalman_steady_state(dt, q, r)
    prior = riccati_prior(dt, q, r)
    gain = prior[:, 0] / (prior[0, 0] + r)
    posterior = prior - np.outer(gain, prior[0])
    assert scaled_error(ss.prior, prior) <= 1e-9
    assert scaled_error(ss.posterior, posterior) <= 1e-9
    np.testing.assert_allclose(ss.gain, gain, rtol=1e-9)
    # matched: the true law is the filter's own P
    assert np.array_equal(ss.true_posterior, ss.posterior)
    assert np.array_equal(ss.true_prior, ss.prior)
    for m in (ss.prior, ss.posterior):
        assert np.array_equal(m, m.T)
        assert np.all(np.linalg.eigvalsh(m) > 0.0)


def test_worked_correlation():
    """dt = 0.1 s, q = 1 m/s^2: the issue's posterior rho of about +0.69 is R = 0.25 m^2
    (sigma_z = 0.5 m): 0.6892. R = 0.25^2 (sigma_z = 0.25 m) gives 0.6817 instead."""
    assert abs(kalman_steady_state(0.1, 1.0, 0.25).rho - 0.6892) < 5e-4
    assert abs(kalman_steady_state(0.1, 1.0, 0.25**2).rho - 0.6817) < 5e-4


@pytest.mark.parametrize(("bad", "value"), [("dt", 0.0), ("q", 0.0), ("r", 0.0), ("r", -1.0)])
def test_steady_state_refuses(bad, value):
    args = {"dt": 0.1, "q": 1.0, "r": 0.1} | {bad: value}
    with pytest.raises(ValueError):
        kalman_steady_state(**args)


# --- 2. the mismatched filter --------------------------------------------------------------


@pytest.mark.parametrize(("q", "q_true"), [(1.0, 3.0), (2.0, 0.0)])
def test_mismatched_filter_true_law(q, q_true):
    dt, sigma_z = 0.1, 0.25
    r = sigma_z * sigma_z
    ss = kalman_steady_state(dt, q, r, q_true)
    # the covariance recursion of the error under the filter's gain, iterated from 0
    F, Q = cv_transition(dt), cv_process_noise(dt, q_true)
    s = np.zeros((2, 2))
    for _ in range(1000):
        s = joseph(F @ s @ F.T + Q, ss.gain, r)
    assert scaled_error(ss.true_posterior, s) <= 1e-9
    assert scaled_error(ss.true_prior, F @ s @ F.T + Q) <= 1e-9
    # the mismatch is real: the filter's own P is not the law of its error
    assert abs(ss.true_posterior[1, 1] / ss.posterior[1, 1] - 1.0) > 0.1
    # the actual filter on simulated truth, from no error, after a long burn-in
    rng = np.random.default_rng(20240611)
    trials, steps = 100_000, 150
    x, u = rng.uniform(-5.0, 5.0, trials), rng.uniform(-2.0, 2.0, trials)
    tracker = KalmanTracker(dt, np.tile(ss.gain, (steps, 1)), (x.copy(), u.copy()))
    for k in range(steps):
        if k:
            a = q_true * rng.standard_normal(trials)
            x, u = x + dt * u + dt * dt / 2.0 * a, u + dt * a
        x_hat, u_hat = tracker.update(k, x + sigma_z * rng.standard_normal(trials))
    assert_law(x_hat - x, u_hat - u, ss.true_posterior, f"q {q}, q_true {q_true}")


# --- 3. the difference pipeline -------------------------------------------------------------


def simulate_difference(dt, window, sigma_z, steps, rng, trials, common=None, heading=0.0):
    """Run DifferenceVelocity on constant-velocity truth: errors (e_p, e_v) per step (steps, n).

    sigma_z (steps,) per step (the detections before step 0 have sigma_z[0]); common: an
    optional (phi, sigma) of the localisation error, projected on a lane at `heading`.
    """
    x0, u = rng.uniform(-5.0, 5.0, trials), rng.uniform(-2.0, 2.0, trials)
    direction = (np.cos(heading), np.sin(heading))
    if common is None:
        before, error = np.zeros((window, trials)), None
    else:
        error = CommonError(*common, rng.standard_normal((2, trials)))
        past = error.past(rng.standard_normal((window, 2, trials)))  # c_{-1}, ..., c_{-m}
        before = np.array([project(c, direction)[0] for c in past[::-1]])
    ages = np.arange(window, 0, -1)[:, None]  # m, ..., 1 steps before step 0
    earlier = x0 - ages * dt * u + before + sigma_z[0] * rng.standard_normal((window, trials))
    estimator = DifferenceVelocity(dt, window, earlier)
    e_p, e_v = np.empty((steps, trials)), np.empty((steps, trials))
    for k in range(steps):
        x = x0 + k * dt * u
        c = 0.0
        if error is not None:
            c = project(error.value if k == 0 else error.advance(rng.standard_normal((2, trials))),
                        direction)[0]  # fmt: skip
        p_hat, v_hat = estimator.update(x + c + sigma_z[k] * rng.standard_normal(trials))
        e_p[k], e_v[k] = p_hat - x, v_hat - u
    return e_p, e_v


@pytest.mark.parametrize("window", [1, 5])
def test_difference_correlation(window):
    dt, sz, steps = 0.1, 0.3, 3
    e_p, e_v = simulate_difference(
        dt, window, np.full(steps, sz), steps, np.random.default_rng(7 + window), 200_000
    )
    law = difference_covariance(dt, window, sz, sz)
    assert law[0, 1] / np.sqrt(law[0, 0] * law[1, 1]) == pytest.approx(1 / np.sqrt(2), rel=1e-14)
    np.testing.assert_allclose(law, [[sz**2, sz**2 / (window * dt)],
                                     [sz**2 / (window * dt), 2 * sz**2 / (window * dt) ** 2]],
                               rtol=1e-15)  # fmt: skip
    for k in range(steps):
        assert_correlation(e_p[k], e_v[k], 1 / np.sqrt(2), f"m {window}, step {k}")
        assert_law(e_p[k], e_v[k], law, f"m {window}, step {k}")


def test_difference_with_common_error_and_a_regime_switch():
    dt, window, phi, sc = 0.1, 4, 0.8, 0.2
    sigma_z = np.where(np.arange(14) < 6, 0.2, 0.6)
    regime = (np.arange(14) >= 6).astype(int)
    schedule = difference_schedule(dt, window, sigma_z, regime, sc, phi)
    e_p, e_v = simulate_difference(
        dt, window, sigma_z, 14, np.random.default_rng(11), 200_000, (phi, sc), heading=0.5
    )
    for k in (0, 3, 6, 8, 10, 13):
        assert_law(e_p[k], e_v[k], schedule.covariance[k], f"step {k}")
    # the window mixes the two sigma_z for m steps, then the law is regime 1's stationary one
    assert schedule.covariance[7, 1, 1] < schedule.stationary[1][1, 1]
    assert np.array_equal(schedule.covariance[0], schedule.stationary[0])
    np.testing.assert_allclose(schedule.covariance[10:], schedule.stationary[1][None].repeat(4, 0),
                               rtol=1e-15)  # fmt: skip
    shared = sc * sc * (1 - phi**window)
    span = window * dt
    np.testing.assert_allclose(
        schedule.covariance[8],
        [[sc**2 + 0.36, (shared + 0.36) / span],
         [(shared + 0.36) / span, (2 * shared + 0.36 + 0.04) / span**2]],
        rtol=1e-14,
    )  # fmt: skip
    np.testing.assert_allclose(schedule.sigma_p, np.sqrt(sc**2 + sigma_z**2), rtol=1e-15)
    assert np.array_equal(schedule.q_true, np.zeros(14))
    assert np.array_equal(schedule.motion_variance(3, np.array([0.0, 1.0])), [0.0, 0.0])


# --- 4. the motion still to come -------------------------------------------------------------


def direct_motion(tau: float, dt: float, q_ahead) -> float:
    """The motion term summed term by term in plain floats."""
    n = int(np.floor(tau / dt + 1e-9))
    f = max(tau - n * dt, 0.0)
    q = [q_ahead[min(j, len(q_ahead) - 1)] for j in range(n + 1)]
    total = sum(q[j] ** 2 * (dt * dt / 2 + dt * (tau - (j + 1) * dt)) ** 2 for j in range(n))
    return total + q[n] ** 2 * f**4 / 4


TAUS = [0.0, 0.05, 0.2, 0.37, 1.0, 2.13]


@pytest.mark.parametrize("q_ahead", [[1.3], [0.5, 2.0, 0.3, 2.0, 2.0, 1.0]])
def test_motion_variance_against_the_process(q_ahead):
    dt, trials = 0.2, 200_000
    rng = np.random.default_rng(3)
    q = np.array([q_ahead[min(j, len(q_ahead) - 1)] for j in range(12)])
    a = q[:, None] * rng.standard_normal((12, trials))
    # the deviation from the unaccelerated path at each step boundary
    x, u = np.zeros((12, trials)), np.zeros((12, trials))
    for j in range(11):
        x[j + 1] = x[j] + dt * u[j] + dt * dt / 2 * a[j]
        u[j + 1] = u[j] + dt * a[j]
    law = motion_variance(np.array(TAUS), dt, q_ahead)
    assert law[0] == 0.0
    for tau, variance in zip(TAUS, law, strict=True):
        n = int(np.floor(tau / dt + 1e-9))
        f = tau - n * dt
        position = x[n] + f * u[n] + f * f / 2 * a[n]  # quadratic within the step
        estimate, se = moments(position, position)
        assert abs(estimate - variance) <= Z * se + 1e-300, (tau, estimate, se, variance)
        assert variance == pytest.approx(direct_motion(tau, dt, q_ahead), rel=1e-12)


def test_motion_variance_closed_form():
    q = 0.7
    for dt in (0.1, 0.2):
        taus = np.linspace(0.0, 4.0, 97)
        closed = motion_variance(taus, dt, [q])
        loop = [direct_motion(t, dt, [q]) for t in taus]
        np.testing.assert_allclose(closed, loop, rtol=1e-12, atol=0.0)
        # a q that varies only beyond the horizon takes the loop and changes nothing
        beyond = motion_variance(taus, dt, [q] * 45 + [3.0])
        np.testing.assert_allclose(beyond, closed, rtol=1e-12, atol=0.0)
        # whole steps: q^2 dt (tau^3 / 3 - tau dt^2 / 12)
        whole = np.arange(31) * dt
        np.testing.assert_allclose(
            motion_variance(whole, dt, [q]),
            q * q * dt * (whole**3 / 3 - whole * dt * dt / 12),
            rtol=1e-12,
            atol=1e-300,
        )
    # tau = 3.0, dt = 0.2 is 15 whole steps (3.0 / 0.2 = 14.999999999999998)
    assert motion_variance(3.0, 0.2, [1.0]) == pytest.approx(0.2 * (9.0 - 3.0 * 0.04 / 12), 1e-14)
    piecewise = [0.0] * 15 + [5.0]  # no acceleration for 15 steps: nothing moves before 3 s
    assert motion_variance(3.0, 0.2, piecewise) == 0.0
    assert motion_variance(3.05, 0.2, piecewise) == pytest.approx(25.0 * 0.05**4 / 4, 1e-12)
    assert motion_variance(np.zeros((2, 3)), 0.1, [1.0]).shape == (2, 3)
    assert np.ndim(motion_variance(0.5, 0.1, [1.0])) == 0
    with pytest.raises(ValueError):
        motion_variance(-0.1, 0.1, [1.0])
    with pytest.raises(ValueError):
        motion_variance(np.inf, 0.1, [1.0])
    with pytest.raises(ValueError):
        motion_variance(0.1, 0.1, [])


# --- 5. the Kalman schedule through a regime switch --------------------------------------------


def simulate_kalman(schedule: AxisSchedule, dt, sigma_z, rng, trials, record):
    """The filter (KalmanTracker) on simulated truth and detections: {step: (e_p, e_v)}."""
    x, u = rng.uniform(-5.0, 5.0, trials), rng.uniform(-2.0, 2.0, trials)
    error = np.linalg.cholesky(schedule.initial_prior) @ rng.standard_normal((2, trials))
    tracker = KalmanTracker(dt, schedule.gain, (x + error[0], u + error[1]))
    out = {}
    for k in range(max(record) + 1):
        if k:  # the motion from step k - 1 belongs to step k - 1
            a = schedule.q_true[k - 1] * rng.standard_normal(trials)
            x, u = x + dt * u + dt * dt / 2 * a, u + dt * a
        x_hat, u_hat = tracker.update(k, x + sigma_z[k] * rng.standard_normal(trials))
        if k in record:
            out[k] = (x_hat - x, u_hat - u)
    return out


def switch(steps=200, at=10, before=(0.25, 1.0, 1.5), after=(0.8, 2.0, 0.7)):
    k = np.arange(steps)
    values = [np.where(k < at, b, a) for b, a in zip(before, after, strict=True)]
    return (*values, (k >= at).astype(int))


def test_kalman_schedule_through_a_switch():
    dt = 0.1
    sigma_z, q, q_true, regime = switch()
    schedule = kalman_schedule(dt, sigma_z, q, q_true, regime)
    first = kalman_steady_state(dt, 1.0, 0.25**2, 1.5)
    second = kalman_steady_state(dt, 2.0, 0.8**2, 0.7)
    # step 0 is the steady state of step 0's parameters
    assert np.array_equal(schedule.initial_prior, first.true_prior)
    assert np.array_equal(schedule.gain[0], first.gain)
    assert np.array_equal(schedule.filter_covariance[0], first.posterior)
    assert np.array_equal(schedule.covariance[0], first.true_posterior)
    assert np.array_equal(schedule.stationary[0], first.true_posterior)
    assert np.array_equal(schedule.stationary[1], second.true_posterior)
    # nothing moves before the switch; after it, the recursion (not a jump) to regime 1
    np.testing.assert_allclose(schedule.covariance[9], first.true_posterior, rtol=1e-12)
    assert scaled_error(schedule.covariance[11], second.true_posterior) > 0.05
    assert scaled_error(schedule.covariance[199], second.true_posterior) <= 1e-8
    assert scaled_error(schedule.filter_covariance[199], second.posterior) <= 1e-8
    # the recursions written out here
    F = cv_transition(dt)
    p, s = first.prior, first.true_prior
    for k in range(200):
        r = sigma_z[k] ** 2
        gain = p[:, 0] / (p[0, 0] + r)
        p_post = p - np.outer(gain, p[0])
        s_post = joseph(s, gain, r)
        np.testing.assert_allclose(schedule.gain[k], gain, rtol=1e-12)
        assert scaled_error(schedule.filter_covariance[k], p_post) <= 1e-12
        assert scaled_error(schedule.covariance[k], s_post) <= 1e-12
        # the motion after step k belongs to step k
        p = F @ p_post @ F.T + cv_process_noise(dt, q[k])
        s = F @ s_post @ F.T + cv_process_noise(dt, q_true[k])
    # the actual filter on simulated truth
    record = (0, 9, 10, 11, 30)
    errors = simulate_kalman(schedule, dt, sigma_z, np.random.default_rng(5), 100_000, record)
    for k in record:
        assert_law(*errors[k], schedule.covariance[k], f"step {k}")
    # the motion term follows q_true from step k on
    taus = np.array([0.0, 0.35, 1.2])
    for k in (0, 7, 12, 199, 250):
        expected = motion_variance(taus, dt, q_true[min(k, 199) :])
        assert np.array_equal(schedule.motion_variance(k, taus), expected)
    assert schedule.motion_variance(7, 0.35) == pytest.approx(direct_motion(0.35, dt, q_true[7:]))


def test_matched_kalman_schedule():
    dt = 0.2
    sigma_z, q, _, regime = switch(steps=60, at=10, before=(0.25, 1.0, 0), after=(0.8, 0.5, 0))
    schedule = kalman_schedule(dt, sigma_z, q, q, regime)
    assert np.array_equal(schedule.filter_covariance, schedule.covariance)
    assert np.array_equal(schedule.initial_prior, kalman_steady_state(dt, 1.0, 0.0625).prior)
    # the true law (Joseph form) written out here agrees: the equality is not a convention
    F = cv_transition(dt)
    s = schedule.initial_prior
    for k in range(60):
        if k:
            s = F @ s @ F.T + cv_process_noise(dt, q[k - 1])
        s = joseph(s, schedule.gain[k], sigma_z[k] ** 2)
        assert scaled_error(schedule.covariance[k], s) <= 1e-10
    assert schedule.steps == 60
    np.testing.assert_allclose(schedule.sigma_p**2, schedule.covariance[:, 0, 0], rtol=1e-15)
    rho = schedule.covariance[:, 0, 1] / (schedule.sigma_p * schedule.sigma_v)
    np.testing.assert_allclose(schedule.rho, rho, rtol=1e-15)
    assert np.all(schedule.rho > 0.3)


# --- 6. each module is calibrated -------------------------------------------------------------


def coverage(errors: np.ndarray, sigma: float) -> tuple[float, float]:
    """The fraction inside +-1.96 sigma and the bound Z SE around 0.95."""
    inside = float(np.mean(np.abs(errors) <= 1.96 * sigma))
    return inside, Z * np.sqrt(0.95 * 0.05 / len(errors))


def assert_covers(errors: np.ndarray, sigma: float, what: str) -> None:
    inside, bound = coverage(errors, sigma)
    assert abs(inside - 0.95) <= bound, f"{what}: coverage {inside:.4f}"


def test_difference_modules_are_calibrated():
    dt, window, steps = 0.1, 3, 6
    sigma_z = np.full(steps, 0.3)
    schedule = difference_schedule(dt, window, sigma_z, np.zeros(steps, int), 0.2, 0.8)
    e_p, e_v = simulate_difference(
        dt, window, sigma_z, steps, np.random.default_rng(13), 100_000, (0.8, 0.2), 2.0
    )
    for k in (0, 5):
        assert_covers(e_p[k], schedule.sigma_p[k], f"difference p, step {k}")
        assert_covers(e_v[k], schedule.sigma_v[k], f"difference v, step {k}")


@pytest.mark.parametrize(("q", "q_true"), [(1.0, 1.0), (1.0, 2.5), (1.5, 0.0)])
def test_kalman_modules_are_calibrated(q, q_true):
    dt, steps = 0.1, 21
    sigma_z = np.full(steps, 0.25)
    schedule = kalman_schedule(dt, sigma_z, q, q_true, np.zeros(steps, int))
    errors = simulate_kalman(
        schedule, dt, sigma_z, np.random.default_rng(17), 100_000, (0, steps - 1)
    )
    for k, (e_p, e_v) in errors.items():
        assert_covers(e_p, schedule.sigma_p[k], f"kalman p, step {k}")
        assert_covers(e_v, schedule.sigma_v[k], f"kalman v, step {k}")
        if q_true > q:  # the filter's own P would under-cover: the check can fail
            inside, bound = coverage(e_v, np.sqrt(schedule.filter_covariance[k, 1, 1]))
            assert inside < 0.95 - bound


# --- 7. the estimators, the common error, the projection ---------------------------------------


def test_difference_velocity_keep():
    rng = np.random.default_rng(1)
    dt, window, trials = 0.1, 3, 7
    earlier = rng.standard_normal((window, trials))
    z = rng.standard_normal((8, trials))
    running = np.array([True, False, True, True, False, False, True])
    estimator = DifferenceVelocity(dt, window, earlier)
    for k in range(4):
        p_hat, v_hat = estimator.update(z[k])
        assert np.array_equal(p_hat, z[k])
        before = earlier[k] if k < window else z[k - window]
        assert np.array_equal(v_hat, (z[k] - before) / (window * dt))
    estimator.keep(running)
    alone = DifferenceVelocity(dt, window, earlier[:, running])
    for k in range(8):
        expected = alone.update(z[k, running])
        if k >= 4:
            got = estimator.update(z[k, running])
            assert all(np.array_equal(g, e) for g, e in zip(got, expected, strict=True))
    with pytest.raises(ValueError):
        estimator.update(z[0])  # the dropped trials are gone
    with pytest.raises(ValueError):
        estimator.keep(np.ones(trials, bool))
    with pytest.raises(ValueError):
        DifferenceVelocity(dt, window, earlier[:2])


def test_kalman_tracker_keep():
    rng = np.random.default_rng(2)
    dt, trials = 0.2, 6
    gain = rng.uniform(0.1, 0.9, (8, 2))
    prior = (rng.standard_normal(trials), rng.standard_normal(trials))
    z = rng.standard_normal((8, trials))
    running = np.array([False, True, True, False, True, False])
    tracker = KalmanTracker(dt, gain, prior)
    x, u = prior
    for k in range(3):
        if k:
            x = x + dt * u
        x, u = x + gain[k, 0] * (z[k] - x), u + gain[k, 1] * (z[k] - x)
        got = tracker.update(k, z[k])
        assert np.array_equal(got[0], x)
        assert np.array_equal(got[1], u)
    tracker.keep(running)
    alone = KalmanTracker(dt, gain, (prior[0][running], prior[1][running]))
    for k in range(8):
        expected = alone.update(k, z[k, running])
        if k >= 3:
            got = tracker.update(k, z[k, running])
            assert all(np.array_equal(g, e) for g, e in zip(got, expected, strict=True))
    with pytest.raises(ValueError):
        KalmanTracker(dt, gain, prior).update(1, z[1])  # steps start at 0
    fresh = KalmanTracker(dt, gain, prior)
    fresh.update(0, z[0])
    with pytest.raises(ValueError):
        fresh.update(2, z[2])  # and go up by one


def test_common_error_is_stationary_and_reversible():
    phi, sigma, trials, m, ahead = 0.8, 0.3, 200_000, 4, 5
    rng = np.random.default_rng(19)
    error = CommonError(phi, sigma, rng.standard_normal((2, trials)))
    past = error.past(rng.standard_normal((m, 2, trials)))  # c_{-1}, ..., c_{-m}
    path = [*past[::-1], error.value]
    path += [error.advance(rng.standard_normal((2, trials))) for _ in range(ahead)]
    path = np.array(path)  # c_{-m}, ..., c_{ahead}: (m + 1 + ahead, 2, n)
    for k in range(len(path)):
        for i in (0, 1):
            variance, se = moments(path[k, i], path[k, i])
            assert abs(variance - sigma * sigma) <= Z * se, (k, i)
        assert_correlation(path[k, 0], path[k, 1], 0.0, f"components at {k}")
    for k in range(len(path) - 1):
        assert_correlation(path[k, 0], path[k + 1, 0], phi, f"lag 1 at {k - m}")
    for j in range(1, m + 1):  # back from c_0
        assert_correlation(path[m - j, 1], path[m, 1], phi**j, f"c_-{j} with c_0")
    assert_correlation(path[m - 1, 0], path[m + 1, 0], phi**2, "c_-1 with c_1")
    # keep drops trials from the present and from the past that past() reverses from
    running = np.zeros(trials, bool)
    running[::3] = True
    error.keep(running)
    assert error.value.shape == (2, int(running.sum()))
    normals = np.ones((1, 2, int(running.sum())))
    expected = phi * path[m, :, running].T + sigma * np.sqrt(1 - phi * phi)
    assert np.array_equal(error.past(normals)[0], expected)
    with pytest.raises(ValueError):
        CommonError(1.0, sigma, np.zeros((2, 3)))


def test_project_signs():
    c = np.random.default_rng(23).standard_normal((2, 9))
    along, across = project(c, (1.0, 0.0))
    assert np.array_equal(along, c[0])
    assert np.array_equal(across, c[1])
    up = project(c, (np.cos(np.pi / 2), np.sin(np.pi / 2)))
    down = project(c, (np.cos(-np.pi / 2), np.sin(-np.pi / 2)))
    np.testing.assert_allclose(up[0], c[1], atol=1e-15)  # heading 90: along is route y
    np.testing.assert_allclose(up[1], -c[0], atol=1e-15)
    for a, b in zip(up, down, strict=True):  # opposite lanes see opposite signs
        np.testing.assert_allclose(a, -b, atol=1e-15)
    h = 0.7
    along, across = project(c, (np.cos(h), np.sin(h)))
    np.testing.assert_allclose(along**2 + across**2, (c**2).sum(0), rtol=1e-14)
    with pytest.raises(ValueError):
        project(c, (1.0, 1.0))


# --- the schedules' bookkeeping -----------------------------------------------------------


def test_injected_schedule():
    regime = np.array([0, 0, 1, 1, 1])
    sp, sv, rho = [0.3, 0.3, 0.5, 0.5, 0.5], [0.2, 0.2, 0.1, 0.1, 0.1], [0, 0, -0.4, -0.4, -0.4]
    schedule = injected_schedule(sp, sv, rho, regime, common_sigma=0.1)
    np.testing.assert_allclose(schedule.covariance[2], [[0.26, -0.02], [-0.02, 0.01]], rtol=1e-14)
    assert np.array_equal(schedule.stationary[1], injected_covariance(0.5, 0.1, -0.4, 0.1))
    np.testing.assert_allclose(schedule.sigma_p, np.sqrt(np.array(sp) ** 2 + 0.01), rtol=1e-15)
    assert np.array_equal(schedule.sigma_v, sv)
    assert schedule.filter_covariance is None and schedule.gain is None
    assert np.array_equal(schedule.motion_variance(0, [1.0, 2.0]), [0.0, 0.0])
    with pytest.raises(ValueError):
        schedule.covariance[0, 0, 0] = 1.0  # read-only
    with pytest.raises(ValueError, match="never in force"):
        injected_schedule(0.3, 0.2, 0.0, [0, 0, 2])
    with pytest.raises(ValueError, match="varies within"):
        injected_schedule([0.3, 0.4], 0.2, 0.0, [0, 0])
    exact = difference_schedule(0.1, 2, 0.0, [0, 0, 0])
    assert np.array_equal(exact.rho, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        kalman_schedule(0.1, 0.0, 1.0, 1.0, [0, 0])
