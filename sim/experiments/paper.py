"""The paper reproduction: every experiment the paper reports, with the paper's protocol.

`run_paper` runs the component-calibration check and the open-loop table (Sec. IV-A), the
closed-loop table (Sec. IV-B), the threshold sensitivity (Appendix A, seed + 1), the finite
joint calibration study (Sec. IV-C) and the analytic coverage check of Eq. 5. It writes a
run directory with `results.json` (every number, results only: the same seed gives the same
bytes), the tables and `report.md`, and returns the results and the replays of a few
instructive trials. Figures and recordings are drawn by viz from what this returns; this
module imports neither viz nor matplotlib.

Independent stages (the two closed-loop suites, the open-loop evaluation) may run in
worker processes; every stage is a pure function of the seed, so results do not depend on
the number of workers.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy import stats
from scipy.special import ndtri

from estimators import GaussianErrorLaw, GaussianPrediction, MarginalReport, make_interface
from estimators.dependence import make_error_law
from estimators.interfaces import PAPER_INTERFACES, Evidence
from sim.experiments.calibration import CalibrationStudyConfig, run_calibration_study
from sim.experiments.closedloop import (
    ClosedLoopConfig,
    ClosedLoopResult,
    closedloop_document,
    outcome_dict,
    run_closedloop,
    trials_table,
)
from sim.experiments.extensions import (
    EXTENSIONS_DIR,
    ExtensionsConfig,
    render_extension_tables,
    run_extensions,
)
from sim.experiments.openloop import (
    OpenLoopConfig,
    OpenLoopSamples,
    composed_samples,
    conflict_risk_at_queries,
    run_openloop,
)
from sim.experiments.trial import TrialReplay, replay_trial
from sim.io.formats import to_csv, to_json
from sim.model.deployment import deploy_interface
from sim.model.randomness import DEFAULT_SEED
from sim.stats import metrics

QUICK_FACTOR = 10  # --quick divides samples, trials and repetitions by this
RESULTS = "results.json"


@dataclass(frozen=True)
class PaperConfig:
    """The paper's protocol (Sec. IV) and what composim adds to it.

    Attributes:
        seed: Root seed of every suite except the sensitivity suite.
        quick: A reduced run (1/10 of samples, trials, repetitions); labelled in every output.
        rho: Error correlations of the open-loop and closed-loop tables.
        interfaces: The paper's interfaces.
        extensions: Interfaces composim adds as an extra row group (not in the paper).
        samples: Held-out open-loop samples per condition.
        n_cal: Calibration samples of the empirical interface.
        levels: Nominal coverage levels, as written.
        trials: Matched closed-loop trials per condition.
        alpha: Risk threshold of the closed-loop table.
        sensitivity_rho: Correlations of the threshold sensitivity (Appendix A).
        sensitivity_alpha: Thresholds of the sensitivity suite.
        sensitivity_seed_offset: The sensitivity suite uses seed + this (the paper says only
            "an independent fixed seed"; the project brief says seed + 1).
        calibration_reps: Repetitions of the finite joint calibration study.
        check_rho: Correlations of the Eq. 5 check, the reliability diagrams and the
            instructive trials.
        table_rho: The correlations of the paper's Table I (for the variance response).
        response_ratios: Variance ratios (interface / true) of the variance response: how
            the open-loop metrics of a Gaussian interface change when its composed variance
            is off by a factor, on the same samples. It tells how much a different
            calibration draw of the empirical interface moves its metrics.
    """

    seed: int = DEFAULT_SEED
    quick: bool = False
    rho: tuple[float, ...] = (-0.9, -0.6, -0.3, 0.0, 0.3, 0.6, 0.9)
    interfaces: tuple[str, ...] = PAPER_INTERFACES
    extensions: tuple[str, ...] = ("budget:0.5",)
    samples: int = 300_000
    n_cal: int = 1000
    levels: tuple[str, ...] = ("0.5", "0.8", "0.9", "0.95")
    trials: int = 30_000
    alpha: float = 0.05
    sensitivity_rho: tuple[float, ...] = (-0.9, 0.9)
    sensitivity_alpha: tuple[float, ...] = (0.01, 0.05, 0.10)
    sensitivity_seed_offset: int = 1
    calibration_reps: int = 400
    check_rho: tuple[float, ...] = (-0.9, 0.9)
    table_rho: tuple[float, ...] = (-0.9, 0.0, 0.9)
    response_ratios: tuple[float, ...] = tuple(round(0.88 + 0.02 * k, 2) for k in range(13))

    @classmethod
    def protocol(cls, *, quick: bool = False, seed: int = DEFAULT_SEED) -> PaperConfig:
        """The paper's protocol, or its quick version (10x fewer samples, trials, repetitions)."""
        full = cls(seed=seed)
        if not quick:
            return full
        return replace(
            full,
            quick=True,
            samples=full.samples // QUICK_FACTOR,
            trials=full.trials // QUICK_FACTOR,
            calibration_reps=full.calibration_reps // QUICK_FACTOR,
        )

    @property
    def all_interfaces(self) -> tuple[str, ...]:
        return (*self.interfaces, *self.extensions)

    def openloop(self) -> OpenLoopConfig:
        return OpenLoopConfig(
            rho=self.rho,
            interfaces=self.all_interfaces,
            samples=self.samples,
            n_cal=self.n_cal,
            levels=self.levels,
            seed=self.seed,
        )

    def closedloop(self) -> ClosedLoopConfig:
        return ClosedLoopConfig(
            rho=self.rho,
            interfaces=self.all_interfaces,
            alpha=(self.alpha,),
            trials=self.trials,
            seed=self.seed,
            n_cal=self.n_cal,
        )

    def sensitivity(self) -> ClosedLoopConfig:
        return ClosedLoopConfig(
            rho=self.sensitivity_rho,
            interfaces=self.all_interfaces,
            alpha=self.sensitivity_alpha,
            trials=self.trials,
            seed=self.seed + self.sensitivity_seed_offset,
            n_cal=self.n_cal,
        )

    def calibration(self) -> CalibrationStudyConfig:
        return replace(CalibrationStudyConfig(), reps=self.calibration_reps, seed=self.seed)

    def beyond(self) -> ExtensionsConfig:
        """The extension studies (beyond the paper), reduced like the rest when quick."""
        full = ExtensionsConfig(seed=self.seed, n_cal=self.n_cal)
        return full.quick() if self.quick else full

    def as_dict(self) -> dict:
        """The resolved configuration, every default written (for config.toml)."""
        closed = self.closedloop().as_dict()
        scenario = closed.pop("scenario")
        sensitivity = self.sensitivity().as_dict()
        sensitivity.pop("scenario")
        return {
            **asdict(self),
            "openloop": asdict(self.openloop()),
            "closedloop": closed,
            "sensitivity": sensitivity,
            "calibration": asdict(self.calibration()),
            "beyond": asdict(self.beyond()),
            "scenario": scenario,
        }


