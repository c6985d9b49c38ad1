"""Uncertainty interfaces: from the marginal reports to a predictive law at horizon h.

Each interface is one class and one registration. An interface sees the two marginal
reports and only the evidence it is allowed (the true correlation for the oracle, a
calibration set for the empirical estimate, a declared bound for the budget). The names in
the registry are the names the command line accepts; ``budget`` takes a parameter, written
``budget:RB``.
"""

from __future__ import annotations

import difflib
from abc import ABC, abstractmethod
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np

from estimators.composition import (
    budget_sum_variance,
    correlated_sum_variance,
    covariance_sum_variance,
    independent_sum_variance,
    worst_case_sum_variance,
)
from estimators.modules import MarginalReport
from estimators.predictions import EmpiricalPrediction, GaussianPrediction
from estimators.registry import PluginError, Registry, check_part_class


@dataclass(frozen=True)
class Evidence:
    """What an interface may draw on besides the marginal reports.

    Attributes:
        rho: The true error correlation (only the oracle reads it).
        calibration_errors: Array (n_cal, 2) of synchronised (e_p, e_v) calibration errors
            drawn separately from any test data (the empirical and conformal interfaces).
        filter_covariance: The 2x2 covariance a tracking filter publishes beside its
            estimates (only the tracker interface reads it).
        motion_normals: (n_cal,) standard normals that give each calibration error its
            share of a future motion term (the conformal interface, where one is added).
    """

    rho: float | None = None
    calibration_errors: np.ndarray | None = None
    filter_covariance: np.ndarray | None = None
    motion_normals: np.ndarray | None = None


class Interface(ABC):
    """An uncertainty interface: marginal reports (plus evidence) -> predictive law.

    Subclasses set `kind`, implement `composed_variance` (the variance of e_p + h e_v that
    the interface assumes) and `assumed_covariance`, and register with `@register` (a
    plug-in declares an entry point in the group ``composim.interfaces`` instead, named
    by its `kind`). The class attributes say what it needs:

    - `takes_parameter`: a name ``kind:X`` with X in [0, 1], given to ``__init__``;
    - `needs`, `optional`: the `Evidence` fields given to ``__init__`` by keyword;
    - `in_all`: part of the word ``all``;
    - `reads_reports`: False when its law comes from its evidence alone;
    - `compiles`: its `predict` is the base Gaussian one (mean p_hat + h v_hat, variance
      `composed_variance(h)`), so the compiled engine may tabulate it. The built-ins are
      trusted; a plug-in that sets it runs compiled only after a batch of its trials gives
      the same outcomes in compiled code as in NumPy (`sim.engines.compiled`).
    """

    kind: ClassVar[str]
    takes_parameter: ClassVar[bool] = False
    needs: ClassVar[frozenset[str]] = frozenset()
    optional: ClassVar[frozenset[str]] = frozenset()  # evidence used when there is some
    in_all: ClassVar[bool] = True  # part of the word `all` (False: needs a tracking filter)
    reads_reports: ClassVar[bool] = True  # False: its law comes from its evidence alone
    compiles: ClassVar[bool] = False  # a plug-in's claim that the compiled engine may run it

    def __init__(self, reports: MarginalReport) -> None:
        self.reports = reports

    @property
    def name(self) -> str:
        """Registry name, as the command line and the result rows write it."""
        return self.kind

    @abstractmethod
    def composed_variance(self, horizon: np.ndarray | float) -> np.ndarray:
        """Variance the interface assigns to e_p + h e_v at horizon h [s] [m^2]."""

    @abstractmethod
    def assumed_covariance(self, horizon: float) -> np.ndarray:
        """The 2x2 (e_p, e_v) covariance the interface implicitly assumes at horizon h."""

    def predict(
        self, p_hat: np.ndarray, v_hat: np.ndarray, horizon: np.ndarray | float, motion=None
    ) -> GaussianPrediction:
        """Predictive law of the position after horizon h: N(p_hat + h v_hat, s_I(h)^2).

        Args:
            motion: None, or a function h -> the variance that the truth's own motion adds
                by horizon h (independent of the estimation errors; SPEC section 11).
        """
        h = np.asarray(horizon, dtype=float)
        variance = self.composed_variance(h)
        if motion is not None:
            variance = variance + motion(h)
        return GaussianPrediction(mean=p_hat + h * v_hat, variance=variance)

    def __repr__(self) -> str:
        return f"<interface {self.name}>"


