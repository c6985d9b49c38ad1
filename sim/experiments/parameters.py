"""The parameters the experiments share, each declared once (name, default, range, help).

Each experiment's option table (`OPTIONS` in its module) takes these, with its own default
where it differs (e.g. the correlations it runs by default). The bounds keep sizes within
memory and float64 arithmetic finite: beyond them a value is refused as bad input instead
of failing, or returning NaN, after the work.
"""

from __future__ import annotations

from estimators.copulas import parse_copula, parse_marginal
from estimators.interfaces import (
    INTERFACES,
    PAPER_INTERFACES,
    available_interfaces,
    canonical_interface_name,
)
from estimators.laws import make_error_law
from planners.base import COMBINE as COMBINES
from planners.base import (
    DEFAULT_PLANNER,
    PLANNERS,
    available_planners,
    unknown_planner,
)
from sim.engines.model import EngineModel
from sim.errors import UsageError
from sim.model.randomness import DEFAULT_SEED
from sim.model.scenario import MAX_STEPS, PAPER_SCENARIO
from sim.options import Option, Words

PAPER_RHO = "-0.9,-0.6,-0.3,0,0.3,0.6,0.9"

MAX_TRIALS = 10**9  # trials per condition [trials]; outcomes are held in memory
MAX_SAMPLES = 10**9  # held-out or test samples [samples]
MAX_REPS = 10**6  # repetitions of the calibration study
MAX_N_CAL = 10**8  # calibration samples
SIGMA_RANGE = (1e-12, 1e12)  # error standard deviations [m, m/s]
MAX_HORIZON = 1e6  # |h| [s]
MAX_RADIUS = 1e12  # conflict radius [m]


def _marginal_name(text: str) -> str:
    parse_marginal(text)
    return text.strip()


def _copula_name(text: str) -> str:
    parse_copula(text)
    return text.strip()


ALL_BOUND = 0.5  # the bound RB of a parameterised interface in `all` (budget:0.5, as in paper)


def _every_interface() -> tuple[str, ...]:
    """Every registered interface: the paper's four first, then the registry's order."""
    names = [
        f"{k}:{ALL_BOUND:g}" if c.takes_parameter else k for k, c in INTERFACES.items() if c.in_all
    ]
    return (*PAPER_INTERFACES, *(n for n in names if n not in PAPER_INTERFACES))


def _all_interfaces() -> tuple[str, ...]:
    """The word ``all``: every registered interface, the plug-ins' included; refused while
    an installed interface plug-in is broken, which it would otherwise leave out unseen."""
    problems = INTERFACES.problems()
    if problems:
        raise UsageError(f"--interface all: {problems[0].line()}")
    return _every_interface()


INTERFACE_WORDS = Words({"all": _all_interfaces, "paper": lambda: PAPER_INTERFACES})


def _interface_help() -> str:
    return (
        "interfaces, comma-separated: " + ", ".join(available_interfaces())
        + f"; paper: the paper's four; all: every one (budget as budget:{ALL_BOUND:g}) but "
        "tracker, which needs a scene whose obstacles have Kalman pipelines"
    )  # fmt: skip


RHO = Option("rho", PAPER_RHO, "error correlations", many=True, lo=-1.0, hi=1.0)
INTERFACE = Option(
    "interface",
    ",".join(PAPER_INTERFACES),
    _interface_help,
    kind=str,
    many=True,
    parse=canonical_interface_name,
    field="interfaces",
    expand=INTERFACE_WORDS,
)
SIGMA_P = Option("sigma_p", "0.30", "position error std [m]", lo=SIGMA_RANGE[0], hi=SIGMA_RANGE[1])
SIGMA_V = Option(
    "sigma_v", "0.20", "velocity error std [m/s]", lo=SIGMA_RANGE[0], hi=SIGMA_RANGE[1]
)
MARGINALS = Option(
    "marginals",
    "gaussian",
    "error marginals: gaussian|laplace|t:DF|uniform",
    kind=str,
    parse=_marginal_name,
)
DEPENDENCE = Option(
    "dependence",
    "gaussian",
    "copula: gaussian|t:DF|clayton|gumbel|frank (its parameter is solved for --rho)",
    kind=str,
    parse=_copula_name,
)
TEMPORAL_PHI = Option(
    "temporal_phi",
    "0",
    "AR(1) coefficient of the errors across steps",
    lo=0.0,
    hi=1.0,
    hi_open=True,
)
SEED = Option("seed", str(DEFAULT_SEED), "root seed", kind=int, lo=0, hi=2**63 - 1)
N_CAL = Option(
    "n_cal",
    "1000",
    "calibration samples of empirical and conformal",
    kind=int,
    lo=3,
    hi=MAX_N_CAL,
)
RADIUS = Option("radius", "0.50", "conflict radius [m]", lo=0.0, lo_open=True, hi=MAX_RADIUS)
ALPHA = Option(
    "alpha", "0.05", "risk thresholds", many=True, lo=0.0, hi=1.0, lo_open=True, hi_open=True
)
TRIALS = Option("trials", "30000", "matched trials per condition", kind=int, lo=1, hi=MAX_TRIALS)
MAX_STEPS_OPTION = Option(
    "max_steps",
    str(PAPER_SCENARIO.max_steps),
    "steps before a timeout",
    kind=int,
    lo=1,
    hi=MAX_STEPS,
    field="scenario.max_steps",
)
HORIZON = Option(
    "horizon", "3.0", "prediction horizons h [s]", many=True, lo=-MAX_HORIZON, hi=MAX_HORIZON
)