def protocol_label(quick: bool) -> str:
    """How every output names the protocol it ran."""
    if quick:
        return (
            f"QUICK RUN: 1/{QUICK_FACTOR} of the paper's samples, trials and repetitions, "
            "not the paper's protocol"
        )
    return "paper protocol"


# ----------------------------------------------------------------------------- progress


class StageLog:
    """One line per stage on stderr with its wall time; `\\r` updates only on a TTY."""

    def __init__(self, stream=None, quiet: bool = False) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.quiet = quiet
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def start(self, stage: str) -> None:
        if not self.quiet and self.tty:
            print(f"\rpaper: {stage} ...", end="", file=self.stream, flush=True)

    def done(self, stage: str, seconds: float, detail: str = "") -> None:
        if self.quiet:
            return
        line = f"paper: {stage:<12} {seconds:6.2f} s" + (f"  {detail}" if detail else "")
        prefix = "\r\033[K" if self.tty else ""
        print(prefix + line, file=self.stream, flush=True)

    def note(self, message: str) -> None:
        if not self.quiet:
            print(f"paper: {message}", file=self.stream, flush=True)

    def warn(self, message: str) -> None:
        """Shown even with --quiet: something the user asked for was not produced."""
        print(f"paper: warning: {message}", file=self.stream, flush=True)


# ----------------------------------------------------------------------------- open loop


