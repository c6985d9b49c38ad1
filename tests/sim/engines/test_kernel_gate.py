"""The compiled kernel runs only the rule it implements (`compiled_table`, its one check).

A subclass of the scenario, the controller, the error law or the temporal dependence may
change what the kernel writes out; each is refused (no table), so its condition runs the
NumPy path and gets the NumPy path's outcomes, trial by trial, whatever the engine.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimators import GaussianErrorLaw
from estimators.laws import TemporalDependence
from planners import CrossingController
from sim.engines import EngineModel, run_batch, step_rule
from sim.engines.batch import run_chunk
from sim.engines.compiled import CompiledConditions, compiled_table
from sim.model.deployment import Condition
from sim.model.randomness import TrialDraws
from sim.model.scenario import PAPER_SCENARIO, CrossingScenario

TRIALS = 4000  # [trials] enough for collisions at rho = +0.9 under independence
CONDITION = Condition(0.9, "independence", 0.05)
MODEL = EngineModel(
    seed=20260719, sigma_p=0.30, sigma_v=0.20, radius=0.50, n_cal=1000, scenario=PAPER_SCENARIO
)


@dataclasses.dataclass(frozen=True)
class NoContactScenario(CrossingScenario):
    """The paper's world whose boxes never overlap at an instant."""

    def overlaps(self, robot_x, obstacle_y):
        return np.zeros(np.broadcast(robot_x, obstacle_y).shape, dtype=bool)


class AlwaysGo(CrossingController):
    """A planner that goes whatever the risk."""

    def plan(self, interface, robot_x, y_hat, v_hat):
        tau, prediction, risk, _ = super().plan(interface, robot_x, y_hat, v_hat)
        return tau, prediction, risk, np.ones(np.shape(robot_x), dtype=bool)


class DoubledLaw(GaussianErrorLaw):
    """The paper's law with every error doubled."""

    def from_standard_normals(self, z1, z2):
        e_p, e_v = super().from_standard_normals(z1, z2)
        return 2.0 * e_p, 2.0 * e_v


class FrozenErrors(TemporalDependence):
    """Errors drawn once, at the first step, and kept."""

    def advance(self, previous, z):
        return z if previous is None else previous


def _draws(scenario: CrossingScenario) -> TrialDraws:
    return TrialDraws(MODEL.seed, 0, TRIALS, scenario)


def _variant(kind: str):
    """(rule, scenario) of one refused variant of the paper's rule."""
    rule = step_rule(CONDITION, MODEL)
    if kind == "scenario":
        scenario = NoContactScenario()
        return step_rule(CONDITION, dataclasses.replace(MODEL, scenario=scenario)), scenario
    if kind == "controller":
        c = rule.controller
        controller = AlwaysGo(c.alpha, c.radius, c.speed, c.commit_x)
        return dataclasses.replace(rule, controller=controller), PAPER_SCENARIO
    if kind == "law":
        law = DoubledLaw(rule.law.sigma_p, rule.law.sigma_v, rule.law.rho)
        return dataclasses.replace(rule, law=law), PAPER_SCENARIO
    return dataclasses.replace(rule, temporal=FrozenErrors(0.0)), PAPER_SCENARIO


def test_the_paper_rule_runs_compiled():
    """The reference point of the tests below: the paper's rule has a table."""
    assert compiled_table(step_rule(CONDITION, MODEL), PAPER_SCENARIO) is not None


@pytest.mark.parametrize("kind", ["scenario", "controller", "law", "temporal"])
def test_a_subclass_is_refused_and_runs_the_numpy_path(kind):
    """No table for the variant; the batch engine, compiled where it may, gives the NumPy
    path's outcomes, and they differ from the paper rule's (the subclass matters)."""
    rule, scenario = _variant(kind)
    assert compiled_table(rule, scenario) is None
    engine = CompiledConditions([rule], scenario, threads=1, compiled=True)
    assert engine.general == [0] and not engine.fast
    (fast,) = engine(_draws(scenario))
    numpy_path = run_chunk(_draws(scenario), rule, scenario)
    assert fast.equals(numpy_path)
    (paper,) = run_batch([CONDITION], TRIALS, model=MODEL, engine="compiled")
    assert not fast.equals(paper)


def test_a_scenario_subclass_gets_its_own_contact_rule():
    """A scenario whose `overlaps` never holds has no discrete collision through any engine
    path, where the paper's box rule has some on the same trials."""
    model = dataclasses.replace(MODEL, scenario=NoContactScenario())
    (paper,) = run_batch([CONDITION], TRIALS, model=MODEL, engine="compiled")
    assert paper.collided.sum() > 0
    for engine in ("batch", "compiled", "numpy"):
        (o,) = run_batch([CONDITION], TRIALS, model=model, engine=engine)
        assert not o.collided.any(), engine
