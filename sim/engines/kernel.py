"""The step rule compiled with numba: many trials of one block, many conditions, many steps.

`advance_block` is the batch engine's loop (`sim.engines.step.run_trials` on an
`ArrayPhysics`) written out per trial for the Gaussian error law, AR(1) errors in time and
the rule's `GoTable` (`sim.engines.gotable`). It performs the same IEEE operations, in
the same order, on the same float64 values as the NumPy path: the law's map of the normals,
the predicted mean, the moves, the discrete and swept contact tests (`sim.model.collision`),
so every outcome is equal bit for bit (numba compiles without fast-math, so no operation is
fused or reordered). Risks are never recomputed here: the table decides, and a step it does
not decide (a Gaussian risk within 2e-12 of alpha, or a non-finite mean) marks the trial
UNDECIDED, to be run again from its start by the NumPy path.

The kernel is compiled on first use for one signature and cached on disk next to this file
(or in numba's user-wide cache directory); when no cache directory is writable it is
compiled in memory, every time a process first needs it (a few seconds). A cache file that
cannot be read is removed and the kernel compiled again, with one line on stderr
(`sim.engines.jitcache`).
"""

from __future__ import annotations

import math

import numba

from sim.engines import jitcache

RUNNING, DONE, UNDECIDED = 0, 1, 2  # trial status
_OPTIONS = dict(nogil=True, error_model="numpy")  # no Python checks on a float division
GAUSSIAN = 0  # sim.engines.gotable.GAUSSIAN; any other kind is the empirical law

_SIGNATURE = (
    "int64("
    "float64[:, :, ::1], int64, int64, int64,"  # z, j0, k0, k1
    "float64[::1], boolean[::1],"  # robot_x, reached
    "int64[::1], boolean[:, ::1], float64[:, ::1], float64[:, ::1], float64[:, ::1],"
    "int64[::1], int64[:, ::1], float64[:, :, ::1],"  # error_index, error_row, errors
    "float64[::1], float64,"  # alpha, radius
    "float64[::1], float64[::1], float64[::1], float64[::1], float64, float64,"  # law, time
    "float64, float64,"  # half_width, reach_x
    "float64[::1], float64[::1],"  # v, dy
    "float64[:, ::1], int64[:, ::1], int64[:, ::1], int8[:, ::1],"  # y, moves, stops, status
    "boolean[:, ::1], boolean[:, ::1], int64[:, ::1], int64[:, ::1], float64[:, :, ::1])"
)


@numba.njit(**_OPTIONS)
def _count_at_most(e, value):
    """np.searchsorted(e, value, "right"): how many of the sorted e are <= value."""
    lo, hi = 0, e.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if e[mid] <= value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@numba.njit(**_OPTIONS)
def _count_below(e, value):
    """np.searchsorted(e, value, "left"): how many of the sorted e are < value."""
    lo, hi = 0, e.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if e[mid] < value:
            lo = mid + 1
        else:
            hi = mid
    return lo


@numba.njit(**_OPTIONS)
def _inside_interval(start, end, w):
    """`sim.model.collision._inside_interval` for one axis of one trial: (lo, hi)."""
    b = end - start
    if b != 0.0:
        s1 = (-w - start) / b
        s2 = (w - start) / b
        lo = s1 if s1 <= s2 else s2
        hi = s2 if s1 <= s2 else s1
        return (lo if lo > 0.0 else 0.0), (hi if hi < 1.0 else 1.0)
    if abs(start) <= w:
        return 0.0, 1.0
    return 2.0, -1.0


@numba.njit(**_OPTIONS)
def _swept_overlap(x0, x1, y0, y1, w):
    """`sim.model.collision.swept_overlap` for one trial."""
    xlo, xhi = _inside_interval(x0, x1, w)
    ylo, yhi = _inside_interval(y0, y1, w)
    lo = xlo if xlo >= ylo else ylo
    hi = xhi if xhi <= yhi else yhi
    return lo <= hi or (abs(x1) <= w and abs(y1) <= w)


