"""Replay of one trial by its index, under one or several interfaces on the same world."""

from __future__ import annotations

from dataclasses import dataclass, field

from estimators import Interface
from estimators.dependence import TemporalDependence, make_error_law
from planners import CrossingController
from sim.engines.world import TrialRun, run_trial
from sim.model.deployment import deploy_interface
from sim.model.randomness import TrialDraws
from sim.model.scenario import CrossingScenario


@dataclass
class TrialReplay:
    """One matched world and its run under each interface.

    Attributes:
        index: Trial index within the batch.
        seed: Root seed.
        law: Joint law of the estimator errors.
        alpha: Risk threshold.
        radius: Conflict radius [m].
        scenario: Geometry and limits.
        obstacle_y0: Obstacle start position [m].
        obstacle_speed: Obstacle speed [m/s].
        runs: Interface name -> its run (steps and outcome).
        interfaces: Interface name -> the deployed interface.
    """

    index: int
    seed: int
    law: object
    alpha: float
    radius: float
    scenario: CrossingScenario
    obstacle_y0: float
    obstacle_speed: float
    runs: dict[str, TrialRun] = field(default_factory=dict)
    interfaces: dict[str, Interface] = field(default_factory=dict)


def replay_trial(
    index: int,
    *,
    rho: float,
    interfaces: list[str],
    alpha: float,
    seed: int,
    radius: float,
    sigma_p: float,
    sigma_v: float,
    n_cal: int,
    scenario: CrossingScenario,
    marginals: str = "gaussian",
    dependence: str = "gaussian",
    temporal_phi: float = 0.0,
) -> TrialReplay:
    """Run trial `index` of a batch in the pymunk world under each interface."""
    draws = TrialDraws(seed, index, index + 1, scenario)
    law = make_error_law(sigma_p, sigma_v, rho, marginals, dependence)
    temporal = TemporalDependence(temporal_phi)
    controller = CrossingController(
        alpha=alpha, radius=radius, speed=scenario.speed, commit_x=scenario.commit_x
    )

    def normals(k):
        z = draws.normals(k)
        return z[0, 0], z[1, 0]

    replay = TrialReplay(
        index=index,
        seed=seed,
        law=law,
        alpha=alpha,
        radius=radius,
        scenario=scenario,
        obstacle_y0=float(draws.obstacle_y0[0]),
        obstacle_speed=float(draws.obstacle_speed[0]),
    )
    for name in interfaces:
        interface = deploy_interface(name, law, seed, n_cal)
        replay.interfaces[interface.name] = interface
        replay.runs[interface.name] = run_trial(
            replay.obstacle_y0,
            replay.obstacle_speed,
            normals,
            law,
            interface,
            controller,
            scenario,
            temporal,
        )
    return replay
