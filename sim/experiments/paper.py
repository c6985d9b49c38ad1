"""The paper reproduction: every experiment the paper reports, with the paper's protocol.

`compute` runs the component-calibration check and the open-loop table (Sec. IV-A), the
closed-loop table (Sec. IV-B), the threshold sensitivity (Appendix A, seed + 1), the finite
joint calibration study (Sec. IV-C), the closed-form checks of Eq. 5-7 and the studies
beyond the paper, and returns every number as one results document (what results.json
holds: results only, so the same seed gives the same bytes) with the replays of a few
instructive trials. Writing the run directory, the figures and the recordings is the
command line's (`sim.cli.paper`).

Independent stages (the two closed-loop suites, the extension studies) go to the executor
it is handed (worker processes, or inline); every stage is a pure function of the seed, so
results do not depend on the number of workers.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import Executor
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from estimators.interfaces import PAPER_INTERFACES
from sim.experiments.calibration import CalibrationStudyConfig
from sim.experiments.checks import (
    analytic_coverage_check,
    budget_identity_check,
    calibration_stage,
    empirical_calibration_spread,
)
from sim.experiments.closedloop import (
    ClosedLoopConfig,
    ClosedLoopResult,
    closedloop_document,
    contrasts,
    outcome_dict,
    run_closedloop,
    trials_table,
)
from sim.experiments.extensions import ExtensionsConfig, run_extensions
from sim.experiments.openloop import (
    OpenLoopConfig,
    OpenLoopSamples,
    openloop_details,
    run_openloop,
    variance_response,
)
from sim.experiments.trial import TrialConfig, TrialReplay, replay_trial
from sim.io.formats import to_json
from sim.model.randomness import DEFAULT_SEED

QUICK_FACTOR = 10  # --quick divides samples, trials and repetitions by this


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

    def extension_studies(self) -> ExtensionsConfig:
        """The extension studies (beyond the paper), reduced like the rest when quick.

        (Not `extensions`, the interfaces composim adds to the paper's tables; the resolved
        config keeps the key "beyond" for these studies, as every results.json has it.)
        """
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
            "beyond": asdict(self.extension_studies()),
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


# ----------------------------------------------------------------------------- open loop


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
    ind = result.at(rho_pos, "independence", config.alpha)
    ora = result.at(rho_pos, "oracle", config.alpha)
    hits = np.flatnonzero(ind.collided & ~ora.collided)
    chosen.append(("independence_collides", rho_pos, int(hits[0]) if hits.size else None))
    ind = result.at(rho_neg, "independence", config.alpha)
    ora = result.at(rho_neg, "oracle", config.alpha)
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
        TrialConfig.of_closedloop(
            closed, rho=trial["rho"], alpha=trial["alpha"], index=trial["index"]
        )
    )
    dt = closed.scenario.dt
    outcomes = {}
    matches = True
    for name in config.all_interfaces:
        batch = result.at(trial["rho"], name, trial["alpha"]).take([trial["index"]])
        outcomes[name] = outcome_dict(batch, 0, dt)
        matches &= batch.equals(replay.runs[name].outcome)
    return replay, {"outcomes": outcomes, "replay_matches_batch": bool(matches)}


# ----------------------------------------------------------------------------- the run


@dataclass
class PaperRun:
    """What `compute` computed.

    Attributes:
        config: The protocol that ran.
        results: The results document (JSON types only), as results.json holds it.
        replays: Instructive trial id -> its replay under every interface.
        timings: Stage -> wall time [s].
        main: The main closed-loop suite, trial by trial.
        sensitivity: The threshold-sensitivity suite, trial by trial.
    """

    config: PaperConfig
    results: dict
    replays: dict[str, TrialReplay] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    main: ClosedLoopResult | None = None
    sensitivity: ClosedLoopResult | None = None


class Stages:
    """What `compute` reports as it goes: `start(stage)` and `done(stage, seconds, detail)`."""

    def start(self, stage: str) -> None:
        pass

    def done(self, stage: str, seconds: float, detail: str = "") -> None:
        pass


def compute(config: PaperConfig, executor: Executor, log: Stages | None = None) -> PaperRun:
    """Run every experiment of the paper and those beyond it.

    The two closed-loop suites and the extension studies go to `executor`; the open-loop
    evaluation, the calibration study and the checks run here meanwhile.
    """
    log = log or Stages()
    timings: dict[str, float] = {}
    log.start("closedloop")
    main_future = executor.submit(timed, run_closedloop, config.closedloop())
    sens_future = executor.submit(timed, run_closedloop, config.sensitivity())
    beyond_future = executor.submit(timed, run_extensions, config.extension_studies())
    openloop = _stage(log, timings, "openloop", lambda o: f"{len(o['rows'])} rows")(
        openloop_stage, config.openloop(), config.check_rho, config.table_rho,
        config.response_ratios,
    )  # fmt: skip
    calibration = _stage(log, timings, "calibration", lambda c: f"{len(c)} rows")(
        calibration_stage, config.calibration()
    )
    checks = _stage(log, timings, "analytic", lambda _: "Eq. 5 coverage, Eq. 6/7 identity")(
        closed_form_checks, config
    )
    log.start("closedloop")
    main, timings["closedloop"] = main_future.result()
    log.done("closedloop", timings["closedloop"], f"{len(main.conditions)} conditions")
    sens, timings["sensitivity"] = sens_future.result()
    log.done("sensitivity", timings["sensitivity"], f"{len(sens.conditions)} conditions")
    beyond, timings["extensions"] = beyond_future.result()
    log.done("extensions", timings["extensions"], ", ".join(beyond))
    trials, replays = _stage(
        log, timings, "trials", lambda tr: f"{len(tr[1])} instructive trials replayed"
    )(replay_instructive_trials, config, main)
    results = results_document(config, openloop, calibration, checks, main, sens, beyond, trials)
    return PaperRun(config, results, replays, timings, main, sens)


def closed_form_checks(config: PaperConfig) -> dict:
    """Eq. 5 coverage, the Eq. 6/7 identity and the empirical interface's exact spread."""
    return {
        "analytic_coverage": analytic_coverage_check(config.openloop(), config.check_rho),
        "budget_identity": budget_identity_check(config.openloop()),
        "empirical_calibration_spread": empirical_calibration_spread(
            config.n_cal, config.openloop().component_level
        ),
    }


def replay_instructive_trials(
    config: PaperConfig, main: ClosedLoopResult
) -> tuple[list[dict], dict[str, TrialReplay]]:
    """The instructive trials (with the batch outcomes their replays reproduce) and replays."""
    replays = {}
    trials = []
    for trial in instructive_trials(config, main):
        if trial["index"] is not None:
            replay, found = replay_instructive(config, main, trial)
            replays[trial["id"]] = replay
            trial.update(found)
        trials.append(trial)
    return trials, replays


def results_document(config, openloop, calibration, checks, main, sens, beyond, trials) -> dict:
    """Every number of the run as results.json holds it (JSON types only)."""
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
    return json.loads(to_json(results))


def _stage(log: Stages, timings: dict, name: str, detail):
    """Run one stage here, timed and logged: `_stage(log, timings, name, detail)(fn, *args)`."""

    def run(fn, *args):
        t0 = time.perf_counter()
        log.start(name)
        value = fn(*args)
        timings[name] = time.perf_counter() - t0
        log.done(name, timings[name], detail(value))
        return value

    return run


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


def timed(fn, *args):
    """fn(*args) and its wall time [s] (a worker-process entry point)."""
    t0 = time.perf_counter()
    return fn(*args), time.perf_counter() - t0
