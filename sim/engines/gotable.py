"""The go/stop rule tabulated over robot positions, for engines that decide many steps at once.

For an interface whose predictive law at the crossing depends on the state only through the
robot's position (tau = max(0, -x) / speed), the planner's test q < alpha
(`planners.crossing.CrossingController.plan`) becomes, at each position, a test on the
predicted mean alone: `go_table` builds that table, and `GoTable.decide` is its NumPy form.
The compiled engine (`sim.engines.compiled`, `sim.engines.kernel`) takes its decisions from
it; `plan` stays the reference, and where the table does not decide, the risk is computed
as `plan` computes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimators.interfaces import Conformal, Interface
from estimators.predictions import GaussianPrediction
from planners.crossing import CrossingController, time_to_crossing

# A bound on |computed q - exact q| for a Gaussian risk (two ndtr and a subtraction carry a
# few 1e-16 of absolute error); decisions whose risk lies within twice this of alpha are
# never taken from the table [probability].
RISK_ROUNDING = 1e-12

GAUSSIAN, EMPIRICAL = 0, 1  # GoTable.kind


@dataclass(frozen=True)
class GoTable:
    """The go/stop rule of one controller and interface, tabulated over robot positions.

    Row i holds position robot_x[i]. The rule is go = commit or q < alpha, and:

    - Gaussian law N(mu, s^2) with s = s(tau): the exact risk q(mu) is symmetric and
      non-increasing in |mu|, and the computed risk is within `RISK_ROUNDING` (E) of it.
      If the computed risk at mu = stop_below is at least alpha + 2E, every |mu| below
      it has computed risk >= alpha (stop); if the computed risk at mu = go_above is below
      alpha - 2E, every finite |mu| above it has computed risk < alpha (go). Between the
      two (a band of width ~1e-11 s around the threshold, and NaN or infinite means) the
      table does not decide: the risk has to be computed as `plan` does. A point mass
      (s = 0) has q = 1 for |mu| <= r and 0 beyond: stop_below = go_above = r.
    - Empirical law (the conformal interface): q = (number of sorted composed errors e
      with mu - r <= e <= mu + r) / n, counted exactly (`errors`, one row per distinct
      tau); the table decides every finite mu.

    Attributes:
        kind: GAUSSIAN or EMPIRICAL.
        alpha: Risk threshold.
        radius: Conflict radius [m].
        robot_x: Robot positions, one per row [m].
        tau: Time to crossing at each position [s].
        commit: The robot is past the commit line (it goes whatever the risk).
        stop_below: Gaussian: |mu| below this stops for certain [m].
        go_above: Gaussian: finite |mu| above this goes for certain [m].
        errors: Empirical: sorted composed errors, shape (distinct tau, n) [m].
        error_row: Empirical: the row of `errors` of each position.
    """

    kind: int
    alpha: float
    radius: float
    robot_x: np.ndarray
    tau: np.ndarray
    commit: np.ndarray
    stop_below: np.ndarray
    go_above: np.ndarray
    errors: np.ndarray
    error_row: np.ndarray

    def decide(self, row: np.ndarray, mean: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The table's decisions for predicted means `mean` at positions `row`.

        Returns:
            (go, decided): where `decided`, go equals `plan`'s go flag bit for bit; where
            not, the risk must be computed.
        """
        row = np.asarray(row)
        mean = np.asarray(mean, dtype=float)
        commit = self.commit[row]
        if self.kind == GAUSSIAN:
            a = np.abs(mean)
            go = (a > self.go_above[row]) & (a < np.inf)
            stop = a < self.stop_below[row]
            return commit | go, commit | go | stop
        finite = np.isfinite(mean)
        inside = np.zeros(mean.shape, dtype=np.int64)
        for r in np.unique(self.error_row[row]):
            at = self.error_row[row] == r
            e = self.errors[r]
            m = mean[at]
            inside[at] = np.searchsorted(e, m + self.radius, "right") - np.searchsorted(
                e, m - self.radius, "left"
            )
        go = inside / self.errors.shape[1] < self.alpha
        return commit | go, commit | finite


