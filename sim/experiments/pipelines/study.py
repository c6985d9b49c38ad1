"""The pipeline study: scenes under estimator pipelines, closed loop and open loop.

Every scene runs under every pipeline variant (`variants`), with and without a common
error, on the same matched trials: a trial's world and every draw of section 11 come from
streams keyed by (seed, block, obstacle), whatever the pipeline, so differences between
pipelines, interfaces and combinations are paired. Interfaces: the paper's four, and
`tracker` where a Kalman filter publishes its P; combinations: `product` and `union` on
scenes of several obstacles, `product` alone on one obstacle (where every combination is
q_1). The conditions run at rho = 0: a pipeline's dependence is its own, and the injected
baseline is independent. A variant that the model refuses (a Kalman filter with a common
error) is reported as not run, with the model's reason.

Beside the closed loop, the open loop of each pipeline (`openloop`) measures its errors
against their closed forms on the first scene's step. Work is split into tasks (a block of
trials of one variant, or the open loop of one pipeline) handed to an executor; no result
depends on how many workers ran them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from planners.base import COMBINE
from sim.engines.scene_run import SceneModel, run_scene_batch
from sim.errors import UsageError
from sim.experiments import parameters as p
from sim.experiments.pipelines import openloop as ol
from sim.experiments.pipelines import variants as pv
from sim.model.deployment import Condition
from sim.model.outcomes import OUTCOME_COLUMNS, aggregate
from sim.model.randomness import TRIAL_BLOCK
from sim.model.scene import Q_RANGE, Scene
from sim.model.scene_outcomes import SceneOutcomes, obstacle_statistics
from sim.options import Option, check_fields, config_fields

TASK_TRIALS = 10 * TRIAL_BLOCK  # trials of one task [trials] (a task builds its rules once)
COMBINES = COMBINE  # how per-obstacle risks combine
RHO = 0.0  # every condition's rho: pipelines make their own dependence
OPENLOOP_LEVEL = 0.95  # the open loop's nominal coverage
STUDY_INTERFACES = "independence,empirical,oracle,robust,tracker"
OPENLOOP_VARIANTS = "difference,kalman,mismatched,difference+common,injected+common"


def _combine(text: str) -> str:
    if text not in COMBINES:
        raise ValueError(f"'{text}' is not one of {', '.join(COMBINES)}")
    return text


_DEFAULT_PARAMS = pv.PipelineParameters()
_POSITIVE = dict(lo=0.0, lo_open=True, hi=1e12)

OPTIONS: tuple[Option, ...] = (
    Option("scenes", "crossing,two-lanes,diagonal",
           "scenes, comma-separated: built-in names or .toml files (their obstacles' errors "
           "are replaced by each pipeline's)", kind=str, many=True, parse=p.SCENE.parse),
    Option("pipelines", "all",
           "pipeline variants, comma-separated: " + ", ".join(pv.VARIANTS) + "; all: every one",
           kind=str, many=True, parse=pv.parse_variant, expand={"all": pv.VARIANTS}),
    p.INTERFACE.with_default(
        STUDY_INTERFACES,
        "interfaces, comma-separated: the registry's names (tracker runs on the Kalman "
        "variants only); paper: the paper's four",
    ),
    Option("combine", "product,union",
           "how per-obstacle risks combine on scenes of several obstacles (one obstacle: the "
           "first alone), comma-separated: product | union | max",
           kind=str, many=True, parse=_combine),
    Option("alpha", "0.05", "risk threshold", lo=0.0, hi=1.0, lo_open=True, hi_open=True),
    p.TRIALS.with_default("10000"),
    p.SEED,
    p.N_CAL,
    Option("difference_sigma_z", str(_DEFAULT_PARAMS.difference_sigma_z),
           "difference pipeline: detection noise along the lane [m]", **_POSITIVE),
    Option("window", str(_DEFAULT_PARAMS.window), "difference pipeline: window m [steps]",
           kind=int, lo=1, hi=10_000),
    Option("kalman_sigma_z", str(_DEFAULT_PARAMS.kalman_sigma_z),
           "Kalman pipelines: detection noise along the lane [m]", **_POSITIVE),
    Option("q", str(_DEFAULT_PARAMS.q),
           "Kalman pipelines: the filter's acceleration noise along the lane [m/s^2]",
           lo=Q_RANGE[0], hi=Q_RANGE[1]),
    Option("q_ratio", str(_DEFAULT_PARAMS.q_ratio),
           "mismatched filter: q_true / q", lo=0.0, lo_open=True, hi=1e6),
    Option("common_phi", str(_DEFAULT_PARAMS.common_phi),
           "common error: AR(1) coefficient per step", lo=0.0, hi=1.0, hi_open=True),
    Option("common_sigma", str(_DEFAULT_PARAMS.common_sigma),
           "common error: stationary sd per route axis [m]", **_POSITIVE),
    Option("openloop", OPENLOOP_VARIANTS,
           "pipeline variants of the open loop, comma-separated", kind=str, many=True,
           parse=pv.parse_variant, expand={"all": pv.VARIANTS}),
    Option("openloop_runs", "100000", "open loop: independent runs per pipeline",
           kind=int, lo=10, hi=p.MAX_SAMPLES),
    Option("openloop_step", "40", "open loop: the step measured", kind=int, lo=10, hi=100_000),
    Option("openloop_tau", "0.5,1,2", "open loop: horizons of the future position [s]",
           many=True, lo=0.0, hi=1e3),
)  # fmt: skip
_DEFAULT = {o.key: o.value for o in OPTIONS}


@dataclass(frozen=True)
class PipelinesConfig:
    """The study's parameters (defaults: `OPTIONS`)."""

    scenes: tuple[str, ...] = _DEFAULT["scenes"]
    pipelines: tuple[str, ...] = _DEFAULT["pipelines"]
    interfaces: tuple[str, ...] = _DEFAULT["interface"]
    combine: tuple[str, ...] = _DEFAULT["combine"]
    alpha: float = _DEFAULT["alpha"]
    trials: int = _DEFAULT["trials"]
    seed: int = _DEFAULT["seed"]
    n_cal: int = _DEFAULT["n_cal"]
    difference_sigma_z: float = _DEFAULT["difference_sigma_z"]
    window: int = _DEFAULT["window"]
    kalman_sigma_z: float = _DEFAULT["kalman_sigma_z"]
    q: float = _DEFAULT["q"]
    q_ratio: float = _DEFAULT["q_ratio"]
    common_phi: float = _DEFAULT["common_phi"]
    common_sigma: float = _DEFAULT["common_sigma"]
    openloop: tuple[str, ...] = _DEFAULT["openloop"]
    openloop_runs: int = _DEFAULT["openloop_runs"]
    openloop_step: int = _DEFAULT["openloop_step"]
    openloop_tau: tuple[float, ...] = _DEFAULT["openloop_tau"]

    def __post_init__(self) -> None:
        check_fields(self, OPTIONS)
        self.parameters()  # checked as a whole
        if self.openloop_step < self.window:
            raise ValueError(
                f"PipelinesConfig.openloop_step: {self.openloop_step} is before the "
                f"difference window's lag {self.window} (give at least {self.window})"
            )

    def parameters(self) -> pv.PipelineParameters:
        names = [f.name for f in pv.PipelineParameters.__dataclass_fields__.values()]
        return pv.PipelineParameters(**{k: getattr(self, k) for k in names})

    def model(self) -> SceneModel:
        return SceneModel(self.seed, self.n_cal)

    def scene_models(self) -> list[Scene]:
        from sim.model.scenefile import load_scene

        return [load_scene(text) for text in self.scenes]

    def combines(self, scene: Scene) -> tuple[str, ...]:
        """The combinations run on `scene`: one obstacle, the first alone (all are q_1)."""
        return self.combine if scene.n_obstacles > 1 else self.combine[:1]

    def conditions(self, scene: Scene, variant: str) -> list[tuple[Condition, str]]:
        """Interface-major, then combination; the interfaces the variant serves."""
        return [
            (Condition(RHO, name, self.alpha), combine)
            for name in self.interfaces
            if pv.serves(variant, name)
            for combine in self.combines(scene)
        ]

    def as_dict(self) -> dict:
        from sim.model.scenefile import scene_description

        d = asdict(self)
        d["scenes"] = [scene_description(s) for s in self.scene_models()]
        d["rho"] = RHO
        d["openloop_level"] = OPENLOOP_LEVEL
        return d


