"""The closed-loop crossing experiment (paper, Sec. IV-B): matched trials per condition."""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from sim.engines.batch import DEFAULT_CHUNK_TRIALS, run_batch, run_world_batch
from sim.model.deployment import Condition
from sim.model.outcomes import TrialOutcomes, aggregate
from sim.model.randomness import Stream, generator
from sim.model.scenario import PAPER_SCENARIO, CrossingScenario
from sim.stats.paired import mcnemar_exact, paired_bootstrap_ci


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Parameters of a closed-loop batch; conditions are rho x interface x alpha."""

    rho: tuple[float, ...] = (-0.9, -0.6, -0.3, 0.0, 0.3, 0.6, 0.9)
    interfaces: tuple[str, ...] = ("independence", "empirical", "oracle", "robust")
    alpha: tuple[float, ...] = (0.05,)
    trials: int = 30_000  # matched trials per condition
    seed: int = 20260719
    radius: float = 0.50  # conflict radius [m]
    sigma_p: float = 0.30  # [m]
    sigma_v: float = 0.20  # [m/s]
    n_cal: int = 1000  # calibration samples of the empirical interface
    engine: str = "batch"  # batch | pymunk
    chunk_trials: int = DEFAULT_CHUNK_TRIALS  # trials per chunk (memory, not results)
    scenario: CrossingScenario = field(default=PAPER_SCENARIO)
    marginals: str = "gaussian"  # marginal law of each module's error
    dependence: str = "gaussian"  # copula coupling the two errors
    temporal_phi: float = 0.0  # AR(1) coefficient of the errors across steps

    def conditions(self) -> list[Condition]:
        """rho-major, then interface, then alpha."""
        return [
            Condition(rho, name, alpha)
            for rho in self.rho
            for name in self.interfaces
            for alpha in self.alpha
        ]

    def as_dict(self) -> dict:
        d = asdict(self)
        d["scenario"] = asdict(self.scenario)
        return d


@dataclass(frozen=True)
class ClosedLoopResult:
    conditions: list[Condition]
    outcomes: list[TrialOutcomes]


def run_closedloop(
    config: ClosedLoopConfig, progress: Callable[[int], None] | None = None
) -> ClosedLoopResult:
    """Run every condition of `config` on the same matched trials."""
    conditions = config.conditions()
    kwargs = dict(
        seed=config.seed,
        sigma_p=config.sigma_p,
        sigma_v=config.sigma_v,
        radius=config.radius,
        n_cal=config.n_cal,
        scenario=config.scenario,
        on_chunk=progress,
        marginals=config.marginals,
        dependence=config.dependence,
        temporal_phi=config.temporal_phi,
    )
    if config.engine == "pymunk":
        outcomes = run_world_batch(conditions, config.trials, **kwargs)
    else:
        outcomes = run_batch(conditions, config.trials, chunk_trials=config.chunk_trials, **kwargs)
    return ClosedLoopResult(conditions, outcomes)


def condition_row(condition: Condition, outcomes: TrialOutcomes, dt: float) -> dict:
    """The JSON row of one condition (results only, no timings)."""
    stats = aggregate(outcomes, dt)
    return {
        "rho": condition.rho,
        "interface": condition.interface,
        "alpha": condition.alpha,
        **stats,
    }


def closedloop_document(config: ClosedLoopConfig, result: ClosedLoopResult) -> dict:
    rows = [
        condition_row(c, o, config.scenario.dt)
        for c, o in zip(result.conditions, result.outcomes, strict=True)
    ]
    return {"config": config.as_dict(), "rows": rows, "comparisons": comparisons(config, result)}


def comparisons(config: ClosedLoopConfig, result: ClosedLoopResult) -> list[dict]:
    """Paired tests between every two interfaces of each (rho, alpha), on matched trials."""
    by_condition = dict(zip(result.conditions, result.outcomes, strict=True))
    out = []
    for rho in config.rho:
        for alpha in config.alpha:
            names = config.interfaces
            for ia, a in enumerate(names):
                for ib in range(ia + 1, len(names)):
                    b = names[ib]
                    oa = by_condition[Condition(rho, a, alpha)]
                    ob = by_condition[Condition(rho, b, alpha)]
                    only_a = int(np.count_nonzero(oa.collided & ~ob.collided))
                    only_b = int(np.count_nonzero(ob.collided & ~oa.collided))
                    diff = oa.stop_steps.astype(np.int64) - ob.stop_steps
                    rng = generator(config.seed, Stream.BOOTSTRAP, *_pair_key(rho, alpha, a, b))
                    out.append(
                        {
                            "rho": rho,
                            "alpha": alpha,
                            "interface_a": a,
                            "interface_b": b,
                            "only_a_collided": only_a,
                            "only_b_collided": only_b,
                            "mcnemar_p": mcnemar_exact(only_a, only_b),
                            "stop_steps_diff": float(np.mean(diff)),
                            "stop_steps_diff_ci": list(paired_bootstrap_ci(diff, rng)),
                        }
                    )
    return out


def _pair_key(rho: float, alpha: float, a: str, b: str) -> tuple[int, ...]:
    """Stream key of one comparison, from its values (not its position in the lists), so
    the same pair gets the same bootstrap whatever else the command compares."""
    return (
        round(rho * 1_000_000) % 2**32,
        round(alpha * 1_000_000_000),
        zlib.crc32(a.encode()),
        zlib.crc32(b.encode()),
    )


def outcome_dict(outcomes: TrialOutcomes, i: int, dt: float) -> dict:
    """Outcome of trial i as plain values."""
    return {
        "collided": bool(outcomes.collided[i]),
        "swept_collided": bool(outcomes.swept_collided[i]),
        "first_collision_step": int(outcomes.first_collision_step[i]),
        "stop_steps": int(outcomes.stop_steps[i]),
        "completion_time_s": float(outcomes.completion_time_s(dt)[i]),
        "timed_out": bool(outcomes.timed_out[i]),
    }


def trials_table(config: ClosedLoopConfig, result: ClosedLoopResult):
    """One row per trial x condition, as a pyarrow Table."""
    import pyarrow as pa

    n = config.trials
    parts = []
    for c, o in zip(result.conditions, result.outcomes, strict=True):
        parts.append(
            {
                "rho": np.full(n, c.rho),
                "interface": np.full(n, c.interface, dtype=object),
                "alpha": np.full(n, c.alpha),
                "trial": np.arange(n, dtype=np.int64),
                "collided": o.collided,
                "swept_collided": o.swept_collided,
                "first_collision_step": o.first_collision_step,
                "stop_steps": o.stop_steps,
                "completion_time_s": o.completion_time_s(config.scenario.dt),
                "timed_out": o.timed_out,
            }
        )
    columns = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    columns["interface"] = pa.array(
        columns["interface"].tolist(), type=pa.dictionary(pa.int32(), pa.string())
    )
    return pa.table(columns)
