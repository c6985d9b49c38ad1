"""The plane view of an obstacle's errors (`estimators.plane`) against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import ndtr, ndtri

from estimators.composition import correlated_sum_variance
from estimators.laws import GaussianErrorLaw
from estimators.plane import (
    covariance_rank,
    ellipse_points,
    ellipse_probability,
    ellipse_quantile,
    inside_ellipse,
    joint_covariance,
    lane_covariance,
    lane_region,
    position_covariance,
    to_world,
)
from estimators.predictions import EmpiricalPrediction, GaussianPrediction

N = 200_000


def within_4se(estimate: float, p: float, n: int = N) -> bool:
    return abs(estimate - p) <= 4.0 * math.sqrt(p * (1.0 - p) / n)


def test_quantiles_are_the_chi_square_closed_forms():
    """rank 2: -2 ln(1 - c); rank 1: z_{(1+c)/2}^2; rank 0: 0."""
    for level in (0.5, 0.9, 0.95, 0.99):
        assert ellipse_quantile(2, level) == pytest.approx(-2.0 * math.log(1.0 - level), 1e-12)
        z = float(ndtri(0.5 * (1.0 + level)))
        assert ellipse_quantile(1, level) == pytest.approx(z * z, 1e-12)
        assert ellipse_quantile(0, level) == 0.0
    for rank, level in ((3, 0.95), (-1, 0.95), (1, 0.0), (2, 1.0), (1, float("nan"))):
        with pytest.raises(ValueError):
            ellipse_quantile(rank, level)


def test_chi2_2_ellipse_on_one_axis_would_cover_98_56_percent():
    """Why the quantile follows the rank: the 2-dof radius on a 1D law covers 98.56%."""
    k2 = ellipse_quantile(2, 0.95)
    assert 2.0 * ndtr(math.sqrt(k2)) - 1.0 == pytest.approx(0.98562, abs=1e-5)
    assert 2.0 * ndtr(math.sqrt(ellipse_quantile(1, 0.95))) - 1.0 == pytest.approx(0.95, 1e-12)


def test_lane_covariance_is_diagonal_elementwise():
    c = lane_covariance(np.array([1.0, 2.0, 3.0]), 0.5)
    assert c.shape == (3, 2, 2)
    assert np.array_equal(c[1], [[2.0, 0.0], [0.0, 0.5]])
    assert lane_covariance(4.0, 1.0).shape == (2, 2)


def test_to_world_rotates():
    c = lane_covariance(4.0, 1.0)
    assert np.array_equal(to_world(c, (0.0, 1.0)), [[1.0, 0.0], [0.0, 4.0]])
    r = math.sqrt(0.5)
    assert np.allclose(to_world(c, (r, r)), [[2.5, 1.5], [1.5, 2.5]], atol=1e-15)
    batch = to_world(lane_covariance([4.0, 9.0], 1.0), np.array([[1.0, 0.0], [0.0, 1.0]]))
    assert np.array_equal(batch[1], [[1.0, 0.0], [0.0, 9.0]])


def test_joint_covariance_blocks_and_position_covariance():
    """(e_pa, e_va, e_pc, e_vc), two 2x2 blocks; A J A^T = the per-axis Eq. 3 variances, and
    the sample covariance of draws of the two axes' laws."""
    sp, sv, rho, h = (0.3, 0.15), (0.2, 0.1), (0.9, -0.4), 3.0
    j = joint_covariance(sp, sv, rho)
    assert j.shape == (4, 4)
    assert np.array_equal(j[:2, 2:], np.zeros((2, 2))) and np.array_equal(j[2:, :2], 0 * j[2:, :2])
    assert j[0, 1] == pytest.approx(0.9 * 0.3 * 0.2) and j[3, 3] == pytest.approx(0.01)
    pos = position_covariance(j, h)
    expected = [float(correlated_sum_variance(sp[a], sv[a], rho[a], h)) for a in (0, 1)]
    assert np.allclose(pos, lane_covariance(*expected), rtol=1e-12, atol=1e-15)
    rng = np.random.default_rng(3)
    draws = []
    for a in (0, 1):
        z = rng.standard_normal((2, N))
        draws.extend(GaussianErrorLaw(sp[a], sv[a], rho[a]).from_standard_normals(z[0], z[1]))
    assert np.allclose(np.cov(np.array(draws)), j, atol=4e-3)
    assert np.array_equal(joint_covariance(sp, sv, 0.5)[2, 3], 0.5 * 0.15 * 0.1)


def test_ellipse_points_are_on_the_level_set():
    """diag(4, 1): the first point is (2 sqrt k, 0), a quarter turn on (0, sqrt k); every
    point at Mahalanobis radius k; closed; rotated with the covariance."""
    k = ellipse_quantile(2, 0.95)
    pts = ellipse_points(np.array([1.0, -1.0]), lane_covariance(4.0, 1.0), 0.95, n=4)
    assert pts.shape == (5, 2)
    assert np.allclose(pts[0], [1.0 + 2.0 * math.sqrt(k), -1.0])
    assert np.allclose(pts[1], [1.0, -1.0 + math.sqrt(k)])
    assert np.array_equal(pts[-1], pts[0])
    r = math.sqrt(0.5)
    cov = to_world(lane_covariance(4.0, 1.0), (r, r))
    ring = ellipse_points(np.zeros(2), cov, 0.9, n=48)
    d2 = np.einsum("ni,ij,nj->n", ring, np.linalg.inv(cov), ring)
    assert np.allclose(d2, ellipse_quantile(2, 0.9))
    batch = ellipse_points(np.zeros((3, 2)), np.broadcast_to(cov, (3, 2, 2)), 0.9)
    assert batch.shape == (3, 49, 2)


