"""The exact swept test of a relative position on a quadratic path within a step.

r(s) = r0 + s (r1 - r0) + s (s - 1) / 2 b for s in [0, 1] (an obstacle with constant
acceleration within the step, b = a_rel dt^2); a collision is |x| <= w and |y| <= w at some
s. `swept_overlap_quadratic` decides it from the roots of r = +-w; here it is checked
against dense sampling of the path, against the linear test when b = 0, and on paths built
so that curvature alone decides the answer.
"""

import functools
import itertools

import numpy as np
import pytest

from sim.model.collision import (
    may_overlap_in_step,
    may_overlap_in_step_quadratic,
    swept_overlap,
    swept_overlap_quadratic,
)

N_CASES = 100_000
N_DENSE = 20_001  # sampled instants per step (spacing 5e-5)
COARSE_EVERY = 200  # every 200th dense instant: a coarse grid of 101 instants, spacing 0.01
S_DENSE = np.linspace(0.0, 1.0, N_DENSE)
S_COARSE = S_DENSE[::COARSE_EVERY]
HALF_WIDTHS = (0.05, 0.1, 0.2, 0.3, 0.45, 0.6)
GRAZE = 1e-6  # [m] disagreements with sampling are allowed only this close to the boundary
ROWS_PER_CHUNK = 400  # rows x instants per evaluation: 8e6 floats at most

W = 0.3
EPS = float(np.spacing(W))
NEAR_BOUNDARY = [-0.6, -W - EPS, -W, -W + EPS, 0.0, W - EPS, W, W + EPS, 0.6]


# ----------------------------------------------------------------------------- sampling


def path(start, end, b, s):
    """Positions on an axis at the instants s, one row per case: (rows, len(s))."""
    start, end, b = (np.asarray(v, dtype=float)[:, None] for v in (start, end, b))
    return start + s * (end - start) + (s * (s - 1.0) / 2.0) * b


def gap(case, s):
    """max(|x|, |y|) - w at the instants s: <= 0 inside the box. (rows, len(s))."""
    x0, x1, y0, y1, bx, by, w = case
    x, y = path(x0, x1, bx, s), path(y0, y1, by, s)
    return np.maximum(np.abs(x), np.abs(y)) - np.asarray(w)[:, None]


def min_gap(case, s):
    """The sampled minimum of `gap` over the instants s, per case, evaluated in chunks."""
    n = len(case[0])
    out = np.empty(n)
    for lo in range(0, n, ROWS_PER_CHUNK):
        rows = slice(lo, lo + ROWS_PER_CHUNK)
        out[rows] = gap([v[rows] for v in case], s).min(axis=1)
    return out


def speed_bound(case):
    """A Lipschitz constant of `gap` in s: |r'(s)| = |d + (s - 1/2) b| <= |d| + |b| / 2."""
    x0, x1, y0, y1, bx, by, _ = case
    return np.maximum(np.abs(x1 - x0) + np.abs(bx) / 2, np.abs(y1 - y0) + np.abs(by) / 2)


def select(case, rows):
    return [v[rows] for v in case]


