"""Running a batch of conditions on matched trials, with either engine.

Trials are processed in chunks (bounded memory); every condition of a batch reuses the
chunk's draws, so all conditions see the same worlds and the same errors.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from estimators.laws import TemporalDependence, make_error_law
from planners import CrossingController
from sim.engines.batch import run_chunk
from sim.engines.step import StepRule
from sim.model.deployment import Condition, deploy_interface
from sim.model.outcomes import TrialOutcomes
from sim.model.randomness import TRIAL_BLOCK, TrialDraws
from sim.model.scenario import CrossingScenario

DEFAULT_CHUNK_TRIALS = 32 * TRIAL_BLOCK  # trials per chunk [trials]
ENGINES = ("batch", "pymunk")


def step_rule(
    condition: Condition,
    *,
    seed: int,
    sigma_p: float,
    sigma_v: float,
    radius: float,
    n_cal: int,
    scenario: CrossingScenario,
    marginals: str = "gaussian",
    dependence: str = "gaussian",
    temporal_phi: float = 0.0,
) -> StepRule:
    """The step rule of one condition: its error law, deployed interface and planner."""
    law = make_error_law(sigma_p, sigma_v, condition.rho, marginals, dependence)
    controller = CrossingController(
        alpha=condition.alpha, radius=radius, speed=scenario.speed, commit_x=scenario.commit_x
    )
    interface = deploy_interface(condition.interface, law, seed, n_cal)
    return StepRule(law, interface, controller, TemporalDependence(temporal_phi))


def chunk_engine(engine: str) -> Callable[[TrialDraws, StepRule, CrossingScenario], TrialOutcomes]:
    """The function that runs one chunk under one condition: "batch" or "pymunk"."""
    if engine == "batch":
        return run_chunk
    if engine == "pymunk":
        from sim.engines.world import run_world_chunk  # pymunk is only needed by this engine

        return run_world_chunk
    raise ValueError(f"unknown engine '{engine}'; valid: {', '.join(ENGINES)}")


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
    engine: str = "batch",
) -> list[TrialOutcomes]:
    """Run trials [first_trial, first_trial + trials) under every condition.

    Returns one TrialOutcomes per condition, in the order given. The result depends neither
    on `chunk_trials` nor on `engine` ("batch", vectorised, or "pymunk", the reference world
    one trial at a time): both run the same step rule and agree bit for bit.
    """
    if chunk_trials < 1:
        raise ValueError("chunk_trials must be at least 1")
    run_one = chunk_engine(engine)
    model = dict(
        seed=seed,
        sigma_p=sigma_p,
        sigma_v=sigma_v,
        radius=radius,
        n_cal=n_cal,
        scenario=scenario,
        marginals=marginals,
        dependence=dependence,
        temporal_phi=temporal_phi,
    )
    rules = [step_rule(c, **model) for c in conditions]
    parts: list[list[TrialOutcomes]] = [[] for _ in conditions]
    stop = first_trial + trials
    for start in range(first_trial, stop, chunk_trials):
        draws = TrialDraws(seed, start, min(start + chunk_trials, stop), scenario)
        for i, rule in enumerate(rules):
            parts[i].append(run_one(draws, rule, scenario))
        if on_chunk is not None:
            on_chunk(draws.n_trials)
    return [TrialOutcomes.concatenate(p) for p in parts]


def run_world_batch(conditions: Sequence[Condition], trials: int, **kwargs) -> list[TrialOutcomes]:
    """`run_batch` in the pymunk world (the reference); chunks default to one block."""
    kwargs.setdefault("chunk_trials", TRIAL_BLOCK)
    return run_batch(conditions, trials, engine="pymunk", **kwargs)
