"""The engine's model: every parameter of a closed-loop batch besides conditions and trials.

`EngineModel` is one frozen value that `step_rule` and `run_batch` take (and
`sim.experiments.parameters.ClosedLoopModel.engine_model` builds from a config), so a new
parameter of the engines is one field here.
"""

from __future__ import annotations

from dataclasses import dataclass

from estimators.copulas import parse_copula, parse_marginal
from sim.model.scenario import CrossingScenario
from sim.options import check_value

MAX_SEED = 2**63 - 1  # largest root seed (the seed option's bound)


@dataclass(frozen=True)
class EngineModel:
    """The world, error model and deployment shared by every condition of a batch.

    Attributes:
        seed: Root seed of the draws and of the interfaces' calibration.
        sigma_p: Position error standard deviation [m].
        sigma_v: Velocity error standard deviation [m/s].
        radius: Conflict radius around the crossing point [m] (0: the point itself).
        n_cal: Calibration samples of the empirical and conformal interfaces [samples].
        scenario: Geometry, kinematics and limits of the crossing.
        marginals: Error marginals: gaussian | laplace | t:DF | uniform.
        dependence: Copula of the two errors: gaussian | t:DF | clayton | gumbel | frank.
        temporal_phi: AR(1) coefficient of the errors across steps, in [0, 1).

    Raises:
        ValueError: at construction, a field of the wrong type or outside its valid range,
            naming the field and the range, or an unknown marginal or copula name.
    """

    seed: int
    sigma_p: float  # [m]
    sigma_v: float  # [m/s]
    radius: float  # [m]
    n_cal: int  # [samples]
    scenario: CrossingScenario
    marginals: str = "gaussian"
    dependence: str = "gaussian"
    temporal_phi: float = 0.0

    def __post_init__(self) -> None:
        def check(name: str, **rng) -> None:
            check_value(f"EngineModel.{name}", getattr(self, name), **rng)

        positive = dict(lo=0.0, lo_open=True)
        check("seed", kind=int, lo=0, hi=MAX_SEED)
        for name in ("sigma_p", "sigma_v"):
            check(name, **positive)
        check("radius", lo=0.0)
        check("n_cal", kind=int, lo=1)
        check("temporal_phi", lo=0.0, hi=1.0, hi_open=True)
        if not isinstance(self.scenario, CrossingScenario):
            raise ValueError(f"EngineModel.scenario: {self.scenario!r} is not a CrossingScenario")
        for name, parse in (("marginals", parse_marginal), ("dependence", parse_copula)):
            value = getattr(self, name)
            if not isinstance(value, str):
                raise ValueError(f"EngineModel.{name}: {value!r} is not a name")
            try:
                parse(value)
            except ValueError as exc:
                raise ValueError(f"EngineModel.{name}: {exc}") from None