@functools.cache
def random_cases():
    """100k random steps, their exact answer and their answer sampled at 20,001 instants.

    Returns (case, exact, sampled): case = (x0, x1, y0, y1, bx, by, w) arrays. The sampled
    answer is that of the 20,001-instant grid without evaluating it everywhere: a case with
    a coarse instant (every 200th) inside collides on the dense grid too, and one whose
    coarse minimum gap exceeds L h / 2 (L bounds |d gap / ds|, h = 0.01) cannot enter the box
    between coarse instants at all; only the rest are sampled densely.
    """
    rng = np.random.default_rng(20240607)
    n = N_CASES
    x0, x1, y0, y1 = rng.uniform(-1.5, 1.5, (4, n))
    w = rng.choice(HALF_WIDTHS, n)

    def curvature():
        b = rng.uniform(-6.0, 6.0, n)
        tiny = rng.random(n) < 0.1  # near-linear: |b| from 1e-20 to 1e-8
        b = np.where(tiny, b * 10.0 ** rng.uniform(-20.0, -8.0, n), b)
        return np.where(rng.random(n) < 0.05, 0.0, b)  # some axes exactly linear

    bx, by = curvature(), curvature()
    case = (x0, x1, y0, y1, bx, by, w)
    exact = np.zeros(n, dtype=bool)
    for half_width in HALF_WIDTHS:  # the half-width is a scalar: one call per value
        rows = w == half_width
        exact[rows] = swept_overlap_quadratic(*select(case[:6], rows), half_width)
    coarse = min_gap(case, S_COARSE)
    margin = speed_bound(case) * (S_COARSE[1] - S_COARSE[0]) / 2 + 1e-12
    sampled = coarse <= 0.0
    undecided = ~sampled & (coarse <= margin)
    sampled[undecided] = min_gap(select(case, undecided), S_DENSE) <= 0.0
    return case, exact, sampled


def refined_min_gap(case):
    """The minimum gap of one case, sampled 1,000 times finer wherever it may enter the box.

    A dense cell [s_i, s_i+1] can only hold an instant inside the box if min(gap_i, gap_i+1)
    <= L h / 2; those cells are resampled at 1,001 instants (spacing 5e-8, sampling error
    <= L 2.5e-8, under 2e-7 m here).
    """
    g = gap(case, S_DENSE)[0]
    h = S_DENSE[1] - S_DENSE[0]
    cells = np.flatnonzero(np.minimum(g[:-1], g[1:]) <= speed_bound(case)[0] * h / 2 + 1e-12)
    fine = (S_DENSE[cells][:, None] + h * np.linspace(0.0, 1.0, 1001)).ravel()
    return min(g.min(), gap(case, fine).min()) if len(cells) else g.min()


# ----------------------------------------------------------------------------- exactness


def test_agrees_with_dense_sampling_except_where_the_path_grazes_the_box():
    """On 100k random steps the exact test agrees with 20,001 sampled instants, except on a
    few paths that clip the box between two instants; sampled 1,000 times finer there, those
    agree too, or else come within 1e-6 m of the box's boundary (a graze)."""
    case, exact, sampled = random_cases()
    linear = swept_overlap(*case[:4], case[6])  # the linear test broadcasts its half-width
    # The random steps exercise curvature: it both adds and removes collisions.
    assert (exact & ~linear).sum() > 2000 and (~exact & linear).sum() > 2000
    assert 20_000 < exact.sum() < 80_000
    disagree = np.flatnonzero(exact != sampled)
    assert len(disagree) <= 20, f"{len(disagree)} disagreements"
    for i in disagree:
        one = select(case, [i])
        g = refined_min_gap(one)
        if (g <= 0.0) != exact[i]:
            assert abs(g) < GRAZE, (i, [float(v[0]) for v in one], bool(exact[i]), g)


def test_near_linear_curvature_is_decided_on_the_chord_continuously():
    """|b| tiny next to the positions: the same answer as the linear test away from ties,
    and no blow-up from the vanishing leading coefficient (no warnings, no NaN)."""
    rng = np.random.default_rng(1)
    x0, x1, y0, y1 = rng.uniform(-1.5, 1.5, (4, 50_000))
    linear = swept_overlap(x0, x1, y0, y1, W)
    case = (x0, x1, y0, y1, np.zeros_like(x0), np.zeros_like(x0), np.full_like(x0, W))
    clear = np.abs(min_gap(case, S_COARSE)) > 1e-6  # the chord's test is not a tie
    with np.errstate(divide="raise", over="raise", invalid="raise"):
        for scale in (1e-300, 1e-17, 1e-15, 1e-13, 1e-10, 1e-7):
            bx, by = scale * rng.uniform(-1, 1, (2, len(x0)))
            flags = swept_overlap_quadratic(x0, x1, y0, y1, bx, by, W)
            assert np.array_equal(flags[clear], linear[clear]), scale