ERROR_MODEL = (SIGMA_P, SIGMA_V, MARGINALS, DEPENDENCE)


def _filter_interfaces(values: dict) -> list[str]:
    """The interfaces asked for that need a tracking filter's covariance (tracker)."""
    names = values.get("interface", ())
    names = (names,) if isinstance(names, str) else names
    return [n for n in names if not INTERFACES[n.partition(":")[0]].in_all]


def check_error_model(values: dict) -> None:
    """Refuse a copula that cannot reach one of the correlations (`--rho`), and an
    interface that needs a tracking filter (there is none without a scene), in one line."""
    for name in _filter_interfaces(values):
        raise UsageError(
            f"--interface: '{name}' needs a Kalman pipeline: give --scene with a scene "
            'whose obstacles have pipeline = "kalman" (e.g. --scene kalman-crossing)'
        )
    rhos = values["rho"] if isinstance(values["rho"], tuple) else (values["rho"],)
    for rho in rhos:
        try:
            make_error_law(
                values["sigma_p"], values["sigma_v"], rho, values["marginals"], values["dependence"]
            )
        except ValueError as exc:
            raise UsageError(f"--rho: {exc}") from None


class ErrorModel:
    """The error law of a config with fields sigma_p, sigma_v, marginals and dependence."""

    def error_law(self, rho: float):
        """The joint law of the estimators' errors at correlation `rho`."""
        return make_error_law(self.sigma_p, self.sigma_v, rho, self.marginals, self.dependence)


class ClosedLoopModel(ErrorModel):
    """A config of the closed loop: everything the engines need besides conditions and trials.

    For configs with a field (or property) of each field of `EngineModel`: seed, sigma_p,
    sigma_v, radius, n_cal, scenario, marginals, dependence and temporal_phi.
    """

    def engine_model(self) -> EngineModel:
        """The engines' model of this config (`sim.engines.run_batch`, `step_rule`)."""
        return EngineModel(
            **{name: getattr(self, name) for name in EngineModel.__dataclass_fields__}
        )


def _scene_text(text: str) -> str:
    """A scene's name or path as written ("" for none), after checking that it loads."""
    text = text.strip()
    if text:
        from sim.model.scenefile import load_scene

        load_scene(text)
    return text


def _scene_help() -> str:
    """The --scene help, naming every scene by name (built-ins and plug-ins)."""
    from sim.model.scenefile import pipeline_scene_names, scene_names

    return (
        f"a scene: a name ({', '.join(scene_names())}; with estimator pipelines: "
        f"{', '.join(pipeline_scene_names())}) or a .toml file (SPEC sections 10 and 11); "
        "none: section 4's crossing"
    )


SCENE = Option(
    "scene",
    "",
    _scene_help,
    kind=str,
    parse=_scene_text,
)
COMBINE = Option(
    "combine",
    "product",
    "with --scene, how per-obstacle risks combine: product | union | max",
    kind=str,
    parse=lambda text: _one_of(text, COMBINES),
)


def _planner_name(text: str) -> str:
    """A registered planner's name, else ValueError with the closest match."""
    text = text.strip()
    if text not in PLANNERS:
        PLANNERS.get(text)  # a plug-in set aside raises its own line (PluginError)
        raise ValueError(unknown_planner(text))
    return text


def _planner_help() -> str:
    return (
        "the planner that decides each step: " + ", ".join(available_planners())
        + f" ({DEFAULT_PLANNER}: full speed or stop; speed: the fastest of a few speeds whose "
        "risk is below alpha); another than go-stop runs the crossing through the scene "
        "engine"
    )  # fmt: skip


def check_planner(where: str, name: str) -> None:
    """Refuse a planner name the registry does not hold (ValueError naming `where`)."""
    if not isinstance(name, str) or name not in PLANNERS:
        raise ValueError(f"{where}: {unknown_planner(str(name))}")


