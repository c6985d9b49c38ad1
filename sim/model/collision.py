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