def test_power_of_two_scaling_changes_no_answer():
    """The test normalises by powers of two, so scaling every length by 2^k (positions, b
    and w) changes no answer, even at scales where B^2 - 4AC would overflow or underflow."""
    case, _, _ = random_cases()
    x0, x1, y0, y1, bx, by = select(case[:6], slice(0, 20_000))
    with np.errstate(divide="raise", over="raise", invalid="raise"):
        for k in (-900, -300, -40, 40, 300, 900):
            scaled = [np.ldexp(v, k) for v in (x0, x1, y0, y1, bx, by)]
            for half_width in (0.05, 0.3, 0.6):
                base = swept_overlap_quadratic(x0, x1, y0, y1, bx, by, half_width)
                flags = swept_overlap_quadratic(*scaled, np.ldexp(half_width, k))
                assert np.array_equal(flags, base), (k, half_width)


# ----------------------------------------------------------------------------- b = 0


def test_zero_curvature_is_the_linear_test_bit_for_bit():
    """b = 0 on both axes (also -0.0): exactly `swept_overlap`, on random paths and on every
    path between points within an ulp of the box's boundary (the linear test's ties)."""
    rng = np.random.default_rng(2)
    x0, x1, y0, y1 = rng.uniform(-1.5, 1.5, (4, 100_000))
    boundary = np.array(list(itertools.product(NEAR_BOUNDARY, repeat=4))).T
    for paths in ((x0, x1, y0, y1), tuple(boundary)):
        expected = swept_overlap(*paths, W)
        for zero in (0.0, -0.0):
            b = np.full_like(paths[0], zero)
            assert np.array_equal(swept_overlap_quadratic(*paths, b, b, W), expected)


def test_an_axis_without_curvature_is_decided_on_its_chord():
    """bx = 0 while y curves but stays inside the box throughout: the answer is the x chord's,
    bit for bit, including the ties at the boundary."""
    paths = np.array(list(itertools.product(NEAR_BOUNDARY, repeat=2))).T
    x0, x1 = paths
    y = np.full_like(x0, 0.1)
    by = np.full_like(x0, 0.8)  # y(1/2) = 0.1 - 0.1 = 0: inside throughout
    flags = swept_overlap_quadratic(x0, x1, y, y, np.zeros_like(x0), by, W)
    assert np.array_equal(flags, swept_overlap(x0, x1, y, y, W))


def test_zero_curvature_bound_is_the_linear_bound_bit_for_bit():
    rng = np.random.default_rng(3)
    x1, y1, dx, dy = rng.uniform(-1.5, 1.5, (4, 100_000))
    zero = np.zeros_like(x1)
    assert np.array_equal(
        may_overlap_in_step_quadratic(x1, y1, dx, dy, zero, zero, W),
        may_overlap_in_step(x1, y1, dx, dy, W),
    )


# ----------------------------------------------------------------------------- endpoints


def test_never_below_the_discrete_test_at_either_end():
    """Ends on, within an ulp of, or just off the boundary, with random curvature: a start
    or end inside the box is always a swept collision."""
    rng = np.random.default_rng(4)
    ends = np.array(list(itertools.product(NEAR_BOUNDARY, repeat=4))).T
    x0, x1, y0, y1 = ends
    for _ in range(5):
        bx, by = rng.uniform(-3, 3, (2, len(x0)))
        flags = swept_overlap_quadratic(x0, x1, y0, y1, bx, by, W)
        start = (np.abs(x0) <= W) & (np.abs(y0) <= W)
        end = (np.abs(x1) <= W) & (np.abs(y1) <= W)
        assert flags[start | end].all()


# ----------------------------------------------------------------------------- curvature


