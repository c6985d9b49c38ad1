"""Running a batch of conditions on matched trials, with either engine.

Trials are processed in chunks (bounded memory); every condition of a batch reuses the
chunk's draws, so all conditions see the same worlds and the same errors.

Engines: "batch" (the vectorised engine: compiled where `sim.engines.compiled` applies and
pays, NumPy otherwise) and "pymunk" (the reference world, one trial at a time), which the
command line offers, and two that tests and benchmarks name to force a path of the batch
engine: "numpy" (the NumPy statement of the rule for every condition) and "compiled"
(compiled for every condition it applies to, whatever the batch size).
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Callable, Sequence

from estimators.laws import TemporalDependence, make_error_law
from planners import CrossingController
from sim.engines.batch import run_chunk
from sim.engines.compiled import COMPILE_WORTH, CompiledConditions
from sim.engines.model import EngineModel
from sim.engines.step import StepRule
from sim.model.deployment import Condition, deploy_interface
from sim.model.outcomes import TrialOutcomes
from sim.model.randomness import TRIAL_BLOCK, TrialDraws
from sim.model.scenario import CrossingScenario

DEFAULT_CHUNK_TRIALS = 32 * TRIAL_BLOCK  # trials per chunk [trials]
ENGINES = ("batch", "pymunk")  # the command line's engines
BATCH_PATHS = ("numpy", "compiled")  # paths of the batch engine, forced (tests, benchmarks)


def step_rule(condition: Condition, model: EngineModel) -> StepRule:
    """The step rule of one condition: its error law, deployed interface and planner."""
    law = make_error_law(
        model.sigma_p, model.sigma_v, condition.rho, model.marginals, model.dependence
    )
    scenario = model.scenario
    controller = CrossingController(
        alpha=condition.alpha, radius=model.radius, speed=scenario.speed, commit_x=scenario.commit_x
    )
    interface = deploy_interface(condition.interface, law, model.seed, model.n_cal)
    return StepRule(law, interface, controller, TemporalDependence(model.temporal_phi))


def chunk_engine(engine: str) -> Callable[[TrialDraws, StepRule, CrossingScenario], TrialOutcomes]:
    """The function that runs one chunk under one condition: "batch" (in NumPy) or "pymunk"."""
    if engine in ("batch", "numpy"):
        return run_chunk
    if engine == "pymunk":
        from sim.engines.world import run_world_chunk  # pymunk is only needed by this engine

        return run_world_chunk
    raise ValueError(f"unknown engine '{engine}'; valid: {', '.join(ENGINES)}")


def batch_engine(
    engine: str, rules: Sequence[StepRule], scenario: CrossingScenario, trial_conditions: int
) -> Callable[[TrialDraws], list[TrialOutcomes]]:
    """The function that runs one chunk under every rule (see the module docstring)."""
    if engine in ("batch", "compiled", "numpy"):
        worth = trial_conditions >= COMPILE_WORTH or "sim.engines.kernel" in sys.modules
        compiled = engine == "compiled" or (engine == "batch" and worth and _has_numba())
        return CompiledConditions(list(rules), scenario, compiled=compiled)
    run_one = chunk_engine(engine)
    return lambda draws: [run_one(draws, rule, scenario) for rule in rules]


def load_compiled_kernel() -> None:
    """Load the compiled kernel into this process (when numba is installed): from then on
    every batch here runs compiled, whatever its size. For a process about to run many
    batches each below `COMPILE_WORTH` (a sweep's tasks) whose sum is worth the load."""
    if _has_numba():
        import sim.engines.kernel  # noqa: F401  (batch_engine looks for it in sys.modules)


def _has_numba() -> bool:
    return importlib.util.find_spec("numba") is not None


def run_batch(
    conditions: Sequence[Condition],
    trials: int,
    *,
    model: EngineModel,
    chunk_trials: int = DEFAULT_CHUNK_TRIALS,
    first_trial: int = 0,
    on_chunk: Callable[[int], None] | None = None,
    engine: str = "batch",
) -> list[TrialOutcomes]:
    """Run trials [first_trial, first_trial + trials) under every condition of `model`.

    Returns one TrialOutcomes per condition, in the order given. The result depends neither
    on `chunk_trials` nor on `engine` ("batch", vectorised, or "pymunk", the reference world
    one trial at a time; "numpy" or "compiled" force a path of the batch engine): all run
    the same step rule and agree bit for bit.
    """
    if chunk_trials < 1:
        raise ValueError("chunk_trials must be at least 1")
    if engine not in (*ENGINES, *BATCH_PATHS):
        raise ValueError(f"unknown engine '{engine}'; valid: {', '.join(ENGINES)}")
    scenario = model.scenario
    rules = [step_rule(c, model) for c in conditions]
    run_chunk_of = batch_engine(engine, rules, scenario, trials * len(rules))
    parts: list[list[TrialOutcomes]] = [[] for _ in conditions]
    stop = first_trial + trials
    for start in range(first_trial, stop, chunk_trials):
        draws = TrialDraws(model.seed, start, min(start + chunk_trials, stop), scenario)
        for i, outcomes in enumerate(run_chunk_of(draws)):
            parts[i].append(outcomes)
        draws.release()
        if on_chunk is not None:
            on_chunk(draws.n_trials)
    return [TrialOutcomes.concatenate(p) for p in parts]


def run_world_batch(conditions: Sequence[Condition], trials: int, **kwargs) -> list[TrialOutcomes]:
    """`run_batch` in the pymunk world (the reference); chunks default to one block."""
    kwargs.setdefault("chunk_trials", TRIAL_BLOCK)
    return run_batch(conditions, trials, engine="pymunk", **kwargs)
