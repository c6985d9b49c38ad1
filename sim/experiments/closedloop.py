"""The closed-loop crossing experiment (paper, Sec. IV-B): matched trials per condition."""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from planners.base import DEFAULT_PLANNER
from sim.engines import DEFAULT_CHUNK_TRIALS, ENGINES, run_batch
from sim.engines.scene_run import SceneModel, run_scene_batch
from sim.experiments import parameters as p
from sim.experiments.residuals import ResidualLog, crossing_scene
from sim.model.deployment import Condition
from sim.model.outcomes import OUTCOME_COLUMNS, TrialOutcomes, aggregate
from sim.model.randomness import TRIAL_BLOCK, Stream, generator
from sim.model.scenario import PAPER_SCENARIO, CrossingScenario
from sim.model.scene_outcomes import SceneOutcomes, obstacle_statistics
from sim.options import Option, check_fields, config_fields
from sim.stats import metrics
from sim.stats.paired import mcnemar_exact, paired_bootstrap_ci


def _engine(text: str) -> str:
    if text not in ENGINES:
        raise ValueError(f"'{text}' is not one of {', '.join(ENGINES)}")
    return text


OPTIONS: tuple[Option, ...] = (
    replace(
        p.RHO,
        help="error correlations (with a --scene whose obstacles all have pipelines, which "
        "make their own dependence, the default is 0 alone)",
    ),
    p.INTERFACE,
    p.ALPHA,
    p.TRIALS,
    p.SEED,
    p.RADIUS,
    p.SIGMA_P,
    p.SIGMA_V,
    p.N_CAL,
    p.MAX_STEPS_OPTION,
    p.MARGINALS,
    p.DEPENDENCE,
    p.TEMPORAL_PHI,
    p.SCENE,
    p.COMBINE,
    p.PLANNER,
    Option("engine", "batch", "batch | pymunk", kind=str, parse=_engine, sweep=False),
    Option(
        "chunk_trials",
        str(DEFAULT_CHUNK_TRIALS),
        "trials per chunk (memory, not results)",
        kind=int,
        lo=1,
        hi=p.MAX_TRIALS,
        sweep=False,
    ),
)
_DEFAULT = {o.key: o.value for o in OPTIONS}


@dataclass(frozen=True)
class ClosedLoopConfig(p.ClosedLoopModel):
    """Parameters of a closed-loop batch; conditions are rho x interface x alpha.

    Defaults: `OPTIONS`.
    """

    rho: tuple[float, ...] = _DEFAULT["rho"]
    interfaces: tuple[str, ...] = _DEFAULT["interface"]
    alpha: tuple[float, ...] = _DEFAULT["alpha"]
    trials: int = _DEFAULT["trials"]  # matched trials per condition
    seed: int = _DEFAULT["seed"]
    radius: float = _DEFAULT["radius"]  # conflict radius [m]
    sigma_p: float = _DEFAULT["sigma_p"]  # [m]
    sigma_v: float = _DEFAULT["sigma_v"]  # [m/s]
    n_cal: int = _DEFAULT["n_cal"]  # calibration samples of the empirical interface
    engine: str = _DEFAULT["engine"]  # batch | pymunk
    chunk_trials: int = _DEFAULT["chunk_trials"]  # trials per chunk (memory, not results)
    scenario: CrossingScenario = field(default=PAPER_SCENARIO)
    marginals: str = _DEFAULT["marginals"]  # marginal law of each module's error
    dependence: str = _DEFAULT["dependence"]  # copula coupling the two errors
    temporal_phi: float = _DEFAULT["temporal_phi"]  # AR(1) coefficient across steps
    scene: str = _DEFAULT["scene"]  # a scene's name or file ("": section 4's crossing)
    combine: str = _DEFAULT["combine"]  # how a scene's per-obstacle risks combine
    planner: str = _DEFAULT["planner"]  # the registered planner (planners.base.PLANNERS)

    def __post_init__(self) -> None:
        """Refuse a value the options would refuse (ValueError naming the field and its
        valid range): a config made in Python is checked as the command line's is."""
        check_fields(self, OPTIONS)
        if not isinstance(self.scenario, CrossingScenario):
            raise ValueError(f"ClosedLoopConfig.scenario: {self.scenario!r} is not a scenario")
        p.check_planner("ClosedLoopConfig.planner", self.planner)

    def conditions(self) -> list[Condition]:
        """rho-major, then interface, then alpha."""
        return [
            Condition(rho, name, alpha)
            for rho in self.rho
            for name in self.interfaces
            for alpha in self.alpha
        ]

    def as_dict(self) -> dict:
        """The config as plain values; a scene's whole description when it has one (and
        without the scene keys when it has none, as before scenes); the planner only when
        it is not the default (the default's configs are as before planners)."""
        d = asdict(self)
        d["scenario"] = asdict(self.scenario)
        p.without_defaults_left_out(d)
        if not self.scene:
            del d["scene"], d["combine"]
        else:
            from sim.model.scenefile import scene_description

            d["scene"] = scene_description(self.scene_model())
        return d

    @property
    def dt(self) -> float:
        """The control step of the trials [s] (the scene's robot's, with a scene)."""
        return self.scene_model().robot.dt if self.scene else self.scenario.dt

    @property
    def through_scene(self) -> bool:
        """Whether section 4's crossing runs through the scene engine: without a scene,
        under a planner other than go-stop (as the scene `crossing`, `crossing_scene`)."""
        return not self.scene and self.planner != DEFAULT_PLANNER

    @property
    def on_scene_engine(self) -> bool:
        """Whether the trials run through the scene engine: a scene, or `through_scene`."""
        return bool(self.scene) or self.through_scene

    def scene_model(self):
        """The `Scene` of `scene`, its step limit from the scenario's when set apart from
        the scene's default by --max-steps (None without a scene)."""
        return p.config_scene(self, OPTIONS, self.scenario.max_steps) if self.scene else None