def openloop_details(config: OpenLoopConfig, rho: float, samples: OpenLoopSamples) -> dict:
    """What the open-loop rows leave out, from the same draws as `sim.experiments.openloop`.

    Per interface: the Monte Carlo standard errors of NLL, Brier score and ECE, and the
    reliability curve of the conflict risk; per module: the component coverage at every
    level. The composed errors, conflict events and risks come from `sim.experiments.openloop`'s own
    `composed_samples` and `conflict_risk_at_queries`, so the Brier score and ECE
    recomputed here equal the rows' bit for bit (a test checks this).

    Returns:
        {"components": {module: {level: coverage}}, "interfaces": {name: {...}}}.
    """
    law = make_error_law(config.sigma_p, config.sigma_v, rho, config.marginals, config.dependence)
    h = config.horizon[0]
    data = composed_samples(law, h, samples, config.radius)
    components = {"position": {}, "velocity": {}}
    for lv in config.levels:
        half_p, half_v = law.marginal_half_width(float(lv))
        components["position"][lv] = float(np.mean(np.abs(data.e_p) <= half_p))
        components["velocity"][lv] = float(np.mean(np.abs(data.e_v) <= half_v))
    out = {}
    for name in config.interfaces:
        interface = deploy_interface(name, law, config.seed, config.n_cal)
        at_zero = interface.predict(np.zeros(1), np.zeros(1), h)
        nll_terms = np.asarray(at_zero.nll(data.e_h), dtype=float)
        risk = conflict_risk_at_queries(interface, h, data.means, config.radius)
        squared = (risk - data.event) ** 2
        counts, mean_risk, event_rate = metrics.reliability_curve(risk, data.event, config.ece_bins)
        out[interface.name] = {
            "nll_se": _se(nll_terms),
            "brier": metrics.brier_score(risk, data.event),
            "brier_se": _se(squared),
            "ece": metrics.expected_calibration_error(risk, data.event, config.ece_bins),
            "ece_se": _ece_se(risk, data.event, config.ece_bins),
            "reliability": {
                "counts": counts.astype(int).tolist(),
                "mean_risk": mean_risk.tolist(),
                "event_rate": event_rate.tolist(),
            },
            "samples": int(data.e_h.size),
        }
    return {"components": components, "interfaces": out}


def variance_response(
    config: OpenLoopConfig, rho: float, samples: OpenLoopSamples, ratios: tuple[float, ...]
) -> list[dict]:
    """Open-loop metrics of N(m, r s_true^2) for each variance ratio r, on the same draws.

    Returns:
        Rows {rho, ratio, coverage (at component_level), nll, brier, ece}.
    """
    law = make_error_law(config.sigma_p, config.sigma_v, rho, config.marginals, config.dependence)
    h = config.horizon[0]
    data = composed_samples(law, h, samples, config.radius)
    true_var = float(law.composed_variance(h))
    z = metrics.central_quantile(config.component_level)
    rows = []
    for ratio in ratios:
        var = ratio * true_var
        risk = GaussianPrediction(mean=data.means, variance=var).probability_within(config.radius)
        rows.append(
            {
                "rho": rho,
                "ratio": ratio,
                "coverage": float(np.mean(np.abs(data.e_h) <= z * np.sqrt(var))),
                "nll": metrics.gaussian_nll(data.e_h, var),
                "brier": metrics.brier_score(risk, data.event),
                "ece": metrics.expected_calibration_error(risk, data.event, config.ece_bins),
            }
        )
    return rows


def _se(values: np.ndarray) -> float:
    """Standard error of a sample mean (ddof = 1)."""
    return float(np.std(values, ddof=1) / np.sqrt(values.size))


def _ece_se(risk: np.ndarray, event: np.ndarray, bins: int) -> float:
    """Plug-in standard error of the ECE: sqrt(sum_b n_b var_b(c - q)) / N.

    Treats each bin's mean gap as an independent sample mean and ignores the bias of
    |.| near zero, so it describes the spread of a calibrated model's ECE only roughly.
    """
    q = np.asarray(risk, dtype=float)
    d = np.asarray(event, dtype=float) - q
    index = np.minimum((q * bins).astype(np.intp), bins - 1)
    n_b = np.bincount(index, minlength=bins).astype(float)
    s1 = np.bincount(index, weights=d, minlength=bins)
    s2 = np.bincount(index, weights=d * d, minlength=bins)
    full = n_b > 0
    within = s2[full] - s1[full] ** 2 / n_b[full]  # n_b var_b
    return float(np.sqrt(np.sum(np.maximum(within, 0.0))) / q.size)