def _accept(name: str, cls) -> type[Interface]:
    """A plug-in's interface class, checked (see `check_interface_class`)."""
    check_interface_class(name, cls)
    return cls


INTERFACES = Registry("composim.interfaces", "interface", _accept)


def register(cls: type[Interface]) -> type[Interface]:
    """Add an interface class to the registry under its `kind`."""
    return INTERFACES.register(cls.kind, cls)


def _cov(sp: float, sv: float, cpv: float) -> np.ndarray:
    return np.array([[sp * sp, cpv], [cpv, sv * sv]])


@register
class Independence(Interface):
    """Assumes independent errors: s^2 = sigma_p^2 + h^2 sigma_v^2 (paper Eq. 4)."""

    kind = "independence"

    def composed_variance(self, horizon):
        return independent_sum_variance((self.reports.sigma_p, self.reports.sigma_v), horizon)

    def assumed_covariance(self, horizon):
        return _cov(self.reports.sigma_p, self.reports.sigma_v, 0.0)


@register
class Oracle(Interface):
    """Knows the true correlation: s^2 = sigma_p^2 + h^2 sigma_v^2 + 2 h rho sigma_p sigma_v."""

    kind = "oracle"
    needs = frozenset({"rho"})

    def __init__(self, reports: MarginalReport, rho: float) -> None:
        super().__init__(reports)
        self.rho = float(rho)

    def composed_variance(self, horizon):
        # |rho| = 1 cancels at h = -rho sigma_p / sigma_v: exactly 0 there, never negative
        sp, sv = self.reports.sigma_p, self.reports.sigma_v
        return correlated_sum_variance(sp, sv, self.rho, horizon)

    def assumed_covariance(self, horizon):
        sp, sv = self.reports.sigma_p, self.reports.sigma_v
        return _cov(sp, sv, self.rho * sp * sv)


def sample_covariance(errors: np.ndarray) -> np.ndarray:
    """Unbiased sample covariance (ddof = 1) of (..., n, 2) errors, batched: (..., 2, 2)."""
    centred = errors - errors.mean(axis=-2, keepdims=True)
    return np.einsum("...ni,...nj->...ij", centred, centred) / (errors.shape[-2] - 1)


@register
class Empirical(Interface):
    """Sample covariance C of a calibration set: s^2 = C_pp + h^2 C_vv + 2 h C_pv."""

    kind = "empirical"
    reads_reports = False
    needs = frozenset({"calibration_errors"})

    def __init__(self, reports: MarginalReport, calibration_errors: np.ndarray) -> None:
        super().__init__(reports)
        errors = np.asarray(calibration_errors, dtype=float)
        if errors.ndim != 2 or errors.shape[1] != 2 or errors.shape[0] < 3:
            raise ValueError("empirical needs an (n_cal, 2) calibration set with n_cal >= 3")
        self.covariance = sample_covariance(errors)

    def composed_variance(self, horizon):
        return covariance_sum_variance(self.covariance, horizon)

    def assumed_covariance(self, horizon):
        return self.covariance.copy()


@register
class Robust(Interface):
    """Dependence-robust Cauchy-Schwarz bound: s^2 = (sigma_p + |h| sigma_v)^2 (paper Eq. 7)."""

    kind = "robust"

    def composed_variance(self, horizon):
        return worst_case_sum_variance((self.reports.sigma_p, self.reports.sigma_v), horizon)

    def assumed_covariance(self, horizon):
        sp, sv = self.reports.sigma_p, self.reports.sigma_v
        return _cov(sp, sv, np.sign(horizon) * sp * sv if horizon != 0 else sp * sv)