def symmetric_dips(n, rng):
    """Paths that cross the box's line at x = 0 in mid-step at |y| = Y > w on both ends, and
    bow towards it: y(1/2) = Y - by / 8 = depth, inside the box for |depth| <= w."""
    X = rng.uniform(0.4, 2.0, n)  # x: -X -> X, x(1/2) = 0
    Y = rng.uniform(W + 0.01, 2.0, n) * rng.choice([-1.0, 1.0], n)
    depth = rng.uniform(-W, W, n)
    by = 8.0 * (Y - depth)
    return -X, X, Y, Y, np.zeros(n), by


def test_a_dip_into_the_box_in_mid_step_is_caught():
    """Outside at both ends, a chord that misses, and a path bowed into the box in mid-step:
    a collision the linear test misses. Also with the axes swapped and the x axis curved."""
    x0, x1, y0, y1, bx, by = symmetric_dips(10_000, np.random.default_rng(5))
    assert not swept_overlap(x0, x1, y0, y1, W).any()
    assert swept_overlap_quadratic(x0, x1, y0, y1, bx, by, W).all()
    assert swept_overlap_quadratic(y0, y1, x0, x1, by, bx, W).all()
    # The same dip with the route axis curving too (x(1/2) within the box).
    bend = np.random.default_rng(6).uniform(-8 * W, 8 * W, len(x0))
    assert swept_overlap_quadratic(x0, x1, y0, y1, bend, by, W).all()


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_dip_is_decided_exactly_at_its_depth(sign):
    """y(1/2) = w -+ 1e-9: in the box by 1 nm, or missing it by 1 nm; and a curvature
    of only 16 delta (far below the positions, but not negligible) carrying a path from
    just outside the box (Y = w + delta) to just inside it."""
    Y = sign * 0.8
    for delta, hit in ((-1e-9, True), (1e-9, False), (0.0, True)):
        by = 8.0 * (Y - sign * (W + delta))
        assert bool(swept_overlap_quadratic(-1.0, 1.0, Y, Y, 0.0, by, W)) is hit, delta
    for delta in (1e-3, 1e-6, 1e-9, 1e-12):
        Y = sign * (W + delta)
        by = 8.0 * (Y - sign * (W - delta))  # y(1/2) = w - delta
        assert not bool(swept_overlap(-1.0, 1.0, Y, Y, W))
        assert bool(swept_overlap_quadratic(-1.0, 1.0, Y, Y, 0.0, by, W)), delta
        assert not bool(swept_overlap_quadratic(-1.0, 1.0, Y, Y, 0.0, -by, W)), delta


def test_curvature_can_carry_the_path_around_the_box():
    """x -1 -> 1 at y = 0 tunnels through the box on its chord, but a path bowed by
    by = 8 (w + 0.1) is at |y| >= (1 - w^2)(w + 0.1) > w while |x| <= w: no collision."""
    by = 8.0 * (W + 0.1)
    assert (1 - W**2) * (W + 0.1) > W
    assert bool(swept_overlap(-1.0, 1.0, 0.0, 0.0, W))
    assert not bool(swept_overlap_quadratic(-1.0, 1.0, 0.0, 0.0, 0.0, by, W))


@pytest.mark.parametrize(
    ("y0", "y1", "hit"),
    [
        (-1.0, 1.0, False),  # y inside for s in [0.35, 0.65]: in x's gap
        (-0.5, 2.5, True),  # y inside for s in [0.067, 0.267]: x's first interval
        (-2.5, 0.5, True),  # y inside for s in [0.733, 0.933]: x's second interval
        (0.31, 0.31, False),  # y never inside
    ],
)
def test_both_intervals_of_an_axis_and_the_gap_between_them(y0, y1, hit):
    """x(s) = 0.5 - 4 s (1 - s) (x0 = x1 = 0.5, bx = 8) passes through the box and beyond:
    |x| <= 0.3 for s in [0.053, 0.276] and [0.724, 0.947] only, outside at both ends."""
    assert bool(swept_overlap_quadratic(0.5, 0.5, y0, y1, 8.0, 0.0, W)) is hit
    assert bool(swept_overlap_quadratic(-0.5, -0.5, y0, y1, -8.0, 0.0, W)) is hit  # mirrored
    assert bool(swept_overlap_quadratic(y0, y1, 0.5, 0.5, 0.0, 8.0, W)) is hit  # axes swapped