def openloop_stage(
    config: OpenLoopConfig,
    reliability_rho: tuple[float, ...],
    response_rho: tuple[float, ...] = (),
    ratios: tuple[float, ...] = (),
) -> dict:
    """Open-loop rows (`sim.experiments.openloop`) with their standard errors, components,
    reliability, and the variance response at `response_rho`."""
    rows = run_openloop(config)
    samples = OpenLoopSamples.draw(config)
    reliability = []
    components = []
    response = [
        row for rho in response_rho for row in variance_response(config, rho, samples, ratios)
    ]
    for rho in config.rho:
        details = openloop_details(config, rho, samples)
        components.append({"rho": rho, **details["components"]})
        for row in rows:
            if row["rho"] != rho:
                continue
            extra = details["interfaces"][row["interface"]]
            row.update(
                nll_se=extra["nll_se"],
                brier_se=extra["brier_se"],
                ece_se=extra["ece_se"],
                samples=extra["samples"],
            )
            if rho in reliability_rho:
                reliability.append(
                    {
                        "rho": rho,
                        "interface": row["interface"],
                        "ece": row["ece"],
                        **extra["reliability"],
                    }
                )
    return {
        "rows": rows,
        "components": components,
        "reliability": reliability,
        "variance_response": response,
    }


# ----------------------------------------------------------------------------- closed loop


def closedloop_stage(config: ClosedLoopConfig) -> tuple[ClosedLoopResult, float]:
    """One closed-loop suite and its wall time [s] (a worker-process entry point)."""
    t0 = time.perf_counter()
    result = run_closedloop(config)
    return result, time.perf_counter() - t0


def contrasts(config: ClosedLoopConfig, result: ClosedLoopResult, reference: str) -> list[dict]:
    """Paired (matched-trial) differences of every interface from `reference`.

    Per (rho, alpha, interface): the mean stop-step difference and its paired standard
    error, the collision counts and the collision ratio with its delta-method standard
    error, sd(log ratio) = sqrt(1/a + 1/b - 2 n11 / (a b)) for matched binary outcomes.
    """
    by_condition = {
        (c.rho, c.interface, c.alpha): o
        for c, o in zip(result.conditions, result.outcomes, strict=True)
    }
    rows = []
    for rho in config.rho:
        for alpha in config.alpha:
            ref = by_condition.get((rho, reference, alpha))
            if ref is None:
                continue
            for name in config.interfaces:
                if name == reference:
                    continue
                o = by_condition[(rho, name, alpha)]
                diff = o.stop_steps.astype(float) - ref.stop_steps.astype(float)
                a = int(np.count_nonzero(o.collided))
                b = int(np.count_nonzero(ref.collided))
                both = int(np.count_nonzero(o.collided & ref.collided))
                ratio = a / b if b else float("nan")
                if a and b:
                    ratio_se = ratio * float(np.sqrt(max(1 / a + 1 / b - 2 * both / (a * b), 0)))
                else:
                    ratio_se = float("nan")
                rows.append(
                    {
                        "rho": rho,
                        "alpha": alpha,
                        "interface": name,
                        "reference": reference,
                        "stop_steps_difference": float(np.mean(diff)),
                        "stop_steps_difference_se": _se(diff),
                        "collisions": a,
                        "reference_collisions": b,
                        "both_collided": both,
                        "collision_ratio": ratio,
                        "collision_ratio_se": ratio_se,
                    }
                )
    return rows


def _outcomes(result: ClosedLoopResult, rho: float, interface: str, alpha: float):
    for c, o in zip(result.conditions, result.outcomes, strict=True):
        if (c.rho, c.interface, c.alpha) == (rho, interface, alpha):
            return o
    raise KeyError((rho, interface, alpha))


INSTRUCTIVE_RULES = {
    "independence_collides": (
        "the first trial at rho = +0.9 where independence collides and oracle does not"
    ),
    "independence_stops_longest": (
        "the first trial at rho = -0.9 where independence stops longest relative to oracle "
        "(largest stop-step difference)"
    ),
}


def instructive_trials(config: PaperConfig, result: ClosedLoopResult) -> list[dict]:
    """Trial indices chosen by rule from the main closed-loop suite (None if none qualifies)."""
    chosen = []
    rho_pos, rho_neg = max(config.check_rho), min(config.check_rho)
    ind = _outcomes(result, rho_pos, "independence", config.alpha)
    ora = _outcomes(result, rho_pos, "oracle", config.alpha)
    hits = np.flatnonzero(ind.collided & ~ora.collided)
    chosen.append(("independence_collides", rho_pos, int(hits[0]) if hits.size else None))
    ind = _outcomes(result, rho_neg, "independence", config.alpha)
    ora = _outcomes(result, rho_neg, "oracle", config.alpha)
    extra = ind.stop_steps.astype(np.int64) - ora.stop_steps.astype(np.int64)
    chosen.append(("independence_stops_longest", rho_neg, int(np.argmax(extra))))
    return [
        {"id": key, "rule": INSTRUCTIVE_RULES[key], "rho": rho, "alpha": config.alpha, "index": k}
        for key, rho, k in chosen
    ]


