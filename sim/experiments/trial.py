"""One trial replayed by its index, under one or several interfaces on the same world.

`replay_trial` runs trial `index` of a batch in the pymunk world (the reference engine)
and keeps every step: the replay is data, which the command line prints and viz records.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, replace

import numpy as np

from estimators import GaussianPrediction, Interface
from sim.engines import EngineModel, step_rule
from sim.engines.step import Step
from sim.engines.world import OneTrial, run_world_trial
from sim.errors import UsageError
from sim.experiments import parameters as p
from sim.model.deployment import Condition
from sim.model.outcomes import TrialOutcomes
from sim.model.randomness import TrialDraws
from sim.model.scenario import PAPER_SCENARIO, CrossingScenario
from sim.options import Option, check_fields, check_value, config_fields

OPTIONS: tuple[Option, ...] = (
    p.RHO.with_default("0.9", "error correlation"),
    p.INTERFACE.with_default("paper"),
    Option("alpha", "0.05", "risk threshold", lo=0.0, hi=1.0, lo_open=True, hi_open=True),
    Option("index", "0", "trial index in the batch", kind=int),
    p.TRIALS.with_default("30000", "batch size the index belongs to"),
    p.SEED,
    p.RADIUS,
    p.SIGMA_P,
    p.SIGMA_V,
    p.N_CAL,
    dataclasses.replace(p.MAX_STEPS_OPTION, field=None),  # a field of TrialConfig
    p.MARGINALS,
    p.DEPENDENCE,
    p.TEMPORAL_PHI,
    p.SCENE,
    p.COMBINE,
    p.PLANNER,
)
_DEFAULT = {o.key: o.value for o in OPTIONS}
# the options of a scene trial (`scene_trial`) only: a planner other than go-stop runs the
# crossing through the scene engine
SCENE_KEYS = ("scene", "combine", "planner")
# the fields of TrialConfig as `check_fields` checks them (one rho; max_steps a field)
_FIELDS = tuple(
    replace(o, many=False) if o.key == "rho" else o for o in OPTIONS if o.key not in SCENE_KEYS
)


@dataclass(frozen=True)
class TrialConfig(p.ClosedLoopModel):
    """Which trial to replay and under what (defaults: `OPTIONS`)."""

    rho: float = _DEFAULT["rho"][0]
    interfaces: tuple[str, ...] = _DEFAULT["interface"]
    alpha: float = _DEFAULT["alpha"]
    index: int = _DEFAULT["index"]  # trial index within the batch
    trials: int = _DEFAULT["trials"]  # the batch the index belongs to
    seed: int = _DEFAULT["seed"]
    radius: float = _DEFAULT["radius"]  # conflict radius [m]
    sigma_p: float = _DEFAULT["sigma_p"]  # [m]
    sigma_v: float = _DEFAULT["sigma_v"]  # [m/s]
    n_cal: int = _DEFAULT["n_cal"]
    max_steps: int = _DEFAULT["max_steps"]  # steps before a timeout
    marginals: str = _DEFAULT["marginals"]
    dependence: str = _DEFAULT["dependence"]
    temporal_phi: float = _DEFAULT["temporal_phi"]

    def __post_init__(self) -> None:
        """Refuse a value the options would refuse (ValueError naming the field and its
        valid range): a config made in Python is checked as the command line's is."""
        check_fields(self, _FIELDS)
        check_value(
            "TrialConfig.index", self.index, kind=int, lo=0, hi=self.trials, hi_open=True,
            why=" (the batch's trials)",
        )  # fmt: skip
        self.scenario  # noqa: B018 (a max_steps the scenario refuses, refused now)

    @property
    def scenario(self) -> CrossingScenario:
        return replace(PAPER_SCENARIO, max_steps=self.max_steps)

    @classmethod
    def of_closedloop(cls, config, *, rho: float, alpha: float, index: int) -> TrialConfig:
        """Trial `index` of a closed-loop batch (a `ClosedLoopConfig`) at (rho, alpha)."""
        # the engine model's fields but the scenario (the trial's is built of max_steps)
        shared = ("trials", *(f for f in EngineModel.__dataclass_fields__ if f != "scenario"))
        return cls(
            rho=rho,
            interfaces=tuple(config.interfaces),
            alpha=alpha,
            index=index,
            max_steps=config.scenario.max_steps,
            **{name: getattr(config, name) for name in shared},
        )