def config_from(values: dict) -> PipelinesConfig:
    """The config of checked option values (each scene was loaded when its name was read:
    a scene that does not load is refused there, in one line).

    Raises:
        UsageError: an open-loop step before the difference window's lag.
    """
    if values["openloop_step"] < values["window"]:
        raise UsageError(
            f"--openloop-step: {values['openloop_step']} is before the difference window's "
            f"lag (--window {values['window']}): give at least {values['window']}"
        )
    return PipelinesConfig(**config_fields(OPTIONS, values))


@dataclass(frozen=True)
class VariantRun:
    """One scene under one variant: its scene and outcomes, or why it was not run.

    Attributes:
        base: The scene as loaded.
        variant: The variant's name.
        scene: The variant's scene (None: not run).
        reason: Why it was not run ("" when it ran).
        conditions: (Condition, combine) in order.
        outcomes: One `SceneOutcomes` per condition.
    """

    base: Scene
    variant: str
    scene: Scene | None
    reason: str
    conditions: list[tuple[Condition, str]]
    outcomes: list[SceneOutcomes]

    @property
    def ran(self) -> bool:
        return self.scene is not None

    def outcome(self, interface: str, combine: str) -> SceneOutcomes | None:
        for (c, comb), o in zip(self.conditions, self.outcomes, strict=True):
            if c.interface == interface and comb == combine:
                return o
        return None


