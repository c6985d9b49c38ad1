"""The closed-loop engines: one step rule (`step`), two physics (`batch`, `world`).

The batch engine runs the rule in NumPy (`batch`) or, where it applies, compiled
(`compiled`, `kernel`); `run` chooses. `model` holds the parameters every engine takes.
"""

from sim.engines.model import EngineModel
from sim.engines.run import DEFAULT_CHUNK_TRIALS, ENGINES, run_batch, run_world_batch, step_rule

__all__ = [
    "DEFAULT_CHUNK_TRIALS",
    "ENGINES",
    "EngineModel",
    "run_batch",
    "run_world_batch",
    "step_rule",
]
