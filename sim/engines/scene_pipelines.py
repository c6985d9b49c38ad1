"""Section 11's estimator pipelines inside a scene's step rule, for the trials still running.

Each obstacle axis with errors has one estimator, fed step by step with what its sensor
sees and returning the estimates the planner is given:

- `InjectedAxis`: sections 2 and 10, the errors drawn from the axis's law (the regime's law
  from its first step), plus the robot's localisation error on the position where the
  scene has one;
- `DifferenceAxis`: detections z_k = x_k + c_k + n_k, p_hat = z_k and
  v_hat = (z_k - z_{k-m}) / (m dt), the m detections before step 0 taken from the same
  constant-velocity motion (`estimators.pipelines.DifferenceVelocity`);
- `KalmanAxis`: a constant-velocity Kalman filter on those detections, started in its
  steady state with an initial error drawn from the true stationary law
  (`estimators.pipelines.KalmanTracker`).

`ObstacleMotion` holds the truth of the obstacles that move with white-noise acceleration
(the Kalman pipelines' process), and `CommonState` the robot's localisation error, which
enters every obstacle once, projected onto its lane's axes. Every random number comes
from the `SceneDraws` streams of section 11 (`Stream.PIPELINE_*`, `Stream.COMMON_*`), so a
trial stays a pure function of (seed, index) whatever the chunking or the engine.
"""

from __future__ import annotations

import numpy as np

from estimators.pipelines import CommonError, DifferenceVelocity, KalmanTracker, project
from sim.model.randomness import Stream


def _subset(x: np.ndarray, idx) -> np.ndarray:
    return x if idx is None else x[..., idx]


class CommonState:
    """The robot's localisation error c_k (route frame) of the running trials."""

    def __init__(self, common, draws, some) -> None:
        self.common, self.draws = common, draws
        self.error = CommonError(
            common.phi, common.sigma, draws.pipeline(Stream.COMMON_ERROR, None, 0)
        )
        self.k = 0

    def at(self, k: int, some) -> np.ndarray:
        """c_k, shape (2, n); steps are asked for in order."""
        if k > self.k:
            self.error.advance(self.draws.pipeline(Stream.COMMON_ERROR, None, k, some))
            self.k = k
        return self.error.value

    def past(self, window: int) -> np.ndarray:
        """c_{-1}, ..., c_{-window} (most recent first), shape (window, 2, n), at step 0."""
        z = np.stack([self.draws.pipeline(Stream.COMMON_PAST, None, j) for j in range(window)])
        return self.error.past(z)

    def keep(self, running: np.ndarray) -> None:
        self.error.keep(running)


def common_on_axis(c: np.ndarray, direction, axis: int) -> np.ndarray:
    """The localisation error c (2, n) on an obstacle's lane axis (0 along, 1 across)."""
    return project(c, direction)[axis]


