"""Exact continuous-time (swept) collision test between two boxes moving linearly in a step."""

from __future__ import annotations

import numpy as np


def _inside_interval(start, end, half_width):
    """Fractions s in [0, 1] where |start + (end - start) s| <= half_width, as (lo, hi).

    Empty intervals have lo > hi. Vectorised over arrays of equal shape.
    """
    a = np.asarray(start, dtype=float)
    b = np.asarray(end, dtype=float) - a
    moving = b != 0.0
    safe_b = np.where(moving, b, 1.0)
    with np.errstate(over="ignore"):  # a tiny displacement gives +-inf bounds: still correct
        s1 = (-half_width - a) / safe_b
        s2 = (half_width - a) / safe_b
    lo = np.where(moving, np.minimum(s1, s2), np.where(np.abs(a) <= half_width, 0.0, 1.0))
    hi = np.where(moving, np.maximum(s1, s2), np.where(np.abs(a) <= half_width, 1.0, 0.0))
    still_outside = ~moving & (np.abs(a) > half_width)
    lo = np.where(still_outside, 2.0, np.maximum(lo, 0.0))
    hi = np.where(still_outside, -1.0, np.minimum(hi, 1.0))
    return lo, hi


def swept_overlap(x_start, x_end, y_start, y_end, half_width: float) -> np.ndarray:
    """True where the relative position (x, y) lies in the collision box at some instant.

    The robot moves from x_start to x_end and the obstacle from y_start to y_end, each
    linearly during the step, so the relative position is linear in time; the test
    intersects the time intervals during which each axis is within `half_width`. It
    includes both ends of the step, so it is never below the discrete test at the end.
    """
    xlo, xhi = _inside_interval(x_start, x_end, half_width)
    ylo, yhi = _inside_interval(y_start, y_end, half_width)
    end_inside = (np.abs(np.asarray(x_end)) <= half_width) & (
        np.abs(np.asarray(y_end)) <= half_width
    )
    return (np.maximum(xlo, ylo) <= np.minimum(xhi, yhi)) | end_inside


def may_overlap_in_step(x_end, y_end, dx, dy, half_width: float):
    """Cheap necessary condition for `swept_overlap`: the step's end is within reach.

    A path that enters the box during a step ends within |dx| (|dy|) of it on each axis,
    so trials failing this test need no exact check.
    """
    return (np.abs(x_end) <= half_width + np.abs(dx)) & (np.abs(y_end) <= half_width + np.abs(dy))


# A curvature |b| <= _NEGLIGIBLE (|start| + |end| + w) moves the path off its chord by at
# most |b| / 8 <= 2^-53 of that sum, less than the rounding of the positions themselves:
# such an axis is decided on the chord (the linear test), and the quadratic formula only
# ever sees leading coefficients of at least ~2^-52 of the (normalised) others.
_NEGLIGIBLE = 2.0**-50


def _roots(A, B, K, disc):
    """Both real roots (lo, hi) of A s^2 + B s + K = 0, given disc = B^2 - 4 A K >= 0, A > 0.

    The stable form: q = -(B + sign(B) sqrt(disc)) / 2, roots q / A and K / q (q = 0 only
    for a double root at 0).
    """
    sq = np.sqrt(np.maximum(disc, 0.0))
    q = -0.5 * (B + np.copysign(sq, B))
    nonzero = q != 0.0
    r1 = q / A
    r2 = np.where(nonzero, K / np.where(nonzero, q, 1.0), 0.0)
    return np.minimum(r1, r2), np.maximum(r1, r2)


