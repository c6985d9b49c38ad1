"""The vectorised batch engine: many matched trials at once, same step rule as the world.

Trials are processed in chunks (bounded memory); inside a chunk only the trials still
running are computed. Every condition of a batch reuses the chunk's draws.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from estimators import Interface
from estimators.dependence import INDEPENDENT_IN_TIME, TemporalDependence, make_error_law
from planners import CrossingController
from sim.model.collision import may_overlap_in_step, swept_overlap
from sim.model.deployment import Condition, deploy_interface
from sim.model.outcomes import NO_COLLISION, TrialOutcomes
from sim.model.randomness import TRIAL_BLOCK, TrialDraws
from sim.model.scenario import CrossingScenario

DEFAULT_CHUNK_TRIALS = 32 * TRIAL_BLOCK  # trials per chunk [trials]


def run_chunk(
    draws: TrialDraws,
    law,
    interface: Interface,
    controller: CrossingController,
    scenario: CrossingScenario,
    temporal: TemporalDependence = INDEPENDENT_IN_TIME,
) -> TrialOutcomes:
    """Run every trial of `draws` to its end under one condition."""
    n = draws.n_trials
    collided = np.zeros(n, dtype=bool)
    swept = np.zeros(n, dtype=bool)
    first = np.full(n, NO_COLLISION, dtype=np.int32)
    stop_steps = np.zeros(n, dtype=np.int32)
    steps = np.full(n, scenario.max_steps, dtype=np.int32)
    timed_out = np.ones(n, dtype=bool)

    idx = np.arange(n)
    x = np.full(n, scenario.robot_start_x)
    y = draws.obstacle_y0.copy()
    v = draws.obstacle_speed
    dy = v * scenario.dt  # the obstacle's displacement per step, as the physics computes it
    step_length = scenario.step_length
    w = scenario.collision_half_width
    stops = np.zeros(n, dtype=np.int32)
    latent = None  # driving normals of the previous step, for errors correlated in time
    for k in range(scenario.max_steps):
        if idx.size == 0:
            break
        z = draws.normals(k)
        latent = temporal.advance(latent, z if idx.size == n else z[:, idx])
        e_p, e_v = law.from_standard_normals(latent[0], latent[1])
        _, _, _, go = controller.plan(interface, x, y + e_p, v[idx] + e_v)
        x_new = np.where(go, x + step_length, x)
        y_new = y + dy[idx]
        stops += ~go
        hit = scenario.overlaps(x_new, y_new)
        if hit.any():
            new_hit = hit & ~collided[idx]
            first[idx[new_hit]] = k
            collided[idx[hit]] = True
        near = may_overlap_in_step(x_new, y_new, step_length, dy[idx], w)
        if near.any():
            j = np.flatnonzero(near)
            sw = swept_overlap(x[j], x_new[j], y[j], y_new[j], w)
            swept[idx[j[sw]]] = True
        done = scenario.reached_goal(x_new)
        if done.any():
            finished = idx[done]
            steps[finished] = k + 1
            timed_out[finished] = False
            stop_steps[finished] = stops[done]
            keep = ~done
            idx, x, y, stops = idx[keep], x_new[keep], y_new[keep], stops[keep]
            latent = latent[:, keep]
        else:
            x, y = x_new, y_new
    stop_steps[idx] = stops  # the trials that timed out
    return TrialOutcomes(collided, swept, first, stop_steps, steps, timed_out)


def deploy_conditions(
    conditions, seed, sigma_p, sigma_v, radius, n_cal, scenario, marginals, dependence
):
    """(error law, deployed interface, controller) for each condition."""
    deployed = []
    for c in conditions:
        law = make_error_law(sigma_p, sigma_v, c.rho, marginals, dependence)
        controller = CrossingController(
            alpha=c.alpha, radius=radius, speed=scenario.speed, commit_x=scenario.commit_x
        )
        deployed.append((law, deploy_interface(c.interface, law, seed, n_cal), controller))
    return deployed


def run_world_chunk(
    draws: TrialDraws,
    law,
    interface: Interface,
    controller: CrossingController,
    scenario: CrossingScenario,
    temporal: TemporalDependence = INDEPENDENT_IN_TIME,
) -> TrialOutcomes:
    """`run_chunk` one trial at a time in the pymunk world (the reference engine)."""
    from sim.engines.world import run_trial  # pymunk is only needed by this engine

    outcomes = []
    for j in range(draws.n_trials):

        def normals(k, j=j):
            z = draws.normals(k)
            return z[0, j], z[1, j]

        run = run_trial(
            draws.obstacle_y0[j],
            draws.obstacle_speed[j],
            normals,
            law,
            interface,
            controller,
            scenario,
            temporal,
        )
        outcomes.append(run.outcome)
    return TrialOutcomes.concatenate(outcomes)


def run_batch(
    conditions: Sequence[Condition],
    trials: int,
    *,
    seed: int,
    sigma_p: float,
    sigma_v: float,
    radius: float,
    n_cal: int,
    scenario: CrossingScenario,
    chunk_trials: int = DEFAULT_CHUNK_TRIALS,
    first_trial: int = 0,
    on_chunk: Callable[[int], None] | None = None,
    marginals: str = "gaussian",
    dependence: str = "gaussian",
    temporal_phi: float = 0.0,
    engine: Callable[..., TrialOutcomes] = run_chunk,
) -> list[TrialOutcomes]:
    """Run trials [first_trial, first_trial + trials) under every condition.

    Returns one TrialOutcomes per condition, in the order given. The result does not
    depend on `chunk_trials`. `engine` runs one chunk under one condition: the vectorised
    `run_chunk` or the pymunk world's `run_world_chunk`.
    """
    if chunk_trials < 1:
        raise ValueError("chunk_trials must be at least 1")
    deployed = deploy_conditions(
        conditions, seed, sigma_p, sigma_v, radius, n_cal, scenario, marginals, dependence
    )
    temporal = TemporalDependence(temporal_phi)
    parts: list[list[TrialOutcomes]] = [[] for _ in conditions]
    stop = first_trial + trials
    for start in range(first_trial, stop, chunk_trials):
        draws = TrialDraws(seed, start, min(start + chunk_trials, stop), scenario)
        for i, (law, interface, controller) in enumerate(deployed):
            parts[i].append(engine(draws, law, interface, controller, scenario, temporal))
        if on_chunk is not None:
            on_chunk(draws.n_trials)
    return [TrialOutcomes.concatenate(p) for p in parts]


def run_world_batch(conditions: Sequence[Condition], trials: int, **kwargs) -> list[TrialOutcomes]:
    """The same batch as `run_batch`, one trial at a time in the pymunk world (reference).

    Takes `run_batch`'s keyword arguments (its chunk size defaults to one block).
    """
    kwargs.setdefault("chunk_trials", TRIAL_BLOCK)
    return run_batch(conditions, trials, engine=run_world_chunk, **kwargs)
