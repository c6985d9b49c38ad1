"""The vectorised batch engine: many matched trials at once, same step rule as the world.

Trials are processed in chunks (bounded memory); inside a chunk only the trials still
running are computed. Every condition of a batch reuses the chunk's draws.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from estimators import GaussianErrorLaw, Interface
from planners import CrossingController
from sim.collision import may_overlap_in_step, swept_overlap
from sim.composition import Condition, deploy_interface
from sim.outcomes import NO_COLLISION, TrialOutcomes
from sim.randomness import TRIAL_BLOCK, TrialDraws
from sim.scenario import CrossingScenario

DEFAULT_CHUNK_TRIALS = 32 * TRIAL_BLOCK  # trials per chunk [trials]


def run_chunk(
    draws: TrialDraws,
    law: GaussianErrorLaw,
    interface: Interface,
    controller: CrossingController,
    scenario: CrossingScenario,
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
    for k in range(scenario.max_steps):
        if idx.size == 0:
            break
        z = draws.normals(k)
        z1, z2 = (z[0], z[1]) if idx.size == n else (z[0, idx], z[1, idx])
        e_p, e_v = law.from_standard_normals(z1, z2)
        _, _, _, go = controller.plan(interface, x, y + e_p, v[idx] + e_v)
        x_new = np.where(go, x + step_length, x)
        y_new = y + dy[idx]
        stops += ~go
        hit = (np.abs(x_new) <= w) & (np.abs(y_new) <= w)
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
        else:
            x, y = x_new, y_new
    stop_steps[idx] = stops  # the trials that timed out
    return TrialOutcomes(collided, swept, first, stop_steps, steps, timed_out)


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
) -> list[TrialOutcomes]:
    """Run trials [first_trial, first_trial + trials) under every condition.

    Returns one TrialOutcomes per condition, in the order given. The result does not
    depend on `chunk_trials`.
    """
    if chunk_trials < 1:
        raise ValueError("chunk_trials must be at least 1")
    deployed = []
    for c in conditions:
        law = GaussianErrorLaw(sigma_p, sigma_v, c.rho)
        controller = CrossingController(
            alpha=c.alpha, radius=radius, speed=scenario.speed, commit_x=scenario.commit_x
        )
        deployed.append((law, deploy_interface(c.interface, law, seed, n_cal), controller))
    parts: list[list[TrialOutcomes]] = [[] for _ in conditions]
    stop = first_trial + trials
    for start in range(first_trial, stop, chunk_trials):
        draws = TrialDraws(seed, start, min(start + chunk_trials, stop), scenario)
        for i, (law, interface, controller) in enumerate(deployed):
            parts[i].append(run_chunk(draws, law, interface, controller, scenario))
        if on_chunk is not None:
            on_chunk(draws.n_trials)
    return [TrialOutcomes.concatenate(p) for p in parts]


def run_world_batch(
    conditions: Sequence[Condition],
    trials: int,
    *,
    seed: int,
    sigma_p: float,
    sigma_v: float,
    radius: float,
    n_cal: int,
    scenario: CrossingScenario,
    first_trial: int = 0,
    on_chunk: Callable[[int], None] | None = None,
) -> list[TrialOutcomes]:
    """The same batch as `run_batch`, one trial at a time in the pymunk world (reference)."""
    from sim.world import run_trial  # pymunk is only needed by this engine

    deployed = []
    for c in conditions:
        law = GaussianErrorLaw(sigma_p, sigma_v, c.rho)
        controller = CrossingController(
            alpha=c.alpha, radius=radius, speed=scenario.speed, commit_x=scenario.commit_x
        )
        deployed.append((law, deploy_interface(c.interface, law, seed, n_cal), controller))
    parts: list[list[TrialOutcomes]] = [[] for _ in conditions]
    stop = first_trial + trials
    for start in range(first_trial, stop, TRIAL_BLOCK):
        draws = TrialDraws(seed, start, min(start + TRIAL_BLOCK, stop), scenario)
        for j in range(draws.n_trials):

            def normals(k, j=j, draws=draws):
                z = draws.normals(k)
                return z[0, j], z[1, j]

            for i, (law, interface, controller) in enumerate(deployed):
                run = run_trial(
                    draws.obstacle_y0[j],
                    draws.obstacle_speed[j],
                    normals,
                    law,
                    interface,
                    controller,
                    scenario,
                )
                parts[i].append(run.outcome)
        if on_chunk is not None:
            on_chunk(draws.n_trials)
    return [TrialOutcomes.concatenate(p) for p in parts]