@dataclass(frozen=True)
class ClosedLoopResult:
    """The outcomes of every condition, in the config's order."""

    conditions: list[Condition]
    outcomes: list[TrialOutcomes]
    scene_outcomes: list[SceneOutcomes] | None = None  # a scene's, beside section 4's

    def at(self, rho: float, interface: str, alpha: float) -> TrialOutcomes:
        """The outcomes of one condition."""
        for c, o in zip(self.conditions, self.outcomes, strict=True):
            if (c.rho, c.interface, c.alpha) == (rho, interface, alpha):
                return o
        raise KeyError((rho, interface, alpha))


def config_from(values: dict) -> ClosedLoopConfig:
    """The config of checked option values (`sim.options.read_all(OPTIONS, ...)`)."""
    if values["scene"]:
        scene = p.scene_of(values, OPTIONS)  # refused here, in one line, before any work
        defaults = {o.key: o.value for o in OPTIONS}
        if values["rho"] == defaults["rho"] and not p.reads_rho(scene):
            values = {**values, "rho": (0.0,)}  # every rho would give the same rows
    else:
        p.check_error_model(values)
    scenario = replace(PAPER_SCENARIO, max_steps=values["max_steps"])
    return ClosedLoopConfig(**config_fields(OPTIONS, values), scenario=scenario)


def run_closedloop(
    config: ClosedLoopConfig,
    progress: Callable[[int], None] | None = None,
    *,
    first_trial: int = 0,
    trials: int | None = None,
    residuals: ResidualLog | None = None,
) -> ClosedLoopResult:
    """Run every condition of `config` on the same matched trials.

    Args:
        progress: Called with the number of trials of each finished chunk.
        first_trial, trials: Run only trials [first_trial, first_trial + trials) (default:
            all of the config's trials); a trial's outcome does not depend on the range.
        residuals: A `residual_log(config)` to fill with the residuals of the first
            condition of each rho (`sim.experiments.residuals`); the outcomes are the same
            with or without it. Without a scene the crossing is run once more for it,
            through the scene engine on the scene `crossing` (section 4 bit for bit).

    Without a scene, under a planner other than go-stop, the crossing runs through the
    scene engine as the scene `crossing` (`crossing_scene`): section 4's engines implement
    go/stop only.
    """
    conditions = config.conditions()
    chunk = config.chunk_trials if config.engine == "batch" else TRIAL_BLOCK
    n = config.trials if trials is None else trials
    model = SceneModel.of(config.engine_model(), config.planner)
    if config.on_scene_engine:
        scene_outcomes = run_scene_batch(
            [(c, config.combine if config.scene else "product") for c in conditions],
            n,
            config.scene_model() if config.scene else crossing_scene(config),
            model,
            first_trial=first_trial,
            chunk_trials=chunk,
            on_chunk=progress,
            engine=config.engine,
            observers=None if residuals is None else residuals.observers(conditions),
        )
        outcomes = [o.crossing() for o in scene_outcomes]
        # the crossing run through the scene engine reports as the crossing (no obstacles)
        return ClosedLoopResult(conditions, outcomes, scene_outcomes if config.scene else None)
    outcomes = run_batch(
        conditions,
        n,
        first_trial=first_trial,
        chunk_trials=chunk,
        on_chunk=progress,
        engine=config.engine,
        model=config.engine_model(),
    )
    if residuals is not None:
        firsts = _firsts(conditions)
        run_scene_batch(
            [(c, "product") for c in firsts],
            n,
            residuals.scene,
            model,
            first_trial=first_trial,
            chunk_trials=chunk,
            engine=config.engine,
            observers=residuals.observers(firsts),
        )
    return ClosedLoopResult(conditions, outcomes)


def _firsts(conditions: list[Condition]) -> list[Condition]:
    """The first condition of each rho, in order."""
    first_of: dict[float, Condition] = {}
    for c in conditions:
        first_of.setdefault(c.rho, c)
    return list(first_of.values())


def residual_log(config: ClosedLoopConfig) -> ResidualLog:
    """An empty residual log of `config`'s batch, for `run_closedloop(residuals=)`: of its
    scene, or of section 4's crossing as the scene `crossing` (`crossing_scene`)."""
    scene = config.scene_model() if config.scene else crossing_scene(config)
    description = {
        "command": "closedloop",
        "scene": scene.name,
        "source": scene.source,
        "seed": config.seed,
        "trials": config.trials,
    }
    return ResidualLog(scene, description)


