"""The open loop of a pipeline (sim.experiments.pipelines.openloop) against closed forms.

Every number the open loop measures (module coverage, emergent correlation, composed
coverage at each horizon, autocorrelation across steps, correlation across obstacles) is
checked against its closed form within 4 Monte Carlo standard errors, the error derived
from the number of runs, at several parameter points including the edge m = 1. The closed
forms themselves are checked against independent derivations written here: a Riccati
iteration for the filter and the autocovariance of the process written out term by term.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.experiments.pipelines.openloop import (
    AxisPipeline,
    correlation_se,
    openloop_rows,
    proportion_se,
    scene_axis_pipeline,
    simulate_pipeline,
)
from sim.model.scenefile import load_scene

RUNS = 20_000  # runs per parameter point: 4 SE of a 95% coverage is 0.6 points
STEP = 12  # past every lag measured; every pipeline starts stationary at step 0
SEED = 20260719

POINTS = {
    "difference m=5": AxisPipeline("difference", sigma_z=0.25, window=5),
    "difference m=1": AxisPipeline("difference", sigma_z=0.25, window=1),
    "difference m=3 dt=0.1": AxisPipeline("difference", dt=0.1, sigma_z=0.4, window=3),
    "kalman": AxisPipeline("kalman", sigma_z=0.5, q=0.3),
    "kalman q large": AxisPipeline("kalman", sigma_z=0.3, q=3.0),
    "kalman q tiny": AxisPipeline("kalman", sigma_z=0.3, q=0.01),
    "kalman mismatched": AxisPipeline("kalman", sigma_z=0.5, q=0.3, q_true=0.6),
    "kalman mismatched low": AxisPipeline("kalman", sigma_z=0.3, q=1.0, q_true=0.5),
    "difference + common": AxisPipeline(
        "difference", sigma_z=0.25, window=5, common_sigma=0.2, common_phi=0.9
    ),
    "difference m=1 + common": AxisPipeline(
        "difference", sigma_z=0.2, window=1, common_sigma=0.3, common_phi=0.5
    ),
    "injected + common": AxisPipeline(
        "injected", sigma_p=0.3, sigma_v=0.2, common_sigma=0.2, common_phi=0.9
    ),
    "injected rho + common": AxisPipeline(
        "injected", sigma_p=0.3, sigma_v=0.2, rho=0.6, common_sigma=0.15, common_phi=0.0
    ),
}


@pytest.fixture(scope="module", params=list(POINTS))
def measured(request):
    axis = POINTS[request.param]
    return request.param, axis, openloop_rows(axis, runs=RUNS, step=STEP, seed=SEED)


def test_every_number_is_within_4_se_of_its_closed_form(measured):
    name, _, rows = measured
    far = [(r["quantity"], r["interface"], r["tau"], r["lag"], r["z"]) for r in rows
           if not abs(r["z"]) <= 4.0]  # fmt: skip
    assert not far, f"{name}: {far}"


def test_the_rows_hold_what_the_pipeline_has(measured):
    """Module coverages, the correlation, autocorrelations at lag 1 (and m), the mirror
    correlation with a common error, and a composed coverage per interface and horizon
    (tracker only where a filter runs)."""
    _, axis, rows = measured
    quantities = [r["quantity"] for r in rows]
    assert quantities[:3] == ["position_coverage", "velocity_coverage", "correlation"]
    lags = sorted({r["lag"] for r in rows if r["lag"] is not None})
    assert lags == ([1, axis.window] if axis.pipeline == "difference" and axis.window > 1 else [1])
    assert ("mirror_correlation" in quantities) == (axis.common_sigma > 0)
    composed = [(r["interface"], r["tau"]) for r in rows if r["quantity"] == "composed_coverage"]
    names = ["independence", "empirical", "oracle", "robust"]
    names += ["tracker"] if axis.pipeline == "kalman" else []
    assert composed == [(n, t) for t in (0.5, 1.0, 2.0) for n in names]


def test_standard_errors_come_from_the_number_of_runs(measured):
    _, _, rows = measured
    for r in rows:
        if r["quantity"].endswith("coverage"):
            assert r["se"] == pytest.approx(
                math.sqrt(r["closed_form"] * (1 - r["closed_form"]) / RUNS)
            )
        else:
            assert r["se"] == pytest.approx((1 - r["closed_form"] ** 2) / math.sqrt(RUNS))
        assert r["z"] == pytest.approx((r["measured"] - r["closed_form"]) / r["se"])
    assert proportion_se(0.95, 100) == pytest.approx(math.sqrt(0.95 * 0.05 / 100))
    assert correlation_se(0.0, 400) == pytest.approx(0.05)


def test_the_matched_tracker_is_the_oracle_and_the_mismatched_one_is_overconfident():
    """Matched, the filter's P is the true law (their composed coverages coincide);
    mismatched (q_true = 2 q), the tracker's 95% interval covers well below 95%."""
    matched = openloop_rows(POINTS["kalman"], runs=RUNS, step=STEP, seed=SEED)
    mismatched = openloop_rows(POINTS["kalman mismatched"], runs=RUNS, step=STEP, seed=SEED)

    def composed(rows, name):
        return [r for r in rows if r["quantity"] == "composed_coverage" and r["interface"] == name]

    for t, o in zip(composed(matched, "tracker"), composed(matched, "oracle"), strict=True):
        assert t["measured"] == o["measured"] and t["closed_form"] == pytest.approx(0.95)
    for t in composed(mismatched, "tracker"):
        assert t["closed_form"] < 0.86 and t["interface_sd"] < t["true_sd"]
    for o in composed(mismatched, "oracle"):
        assert o["closed_form"] == pytest.approx(0.95)