@dataclass(frozen=True)
class OpenLoopPipeline:
    """The open loop of one variant: its pipeline and rows, or why it was not run."""

    variant: str
    axis: ol.AxisPipeline | None
    reason: str
    rows: list[dict]


@dataclass(frozen=True)
class PipelineStudy:
    config: PipelinesConfig
    runs: list[VariantRun]
    openloop: list[OpenLoopPipeline]


def variant_runs(config: PipelinesConfig) -> list[tuple[Scene, str, Scene | None, str]]:
    """(base scene, variant, its scene or None, the reason it is not run), scene-major."""
    params = config.parameters()
    out = []
    for base in config.scene_models():
        for variant in config.pipelines:
            try:
                out.append((base, variant, pv.variant_scene(base, variant, params), ""))
            except ValueError as exc:
                out.append((base, variant, None, str(exc)))
    return out


def task_cost(config: PipelinesConfig, base: Scene, variant: str, scene: Scene | None) -> float:
    """A rough relative cost of a variant's trials: obstacles x conditions, a Kalman
    filter's about three times an injected axis's (0: not run)."""
    if scene is None:
        return 0.0
    filters = 3.0 if pv.estimator_of(variant) == "kalman" else 1.0
    return scene.n_obstacles * len(config.conditions(base, variant)) * filters


def scene_task(scene: Scene, conditions, model: SceneModel, first: int, count: int):
    """Trials [first, first + count) of `scene` under every condition (a worker's task)."""
    return run_scene_batch(conditions, count, scene, model, first_trial=first)


def openloop_axis(config: PipelinesConfig, variant: str) -> ol.AxisPipeline:
    """The open loop's pipeline of a variant: obstacle 1's along axis of the first scene's
    variant (the closed loop's very parameters).

    Raises:
        ValueError: a variant the model refuses.
    """
    base = config.scene_models()[0]
    scene = pv.variant_scene(base, variant, config.parameters())
    return ol.scene_axis_pipeline(scene, 0, 0, RHO)


def openloop_task(config: PipelinesConfig, variant: str, key: tuple[int, int]) -> list[dict]:
    """The open-loop rows of one variant (a worker's task)."""
    axis = openloop_axis(config, variant)
    return ol.openloop_rows(
        axis, runs=config.openloop_runs, step=config.openloop_step,
        horizons=config.openloop_tau, interfaces=config.interfaces, level=OPENLOOP_LEVEL,
        n_cal=config.n_cal, seed=config.seed, key=key,
    )  # fmt: skip


def run_pipelines(config: PipelinesConfig, submit: Callable, progress=None) -> PipelineStudy:
    """Run the study, its tasks handed to `submit(fn, *args)` (an executor's submit).

    The open loop's tasks go first (short), then each variant's blocks of trials, the
    heaviest first (`task_cost`) so that the last tasks to finish are short ones.
    """
    model = config.model()
    loops = []
    for variant in config.openloop:
        try:
            axis = openloop_axis(config, variant)
        except ValueError as exc:
            loops.append((variant, None, str(exc), None))
            continue
        loops.append((variant, axis, "", submit(openloop_task, config, variant, (0, 0))))
    planned = variant_runs(config)
    jobs: dict[int, list] = {}
    order = sorted(range(len(planned)), key=lambda j: -task_cost(config, *planned[j][:3]))
    for j in order:
        base, variant, scene, _ = planned[j]
        if scene is None:
            continue
        conditions = config.conditions(base, variant)
        jobs[j] = [
            submit(scene_task, scene, conditions, model, a, min(TASK_TRIALS, config.trials - a))
            for a in range(0, config.trials, TASK_TRIALS)
        ]
    runs = []
    for j, (base, variant, scene, reason) in enumerate(planned):
        if scene is None:
            runs.append(VariantRun(base, variant, None, reason, [], []))
            continue
        parts = []
        for job in jobs[j]:
            parts.append(job.result())
            if progress is not None:
                progress(len(parts[-1][0]))
        outcomes = [SceneOutcomes.concatenate(list(c)) for c in zip(*parts, strict=True)]
        runs.append(VariantRun(base, variant, scene, "", config.conditions(base, variant),
                               outcomes))  # fmt: skip
    openloop = [
        OpenLoopPipeline(variant, axis, reason, [] if job is None else job.result())
        for variant, axis, reason, job in loops
    ]
    return PipelineStudy(config, runs, openloop)