def checked_fields(values: dict) -> dict:
    """The config fields of checked option values, one rho and the index checked."""
    if len(values["rho"]) != 1:
        raise UsageError("--rho: trial takes a single value")
    if not 0 <= values["index"] < values["trials"]:
        raise UsageError(
            f"--index: {values['index']} is outside [0, {values['trials']}) (the batch's trials)"
        )
    fields = config_fields(OPTIONS, values)
    fields.update(rho=values["rho"][0])
    return fields


def config_from(values: dict) -> TrialConfig:
    """The config of checked option values (`sim.options.read_all(OPTIONS, ...)`) of a
    crossing trial; `sim.experiments.scene_trial.config_from` takes --scene too."""
    fields = checked_fields(values)
    p.check_error_model(values)
    for key in SCENE_KEYS:
        fields.pop(key)
    return TrialConfig(**fields)


@dataclass(frozen=True)
class StepRecord:
    """Everything one step of one trial computed, for tables and recordings.

    Positions are at the start of the step (before the move) unless named `_after`.
    """

    step: int
    t: float  # time at the start of the step [s]
    robot_x: float  # [m]
    obstacle_y: float  # [m]
    e_p: float  # position error this step [m]
    e_v: float  # velocity error this step [m/s]
    y_hat: float  # published obstacle position [m]
    v_hat: float  # published obstacle velocity [m/s]
    tau: float  # time to crossing, the prediction horizon [s]
    pred_mean: float  # predicted obstacle position at the crossing [m]
    pred_std: float  # its standard deviation under the interface [m]
    risk: float  # conflict risk q
    go: bool
    robot_x_after: float  # [m]
    obstacle_y_after: float  # [m]
    collided: bool  # overlap after the move (discrete)
    swept_collided: bool  # overlap at some instant of the step
    committed: bool = False  # past the commit line: the robot goes whatever the risk
    # what the rule tests: the predicted Y's alpha and 1 - alpha quantiles [m]; when both
    # lie on one side of the zone |y| <= r, q < alpha
    decision_lo: float = float("nan")
    decision_hi: float = float("nan")
    # the (e_p, e_v) covariance the interface composes at this tau (NaN: an empirical law,
    # which composes no covariance)
    assumed_cov: tuple[float, float, float] = (float("nan"),) * 3  # (pp, pv, vv)

    @classmethod
    def of(cls, step: Step, dt: float, rule=None) -> StepRecord:
        """The record of a one-trial `Step`; with its `StepRule`, what the rule tested."""
        extra = {} if rule is None else _rule_fields(step, rule)
        return cls(
            step=step.k,
            t=round(step.k * dt, 9),
            robot_x=float(step.robot_x[0]),
            obstacle_y=float(step.obstacle_y[0]),
            e_p=float(step.e_p[0]),
            e_v=float(step.e_v[0]),
            y_hat=float(step.y_hat[0]),
            v_hat=float(step.v_hat[0]),
            tau=float(step.tau[0]),
            pred_mean=float(step.prediction.mean[0]),
            pred_std=float(step.prediction.std[0]),
            risk=float(step.risk[0]),
            go=bool(step.go[0]),
            robot_x_after=float(step.robot_x_after[0]),
            obstacle_y_after=float(step.obstacle_y_after[0]),
            collided=bool(step.collided[0]),
            swept_collided=bool(step.swept_collided[0]),
            **extra,
        )


