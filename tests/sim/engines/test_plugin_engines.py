"""Plug-in interfaces in the crossing's engines: compiled only when declared and equal to
NumPy, and a bad value stopped at its step with the plug-in named."""

from __future__ import annotations

import numpy as np
import pytest

from estimators.interfaces import INTERFACES, Independence
from estimators.registry import Origin, PluginError
from sim.engines import run_batch
from sim.engines.compiled import CompiledConditions, equal_to_numpy
from sim.engines.model import EngineModel
from sim.engines.run import step_rule
from sim.model.deployment import Condition
from sim.model.scenario import PAPER_SCENARIO

MODEL = EngineModel(
    seed=20260719, sigma_p=0.30, sigma_v=0.20, radius=0.50, n_cal=200, scenario=PAPER_SCENARIO
)
FIELDS = ("collided", "swept_collided", "first_collision_step", "stop_steps", "steps", "timed_out")


class Inflated(Independence):
    """The independence variance times 1.2, declared fit for the compiled engine."""

    kind = "inflated-engine-test"
    compiles = True

    def composed_variance(self, horizon):
        return 1.2 * super().composed_variance(horizon)


class Undeclared(Inflated):
    kind = "undeclared-engine-test"
    compiles = False


class Liar(Inflated):
    """Declares the capability, but gives a table's sorted distinct horizons another
    variance than a step's horizons: the kernel's table is not what NumPy sees."""

    kind = "liar-engine-test"

    def composed_variance(self, horizon):
        h = np.asarray(horizon)
        table = h.ndim == 1 and h.size > 1 and bool(np.all(np.diff(h) > 0))
        return (1.0 if table else 30.0) * super().composed_variance(horizon)


class NegativeLate(Independence):
    """A negative variance once the horizon is below 1 s (late in a trial)."""

    kind = "negative-late-engine-test"

    def composed_variance(self, horizon):
        v = super().composed_variance(horizon)
        return np.where(np.asarray(horizon) < 1.0, -v, v)


PLUGINS = (Inflated, Undeclared, Liar, NegativeLate)


@pytest.fixture(autouse=True)
def plugins():
    """The classes registered as a plug-in package's, for the test only."""
    for cls in PLUGINS:
        INTERFACES.register(cls.kind, cls, Origin("their-pkg", "1.0", f"their_pkg:{cls.__name__}"))
    yield
    for cls in PLUGINS:
        INTERFACES._parts.pop(cls.kind)
        INTERFACES._origins.pop(cls.kind)


def rule(name: str, rho: float = 0.6):
    return step_rule(Condition(rho, name, 0.05), MODEL)


def test_a_declared_plugin_runs_compiled_and_equals_numpy():
    pytest.importorskip("numba")
    compiled = CompiledConditions([rule(Inflated.kind)], PAPER_SCENARIO)
    assert compiled.fast == [0]
    conditions = [Condition(0.6, Inflated.kind, 0.05), Condition(-0.6, Inflated.kind, 0.05)]
    fast = run_batch(conditions, 3000, model=MODEL, engine="compiled")
    slow = run_batch(conditions, 3000, model=MODEL, engine="numpy")
    for a, b in zip(fast, slow, strict=True):
        for f in FIELDS:
            assert np.array_equal(getattr(a, f), getattr(b, f))
    assert sum(int(o.collided.sum()) for o in fast) > 0 or sum(
        int(o.stop_steps.sum()) for o in fast
    )


def test_an_undeclared_plugin_or_a_subclass_runs_in_numpy():
    pytest.importorskip("numba")
    assert CompiledConditions([rule(Undeclared.kind)], PAPER_SCENARIO).fast == []

    class Notebook(Independence):  # registered nowhere: not trusted as the built-in is
        pass

    r = rule("independence")
    object.__setattr__(r, "interface", Notebook(r.interface.reports))
    assert CompiledConditions([r], PAPER_SCENARIO).fast == []
    assert CompiledConditions([rule("independence")], PAPER_SCENARIO).fast == [0]


def test_a_plugin_that_fails_the_equality_test_runs_in_numpy():
    pytest.importorskip("numba")
    assert not equal_to_numpy(rule(Liar.kind), PAPER_SCENARIO)
    assert CompiledConditions([rule(Liar.kind)], PAPER_SCENARIO).fast == []


@pytest.mark.parametrize("engine", ["numpy", "compiled", "pymunk"])
def test_a_negative_variance_stops_the_run_at_its_step_naming_the_plugin(engine):
    if engine == "compiled":
        pytest.importorskip("numba")
    with pytest.raises(PluginError) as caught:
        run_batch([Condition(0.0, NegativeLate.kind, 0.05)], 50, model=MODEL, engine=engine)
    message = str(caught.value)
    assert message.startswith(f"interface '{NegativeLate.kind}' (plugin their-pkg 1.0) at step ")
    assert "variance -" in message and "\n" not in message
    step = int(message.split("at step ")[1].split(":")[0])
    # tau < 1 s first when the robot is within 1 m of the crossing: 2 m from the start
    assert step >= 10