# --- rows -------------------------------------------------------------------------------


def paired_difference(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Per 10k trials: the mean of a - b over matched trials and its standard error."""
    d = a.astype(np.int64) - b.astype(np.int64)
    n = d.size
    if n < 2:
        return float(1e4 * d.sum() / n) if n else float("nan"), float("nan")
    return float(1e4 * int(d.sum()) / n), float(1e4 * d.std(ddof=1) / np.sqrt(n))


def same_decisions(a: SceneOutcomes, b: SceneOutcomes | None) -> bool:
    """Whether two conditions ended every matched trial alike (collisions, stops, steps)."""
    return b is not None and all(
        np.array_equal(getattr(a, k), getattr(b, k))
        for k in ("collided", "swept_collided", "stop_steps", "steps")
    )


def reports(scene: Scene) -> dict:
    """Obstacle 1's along-lane reports in the variant (stationary): sigma_p, sigma_v, the
    hidden correlation, and a filter's own sigmas."""
    d = ol.scene_axis_pipeline(scene, 0, 0, RHO).describe()
    out = {"sigma_p": d["reported_sigma_p"], "sigma_v": d["reported_sigma_v"],
           "hidden_rho": d["hidden_rho"]}  # fmt: skip
    out["filter_sigma_p"] = d.get("filter_sigma_p")
    out["filter_sigma_v"] = d.get("filter_sigma_v")
    return out


def study_rows(study: PipelineStudy) -> list[dict]:
    """One row per scene x variant x condition (section 4's statistics, the scene's own,
    the paired excess over the oracle and over the first combination), and one row per
    variant not run (status "not run" and its reason)."""
    rows = []
    first = study.config.combine[0]
    for run in study.runs:
        head = {
            "scene": run.base.name,
            "obstacles": run.base.n_obstacles,
            "pipeline": run.variant,
            "estimator": pv.estimator_of(run.variant),
            "common": pv.has_common(run.variant),
        }
        if not run.ran:
            rows.append({**head, "status": "not run", "reason": run.reason})
            continue
        info = reports(run.scene)
        for (c, combine), o in zip(run.conditions, run.outcomes, strict=True):
            oracle = run.outcome("oracle", combine)
            against = run.outcome(c.interface, first)
            excess = paired_difference(o.collided, oracle.collided) if oracle else (None, None)
            versus = (
                paired_difference(o.collided, against.collided)
                if against is not None and combine != first
                else (None, None)
            )
            rows.append(
                {**head, "status": "ran", "reason": "", "interface": c.interface,
                 "combine": combine, "alpha": c.alpha, **info,
                 **aggregate(o.crossing(), run.scene.robot.dt), **obstacle_statistics(o),
                 "identical_to_oracle": same_decisions(o, oracle),
                 "excess_over_oracle_per_10k": excess[0],
                 "excess_over_oracle_per_10k_se": excess[1],
                 f"excess_over_{first}_per_10k": versus[0],
                 f"excess_over_{first}_per_10k_se": versus[1]}
            )  # fmt: skip
    return rows


def openloop_table(study: PipelineStudy) -> list[dict]:
    """The open-loop rows, each with its variant's name (a variant not run: one row with
    its reason)."""
    out = []
    for loop in study.openloop:
        if loop.axis is None:
            out.append({"pipeline": loop.variant, "quantity": "not run", "reason": loop.reason})
            continue
        out.extend({"pipeline": loop.variant, **row} for row in loop.rows)
    return out


def openloop_pipelines(study: PipelineStudy) -> list[dict]:
    """Each open-loop pipeline's parameters and stationary reports."""
    return [
        {"variant": loop.variant, **loop.axis.describe()}
        for loop in study.openloop
        if loop.axis is not None
    ]


def variant_pipelines(study: PipelineStudy) -> list[dict]:
    """Each variant's parameters and stationary reports (obstacle 1's along axis on the
    first scene it ran on), or its reason for not running."""
    out = []
    for variant in study.config.pipelines:
        ran = [r for r in study.runs if r.variant == variant]
        done = next((r for r in ran if r.ran), None)
        if done is None:
            reason = ran[0].reason if ran else "no scene"
            out.append({"variant": variant, "pipeline": pv.estimator_of(variant),
                        "status": "not run", "reason": reason})  # fmt: skip
            continue
        axis = ol.scene_axis_pipeline(done.scene, 0, 0, RHO)
        out.append({"variant": variant, "status": "ran", **axis.describe()})
    return out


def _dictionary(values: list[np.ndarray], names: list[str]):
    """A dictionary-encoded string column from per-part index arrays."""
    import pyarrow as pa

    codes = np.concatenate(values) if values else np.empty(0, dtype=np.int32)
    indices = pa.array(codes.astype(np.int32))
    return pa.DictionaryArray.from_arrays(indices, pa.array(names, pa.string()))


def trials_table(study: PipelineStudy):
    """One row per scene x variant x condition x trial, as a pyarrow Table."""
    import pyarrow as pa

    names: dict[str, list[str]] = {k: [] for k in ("scene", "pipeline", "interface", "combine")}
    codes: dict[str, list] = {k: [] for k in names}
    trial, outcome = [], {k: [] for k in (*OUTCOME_COLUMNS, "first_obstacle")}

    def code(key: str, value: str) -> int:
        if value not in names[key]:
            names[key].append(value)
        return names[key].index(value)

    for run in study.runs:
        for (c, combine), o in zip(run.conditions, run.outcomes, strict=True):
            n = len(o)
            for key, value in (("scene", run.base.name), ("pipeline", run.variant),
                               ("interface", c.interface), ("combine", combine)):  # fmt: skip
                codes[key].append(np.full(n, code(key, value), dtype=np.int32))
            trial.append(np.arange(n, dtype=np.int64))
            for k, v in o.crossing().columns(run.scene.robot.dt).items():
                outcome[k].append(v)
            outcome["first_obstacle"].append(o.first_obstacle)
    data = {k: _dictionary(codes[k], names[k]) for k in names}
    data["trial"] = np.concatenate(trial) if trial else np.empty(0, dtype=np.int64)
    for k, parts in outcome.items():
        data[k] = np.concatenate(parts) if parts else np.empty(0)
    return pa.table(data)


# --- the trials worth replaying ----------------------------------------------------------


def telling_pairs(run: VariantRun) -> list[tuple[tuple[str, str], tuple[str, str]]]:
    """The (interface, combine) pairs whose disagreement tells the variant's story, in
    order of preference: with a common error on several obstacles, the oracle under the
    first combination against the oracle under the second; a mismatched filter, tracker
    against oracle; then independence against oracle (under the first combination)."""
    combines = list(dict.fromkeys(comb for _, comb in run.conditions))
    first = combines[0]
    pairs = []
    if pv.has_common(run.variant) and run.base.n_obstacles > 1 and len(combines) > 1:
        pairs.append((("oracle", first), ("oracle", combines[1])))
    if pv.base_of(run.variant) == "mismatched":
        pairs.append((("tracker", first), ("oracle", first)))
    pairs.append((("independence", first), ("oracle", first)))
    return pairs


def telling_trial(run: VariantRun) -> tuple[str, int, str]:
    """(combine, trial index, why): the first trial where a pair's first member collided
    and its second did not (`telling_pairs`, in order), else the first where any
    condition collided, else trial 0."""
    for (a, comb_a), (b, comb_b) in telling_pairs(run):
        oa, ob = run.outcome(a, comb_a), run.outcome(b, comb_b)
        if oa is None or ob is None:
            continue
        hit = oa.collided & ~ob.collided
        if hit.any():
            return comb_a, int(np.argmax(hit)), f"{a} ({comb_a}) collided, {b} ({comb_b}) did not"
    first = run.conditions[0][1]
    hit = np.logical_or.reduce([o.collided for o in run.outcomes])
    if hit.any():
        return first, int(np.argmax(hit)), "the first trial where any interface collided"
    return first, 0, "no interface collided: trial 0"


def recorded_runs(study: PipelineStudy) -> list[VariantRun]:
    """One run per variant that ran: on the first scene of several obstacles for a variant
    with a common error (its effect is across obstacles), else on the first scene."""
    out = []
    for variant in study.config.pipelines:
        ran = [r for r in study.runs if r.variant == variant and r.ran]
        if not ran:
            continue
        several = [r for r in ran if r.base.n_obstacles > 1]
        out.append(several[0] if pv.has_common(variant) and several else ran[0])
    return out