def _advance_block(
    z, j0, k0, k1,
    robot_x, reached,
    kind, commit, tau, stop_below, go_above,
    error_index, error_row, errors,
    alpha, radius,
    sigma_p, sigma_v, rho, rho_c, phi, phi_c,
    half_width, reach_x,
    v, dy,
    y, moves, stops, status,
    collided, swept, first, steps, latent,
):  # fmt: skip
    """Advance every running trial of every condition through steps [k0, k1).

    Trial i of the state arrays is trial j0 + i of the block whose normals are z
    (steps, 2, TRIAL_BLOCK). Row c of the tables and of the state is condition c.
    Returns how many (condition, trial) pairs are still running after step k1 - 1.
    """
    w = half_width
    n = y.shape[1]
    running = 0
    for c in range(y.shape[0]):
        gaussian = kind[c] == GAUSSIAN
        table = errors[error_index[c]]
        n_errors = table.shape[1]
        for i in range(n):
            if status[c, i] != RUNNING:
                continue
            j = j0 + i
            yy, m, st = y[c, i], moves[c, i], stops[c, i]
            hit_any, swept_any, first_hit = collided[c, i], swept[c, i], first[c, i]
            l1, l2 = latent[c, 0, i], latent[c, 1, i]
            vv, d = v[i], dy[i]
            reach_y = w + abs(d)
            outcome = RUNNING
            for k in range(k0, k1):
                # 1. sense: this step's errors (AR(1) in time when phi > 0)
                if k == 0 or phi == 0.0:
                    l1, l2 = z[k, 0, j], z[k, 1, j]
                else:
                    l1 = phi * l1 + phi_c * z[k, 0, j]
                    l2 = phi * l2 + phi_c * z[k, 1, j]
                e_p = sigma_p[c] * l1
                e_v = sigma_v[c] * (rho[c] * l1 + rho_c[c] * l2)
                y_hat = yy + e_p
                v_hat = vv + e_v
                # 2-5. plan: the controller's table decides go or stop
                if commit[c, m]:
                    go = True
                else:
                    mu = y_hat + tau[c, m] * v_hat
                    if gaussian:
                        a = abs(mu)
                        if a > go_above[c, m] and a < math.inf:
                            go = True
                        elif a < stop_below[c, m]:
                            go = False
                        else:
                            outcome = UNDECIDED
                            break
                    else:
                        if not math.isfinite(mu):
                            outcome = UNDECIDED
                            break
                        e = table[error_row[c, m]]
                        inside = _count_at_most(e, mu + radius) - _count_below(e, mu - radius)
                        go = inside / n_errors < alpha[c]
                # 6. move, then discrete and swept contact
                m_after = m + 1 if go else m
                x, x_after = robot_x[m], robot_x[m_after]
                y_after = yy + d
                if not go:
                    st += 1
                if abs(x_after) <= w and abs(y_after) <= w:
                    if not hit_any:
                        first_hit = k
                    hit_any = True
                near = abs(x_after) <= reach_x and abs(y_after) <= reach_y
                if near and _swept_overlap(x, x_after, yy, y_after, w):
                    swept_any = True
                yy, m = y_after, m_after
                # 7. the goal ends the trial
                if reached[m]:
                    outcome = DONE
                    steps[c, i] = k + 1
                    break
            y[c, i], moves[c, i], stops[c, i] = yy, m, st
            collided[c, i], swept[c, i], first[c, i] = hit_any, swept_any, first_hit
            latent[c, 0, i], latent[c, 1, i] = l1, l2
            status[c, i] = outcome
            if outcome == RUNNING:
                running += 1
    return running


def compile_cached(function, signature: str):
    """`function` compiled by numba for `signature` with the kernel's options, cached on disk
    when numba finds a writable cache directory, else compiled in memory; a cache that
    cannot be read is rebuilt (`sim.engines.jitcache.compile_cached`)."""
    return jitcache.compile_cached(function, signature, **_OPTIONS)


advance_block = compile_cached(_advance_block, _SIGNATURE)