# --- the closed forms against independent derivations -----------------------------------


def riccati(dt: float, q: float, r: float, steps: int = 20_000):
    """The posterior P of the constant-velocity filter by plain iteration, and its gain."""
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = q * q * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt * dt]])
    P = np.eye(2)
    for _ in range(steps):
        prior = F @ P @ F.T + Q
        K = prior[:, 0] / (prior[0, 0] + r)
        P = prior - np.outer(K, prior[0, :])
    return P, K


@pytest.mark.parametrize(("dt", "q", "sz"), [(0.2, 0.3, 0.5), (0.1, 1.0, 0.5), (0.2, 3.0, 0.3)])
def test_kalman_stationary_law_and_autocovariance_against_an_iteration(dt, q, sz):
    """Matched: the stationary law is the iterated P (the issue's worked example, dt 0.1,
    q 1, R 0.25, gives rho near +0.69); lag l: ((I - K H) F)^l P, built here step by step."""
    axis = AxisPipeline("kalman", dt=dt, sigma_z=sz, q=q)
    P, K = riccati(dt, q, sz * sz)
    np.testing.assert_allclose(axis.stationary(), P, rtol=1e-9)
    if (dt, q, sz) == (0.1, 1.0, 0.5):
        assert axis.describe()["hidden_rho"] == pytest.approx(0.69, abs=0.01)
    step = np.array([[1.0 - K[0], 0.0], [-K[1], 1.0]]) @ np.array([[1.0, dt], [0.0, 1.0]])
    lagged = P.copy()
    for lag in range(1, 6):
        lagged = step @ lagged
        np.testing.assert_allclose(axis.cross_covariance(lag), lagged, rtol=1e-8, atol=1e-14)


def test_difference_closed_forms():
    """1/sqrt(2) whatever m and sigma_z; e_v's autocorrelation is -1/2 at lag m and 0 at
    every other lag; e_p's is 0 at every lag (detections are independent over steps)."""
    for m in (1, 2, 5, 9):
        axis = AxisPipeline("difference", sigma_z=0.4, window=m)
        s = axis.stationary()
        assert s[0, 1] / math.sqrt(s[0, 0] * s[1, 1]) == pytest.approx(1 / math.sqrt(2))
        for lag in range(1, 12):
            p, v = axis.autocorrelation(lag)
            assert p == 0.0
            assert v == pytest.approx(-0.5 if lag == m else 0.0)


def test_difference_with_common_error_against_the_process_term_by_term():
    """With y = c + n, e_p = y_k, e_v = (y_k - y_{k-m}) / (m dt): the lag-l covariances
    written out from the AR(1) and white-noise autocovariances."""
    sz, sc, phi, m, dt = 0.25, 0.2, 0.9, 5, 0.2
    axis = AxisPipeline("difference", sigma_z=sz, window=m, common_sigma=sc, common_phi=phi)
    T = m * dt
    for lag in (0, 1, 3, 5, 7):
        c = lambda k: sc * sc * phi ** abs(k)  # noqa: E731
        n = lambda k: sz * sz * (k == 0)  # noqa: E731
        pp = c(lag) + n(lag)
        vv = (2 * c(lag) - c(lag + m) - c(lag - m) + 2 * n(lag) - n(lag + m) - n(lag - m)) / T**2
        pv = (c(lag) - c(lag + m) + n(lag) - n(lag + m)) / T
        vp = (c(lag) - c(lag - m) + n(lag) - n(lag - m)) / T
        np.testing.assert_allclose(axis.cross_covariance(lag), [[pp, pv], [vp, vv]], atol=1e-15)
    assert axis.mirror_correlation() == pytest.approx(-sc * sc / (sc * sc + sz * sz))


