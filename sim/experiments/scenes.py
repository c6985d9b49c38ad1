"""The scene study: every scene under every interface, correlation and risk combination.

For each scene, the same matched trials (`sim.model.scene_draws`) run under every condition
(rho x interface x combine), so differences between interfaces, and between `product` and
`union`, are paired. A scene's trials are split into tasks of `TASK_TRIALS`; a trial's
outcome depends on nothing but (seed, scene, trial index), so the results do not depend on
how many workers ran the tasks.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from planners.base import COMBINE
from sim.engines.scene_run import SceneModel, run_scene_batch
from sim.errors import UsageError
from sim.experiments import parameters as p
from sim.model.deployment import Condition
from sim.model.outcomes import OUTCOME_COLUMNS, aggregate
from sim.model.randomness import TRIAL_BLOCK
from sim.model.scene import Scene
from sim.model.scene_outcomes import SceneOutcomes, obstacle_statistics
from sim.options import Option, Words, check_fields, config_fields

TASK_TRIALS = 2 * TRIAL_BLOCK  # trials of one task [trials]
COMBINES = COMBINE  # how per-obstacle risks combine


def _study_names() -> tuple[str, ...]:
    """The word ``all``: the built-in scenes, then the installed plug-ins' (`scene_names`);
    refused while an installed scene plug-in is broken, which it would leave out unseen."""
    from sim.model.scenefile import SCENES, scene_names

    problems = SCENES.problems()
    if problems:
        raise UsageError(f"--scenes all: {problems[0].line()}")
    return scene_names()


def _combine(text: str) -> str:
    if text not in COMBINES:
        raise ValueError(f"'{text}' is not one of {', '.join(COMBINES)}")
    return text


OPTIONS: tuple[Option, ...] = (
    Option(
        "scenes",
        "all",
        "scenes, comma-separated: names or .toml files; all: every built-in scene and every "
        "installed plug-in's",
        kind=str,
        many=True,
        parse=p.SCENE.parse,
        expand=Words({"all": _study_names}),
    ),
    p.RHO.with_default("-0.9,0,0.9"),
    p.INTERFACE.with_default("paper"),
    Option(
        "combine",
        "product,union",
        "how per-obstacle risks combine, comma-separated: product | union | max",
        kind=str,
        many=True,
        parse=_combine,
    ),
    Option("alpha", "0.05", "risk threshold", lo=0.0, hi=1.0, lo_open=True, hi_open=True),
    p.TRIALS.with_default("10000"),
    p.SEED,
    p.N_CAL,
    p.MARGINALS,
    p.DEPENDENCE,
    p.TEMPORAL_PHI,
    p.PLANNER,
)
_DEFAULT = {o.key: o.value for o in OPTIONS}


@dataclass(frozen=True)
class ScenesConfig:
    """The study's parameters (defaults: `OPTIONS`)."""

    scenes: tuple[str, ...] = _DEFAULT["scenes"]
    rho: tuple[float, ...] = _DEFAULT["rho"]
    interfaces: tuple[str, ...] = _DEFAULT["interface"]
    combine: tuple[str, ...] = _DEFAULT["combine"]
    alpha: float = _DEFAULT["alpha"]
    trials: int = _DEFAULT["trials"]
    seed: int = _DEFAULT["seed"]
    n_cal: int = _DEFAULT["n_cal"]
    marginals: str = _DEFAULT["marginals"]
    dependence: str = _DEFAULT["dependence"]
    temporal_phi: float = _DEFAULT["temporal_phi"]
    planner: str = _DEFAULT["planner"]  # the registered planner (planners.base.PLANNERS)

    def __post_init__(self) -> None:
        check_fields(self, OPTIONS)
        p.check_planner("ScenesConfig.planner", self.planner)

    def conditions(self) -> list[tuple[Condition, str]]:
        """rho-major, then interface, then combine."""
        return [
            (Condition(rho, name, self.alpha), combine)
            for rho in self.rho
            for name in self.interfaces
            for combine in self.combine
        ]

    def model(self) -> SceneModel:
        return SceneModel(
            self.seed, self.n_cal, self.marginals, self.dependence, self.temporal_phi,
            self.planner,
        )  # fmt: skip

    def scene_models(self) -> list[Scene]:
        from sim.model.scenefile import load_scene

        return [load_scene(text) for text in self.scenes]

    def as_dict(self) -> dict:
        from sim.model.scenefile import scene_description

        d = asdict(self)
        p.without_defaults_left_out(d)
        d["scenes"] = [scene_description(s) for s in self.scene_models()]
        return d