class ObstacleMotion:
    """The truth of the obstacles whose velocity moves with white-noise acceleration.

    Per such obstacle and lane axis: the velocity u_k (along: the drawn speed at step 0;
    across: 0), and this step's acceleration a_k ~ N(0, q_true_k^2). Within a step the
    obstacle moves by dt (u_k + dt a_k / 2) on each axis, on a quadratic path.
    """

    def __init__(self, rule, draws, speed: np.ndarray) -> None:
        self.rule, self.draws = rule, draws
        self.moving = [i for i, axes in enumerate(rule.axes) if any(_moves(a) for a in axes)]
        self.across = [i for i in self.moving if _moves(rule.axes[i][1])]  # leave their lanes
        n = speed.shape[0]
        self.velocity = {i: np.stack([speed[:, i], np.zeros(n)]) for i in self.moving}
        self.acceleration = {i: np.zeros((2, n)) for i in self.moving}

    def draw(self, k: int, some) -> None:
        """This step's accelerations of every moving axis."""
        for i in self.moving:
            z = self.draws.pipeline(Stream.PIPELINE_MOTION, i, k, some)
            a = np.zeros_like(z)
            for axis, model in enumerate(self.rule.axes[i]):
                if _moves(model):
                    a[axis] = model.schedule.q_true[k] * z[axis]
            self.acceleration[i] = a

    def step_velocity(self) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per moving obstacle: (mean velocity over the step (2, n), acceleration (2, n))."""
        dt = self.rule.dt
        return {
            i: (self.velocity[i] + (0.5 * dt) * self.acceleration[i], self.acceleration[i])
            for i in self.moving
        }

    def advance(self) -> None:
        dt = self.rule.dt
        for i in self.moving:
            self.velocity[i] = self.velocity[i] + dt * self.acceleration[i]

    def keep(self, running: np.ndarray) -> None:
        for i in self.moving:
            self.velocity[i] = self.velocity[i][:, running]
            self.acceleration[i] = self.acceleration[i][:, running]


def _moves(model) -> bool:
    return model is not None and model.moving


class InjectedAxis:
    """Injected errors of one axis (its AR(1) driving normals too), regime by regime."""

    def __init__(self, model, normals, temporal, i: int, axis: int) -> None:
        self.model, self.normals, self.temporal = model, normals, temporal
        self.i, self.axis = i, axis
        self.latent = None

    def observe(self, k, some, truth_p, truth_v, common):
        """(p_hat, v_hat, e_p, e_v, detection None) at step k."""
        self.latent = self.temporal.advance(self.latent, self.normals(k, some))
        law = self.model.law_at(k)
        e_p, e_v = law.from_standard_normals(self.latent[0], self.latent[1])
        if common is not None:
            e_p = e_p + common_on_axis(common, self.model.direction, self.axis)
        if truth_p is None:  # held on its lane: the across estimates are the errors
            return e_p, e_v, e_p, e_v, None
        return truth_p + e_p, truth_v + e_v, e_p, e_v, None

    def keep(self, running) -> None:
        if self.latent is not None and self.temporal.phi != 0.0:  # fresh errors keep nothing
            self.latent = self.latent[:, running]


class _Detected:
    """An axis whose estimator is fed detections z_k = x_k + c_k + sigma_z n_k."""

    def __init__(self, model, draws, i: int, axis: int) -> None:
        self.model, self.draws, self.i, self.axis = model, draws, i, axis

    def detection(self, k, some, truth_p, common):
        n = self.draws.pipeline(Stream.PIPELINE_DETECTIONS, self.i, k, some)[self.axis]
        z = truth_p + self.model.sigma_z[k] * n
        if common is not None:
            z = z + common_on_axis(common, self.model.direction, self.axis)
        return z

    def observe(self, k, some, truth_p, truth_v, common):
        if truth_p is None:  # held on its lane, at rest across it
            truth_p, truth_v = 0.0, 0.0
        z = self.detection(k, some, truth_p, common)
        p_hat, v_hat = self.update(k, z)
        return p_hat, v_hat, p_hat - truth_p, v_hat - truth_v, z


class DifferenceAxis(_Detected):
    """The finite-difference velocity of one axis (window m)."""

    def __init__(self, model, draws, i, axis, truth_p, truth_v, common_state) -> None:
        super().__init__(model, draws, i, axis)
        m, dt = model.window, model.dt
        earlier = []
        past = None if common_state is None else common_state.past(m)
        for j in range(m, 0, -1):  # z_{-m}, ..., z_{-1}: oldest first
            n = draws.pipeline(Stream.PIPELINE_START, i, j - 1)[axis]
            z = (truth_p - (j * dt) * truth_v) + model.sigma_z[0] * n
            if past is not None:
                z = z + common_on_axis(past[j - 1], model.direction, axis)
            earlier.append(z)
        self.estimator = DifferenceVelocity(dt, m, np.stack(earlier))

    def update(self, k, z):
        return self.estimator.update(z)

    def keep(self, running) -> None:
        self.estimator.keep(running)


class KalmanAxis(_Detected):
    """A constant-velocity Kalman filter on one axis, from its steady state."""

    def __init__(self, model, draws, i, axis, truth_p, truth_v) -> None:
        super().__init__(model, draws, i, axis)
        z = draws.pipeline(Stream.PIPELINE_START, i, axis)  # (2, n): the initial error
        chol = np.linalg.cholesky(model.schedule.initial_prior)
        e_p = chol[0, 0] * z[0]
        e_v = chol[1, 0] * z[0] + chol[1, 1] * z[1]
        self.estimator = KalmanTracker(
            model.dt, model.schedule.gain, (truth_p + e_p, truth_v + e_v)
        )

    def update(self, k, z):
        return self.estimator.update(k, z)

    def keep(self, running) -> None:
        self.estimator.keep(running)


def axis_estimators(rule, draws, truth, common_state):
    """Per obstacle, the (along, across) estimators of step 0 (None: an exact axis).

    Args:
        truth: Per obstacle, (along offset, along velocity, across offset, across
            velocity) at step 0 [m, m/s].
    """
    out = []
    for i, axes in enumerate(rule.axes):
        pair = []
        for axis, model in enumerate(axes):
            if model is None:
                pair.append(None)
                continue
            p, v = truth[i][2 * axis], truth[i][2 * axis + 1]
            if p is None:
                p, v = 0.0, 0.0
            if model.pipeline == "injected":
                if axis == 0:
                    normals = lambda k, t, i=i: draws.along(i, k, t)  # noqa: E731
                else:
                    normals = lambda k, t, i=i: draws.across(i, k, t)  # noqa: E731
                pair.append(InjectedAxis(model, normals, rule.temporal, i, axis))
            elif model.pipeline == "difference":
                pair.append(DifferenceAxis(model, draws, i, axis, p, v, common_state))
            else:
                pair.append(KalmanAxis(model, draws, i, axis, p, v))
        out.append(tuple(pair))
    return out