def certain_band(variance: np.ndarray, radius: float, alpha: float):
    """(stop_below, go_above) of Gaussian laws N(mu, variance), elementwise (see `GoTable`).

    Each bound is a point where the computed risk was evaluated, with `probability_within`
    itself, and found beyond alpha by more than 2 `RISK_ROUNDING`: the bound is certified
    by that evaluation, whatever the bisection that found it.
    """
    variance = np.asarray(variance, dtype=float)
    s = np.sqrt(variance)
    stop_below = np.zeros(variance.shape)
    go_above = np.full(variance.shape, np.inf)
    point = ~(s > 0)  # zero (or NaN) variance: probability_within's point mass
    if point.any():
        go_inside, go_outside = bool(alpha > 1.0), bool(alpha > 0.0)  # q = 1 and q = 0
        if go_inside and go_outside:
            stop_below[point], go_above[point] = 0.0, -1.0
        elif go_outside:
            stop_below[point], go_above[point] = radius, radius
        else:
            stop_below[point], go_above[point] = np.inf, np.inf
    smooth = (s > 0) & np.isfinite(s)
    if smooth.any() and radius >= 0:
        v = variance[smooth]
        high, low = alpha + 2 * RISK_ROUNDING, alpha - 2 * RISK_ROUNDING
        stop_below[smooth], go_above[smooth] = _certified_points(v, radius, high, low)
    return stop_below, go_above


def _risk(mean, variance, radius):
    return GaussianPrediction(mean=mean, variance=variance).probability_within(radius)


def _far(variance, radius):
    """A mean where the risk is ~0: r + 64 s (the largest float if that overflows) [m]."""
    far = radius + 64.0 * np.sqrt(variance)
    return np.where(np.isfinite(far), far, np.finfo(float).max)


def _bisect(variance, radius, lo, hi, target):
    """Shrink [lo, hi] keeping risk(lo) >= target > risk(hi), to adjacent floats
    (elementwise: each element's interval shrinks as if it were alone)."""
    for _ in range(2100):
        mid = lo + 0.5 * (hi - lo)
        moved = (mid > lo) & (mid < hi)
        if not moved.any():
            break
        above = _risk(mid, variance, radius) >= target
        lo = np.where(moved & above, mid, lo)
        hi = np.where(moved & ~above, mid, hi)
    return lo, hi


def _certified_points(variance, radius, high, low):
    """For each variance, (a mean m >= 0 with risk(m) >= high, a mean with risk < low) [m].

    The first is 0 when risk(0) is already below `high` (and `far` when risk(far) is not);
    the second is -1 when risk(0) is already below `low`, inf when no mean is. Both searches
    run as one bisection over every element.
    """
    far = _far(variance, radius)
    at_zero = _risk(np.zeros(variance.shape), variance, radius)
    at_far = _risk(far, variance, radius)
    stop = np.where(at_far >= high, far, 0.0)
    go = np.where(at_zero < low, -1.0, np.inf)
    cross_stop = (at_zero >= high) & ~(at_far >= high)
    cross_go = ~(at_zero < low) & (at_far < low)
    n = int(cross_stop.sum())
    if n or cross_go.any():
        v = np.concatenate([variance[cross_stop], variance[cross_go]])
        target = np.concatenate([np.full(n, high), np.full(v.size - n, low)])
        lo, hi = _bisect(
            v, radius, np.zeros(v.size), np.concatenate([far[cross_stop], far[cross_go]]), target
        )
        stop[cross_stop], go[cross_go] = lo[:n], hi[n:]
    return stop, go


def go_table(
    controller: CrossingController,
    interface: Interface,
    robot_x: np.ndarray,
    max_errors: int = 50_000_000,
) -> GoTable | None:
    """The controller's rule under `interface` as a `GoTable` over positions `robot_x`, or None.

    Args:
        controller: The go/stop planner (its alpha, radius, speed and commit line).
        interface: The uncertainty interface the planner consumes.
        robot_x: Robot positions, one per row [m].
        max_errors: Largest conformal table, in numbers [numbers].

    Returns:
        The table, or None when the interface's prediction is not the base Gaussian one
        (mean p_hat + tau v_hat, variance `composed_variance(tau)`) nor the conformal
        empirical law, or when the conformal table would exceed `max_errors` numbers.
    """
    x = np.asarray(robot_x, dtype=float)
    tau = time_to_crossing(x, controller.speed)
    commit = x > controller.commit_x
    method = type(interface).predict
    distinct, row = np.unique(tau, return_inverse=True)
    if method is Interface.predict:
        variance = np.broadcast_to(interface.composed_variance(distinct), distinct.shape)
        stop_below, go_above = certain_band(variance, controller.radius, controller.alpha)
        return GoTable(
            GAUSSIAN, controller.alpha, controller.radius, x, tau, commit,
            stop_below[row], go_above[row], np.zeros((1, 1)), np.zeros(x.shape, np.intp),
        )  # fmt: skip
    if isinstance(interface, Conformal) and method is Conformal.predict:
        if distinct.size * interface.calibration_errors.shape[0] > max_errors:
            return None
        errors = np.stack([interface.composed_errors(float(h)) for h in distinct])
        if not np.all(np.isfinite(errors)):
            return None
        none = np.zeros(x.shape)
        return GoTable(
            EMPIRICAL, controller.alpha, controller.radius, x, tau, commit, none, none, errors, row
        )
    return None
