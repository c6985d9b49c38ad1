"""The planner protocol of the scene engine (SPEC section 10) and the registry of planners.

At each step the engine hands a planner the robot's state (`RobotState`) and, per
obstacle, what it knows of it (`ObstacleForecast`): where its crossing is, whether the
robot is past it by `commit`, and `at(tau)`, the predictive laws of the obstacle's lane
offsets at horizon tau with the conflict risk q_i = P(|A| <= r) P(|B| <= r). The planner
returns a `ScenePlan`: go or stop per trial, the robot speed it chose (None: full speed
where it goes), the combined risk and each obstacle's plan.

Planners are registered by name in `PLANNERS`: the built-ins (`planners.scene`) and the
plug-ins of the entry point group ``composim.planners``, whose value is a `Planner`
subclass whose `kind` is the entry point's name. `make_planner(name, **fields)` builds one.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from estimators import Interface
from estimators.registry import PluginError, Registry, check_part_class

COMBINE = ("product", "union", "max")  # how per-obstacle risks combine
DEFAULT_PLANNER = "go-stop"


def combine_risks(q: Sequence[np.ndarray], combine: str) -> np.ndarray:
    """The combined risk of per-obstacle risks `q` (0 for a committed crossing).

    Args:
        q: Per obstacle, its risk q_i (arrays over the trials).
        combine: "product" (1 - prod(1 - q_i)), "union" (min(1, sum q_i)) or "max".
    """
    if len(q) == 1:
        return q[0]
    if combine == "product":
        clear = 1.0 - q[0]
        for qi in q[1:]:
            clear = clear * (1.0 - qi)
        return 1.0 - clear
    if combine == "union":
        total = q[0]
        for qi in q[1:]:
            total = total + qi
        return np.minimum(1.0, total)
    if combine == "max":
        top = q[0]
        for qi in q[1:]:
            top = np.maximum(top, qi)
        return top
    raise ValueError(f"unknown combine '{combine}'; valid: {', '.join(COMBINE)}")


@dataclass(frozen=True)
class RobotState:
    """The robot of the trials still running, at the start of a step.

    Attributes:
        u: Route coordinate of each running trial, shape (n,) [m].
        speed: The robot's full speed [m/s].
        dt: The control step [s].
    """

    u: np.ndarray
    speed: float
    dt: float


@dataclass(frozen=True)
class ObstaclePlan:
    """What the planner computed for one obstacle (arrays over the trials).

    Attributes:
        tau: Horizon: time to its crossing at the speed planned [s].
        along: Predictive law of the along-lane offset at the crossing at tau [m].
        across: That of the across-lane offset (None: exact axis) [m].
        risk: q_i = P(|A| <= r) P(|B| <= r).
        committed: Past its crossing by `commit`: no longer stopped for.
    """

    tau: np.ndarray
    along: object
    across: object | None
    risk: np.ndarray
    committed: np.ndarray


@dataclass(frozen=True)
class ScenePlan:
    """One step's decision for every running trial.

    Attributes:
        obstacles: Per obstacle, its `ObstaclePlan`.
        risk: The combined risk (of the speed chosen) over the crossings not committed.
        go: Whether the robot moves this step, bool (n,).
        committed: Every crossing committed: the robot goes whatever the risk, bool (n,).
        speed: The robot speed chosen per trial for this step, (n,) [m/s]; None: full
            speed where go, 0 where not.
    """

    obstacles: tuple[ObstaclePlan, ...]
    risk: np.ndarray
    go: np.ndarray
    committed: np.ndarray
    speed: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class ObstacleForecast:
    """What a planner knows of one obstacle at this step (arrays over the running trials).

    Attributes:
        crossing: Route coordinate c_i of its crossing [m].
        committed: u > c_i + commit, bool (n,).
        along, across: The interfaces of its along- and across-lane axes (across None:
            an exact axis).
        estimates: (along offset, along velocity, across offset, across velocity) as
            published (the across pair None when exact) [m, m/s].
        motions: (along, across) functions h -> the variance the truth's own motion adds
            by horizon h (None: constant velocity).
        radius: The conflict radius r [m].
    """

    crossing: float
    committed: np.ndarray
    along: Interface
    across: Interface | None
    estimates: tuple
    motions: tuple = (None, None)
    radius: float = 0.5

    def at(self, tau: np.ndarray) -> ObstaclePlan:
        """The predictive laws of its lane offsets at horizon `tau` [s] and its risk q_i
        (an exact across axis is a point mass at 0: its factor 1 is left out)."""
        pa, va, pc, vc = self.estimates
        law_a = self.along.predict(pa, va, tau, self.motions[0])
        risk = law_a.probability_within(self.radius)
        law_c = None
        if self.across is not None:
            law_c = self.across.predict(pc, vc, tau, self.motions[1])
            risk = risk * law_c.probability_within(self.radius)
        return ObstaclePlan(tau, law_a, law_c, risk, self.committed)


def forecasts_of(
    crossings: Sequence[float],
    commit: float,
    radius: float,
    interfaces: Sequence[tuple[Interface, Interface | None]],
    u: np.ndarray,
    estimates: Sequence[tuple],
    motions: Sequence[tuple] | None = None,
) -> tuple[ObstacleForecast, ...]:
    """Every obstacle's `ObstacleForecast` of one step (as the engine builds them).

    Args:
        crossings: Route coordinate of each crossing [m].
        commit: Past a crossing by this the robot no longer stops for it [m].
        radius: Conflict radius [m].
        interfaces: Per obstacle, the (along, across) interfaces.
        u: The robot's route coordinate (n,) [m].
        estimates: Per obstacle, (pa, va, pc, vc) [m, m/s].
        motions: Per obstacle, (along, across) motion terms, or None for all.
    """
    if motions is None:
        motions = ((None, None),) * len(crossings)
    rows = zip(crossings, interfaces, estimates, motions, strict=True)
    return tuple(
        ObstacleForecast(c, u > c + commit, along, across, tuple(est), tuple(m), radius)
        for c, (along, across), est, m in rows
    )


@dataclass(frozen=True)
class Planner(ABC):
    """A rule that decides each step's move from the obstacles' forecasts.

    Subclasses set `kind` (their registered name) and implement `plan`.

    Attributes:
        alpha: Risk threshold, in (0, 1).
        radius: Conflict radius r [m].
        speed: The robot's full speed [m/s].
        commit: Past a crossing by this, the robot no longer stops for it [m].
        crossings: Route coordinate c_i of each crossing [m].
        combine: How per-obstacle risks combine: "product", "union" or "max".
    """

    kind: ClassVar[str] = ""

    alpha: float
    radius: float
    speed: float
    commit: float
    crossings: tuple[float, ...]
    combine: str = "product"

    def __post_init__(self) -> None:
        if self.combine not in COMBINE:
            raise ValueError(f"unknown combine '{self.combine}'; valid: {', '.join(COMBINE)}")

    @abstractmethod
    def plan(self, robot: RobotState, forecasts: Sequence[ObstacleForecast]) -> ScenePlan:
        """One decision per running trial.

        Args:
            robot: The robot's route coordinates, full speed and step.
            forecasts: Per obstacle (in the scene's order), its forecast.
        """

    @staticmethod
    def time_to(forecast: ObstacleForecast, u: np.ndarray, speed) -> np.ndarray:
        """tau = max(0, c - u) / speed: time to the obstacle's crossing at `speed` [s]."""
        return np.maximum(0.0, forecast.crossing - u) / speed

    def combined(self, risks: Sequence[np.ndarray], committed: Sequence[np.ndarray]):
        """The combined risk (`combine`) over the obstacles not yet committed (with one
        obstacle its q itself, committed or not)."""
        if len(risks) > 1:
            risks = [np.where(c, 0.0, q) for q, c in zip(risks, committed, strict=True)]
        return combine_risks(list(risks), self.combine)


def _accept(name: str, obj: Any) -> type[Planner]:
    """A plug-in's planner class, checked: a non-abstract `Planner` subclass whose `kind`
    is its entry point's name."""
    check_part_class(name, obj, Planner)
    return obj


PLANNERS = Registry("composim.planners", "planner", _accept)


def register_planner(cls: type[Planner]) -> type[Planner]:
    """Add a built-in planner class to the registry under its `kind` (a decorator)."""
    return PLANNERS.register(cls.kind, cls)


def available_planners() -> list[str]:
    """The names `PLANNERS` accepts (built-ins first)."""
    return list(PLANNERS)


def make_planner(name: str, **fields) -> Planner:
    """The planner `name` with these fields (`Planner`'s attributes).

    Raises:
        PluginError: `name` is a plug-in that was set aside.
        ValueError: an unknown name (with the closest match) or a bad field.
    """
    try:
        cls = PLANNERS[name]
    except KeyError:
        raise ValueError(unknown_planner(name)) from None
    return cls(**fields)


def unknown_planner(name: str) -> str:
    """The one-line message of an unknown planner name, with a close match if any."""
    import difflib

    names = available_planners()
    close = difflib.get_close_matches(name, names, n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return f"unknown planner '{name}'{hint}; valid: {', '.join(names)}"


def check_plan(plan: Any, n: int, full_speed: float, n_obstacles: int) -> None:
    """Refuse a plan an engine cannot use, in one line.

    Args:
        plan: What a planner returned.
        n: The running trials.
        full_speed: The robot's full speed [m/s].
        n_obstacles: The scene's obstacles.

    Raises:
        PluginError: not a `ScenePlan`; `go` or `committed` not a bool array of shape
            (n,); `risk` not of shape (n,) finite in [0, 1] (NaN included); `speed` not
            None and not of shape (n,) finite in [0, full_speed]; `obstacles` not one
            `ObstaclePlan` per obstacle with a law and a tau and risk of shape (n,).
    """
    if not isinstance(plan, ScenePlan):
        raise PluginError(f"plan() returned {type(plan).__name__}, not a ScenePlan")
    obstacles = plan.obstacles
    if not isinstance(obstacles, tuple | list) or len(obstacles) != n_obstacles:
        raise PluginError(f"obstacles is not a sequence of {n_obstacles} ObstaclePlan")
    for i, o in enumerate(obstacles, start=1):
        if not isinstance(o, ObstaclePlan):
            raise PluginError(f"obstacles[{i}] is a {type(o).__name__}, not an ObstaclePlan")
        if not callable(getattr(o.along, "probability_within", None)):
            raise PluginError(f"obstacles[{i}].along is not a law (no probability_within)")
        if np.shape(o.tau) != (n,) or np.shape(o.risk) != (n,):
            raise PluginError(f"obstacles[{i}]: tau and risk must have shape ({n},)")
    go = plan.go
    if not isinstance(go, np.ndarray) or go.dtype != np.bool_ or go.shape != (n,):
        what = (
            f"{go.dtype} array of shape {go.shape}"
            if isinstance(go, np.ndarray)
            else type(go).__name__
        )
        raise PluginError(f"go is a {what}, not a bool array of shape ({n},)")
    committed = plan.committed
    if (
        not isinstance(committed, np.ndarray)
        or committed.dtype != np.bool_
        or committed.shape != (n,)
    ):
        raise PluginError(f"committed is not a bool array of shape ({n},)")
    risk = np.asarray(plan.risk, dtype=float) if _numeric(plan.risk) else None
    if risk is None:
        raise PluginError(f"risk is a {type(plan.risk).__name__}, not an array of numbers")
    if risk.shape != (n,):
        raise PluginError(f"risk has shape {risk.shape}, not ({n},)")
    bad = ~((risk >= 0.0) & (risk <= 1.0))  # NaN fails both
    if bad.any():
        value = float(risk.reshape(-1)[np.argmax(bad.reshape(-1))])
        raise PluginError(f"risk {value!r} is not in [0, 1]")
    if plan.speed is not None:
        if not _numeric(plan.speed):
            raise PluginError(f"speed is a {type(plan.speed).__name__}, not an array of numbers")
        s = np.asarray(plan.speed, dtype=float)
        if s.shape != (n,):
            raise PluginError(f"speed has shape {s.shape}, not ({n},)")
        bad = ~((s >= 0.0) & (s <= full_speed))
        if bad.any():
            value = float(s.reshape(-1)[np.argmax(bad.reshape(-1))])
            raise PluginError(f"speed {value!r} is not in [0, {full_speed:g}] m/s")


def _numeric(x) -> bool:
    try:
        return np.asarray(x).dtype.kind in "biuf"
    except Exception:  # an object numpy cannot hold
        return False


__all__ = [
    "COMBINE",
    "DEFAULT_PLANNER",
    "PLANNERS",
    "ObstacleForecast",
    "ObstaclePlan",
    "Planner",
    "RobotState",
    "ScenePlan",
    "available_planners",
    "check_plan",
    "combine_risks",
    "forecasts_of",
    "make_planner",
    "register_planner",
]