def test_rank_one_ellipse_is_the_segment():
    """An exact across axis: the polyline runs along the lane to +-sqrt(k_1 var)."""
    k1 = ellipse_quantile(1, 0.95)
    cov = to_world(lane_covariance(4.0, 0.0), (0.6, 0.8))
    assert covariance_rank(cov) == 1
    pts = ellipse_points(np.zeros(2), cov, 0.95)
    across = pts[:, 0] * -0.8 + pts[:, 1] * 0.6
    along = pts[:, 0] * 0.6 + pts[:, 1] * 0.8
    assert np.allclose(across, 0.0, atol=1e-12)
    assert np.max(along) == pytest.approx(2.0 * math.sqrt(k1))
    assert np.min(along) == pytest.approx(-2.0 * math.sqrt(k1))
    assert covariance_rank(np.zeros((2, 2))) == 0
    assert np.array_equal(ellipse_points(np.ones(2), np.zeros((2, 2)), 0.5, n=3), np.ones((4, 2)))


@pytest.mark.parametrize("level", [0.5, 0.95])
def test_inside_ellipse_covers_the_level(level):
    """Monte Carlo coverage of a known, rotated, correlated Gaussian within 4 SE."""
    cov = to_world(lane_covariance(0.5, 0.02), (math.cos(1.0), math.sin(1.0)))
    x = np.random.default_rng(5).multivariate_normal(np.zeros(2), cov, N)
    assert within_4se(float(np.mean(inside_ellipse(x, cov, level))), level)


def test_inside_rank_one_is_the_interval_and_nothing_across():
    cov = to_world(lane_covariance(0.25, 0.0), (0.0, 1.0))
    z = np.random.default_rng(7).standard_normal(N)
    on_lane = np.stack([np.zeros(N), 0.5 * z], -1)
    inside = inside_ellipse(on_lane, cov, 0.95)
    assert within_4se(float(np.mean(inside)), 0.95)
    assert not within_4se(float(np.mean(inside)), 0.98562)
    assert not inside_ellipse(np.array([1e-3, 0.0]), cov, 0.95)
    assert inside_ellipse(np.array([0.0, 0.97]), cov, 0.95)
    assert not inside_ellipse(np.array([0.0, 0.99]), cov, 0.95)
    assert inside_ellipse(np.zeros(2), np.zeros((2, 2)), 0.95)
    assert not inside_ellipse(np.array([1e-9, 0.0]), np.zeros((2, 2)), 0.95)


def test_ellipse_probability_closed_forms():
    """The true covariance c times the interface's: P = 1 - exp(-k / (2 c)); rank 1:
    2 Phi(sqrt(k_1) s / t) - 1; an exact interface axis with a true spread: 0."""
    k = ellipse_quantile(2, 0.95)
    for c in (0.5, 1.0, 2.0):
        got = ellipse_probability((0.3, 0.05), (0.3 * c, 0.05 * c), 0.95)
        assert got == pytest.approx(1.0 - math.exp(-k / (2.0 * c)), abs=1e-10)
    got = ellipse_probability((0.3, 0.0), (0.2, 0.0), 0.95)
    assert got == pytest.approx(2.0 * ndtr(math.sqrt(ellipse_quantile(1, 0.95) * 1.5)) - 1.0)
    assert ellipse_probability((0.3, 0.0), (0.3, 0.01), 0.95) == 0.0
    assert ellipse_probability((0.0, 0.0), (0.0, 0.0), 0.95) == 1.0


def test_ellipse_probability_matches_monte_carlo():
    s2, t2 = (0.4, 0.05), (0.25, 0.09)
    p = ellipse_probability(s2, t2, 0.95)
    x = np.random.default_rng(11).standard_normal((N, 2)) * np.sqrt(t2)
    assert within_4se(float(np.mean(inside_ellipse(x, lane_covariance(*s2), 0.95))), p)


def test_lane_region_gaussian_is_the_ellipse_and_empirical_the_rectangle():
    """Gaussian laws: the ellipse of their variances; an empirical law: per-axis intervals
    at sqrt(level), whose product covers level for independent axes."""
    g = lane_region(GaussianPrediction(0.0, 0.4), GaussianPrediction(0.0, 0.05), 0.95)
    assert (g.kind, g.rank) == ("ellipse", 2)
    assert g.probability((0.4, 0.05)) == pytest.approx(0.95, abs=1e-10)
    one = lane_region(GaussianPrediction(0.0, 0.4), None, 0.95)
    assert (one.kind, one.rank) == ("ellipse", 1)
    assert one.probability((0.4, 0.0)) == pytest.approx(0.95, abs=1e-12)
    rng = np.random.default_rng(13)
    cal = [np.sort(rng.standard_normal(5000) * s) for s in (0.6, 0.2)]
    box = lane_region(EmpiricalPrediction(0.0, cal[0]), EmpiricalPrediction(0.0, cal[1]), 0.95)
    assert (box.kind, box.rank) == ("rectangle", 2)
    p = box.probability((0.36, 0.04))
    assert p == pytest.approx(0.95, abs=0.01)
    x = rng.standard_normal((N, 2)) * [0.6, 0.2]
    assert within_4se(float(np.mean(box.contains(x))), p)
    flat = lane_region(EmpiricalPrediction(0.0, cal[0]), None, 0.95)
    assert flat.rank == 1 and flat.half_widths[1] == 0.0
    assert flat.probability((0.36, 0.0)) == pytest.approx(0.95, abs=0.01)