def replay_instructive(
    config: PaperConfig, result: ClosedLoopResult, trial: dict
) -> tuple[TrialReplay, dict]:
    """Replay a chosen trial in the pymunk world under every interface.

    Returns:
        The replay and the batch engine's outcome of each interface, with whether the
        pymunk replay reproduces it (the two engines must agree bit for bit).
    """
    closed = config.closedloop()
    replay = replay_trial(
        trial["index"],
        rho=trial["rho"],
        interfaces=list(config.all_interfaces),
        alpha=trial["alpha"],
        seed=closed.seed,
        radius=closed.radius,
        sigma_p=closed.sigma_p,
        sigma_v=closed.sigma_v,
        n_cal=closed.n_cal,
        scenario=closed.scenario,
    )
    dt = closed.scenario.dt
    outcomes = {}
    matches = True
    for name in config.all_interfaces:
        batch = _outcomes(result, trial["rho"], name, trial["alpha"]).take([trial["index"]])
        outcomes[name] = outcome_dict(batch, 0, dt)
        matches &= batch.equals(replay.runs[name].outcome)
    return replay, {"outcomes": outcomes, "replay_matches_batch": bool(matches)}


# ----------------------------------------------------------------------------- checks


def analytic_coverage_check(config: PaperConfig) -> list[dict]:
    """Eq. 5: coverage of the independence interval at the nominal 95% level, at check_rho."""
    ol = config.openloop()
    rows = []
    for rho in config.check_rho:
        law = GaussianErrorLaw(ol.sigma_p, ol.sigma_v, rho)
        reports = MarginalReport(ol.sigma_p, ol.sigma_v)
        interface = make_interface("independence", reports, Evidence())
        s_i = float(np.sqrt(interface.composed_variance(ol.horizon[0])))
        s_t = float(np.sqrt(law.composed_variance(ol.horizon[0])))
        rows.append(
            {
                "rho": rho,
                "interface": "independence",
                "level": ol.component_level,
                "std_interface": s_i,
                "std_true": s_t,
                "coverage": float(metrics.analytic_coverage(s_i, s_t, ol.component_level)),
            }
        )
    return rows


def budget_identity_check(config: PaperConfig) -> dict:
    """Eq. 6 with rho-bar = 1 is the robust bound (Eq. 7); the truth lies in the Eq. 6 band."""
    ol = config.openloop()
    reports = MarginalReport(ol.sigma_p, ol.sigma_v)
    h = np.linspace(-6.0, 6.0, 121)  # [s]
    robust = make_interface("robust", reports, Evidence()).composed_variance(h)
    budget = make_interface("budget:1", reports, Evidence()).composed_variance(h)
    base = ol.sigma_p**2 + h * h * ol.sigma_v**2
    in_band = True
    for rho_bar in (0.5, 1.0):
        half = 2 * np.abs(h) * rho_bar * ol.sigma_p * ol.sigma_v
        for rho in np.linspace(-rho_bar, rho_bar, 21):
            true = GaussianErrorLaw(ol.sigma_p, ol.sigma_v, float(rho)).composed_variance(h)
            in_band &= bool(np.all((true >= base - half - 1e-12) & (true <= base + half + 1e-12)))
    at_h = float(make_interface("budget:1", reports, Evidence()).composed_variance(ol.horizon[0]))
    return {
        "max_abs_difference_robust_budget1": float(np.max(np.abs(robust - budget))),
        "budget1_variance_at_horizon": at_h,
        "true_variance_in_band": in_band,
    }


def empirical_calibration_spread(n_cal: int, level: float) -> dict:
    """Spread of the empirical interface's coverage over calibration draws (exact law).

    The fitted composed variance is s_true^2 X / (n_cal - 1) with X ~ chi2(n_cal - 1), so
    its coverage is 2 Phi(z_c sqrt(X / (n_cal - 1))) - 1 whatever rho is.
    """
    df = n_cal - 1
    z = metrics.central_quantile(level)
    law = stats.chi2(df)

    def cov(x):
        return float(metrics.analytic_coverage(np.sqrt(x / df), 1.0, level))

    mean = law.expect(cov)
    second = law.expect(lambda x: cov(x) ** 2)
    return {
        "n_cal": n_cal,
        "level": level,
        "z": z,
        "coverage_mean": float(mean),
        "coverage_sd": float(np.sqrt(max(second - mean * mean, 0.0))),
    }