@register
class Budget(Interface):
    """Declared bound |rho| <= RB: s^2 = sigma_p^2 + h^2 sigma_v^2 + 2 |h| RB sigma_p sigma_v.

    The upper end of the paper's Eq. 6; RB = 1 is the robust bound, RB = 0 independence.
    """

    kind = "budget"
    takes_parameter = True

    def __init__(self, reports: MarginalReport, bound: float) -> None:
        super().__init__(reports)
        if not (0.0 <= bound <= 1.0) or not np.isfinite(bound):
            raise ValueError(f"budget bound RB must lie in [0, 1], got {bound}")
        self.bound = float(bound)

    @property
    def name(self) -> str:
        return f"budget:{format_parameter(self.bound)}"

    def composed_variance(self, horizon):
        sigmas = (self.reports.sigma_p, self.reports.sigma_v)
        return budget_sum_variance(sigmas, self.bound, horizon)

    def assumed_covariance(self, horizon):
        sp, sv = self.reports.sigma_p, self.reports.sigma_v
        sign = np.sign(horizon) if horizon != 0 else 1.0
        return _cov(sp, sv, sign * self.bound * sp * sv)


@register
class Conformal(Interface):
    """System-level calibration: the empirical law of e_p + h e_v over n_cal calibration pairs.

    Distribution-free: its central interval is the split-conformal interval of the composed
    error, with coverage in [c, c + 1 / (n_cal + 1)) for exchangeable errors of any law, and
    its conflict risk is the fraction of calibration errors that put the obstacle in the zone.
    """

    kind = "conformal"
    reads_reports = False
    needs = frozenset({"calibration_errors"})
    optional = frozenset({"motion_normals"})

    def __init__(
        self,
        reports: MarginalReport,
        calibration_errors: np.ndarray,
        motion_normals: np.ndarray | None = None,
    ) -> None:
        super().__init__(reports)
        errors = np.asarray(calibration_errors, dtype=float)
        if errors.ndim != 2 or errors.shape[1] != 2 or errors.shape[0] < 3:
            raise ValueError("conformal needs an (n_cal, 2) calibration set with n_cal >= 3")
        self.calibration_errors = errors
        self.motion_normals = motion_normals
        self._sorted: dict[tuple[float, float], np.ndarray] = {}

    def composed_errors(self, horizon: float, motion_variance: float = 0.0) -> np.ndarray:
        """Sorted composed calibration errors e_p + h e_v at horizon h [m] (cached per h),
        each with its share sqrt(m) z of a future motion term of variance m (z its
        `motion_normals`) when m > 0."""
        h, m = float(horizon), float(motion_variance)
        cached = self._sorted.get((h, m))
        if cached is None:
            e = self.calibration_errors
            composed = e[:, 0] + h * e[:, 1]
            if m > 0.0:
                if self.motion_normals is None:
                    raise ValueError("conformal needs motion normals to add a motion term")
                composed = composed + np.sqrt(m) * self.motion_normals
            cached = np.sort(composed)
            self._sorted[(h, m)] = cached
        return cached

    def composed_variance(self, horizon):
        h = np.asarray(horizon, dtype=float)
        return (
            np.vectorize(lambda x: np.var(self.composed_errors(x)))(h)
            if h.ndim
            else np.var(self.composed_errors(float(h)))
        )

    def assumed_covariance(self, horizon):
        return np.cov(self.calibration_errors, rowvar=False, ddof=0)

    def predict(self, p_hat, v_hat, horizon, motion=None) -> EmpiricalPrediction:
        h = np.asarray(horizon, dtype=float)
        mean = p_hat + h * v_hat
        errors = self.composed_errors
        if motion is not None:

            def errors(x: float) -> np.ndarray:
                return self.composed_errors(x, float(motion(np.float64(x))))

        if h.ndim == 0:
            return EmpiricalPrediction(mean=mean, errors=errors(float(h)))
        return EmpiricalPrediction(mean=mean, errors=errors, horizon=h)