def _quadratic_inside_intervals(start, end, b, half_width):
    """The s in [0, 1] where |f(s)| <= half_width, f(s) = start + s (end - start) + s (s - 1) / 2 b.

    Returns (lo1, hi1, lo2, hi2, linear): the set is [lo1, hi1] U [lo2, hi2] (an empty
    interval has lo > hi); `linear` marks the elements whose curvature is negligible, for
    which [lo1, hi1] is `_inside_interval` of the chord and the second interval is empty.
    """
    c, e, b = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (start, end, b)))
    w = float(half_width)
    if not b.any():  # a straight axis (a lane along it, or at rest across): its chord
        lo, hi = _inside_interval(start, end, w)
        never = np.full(c.shape, 2.0), np.full(c.shape, -1.0)
        return lo, hi, *never, np.ones(c.shape, dtype=bool)
    linear = np.abs(b) <= _NEGLIGIBLE * (np.abs(c) + np.abs(e) + w)
    # Scale by a power of two (exact) so every coefficient is below 1 in magnitude: no
    # overflow in B^2 - 4 A K, and the roots are at most ~2^54 (A is not negligible).
    _, exponent = np.frexp(np.abs(c) + np.abs(e) + np.abs(b) + w)
    c, e, b = (np.ldexp(v, -exponent) for v in (c, e, b))
    wn = np.ldexp(w, -exponent)
    A = 0.5 * b
    B = (e - c) - A  # f(s) = A s^2 + B s + c
    # |f| <= w is symmetric in f: flip the sign so that A > 0 (the parabola opens upwards).
    flip = A < 0.0
    A, B, C = (np.where(flip, -v, v) for v in (A, B, c))
    A = np.where(linear, 1.0, A)  # placeholders on the linear elements (results unused)
    B = np.where(linear, 0.0, B)
    C = np.where(linear, 0.0, C)
    # f <= w on [u1, u2] (empty if f > w throughout); f >= -w except on the open hole
    # (l1, l2) (none if f > -w throughout), and u1 <= l1 <= l2 <= u2.
    K_upper, K_lower = C - wn, C + wn
    disc_upper = B * B - 4.0 * A * K_upper
    disc_lower = B * B - 4.0 * A * K_lower  # <= disc_upper (rounding is monotone)
    u1, u2 = _roots(A, B, K_upper, disc_upper)
    l1, l2 = _roots(A, B, K_lower, disc_lower)
    reaches, hole = disc_upper >= 0.0, disc_lower >= 0.0
    lo1 = np.where(reaches, u1, 2.0)
    hi1 = np.where(reaches, np.where(hole, l1, u2), -1.0)
    lo2 = np.where(reaches & hole, l2, 2.0)
    hi2 = np.where(reaches & hole, u2, -1.0)
    if not linear.any():
        lo1, hi1 = np.maximum(lo1, 0.0), np.minimum(hi1, 1.0)
        return lo1, hi1, np.maximum(lo2, 0.0), np.minimum(hi2, 1.0), linear
    lin_lo, lin_hi = _inside_interval(start, end, w)
    lo1 = np.where(linear, lin_lo, np.maximum(lo1, 0.0))
    hi1 = np.where(linear, lin_hi, np.minimum(hi1, 1.0))
    lo2 = np.where(linear, 2.0, np.maximum(lo2, 0.0))
    hi2 = np.where(linear, -1.0, np.minimum(hi2, 1.0))
    return lo1, hi1, lo2, hi2, linear


def swept_overlap_quadratic(
    x_start, x_end, y_start, y_end, bx, by, half_width: float
) -> np.ndarray:
    """True where the relative position on the quadratic path lies in the box at some s in [0, 1].

    Within the step the relative position (obstacle minus robot, x along the route, y across)
    is r(s) = r0 + s (r1 - r0) + s (s - 1) / 2 b for s = t / dt in [0, 1]: r0 = (x_start,
    y_start) and r1 = (x_end, y_end) are the step's discrete positions and b = (bx, by) the
    relative acceleration times dt^2 (an obstacle with constant acceleration within the
    step, a robot moving linearly). The box is symmetric, so an axis may be given with the
    opposite sign (e.g. the robot's x), provided its start, end and b all flip together.

    Exact: on each axis {s : |r(s)| <= w} is at most two closed intervals (a root pair for
    r = w, minus the open gap between the roots for r = -w), and the path collides iff an
    x-interval meets a y-interval. An axis whose curvature is negligible next to its
    positions (b == 0 in particular) is decided on its chord, as `swept_overlap` does; where
    both axes are, the result is `swept_overlap`'s, bit for bit. Both ends of the step are
    included, so the test is never below the discrete test at s = 0 or s = 1. Arrays
    broadcast; only paths within rounding of the box's boundary can be decided either way.
    """
    x_start, x_end, y_start, y_end, bx, by = np.broadcast_arrays(
        *(np.asarray(v, dtype=float) for v in (x_start, x_end, y_start, y_end, bx, by))
    )
    w = float(half_width)
    x_lo1, x_hi1, x_lo2, x_hi2, x_linear = _quadratic_inside_intervals(x_start, x_end, bx, w)
    y_lo1, y_hi1, y_lo2, y_hi2, y_linear = _quadratic_inside_intervals(y_start, y_end, by, w)
    meet = np.zeros(x_start.shape, dtype=bool)
    for x_lo, x_hi in ((x_lo1, x_hi1), (x_lo2, x_hi2)):
        for y_lo, y_hi in ((y_lo1, y_hi1), (y_lo2, y_hi2)):
            meet |= np.maximum(x_lo, y_lo) <= np.minimum(x_hi, y_hi)
    start_inside = (np.abs(x_start) <= w) & (np.abs(y_start) <= w)
    end_inside = (np.abs(x_end) <= w) & (np.abs(y_end) <= w)
    quadratic = meet | start_inside | end_inside
    straight = x_linear & y_linear
    if not straight.any():
        return quadratic
    linear = swept_overlap(x_start, x_end, y_start, y_end, w)
    return np.where(straight, linear, quadratic)


def may_overlap_in_step_quadratic(x_end, y_end, dx, dy, bx, by, half_width: float) -> np.ndarray:
    """Cheap necessary condition: a quadratic path strays from its chord by at most |b|/8 per axis.

    r(s) - r1 = -(1 - s) d + s (s - 1) / 2 b with d = r1 - r0, so each axis stays within
    |d| + |b| / 8 of the step's end: trials failing this need no exact check. With b = 0 it
    is `may_overlap_in_step`, bit for bit.
    """
    return (np.abs(x_end) <= half_width + np.abs(dx) + 0.125 * np.abs(bx)) & (
        np.abs(y_end) <= half_width + np.abs(dy) + 0.125 * np.abs(by)
    )