def _rule_fields(step: Step, rule) -> dict:
    """The commit flag, the quantiles the rule compares with the zone, and the assumed
    covariance, of a one-trial `Step` under its rule."""
    controller, prediction = rule.controller, step.prediction
    alpha, tau = controller.alpha, float(step.tau[0])
    if isinstance(prediction, GaussianPrediction):
        lo, hi = (float(v[0]) for v in prediction.central_interval(1.0 - 2.0 * alpha))
        c = np.asarray(rule.interface.assumed_covariance(tau), dtype=float)
        cov = (float(c[0, 0]), float(c[0, 1]), float(c[1, 1]))
    else:  # Y = mean - E: the k-th smallest and largest of the n values (k = ceil(alpha n))
        errors = prediction.errors(tau) if callable(prediction.errors) else prediction.errors
        e = np.sort(np.asarray(errors, dtype=float))
        k = max(1, int(np.ceil(alpha * e.size)))
        mean = float(np.asarray(prediction.mean, dtype=float).reshape(-1)[0])
        lo, hi = mean - float(e[-k]), mean - float(e[k - 1])
        cov = (float("nan"),) * 3
    return {
        "committed": bool(step.robot_x[0] > controller.commit_x),
        "decision_lo": lo,
        "decision_hi": hi,
        "assumed_cov": cov,
    }


@dataclass
class TrialRun:
    """One trial under one interface: its steps and its outcome."""

    interface: str
    steps: list[StepRecord] = field(default_factory=list)
    outcome: TrialOutcomes | None = None

    def column(self, name: str, dtype=float) -> np.ndarray:
        """One field of every step, as an array."""
        return np.array([getattr(s, name) for s in self.steps], dtype=dtype)


@dataclass
class TrialReplay:
    """One matched world and its run under each interface.

    Attributes:
        config: What was replayed.
        scenario: Geometry and limits of the world.
        law: Joint law of the estimator errors.
        obstacle_y0: Obstacle start position [m].
        obstacle_speed: Obstacle speed [m/s].
        runs: Interface name -> its run (steps and outcome).
        interfaces: Interface name -> the deployed interface.
    """

    config: TrialConfig
    scenario: CrossingScenario
    law: object
    obstacle_y0: float
    obstacle_speed: float
    runs: dict[str, TrialRun] = field(default_factory=dict)
    interfaces: dict[str, Interface] = field(default_factory=dict)

    @property
    def index(self) -> int:
        return self.config.index

    @property
    def seed(self) -> int:
        return self.config.seed

    @property
    def alpha(self) -> float:
        return self.config.alpha

    @property
    def radius(self) -> float:
        return self.config.radius


def replay_trial(config: TrialConfig, scenario: CrossingScenario | None = None) -> TrialReplay:
    """Run trial `config.index` of its batch in the pymunk world under each interface.

    Args:
        scenario: The world's geometry and limits (default: the paper's, with the config's
            max_steps).
    """
    scenario = config.scenario if scenario is None else scenario
    draws = OneTrial(TrialDraws(config.seed, config.index, config.index + 1, scenario), 0)
    law = config.error_law(config.rho)
    replay = TrialReplay(
        config=config,
        scenario=scenario,
        law=law,
        obstacle_y0=float(draws.obstacle_y0[0]),
        obstacle_speed=float(draws.obstacle_speed[0]),
    )
    for name in config.interfaces:
        condition = Condition(config.rho, name, config.alpha)
        rule = step_rule(condition, replace(config.engine_model(), scenario=scenario))
        run = TrialRun(interface=rule.interface.name)

        def record(step: Step, run=run, rule=rule) -> None:
            run.steps.append(StepRecord.of(step, scenario.dt, rule))

        run.outcome = run_world_trial(draws, rule, scenario, on_step=record)
        replay.interfaces[run.interface] = rule.interface
        replay.runs[run.interface] = run
    return replay