def exact_fraction_within(n_cal: int, level: float, tolerance: float) -> float:
    """P(|analytic coverage - level| <= tolerance) for an n_cal-sample covariance (exact)."""
    df = n_cal - 1
    z = metrics.central_quantile(level)
    lo = max(level - tolerance, 0.0)
    hi = min(level + tolerance, 1.0)
    r_lo = float(ndtri(0.5 * (1 + lo))) / z
    r_hi = float(ndtri(0.5 * (1 + hi))) / z if hi < 1 else np.inf
    law = stats.chi2(df)
    return float(law.cdf(r_hi**2 * df) - law.cdf(r_lo**2 * df))


def calibration_stage(config: CalibrationStudyConfig) -> list[dict]:
    """The rows of `composim calibration`, plus a binomial SE and the exact fraction."""
    rows = run_calibration_study(config)
    for row in rows:
        p = row["fraction_within_tolerance"]
        row["fraction_within_tolerance_se"] = metrics.binomial_se(p, row["reps"])
        row["exact_fraction_within_tolerance"] = exact_fraction_within(
            row["n_cal"], config.level, config.tolerance
        )
    return rows


# ----------------------------------------------------------------------------- the run


@dataclass(frozen=True)
class Drawing:
    """The viz functions the command line hands to `run_paper` (None: skipped).

    sim may not import viz (SPEC section 1), so figures and recordings come in as callbacks.

    Attributes:
        render_figures: results document -> {file name: PNG bytes}; must be picklable
            (a module-level function): it runs in a worker process when workers > 1.
        render_extension_figures: extension rows -> {file name: PNG bytes}, likewise.
        record_trial: (path, TrialReplay) -> None.
        record_closedloop: (path, ClosedLoopConfig, rows) -> None.
        record_openloop: (path, OpenLoopConfig, rows) -> None.
    """

    render_figures: Callable[[dict], dict[str, bytes]] | None = None
    render_extension_figures: Callable[[dict], dict[str, bytes]] | None = None
    record_trial: Callable | None = None
    record_closedloop: Callable | None = None
    record_openloop: Callable | None = None


@dataclass
class PaperRun:
    """What `run_paper` computed and wrote.

    Attributes:
        config: The protocol that ran.
        results: The document saved as results.json (JSON types only).
        replays: Instructive trial id -> its replay under every interface.
        timings: Stage -> wall time [s].
    """

    config: PaperConfig
    results: dict
    replays: dict[str, TrialReplay] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


class _Inline(Executor):
    """Runs submitted work at once in this process (workers = 1)."""

    def submit(self, fn, /, *args, **kwargs):
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:
            future.set_exception(exc)
        return future