def config_from(values: dict) -> ScenesConfig:
    """The config of checked option values; every scene is loaded and checked against the
    correlations and the error law (one line each)."""
    for text in values["scenes"]:
        p.scene_of({**values, "scene": text}, ())
    return ScenesConfig(**config_fields(OPTIONS, values))


def scene_task(scene: Scene, conditions, model: SceneModel, first: int, count: int):
    """Trials [first, first + count) of `scene` under every condition (a worker's task)."""
    return run_scene_batch(conditions, count, scene, model, first_trial=first)


@dataclass(frozen=True)
class SceneStudy:
    """Every scene's outcomes: `outcomes[s][c]` for scene s and condition c."""

    config: ScenesConfig
    scenes: list[Scene]
    conditions: list[tuple[Condition, str]]
    outcomes: list[list[SceneOutcomes]]


def run_scenes(config: ScenesConfig, submit: Callable, progress=None) -> SceneStudy:
    """Run the study, its tasks handed to `submit(fn, *args)` (an executor's submit)."""
    scenes, conditions, model = config.scene_models(), config.conditions(), config.model()
    jobs = []
    for scene in scenes:
        starts = range(0, config.trials, TASK_TRIALS)
        jobs.append(
            [
                submit(scene_task, scene, conditions, model, a, min(TASK_TRIALS, config.trials - a))
                for a in starts
            ]
        )
    outcomes = []
    for scene_jobs in jobs:
        parts = []
        for job in scene_jobs:
            parts.append(job.result())
            if progress is not None:
                progress(len(parts[-1][0]))
        outcomes.append([SceneOutcomes.concatenate(list(c)) for c in zip(*parts, strict=True)])
    return SceneStudy(config, scenes, conditions, outcomes)


def study_rows(study: SceneStudy) -> list[dict]:
    """One row per scene x condition: section 4's statistics and the scene's own."""
    rows = []
    for scene, outcomes in zip(study.scenes, study.outcomes, strict=True):
        for (c, combine), o in zip(study.conditions, outcomes, strict=True):
            rows.append(
                {
                    "scene": scene.name,
                    "obstacles": scene.n_obstacles,
                    "rho": c.rho,
                    "interface": c.interface,
                    "combine": combine,
                    "alpha": c.alpha,
                    **aggregate(o.crossing(), scene.robot.dt),
                    **obstacle_statistics(o),
                }
            )
    return rows


def trials_table(study: SceneStudy):
    """One row per scene x condition x trial, as a pyarrow Table (dictionary-encoded
    names)."""
    import pyarrow as pa

    columns: dict[str, list] = {k: [] for k in ("scene", "rho", "interface", "combine", "trial")}
    outcome: dict[str, list] = {k: [] for k in (*OUTCOME_COLUMNS, "first_obstacle")}
    for scene, outcomes in zip(study.scenes, study.outcomes, strict=True):
        for (c, combine), o in zip(study.conditions, outcomes, strict=True):
            n = len(o)
            columns["scene"].append(np.full(n, scene.name, dtype=object))
            columns["rho"].append(np.full(n, c.rho))
            columns["interface"].append(np.full(n, c.interface, dtype=object))
            columns["combine"].append(np.full(n, combine, dtype=object))
            columns["trial"].append(np.arange(n, dtype=np.int64))
            for k, v in o.crossing().columns(scene.robot.dt).items():
                outcome[k].append(v)
            outcome["first_obstacle"].append(o.first_obstacle)
    data = {}
    for k, parts in {**columns, **outcome}.items():
        values = np.concatenate(parts)
        if values.dtype == object:
            data[k] = pa.array(values, pa.string()).dictionary_encode()
        else:
            data[k] = values
    return pa.table(data)


def telling_trials(study: SceneStudy, first: str = "independence", second: str = "oracle"):
    """Per scene, the trial that tells its story: at the highest rho, under the first
    combination, the first trial where `first` collided and `second` did not (else the
    first where any interface collided, else trial 0); as (scene, rho, combine, index)."""
    rho, combine = max(study.config.rho), study.config.combine[0]
    out = []
    for scene, outcomes in zip(study.scenes, study.outcomes, strict=True):
        at = {
            c.interface: o
            for (c, comb), o in zip(study.conditions, outcomes, strict=True)
            if c.rho == rho and comb == combine
        }
        hit = np.zeros(study.config.trials, dtype=bool)
        if first in at and second in at:
            hit = at[first].collided & ~at[second].collided
        if not hit.any():
            hit = np.logical_or.reduce([o.collided for o in at.values()])
        index = int(np.argmax(hit)) if hit.any() else 0
        out.append((scene, rho, combine, index))
    return out