def test_injected_with_common_error_closed_forms():
    axis = AxisPipeline("injected", sigma_p=0.3, sigma_v=0.2, rho=0.5, common_sigma=0.2,
                        common_phi=0.9)  # fmt: skip
    s = axis.stationary()
    np.testing.assert_allclose(s, [[0.09 + 0.04, 0.5 * 0.06], [0.03, 0.04]])
    assert axis.autocorrelation(2) == pytest.approx((0.04 * 0.81 / 0.13, 0.0))
    assert axis.mirror_correlation() == pytest.approx(-0.04 / 0.13)


def test_the_future_error_has_the_motion_term_of_the_process():
    """The simulated future position error's variance at a fractional horizon is the
    estimation error's plus SPEC 11's motion term, within 4 SE (SE of a variance:
    var sqrt(2 / n))."""
    axis = POINTS["kalman mismatched"]
    runs = simulate_pipeline(axis, 40_000, step=STEP, horizons=(0.5, 1.3), seed=SEED)
    s = axis.stationary()
    for tau, error in runs.future.items():
        w = np.array([1.0, tau])
        closed = float(w @ s @ w) + float(runs.schedule.motion_variance(STEP, tau))
        assert abs(np.var(error) - closed) <= 4 * closed * math.sqrt(2 / error.size)


def test_runs_are_a_pure_function_of_seed_and_key():
    axis = POINTS["difference + common"]
    a = simulate_pipeline(axis, 500, step=8, seed=3, key=(1, 0))
    b = simulate_pipeline(axis, 500, step=8, seed=3, key=(1, 0))
    c = simulate_pipeline(axis, 500, step=8, seed=3, key=(2, 0))
    assert np.array_equal(a.errors, b.errors) and np.array_equal(a.mirror, b.mirror)
    assert all(np.array_equal(a.future[t], b.future[t]) for t in a.future)
    assert not np.array_equal(a.errors, c.errors)


def test_refusals():
    with pytest.raises(ValueError, match="common error"):
        AxisPipeline("kalman", sigma_z=0.3, q=0.5, common_sigma=0.1, common_phi=0.5)
    with pytest.raises(ValueError, match="not one of"):
        AxisPipeline("particle")
    with pytest.raises(ValueError, match="window"):
        AxisPipeline("difference", sigma_z=0.3, window=0)
    with pytest.raises(ValueError, match="q"):
        AxisPipeline("kalman", sigma_z=0.3, q=0.0)
    with pytest.raises(ValueError, match="largest lag"):
        simulate_pipeline(POINTS["difference m=5"], 100, step=3)


def test_a_scene_axis_is_the_scene_files_pipeline():
    """The example scenes' reports as their files state them."""
    kalman = scene_axis_pipeline(load_scene("kalman-crossing"), 0, 0).describe()
    assert (kalman["reported_sigma_p"], kalman["reported_sigma_v"], kalman["hidden_rho"]) == (
        pytest.approx(0.166, abs=5e-4), pytest.approx(0.224, abs=5e-4),
        pytest.approx(0.67, abs=0.005),
    )  # fmt: skip
    mismatched = scene_axis_pipeline(load_scene("mismatched-crossing"), 0, 0).describe()
    assert mismatched["reported_sigma_p"] == pytest.approx(0.211, abs=5e-4)
    assert mismatched["reported_sigma_v"] == pytest.approx(0.399, abs=5e-4)
    assert mismatched["filter_sigma_p"] == pytest.approx(0.166, abs=5e-4)
    common = scene_axis_pipeline(load_scene("common-two-lanes"), 1, 0)
    assert (common.pipeline, common.common_sigma, common.common_phi) == ("difference", 0.2, 0.9)
    with pytest.raises(ValueError, match="regimes"):
        scene_axis_pipeline(load_scene("regimes-crossing"), 0, 0)
    with pytest.raises(ValueError, match="exact"):
        scene_axis_pipeline(load_scene("kalman-crossing"), 0, 1)