@register
class Tracker(Interface):
    """A tracking filter's own covariance P: s^2 = P_pp + h^2 P_vv + 2 h P_pv.

    What a Kalman tracker could publish beside its estimates. It is the true joint law
    when the filter's model is the truth's, and differs from it (and from the oracle) when
    the filter is mismatched.
    """

    kind = "tracker"
    reads_reports = False
    needs = frozenset({"filter_covariance"})
    in_all = False

    def __init__(self, reports: MarginalReport, filter_covariance: np.ndarray) -> None:
        super().__init__(reports)
        p = np.asarray(filter_covariance, dtype=float)
        if p.shape != (2, 2) or not np.all(np.isfinite(p)):
            raise ValueError("tracker needs a finite 2x2 filter covariance")
        self.covariance = p

    def composed_variance(self, horizon):
        return covariance_sum_variance(self.covariance, horizon)

    def assumed_covariance(self, horizon):
        return self.covariance.copy()


PAPER_INTERFACES: tuple[str, ...] = ("independence", "empirical", "oracle", "robust")


def available_interfaces() -> list[str]:
    """Names the registry accepts, parameterised ones written with their placeholder."""
    return [f"{k}:RB" if c.takes_parameter else k for k, c in INTERFACES.items()]


def parse_interface_name(name: str) -> tuple[str, float | None]:
    """Split and check an interface name such as ``oracle`` or ``budget:0.5``.

    Raises:
        ValueError: unknown name (naming the valid ones and the closest match), or a
            missing, extra or malformed parameter.
    """
    kind, sep, arg = name.strip().partition(":")
    cls = INTERFACES.get(kind)
    if cls is None:
        valid = ", ".join(available_interfaces())
        close = difflib.get_close_matches(kind, list(INTERFACES), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise ValueError(f"unknown interface '{name}'{hint}; valid: {valid}")
    if not cls.takes_parameter:
        if sep:
            raise ValueError(f"interface '{kind}' takes no parameter, got '{name}'")
        return kind, None
    if not arg:
        raise ValueError(f"interface '{kind}' needs a parameter, e.g. '{kind}:0.5'")
    try:
        value = float(arg)
    except ValueError:
        raise ValueError(f"interface '{name}': parameter '{arg}' is not a number") from None
    if not np.isfinite(value) or not 0.0 <= value <= 1.0:
        raise ValueError(f"interface '{name}': bound RB must lie in [0, 1]")
    return kind, value


def format_parameter(value: float) -> str:
    """Shortest spelling that reads back as the same float (0.50 -> 0.5, 1.0 -> 1)."""
    return np.format_float_positional(float(value), trim="-")


def canonical_interface_name(name: str) -> str:
    """The registry's spelling of an interface name (``budget:0.50`` -> ``budget:0.5``)."""
    kind, param = parse_interface_name(name)
    return kind if param is None else f"{kind}:{format_parameter(param)}"


def make_interface(name: str, reports: MarginalReport, evidence: Evidence) -> Interface:
    """Build the interface `name` from the marginal reports and the evidence it may use."""
    kind, param = parse_interface_name(name)
    return build_interface(INTERFACES[kind], param, reports, evidence)


def build_interface(
    cls: type[Interface], param: float | None, reports: MarginalReport, evidence: Evidence
) -> Interface:
    """An instance of the interface class `cls` (with its parameter, when it takes one)."""
    kwargs = {}
    for field in sorted(cls.needs):
        value = getattr(evidence, field)
        if value is None:
            raise ValueError(f"interface '{cls.kind}' needs evidence '{field}'")
        kwargs[field] = value
    for field in sorted(cls.optional):
        if getattr(evidence, field) is not None:
            kwargs[field] = getattr(evidence, field)
    if cls.takes_parameter:
        return cls(reports, param)
    return cls(reports, **kwargs)


# A plug-in interface is tried on these before it is registered: reports, evidence of every
# kind and horizons [s] (a calibration set of fixed numbers: no random state).
_TRIAL_REPORTS = MarginalReport(0.30, 0.20)
_TRIAL_HORIZONS = np.array([0.0, 0.5, 3.0])
_TRIAL_EVIDENCE = Evidence(
    rho=0.5,
    calibration_errors=np.column_stack(
        [0.30 * np.sin(np.arange(1.0, 65.0)), 0.20 * np.cos(np.arange(1.0, 65.0) * 1.7)]
    ),
    filter_covariance=np.array([[0.09, 0.03], [0.03, 0.04]]),
    motion_normals=np.cos(np.arange(1.0, 65.0) * 2.3),
)


def check_interface_class(name: str, cls) -> None:
    """Check a plug-in's interface class: what it declares, and what it returns on trial
    reports and evidence at a few horizons.

    Raises:
        TypeError or ValueError: the first thing wrong, in one line.
    """
    check_part_class(name, cls, Interface)
    known = {f.name for f in fields(Evidence)}
    unknown = sorted((set(cls.needs) | set(cls.optional)) - known)
    if unknown:
        raise ValueError(f"needs unknown evidence {', '.join(unknown)}; known: {sorted(known)}")
    parameter = 0.5 if cls.takes_parameter else None
    interface = build_interface(cls, parameter, _TRIAL_REPORTS, _TRIAL_EVIDENCE)
    h = _TRIAL_HORIZONS
    variance = interface.composed_variance(h)
    if not isinstance(variance, np.ndarray | float | np.floating) or np.shape(variance) != h.shape:
        raise TypeError(
            f"composed_variance of {h.size} horizons gave {type(variance).__name__} "
            f"of shape {np.shape(variance)}, not an array of shape {h.shape}"
        )
    zeros = np.zeros(h.shape)
    prediction = interface.predict(zeros, zeros, h)
    check_prediction(prediction, h)
    covariance = interface.assumed_covariance(3.0)
    if np.shape(covariance) != (2, 2) or not np.all(np.isfinite(covariance)):
        raise TypeError("assumed_covariance(h) is not a finite 2x2 array")


def check_prediction(prediction, horizon, risk=None) -> None:
    """Check an interface's prediction: a law with `probability_within`, finite means,
    a finite non-negative variance (a Gaussian law) and its risk in [0, 1] (`risk` as the
    planner computed it, else within 0.5 m).

    Raises:
        PluginError: what is wrong, in one line (the caller names the interface and step).
    """
    if not callable(getattr(prediction, "probability_within", None)):
        raise PluginError(
            f"predict gave {type(prediction).__name__}, not a law with probability_within "
            "(estimators.predictions.GaussianPrediction or EmpiricalPrediction)"
        )
    mean = np.asarray(getattr(prediction, "mean", np.nan), dtype=float)
    if not np.all(np.isfinite(mean)):
        raise PluginError("predict gave a mean that is not finite")
    if isinstance(prediction, GaussianPrediction):
        variance = np.asarray(prediction.variance, dtype=float)
        bad = ~np.isfinite(variance) | (variance < 0)
        if bad.any():
            value = variance[bad].flat[0]
            at = np.broadcast_to(np.asarray(horizon, dtype=float), variance.shape)[bad].flat[0]
            raise PluginError(f"predict gave the variance {value:g} at horizon {at:g} s")
    risk = np.asarray(prediction.probability_within(0.5) if risk is None else risk, dtype=float)
    if not np.all((risk >= 0) & (risk <= 1)):  # NaN fails too
        raise PluginError(f"its law gave the risk {risk[~((risk >= 0) & (risk <= 1))].flat[0]:g}")