# x(s) = 0.5 - 4 s (1 - s): |x| <= w on [u1, l1] and [l2, u2], the roots of x = w and x = -w.
U1, U2 = (1 - np.sqrt(0.8)) / 2, (1 + np.sqrt(0.8)) / 2
L1, L2 = (1 - np.sqrt(0.2)) / 2, (1 + np.sqrt(0.2)) / 2


@pytest.mark.parametrize("delta", [1e-9, -1e-9])
@pytest.mark.parametrize(("edge", "opens"), [(U1, True), (L1, False), (L2, True), (U2, False)])
def test_each_edge_of_the_two_intervals_is_exact(edge, opens, delta):
    """y is inside for a window of 0.15 in s that ends (starts) 1e-9 after (before) an
    interval of x opens (closes): a hit; 1e-9 short of it: a miss."""
    a = edge + delta - 0.15 if opens else edge - delta  # y inside for s in [a, a + 0.15]
    y0, y1 = W + 4 * a, W + 4 * a - 4  # y(s) = w - 4 (s - a)
    hit = delta > 0
    assert bool(swept_overlap_quadratic(0.5, 0.5, y0, y1, 8.0, 0.0, W)) is hit
    assert bool(swept_overlap_quadratic(-0.5, -0.5, -y0, -y1, -8.0, 0.0, W)) is hit


# ----------------------------------------------------------------------------- bound, API


def test_the_bound_holds_for_every_sampled_colliding_path():
    """A path with any sampled instant inside the box passes may_overlap_in_step_quadratic;
    so does every path the exact test says collides; and the bound is not vacuous."""
    case, exact, sampled = random_cases()
    x0, x1, y0, y1, bx, by, w = case
    near = may_overlap_in_step_quadratic(x1, y1, x1 - x0, y1 - y0, bx, by, w)
    assert near[sampled].all()
    assert near[exact].all()
    assert (~near).sum() > 10_000


def test_a_path_strays_from_its_end_by_at_most_the_chord_and_an_eighth_of_b():
    """Sampled: |r(s) - r1| <= |r1 - r0| + |b| / 8 on each axis, attained with r0 = r1."""
    rng = np.random.default_rng(7)
    x0, x1 = rng.uniform(-1.5, 1.5, (2, 2000))
    bx = rng.uniform(-6, 6, 2000)
    x0[:500] = x1[:500]
    deviation = np.abs(path(x0, x1, bx, S_DENSE) - x1[:, None]).max(axis=1)
    bound = np.abs(x1 - x0) + np.abs(bx) / 8
    assert (deviation <= bound + 1e-12).all()
    assert np.allclose(deviation[:500], bound[:500], rtol=0, atol=1e-12)


def test_vectorised_and_broadcasting():
    """Arrays in, one flag per element out, equal to the scalar calls; arguments broadcast."""
    rng = np.random.default_rng(8)
    x0, x1, y0, y1 = rng.uniform(-1, 1, (4, 300))
    bx, by = rng.uniform(-4, 4, (2, 300))
    flags = swept_overlap_quadratic(x0, x1, y0, y1, bx, by, W)
    assert flags.shape == (300,) and flags.dtype == bool
    scalar = [
        bool(swept_overlap_quadratic(*v, W)) for v in zip(x0, x1, y0, y1, bx, by, strict=True)
    ]
    assert flags.tolist() == scalar
    grid = swept_overlap_quadratic(x0[:, None], x1[:, None], y0[:, None], y1[:, None], bx, 0.0, W)
    assert grid.shape == (300, 300)
    assert np.array_equal(
        grid[np.arange(300), np.arange(300)], swept_overlap_quadratic(x0, x1, y0, y1, bx, 0.0, W)
    )