def compute(
    config: PaperConfig, executor: Executor, log: StageLog
) -> tuple[dict, dict[str, TrialReplay], dict[str, float], ClosedLoopResult, ClosedLoopResult]:
    """Run every experiment; return (results, replays, timings, main suite, sensitivity).

    The two closed-loop suites go to `executor` (worker processes, or inline); the
    open-loop evaluation, the calibration study and the checks run here meanwhile.
    """
    timings: dict[str, float] = {}
    log.start("closedloop")
    main_future = executor.submit(closedloop_stage, config.closedloop())
    sens_future = executor.submit(closedloop_stage, config.sensitivity())
    beyond_future = executor.submit(_timed, run_extensions, config.beyond())
    t0 = time.perf_counter()
    log.start("openloop")
    openloop = openloop_stage(
        config.openloop(), config.check_rho, config.table_rho, config.response_ratios
    )
    timings["openloop"] = time.perf_counter() - t0
    log.done("openloop", timings["openloop"], f"{len(openloop['rows'])} rows")
    t0 = time.perf_counter()
    log.start("calibration")
    calibration = calibration_stage(config.calibration())
    timings["calibration"] = time.perf_counter() - t0
    log.done("calibration", timings["calibration"], f"{len(calibration)} rows")
    t0 = time.perf_counter()
    checks = {
        "analytic_coverage": analytic_coverage_check(config),
        "budget_identity": budget_identity_check(config),
        "empirical_calibration_spread": empirical_calibration_spread(
            config.n_cal, config.openloop().component_level
        ),
    }
    timings["analytic"] = time.perf_counter() - t0
    log.done("analytic", timings["analytic"], "Eq. 5 coverage, Eq. 6/7 identity")
    log.start("closedloop")
    main, timings["closedloop"] = main_future.result()
    log.done("closedloop", timings["closedloop"], f"{len(main.conditions)} conditions")
    sens, timings["sensitivity"] = sens_future.result()
    log.done("sensitivity", timings["sensitivity"], f"{len(sens.conditions)} conditions")
    beyond, timings["extensions"] = beyond_future.result()
    log.done("extensions", timings["extensions"], ", ".join(beyond))
    t0 = time.perf_counter()
    log.start("trials")
    replays = {}
    trials = []
    for trial in instructive_trials(config, main):
        if trial["index"] is not None:
            replay, found = replay_instructive(config, main, trial)
            replays[trial["id"]] = replay
            trial.update(found)
        trials.append(trial)
    timings["trials"] = time.perf_counter() - t0
    log.done("trials", timings["trials"], f"{len(replays)} instructive trials replayed")
    cl_config, sens_config = config.closedloop(), config.sensitivity()
    main_document = closedloop_document(cl_config, main)
    results = {
        "protocol": "quick" if config.quick else "paper",
        "label": protocol_label(config.quick),
        "config": config.as_dict(),
        "openloop": openloop["rows"],
        "components": openloop["components"],
        "reliability": openloop["reliability"],
        "variance_response": openloop["variance_response"],
        "closedloop": {
            "rows": main_document["rows"],
            "contrasts": contrasts(cl_config, main, "oracle"),
        },
        "sensitivity": {
            "rows": closedloop_document(sens_config, sens)["rows"],
            "contrasts": contrasts(sens_config, sens, "oracle"),
        },
        "calibration": calibration,
        **checks,
        "instructive_trials": trials,
        "extensions": {
            **beyond,
            "comparisons": main_document["comparisons"],
        },
    }
    # Through JSON and back, so what the tables are rendered from is what results.json holds.
    return json.loads(to_json(results)), replays, timings, main, sens


def load_results(run_dir) -> dict:
    """The results document of a paper run directory."""
    from pathlib import Path

    return json.loads((Path(run_dir) / RESULTS).read_text(encoding="utf-8"))


def trials_parquet(config: PaperConfig, main: ClosedLoopResult, sens: ClosedLoopResult):
    """Both closed-loop suites, one row per trial x condition, with `suite` and `seed`."""
    import pyarrow as pa

    parts = []
    for suite, cfg, result in (
        ("main", config.closedloop(), main),
        ("sensitivity", config.sensitivity(), sens),
    ):
        table = trials_table(cfg, result)
        names = pa.array([suite] * table.num_rows).dictionary_encode()
        seeds = pa.array(np.full(table.num_rows, cfg.seed, dtype=np.int64))
        parts.append(table.add_column(0, "suite", names).add_column(1, "seed", seeds))
    return pa.concat_tables(parts)


def summary_rows(results: dict) -> list[dict]:
    """Every closed-loop condition row of both suites (summary.csv)."""
    return [
        {"suite": suite, **row}
        for suite in ("closedloop", "sensitivity")
        for row in results[suite]["rows"]
    ]


def recording_names(results: dict) -> dict[str, str]:
    """Run-directory names of the recordings: key -> recordings/<file>.rrd."""
    names = {
        "openloop": "recordings/openloop.rrd",
        "closedloop": "recordings/closedloop.rrd",
        "sensitivity": "recordings/sensitivity.rrd",
    }
    for t in results["instructive_trials"]:
        if t["index"] is not None:
            names[t["id"]] = f"recordings/trial_rho{t['rho']:+g}_index{t['index']}_{t['id']}.rrd"
    return names


