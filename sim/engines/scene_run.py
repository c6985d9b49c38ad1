"""Running a batch of conditions on a scene's matched trials, with either engine.

As `sim.engines.run` for the crossing: trials in chunks, every condition of a batch on the
chunk's draws. Engines: "batch" (NumPy, `sim.engines.scene_batch`; the compiled kernel
implements only the crossing) and "pymunk" (`sim.engines.scene_world`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from estimators.laws import TemporalDependence, make_error_law
from planners.scene import ScenePlanner
from sim.engines.scene_batch import run_scene_chunk
from sim.engines.scene_step import AxisModel, SceneRule
from sim.model.deployment import Condition, deploy_interface
from sim.model.randomness import TRIAL_BLOCK
from sim.model.scene import AXES, Scene
from sim.model.scene_draws import SceneDraws
from sim.model.scene_outcomes import SceneOutcomes

SCENE_ENGINES = ("batch", "pymunk")
DEFAULT_SCENE_CHUNK = 8 * TRIAL_BLOCK  # trials per chunk [trials]


@dataclass(frozen=True)
class SceneModel:
    """What a scene's step rules need besides the scene and the condition.

    Attributes:
        seed: Root seed.
        n_cal: Calibration samples of the empirical and conformal interfaces.
        marginals, dependence: The error law family of every axis (section 2).
        temporal_phi: AR(1) coefficient of every axis's driving normals across steps.
    """

    seed: int
    n_cal: int = 1000
    marginals: str = "gaussian"
    dependence: str = "gaussian"
    temporal_phi: float = 0.0

    @classmethod
    def of(cls, model) -> SceneModel:
        """The scene's part of a crossing's `EngineModel` (a scene sets its own sigmas,
        radius and geometry)."""
        return cls(model.seed, model.n_cal, model.marginals, model.dependence, model.temporal_phi)


def axis_law(scene: Scene, i: int, axis: int, rho: float, model: SceneModel):
    """The error law of obstacle i's lane axis `axis` under the condition's rho (None:
    an exact axis)."""
    o = scene.obstacles[i]
    if o.exact(axis):
        return None
    rho_axis = o.rho_of(axis, rho)
    return make_error_law(
        o.sigma_p[axis], o.sigma_v[axis], rho_axis, model.marginals, model.dependence
    )


def scene_rule(
    condition: Condition, scene: Scene, model: SceneModel, combine: str = "product"
) -> SceneRule:
    """The step rule of one condition on a scene: every axis's law and interface, the planner.

    Obstacle i's axis a is calibrated on its own stream (`calibration_normals`, key (i, a));
    obstacle 1's along-lane axis on section 4's, so that `crossing` is section 4.
    """
    axes = []
    for i in range(scene.n_obstacles):
        pair = []
        for a in range(len(AXES)):
            law = axis_law(scene, i, a, condition.rho, model)
            if law is None:
                pair.append(None)
                continue
            key = () if (i, a) == (0, 0) else (i, a)
            interface = deploy_interface(condition.interface, law, model.seed, model.n_cal, key)
            pair.append(AxisModel(law, interface))
        axes.append(tuple(pair))
    robot = scene.robot
    planner = ScenePlanner(
        alpha=condition.alpha,
        radius=robot.radius,
        speed=robot.speed,
        commit=robot.commit,
        crossings=tuple(scene.crossing(i) for i in range(scene.n_obstacles)),
        combine=combine,
    )
    return SceneRule(tuple(axes), planner, TemporalDependence(model.temporal_phi))


def scene_chunk_engine(engine: str) -> Callable[[SceneDraws, SceneRule, Scene], SceneOutcomes]:
    if engine in ("batch", "numpy"):
        return run_scene_chunk
    if engine == "pymunk":
        from sim.engines.scene_world import run_scene_world_chunk

        return run_scene_world_chunk
    raise ValueError(f"unknown engine '{engine}'; valid: {', '.join(SCENE_ENGINES)}")


def run_scene_batch(
    conditions: Sequence[tuple[Condition, str]],
    trials: int,
    scene: Scene,
    model: SceneModel,
    *,
    engine: str = "batch",
    chunk_trials: int = DEFAULT_SCENE_CHUNK,
    first_trial: int = 0,
    on_chunk: Callable[[int], None] | None = None,
) -> list[SceneOutcomes]:
    """Run trials [first_trial, first_trial + trials) of `scene` under every
    (condition, combine); one `SceneOutcomes` per condition, in order. The result depends
    neither on `chunk_trials` nor on the engine."""
    if chunk_trials < 1:
        raise ValueError("chunk_trials must be at least 1")
    run_one = scene_chunk_engine(engine)
    rules = [scene_rule(c, scene, model, combine) for c, combine in conditions]
    parts: list[list[SceneOutcomes]] = [[] for _ in rules]
    stop = first_trial + trials
    for start in range(first_trial, stop, chunk_trials):
        draws = SceneDraws(model.seed, start, min(start + chunk_trials, stop), scene)
        for i, rule in enumerate(rules):
            parts[i].append(run_one(draws, rule, scene))
        draws.release()
        if on_chunk is not None:
            on_chunk(draws.n_trials)
    return [SceneOutcomes.concatenate(p) for p in parts]