PLANNER = Option("planner", DEFAULT_PLANNER, _planner_help, kind=str, parse=_planner_name)
# Options a config (and a resolved sweep) writes only away from their default: added after
# configs were pinned, they leave a config that does not use them as it was (and a sweep's
# hash, which its --resume checks).
LEFT_OUT_AT_DEFAULT = {PLANNER.key: PLANNER.default}


def without_defaults_left_out(d: dict) -> dict:
    """`d` without the `LEFT_OUT_AT_DEFAULT` keys that hold their default (in place)."""
    for key, default in LEFT_OUT_AT_DEFAULT.items():
        if key in d and d[key] == default:
            del d[key]
    return d


# Options a scene file sets for itself: with --scene they must keep their defaults.
SCENE_SETS = {
    "sigma_p": "obstacle.sigma_p",
    "sigma_v": "obstacle.sigma_v",
    "radius": "robot.radius",
}


def _one_of(text: str, names: tuple[str, ...]) -> str:
    if text not in names:
        raise ValueError(f"'{text}' is not one of {', '.join(names)}")
    return text


def scene_of(values: dict, table) -> object | None:
    """The scene of checked option values (None without --scene), its step limit from
    --max-steps when that is not the default; the options a scene file sets for itself
    (`SCENE_SETS`) refused when they differ from their defaults, and a copula that cannot
    reach a correlation of an obstacle axis refused, each in one line."""
    if not values.get("scene"):
        return None
    from sim.model.scenefile import load_scene

    scene = load_scene(values["scene"])
    defaults = {o.key: o.value for o in table}
    for key, where in SCENE_SETS.items():
        if key in values and values[key] != defaults[key]:
            raise UsageError(
                f"--{key.replace('_', '-')}: with --scene, the scene file sets it ({where})"
            )
    if "max_steps" in values and values["max_steps"] != defaults["max_steps"]:
        steps = values["max_steps"]
        for i, o in enumerate(scene.obstacles, start=1):  # a regime must still begin
            for r in o.regimes:
                if r.from_step >= steps:
                    raise UsageError(
                        f"--max-steps: {steps} ends every trial before step {r.from_step}, where "
                        f"regime '{r.name}' of obstacle {i} of scene '{scene.name}' begins "
                        f"(give at least {r.from_step + 1})"
                    )
        try:
            scene = scene.with_max_steps(steps)
        except ValueError as exc:  # nothing else depends on the step limit; one line anyway
            raise UsageError(f"--max-steps: scene '{scene.name}': {exc}") from None
    from sim.engines.scene_run import check_pipelines

    try:
        check_pipelines(scene)
    except ValueError as exc:
        raise UsageError(f"--scene: scene '{scene.name}': {exc}") from None
    for name in _filter_interfaces(values):
        for i, o in enumerate(scene.obstacles, start=1):
            if o.pipeline != "kalman":
                raise UsageError(
                    f"--interface: '{name}' needs a Kalman pipeline on every obstacle; "
                    f"obstacle {i} of scene '{scene.name}' has pipeline '{o.pipeline}'"
                )
    rhos = values["rho"] if isinstance(values["rho"], tuple) else (values["rho"],)
    for i, o in enumerate(scene.obstacles, start=1):
        for axis in (0, 1):
            if o.exact(axis) or o.pipeline != "injected":
                continue
            for rho in rhos:
                try:
                    make_error_law(
                        o.sigma_p[axis], o.sigma_v[axis], o.rho_of(axis, rho),
                        values["marginals"], values["dependence"],
                    )  # fmt: skip
                except ValueError as exc:
                    raise UsageError(f"--rho: obstacle {i}: {exc}") from None
    return scene


def reads_rho(scene) -> bool:
    """Whether --rho acts on some obstacle of `scene` (injected errors with no correlation
    of their own in some regime); pipelines make their own dependence."""
    return any(
        o.pipeline == "injected" and any(v.rho is None for v in o.regime_values)
        for o in scene.obstacles
    )


def config_scene(config, table, max_steps: int | None = None):
    """The `Scene` of a config's `scene` (its rho, error law and the options a scene sets
    for itself checked as the command line checks them; `max_steps` from --max-steps),
    loaded once per config: the file is read on the first call only."""
    scene = config.__dict__.get("_scene_model")
    if scene is None:
        keys = ("scene", "rho", "marginals", "dependence", *SCENE_SETS)
        values = {k: getattr(config, k) for k in keys}
        if max_steps is not None:
            values["max_steps"] = max_steps
        scene = scene_of(values, table)
        object.__setattr__(config, "_scene_model", scene)  # a cache, not a field
    return scene