def run_paper(
    config: PaperConfig,
    run,
    *,
    workers: int = 2,
    log: StageLog | None = None,
    drawing: Drawing | None = None,
) -> PaperRun:
    """Run the reproduction into the run directory `run` (a `sim.io.rundir.RunDirectory`).

    Writes results.json, table1.{md,csv}, sensitivity.{md,csv}, calibration.{md,csv},
    report.md, summary.{md,csv}, trials.parquet, and, through `drawing`, the figures and
    the recordings; records stage timings in the manifest. The caller calls
    `run.finish()`. Results do not depend on `workers`.
    """
    from sim import report

    log = log or StageLog(quiet=True)
    drawing = drawing or Drawing()
    executor: Executor = (
        ProcessPoolExecutor(max_workers=workers, initializer=_worker_signals)
        if workers > 1
        else _Inline()
    )
    try:
        results, replays, timings, main, sens = compute(config, executor, log)
        t0 = time.perf_counter()
        figures = None
        if drawing.render_figures is not None:
            figures = executor.submit(_timed, drawing.render_figures, results)
        extension_figures = None
        if drawing.render_extension_figures is not None:
            extension_figures = executor.submit(
                _timed, drawing.render_extension_figures, results["extensions"], results
            )
        run.write_text(RESULTS, to_json(results))
        for name, text in report.render_tables(results).items():
            run.write_text(name, text)
        timings["tables"] = time.perf_counter() - t0
        log.done("tables", timings["tables"], "results.json, table1, sensitivity, calibration")
        t0 = time.perf_counter()
        for name, text in report.render_comparison(results).items():
            run.write_text(name, text)
        run.write_text("summary.csv", to_csv(summary_rows(results)))
        for name, text in render_extension_tables(results["extensions"], results).items():
            run.write_text(f"{EXTENSIONS_DIR}/{name}", text)
        timings["report"] = time.perf_counter() - t0
        log.done("report", timings["report"], "report.md, summary.md, summary.csv")
        t0 = time.perf_counter()
        run.write_parquet("trials.parquet", trials_parquet(config, main, sens))
        timings["parquet"] = time.perf_counter() - t0
        log.done("parquet", timings["parquet"], "trials.parquet")
        t0 = time.perf_counter()
        written = _write_recordings(config, results, replays, run, drawing, log)
        timings["recordings"] = time.perf_counter() - t0
        log.done("recordings", timings["recordings"], f"{written} recordings")
        if figures is not None:
            t0 = time.perf_counter()
            log.start("figures")
            pngs, timings["figures"] = figures.result()
            for name, data in pngs.items():
                run.write_bytes(name, data)
            log.done("figures", timings["figures"], ", ".join(pngs))
        if extension_figures is not None:
            pngs, timings["extension figures"] = extension_figures.result()
            for name, data in pngs.items():
                run.write_bytes(f"{EXTENSIONS_DIR}/{name}", data)
            log.done("extension figures", timings["extension figures"], ", ".join(pngs))
    except BaseException:
        _abandon(executor)  # interrupted (Ctrl-C, SIGTERM) or failed: do not wait for workers
        raise
    executor.shutdown()
    for stage, seconds in timings.items():
        run.timing(stage, seconds)
    return PaperRun(config=config, results=results, replays=replays, timings=timings)


def _worker_signals() -> None:
    """Worker initializer: Ctrl-C and SIGTERM are the driver's to handle; workers just end.

    Forked workers inherit the driver's handlers: SIGINT would raise KeyboardInterrupt in
    every worker (a traceback per idle worker), and the command line's SIGTERM handler would
    turn the driver's `terminate()` into an exception the pool reports and survives.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _abandon(executor: Executor) -> None:
    """End a pool's worker processes now, without waiting for the work they hold."""
    if not isinstance(executor, ProcessPoolExecutor):
        return
    processes = list((executor._processes or {}).values())  # no public API before 3.14
    executor.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(timeout=1.0)
        if process.is_alive():
            process.kill()
            process.join(timeout=1.0)


def _timed(fn, *args):
    t0 = time.perf_counter()
    return fn(*args), time.perf_counter() - t0


def _write_recordings(config, results, replays, run, drawing: Drawing, log: StageLog) -> int:
    names = recording_names(results)
    written = 0
    jobs = []
    if drawing.record_openloop is not None:
        jobs.append(("openloop", drawing.record_openloop, config.openloop(), results["openloop"]))
    if drawing.record_closedloop is not None:
        for key in ("closedloop", "sensitivity"):
            cfg = config.closedloop() if key == "closedloop" else config.sensitivity()
            jobs.append((key, drawing.record_closedloop, cfg, results[key]["rows"]))
    for key, record, cfg, rows in jobs:
        record(run.file(names[key]), cfg, rows)
        run.add(names[key])
        written += 1
    if drawing.record_trial is not None:
        for key, replay in replays.items():
            drawing.record_trial(run.file(names[key]), replay)
            run.add(names[key])
            written += 1
    return written