def condition_row(condition: Condition, outcomes: TrialOutcomes, dt: float) -> dict:
    """The JSON row of one condition (results only, no timings)."""
    stats = aggregate(outcomes, dt)
    return {
        "rho": condition.rho,
        "interface": condition.interface,
        "alpha": condition.alpha,
        **stats,
    }


def closedloop_rows(config: ClosedLoopConfig, result: ClosedLoopResult) -> list[dict]:
    """The JSON rows of every condition, in the config's order."""
    return [
        condition_row(c, o, config.dt)
        for c, o in zip(result.conditions, result.outcomes, strict=True)
    ]


def closedloop_document(config: ClosedLoopConfig, result: ClosedLoopResult) -> dict:
    rows = closedloop_rows(config, result)
    document = {"config": config.as_dict(), "rows": rows}
    if result.scene_outcomes is not None:
        document["obstacles"] = obstacle_rows(config, result)
    document["comparisons"] = comparisons(config, result)
    return document


def obstacle_rows(config: ClosedLoopConfig, result: ClosedLoopResult) -> list[dict]:
    """A scene's own rows, one per condition: per-obstacle collisions and first hits, and
    the mean combined risk of the go decisions beside the realised collision rate."""
    return [
        {"rho": c.rho, "interface": c.interface, "alpha": c.alpha, "combine": config.combine,
         **obstacle_statistics(o)}
        for c, o in zip(result.conditions, result.scene_outcomes, strict=True)
    ]  # fmt: skip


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
    """One row per trial x condition, as a pyarrow Table.

    The interface column is dictionary-encoded, built from its codes (names in order of
    first appearance), never from a Python list of one string per row.
    """
    import pyarrow as pa

    n = config.trials
    pairs = list(zip(result.conditions, result.outcomes, strict=True))
    names = list(dict.fromkeys(c.interface for c, _ in pairs))
    codes = np.repeat(np.array([names.index(c.interface) for c, _ in pairs], dtype=np.int32), n)

    def column(value) -> np.ndarray:
        return np.concatenate([value(c, o) for c, o in pairs])

    outcomes = [o.columns(config.dt) for _, o in pairs]
    return pa.table(
        {
            "rho": column(lambda c, o: np.full(n, c.rho)),
            "interface": pa.DictionaryArray.from_arrays(codes, pa.array(names, pa.string())),
            "alpha": column(lambda c, o: np.full(n, c.alpha)),
            "trial": np.tile(np.arange(n, dtype=np.int64), len(pairs)),
            **{k: np.concatenate([o[k] for o in outcomes]) for k in OUTCOME_COLUMNS},
        }
    )


def contrasts(config: ClosedLoopConfig, result: ClosedLoopResult, reference: str) -> list[dict]:
    """Paired (matched-trial) differences of every interface from `reference`.

    Per (rho, alpha, interface): the mean stop-step difference and its paired standard
    error, the collision counts and the collision ratio with its delta-method standard
    error, sd(log ratio) = sqrt(1/a + 1/b - 2 n11 / (a b)) for matched binary outcomes.
    """
    by_condition = {
        (c.rho, c.interface, c.alpha): o
        for c, o in zip(result.conditions, result.outcomes, strict=True)
    }
    rows = []
    for rho in config.rho:
        for alpha in config.alpha:
            ref = by_condition.get((rho, reference, alpha))
            if ref is None:
                continue
            for name in config.interfaces:
                if name == reference:
                    continue
                o = by_condition[(rho, name, alpha)]
                diff = o.stop_steps.astype(float) - ref.stop_steps.astype(float)
                a = int(np.count_nonzero(o.collided))
                b = int(np.count_nonzero(ref.collided))
                both = int(np.count_nonzero(o.collided & ref.collided))
                ratio = a / b if b else float("nan")
                if a and b:
                    ratio_se = ratio * float(np.sqrt(max(1 / a + 1 / b - 2 * both / (a * b), 0)))
                else:
                    ratio_se = float("nan")
                rows.append(
                    {
                        "rho": rho,
                        "alpha": alpha,
                        "interface": name,
                        "reference": reference,
                        "stop_steps_difference": float(np.mean(diff)),
                        "stop_steps_difference_se": metrics.mean_standard_error(diff),
                        "collisions": a,
                        "reference_collisions": b,
                        "both_collided": both,
                        "collision_ratio": ratio,
                        "collision_ratio_se": ratio_se,
                    }
                )
    return rows


def collided_indices(config, result) -> dict[tuple[float, float], np.ndarray]:
    """(rho, alpha) -> sorted trial indices that collided under any interface."""
    out: dict[tuple[float, float], np.ndarray] = {}
    for condition, outcomes in zip(result.conditions, result.outcomes, strict=True):
        key = (condition.rho, condition.alpha)
        hit = np.asarray(outcomes.collided, dtype=bool)
        out[key] = out[key] | hit if key in out else hit.copy()
    return {key: np.flatnonzero(hit) for key, hit in out.items()}
