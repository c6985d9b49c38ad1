"""The paper reproduction: every experiment the paper reports, with the paper's protocol.

`compute` runs the component-calibration check and the open-loop table (Sec. IV-A), the
closed-loop table (Sec. IV-B), the threshold sensitivity (Appendix A, seed + 1), the finite
joint calibration study (Sec. IV-C), the closed-form checks of Eq. 5-7 and the studies
beyond the paper, and returns every number as one results document (what results.json
holds: results only, so the same seed gives the same bytes) with the replays of a few
instructive trials. Writing the run directory, the figures and the recordings is the
command line's (`sim.cli.paper`).

Every stage is cut into jobs that go to the executor it is handed (worker processes, or
inline): the closed loops (one job, so that one worker loads the compiled engine once),
each cell of the dependence study, each rho of the open loop, the calibration study, the
checks. Jobs are submitted longest first, so that the workers finish together. Every job
is a pure function of the seed and its results are put together in a fixed order, so
results do not depend on the number of workers or on which job ends first.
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
    closedloop_rows,
    comparisons,
    contrasts,
    outcome_dict,
    run_closedloop,
    trials_table,
)
from sim.experiments.extensions import (
    COPULAS,
    MARGINALS,
    ExtensionsConfig,
    dependence_cell,
    extension_maps,
    temporal_study,
)
from sim.experiments.openloop import (
    OpenLoopConfig,
    OpenLoopSamples,
    evaluate_condition,
    evaluate_with_details,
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


def openloop_part(
    config: OpenLoopConfig,
    rho: float,
    reliability: bool,
    ratios: tuple[float, ...] = (),
    rows: bool = True,
) -> dict:
    """The open-loop results of one rho (a job of the open-loop stage).

    Rows (`sim.experiments.openloop`) with their standard errors, the components, the
    reliability curves when `reliability`, and the variance response at `ratios`; all from
    the same matched draws as every other rho.
    """
    samples = OpenLoopSamples.draw(config)
    out = {"rows": [], "components": [], "reliability": [], "variance_response": []}
    if ratios:
        out["variance_response"] = variance_response(config, rho, samples, ratios)
    if not rows:
        return out
    first, details = evaluate_with_details(config, rho, config.horizon[0], samples)
    later = [r for h in config.horizon[1:] for r in evaluate_condition(config, rho, h, samples)]
    out["components"].append({"rho": rho, **details["components"]})
    for row in [*first, *later]:
        extra = details["interfaces"][row["interface"]]
        row.update(
            nll_se=extra["nll_se"],
            brier_se=extra["brier_se"],
            ece_se=extra["ece_se"],
            samples=extra["samples"],
        )
        if reliability:
            out["reliability"].append(
                {
                    "rho": rho,
                    "interface": row["interface"],
                    "ece": row["ece"],
                    **extra["reliability"],
                }
            )
        out["rows"].append(row)
    return out


def openloop_jobs(
    config: OpenLoopConfig,
    reliability_rho: tuple[float, ...],
    response_rho: tuple[float, ...] = (),
    ratios: tuple[float, ...] = (),
) -> dict[float, tuple]:
    """rho -> the arguments of its `openloop_part` job."""
    every = list(dict.fromkeys([*config.rho, *response_rho]))
    return {
        rho: (
            config,
            rho,
            rho in reliability_rho,
            ratios if rho in response_rho else (),
            rho in config.rho,
        )
        for rho in every
    }


def merge_openloop(
    config: OpenLoopConfig, response_rho: tuple[float, ...], parts: dict[float, dict]
) -> dict:
    """The open-loop stage's results from its parts, in the order of `config.rho`."""
    return {
        key: [item for rho in config.rho for item in parts[rho][key]]
        for key in ("rows", "components", "reliability")
    } | {"variance_response": [r for rho in response_rho for r in parts[rho]["variance_response"]]}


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
        results_json: The text of results.json (`to_json(results)`, encoded once).
        replays: Instructive trial id -> its replay under every interface.
        timings: Stage -> wall time [s].
        main: The main closed-loop suite, trial by trial.
        sensitivity: The threshold-sensitivity suite, trial by trial.
    """

    config: PaperConfig
    results: dict
    results_json: str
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


def closed_loops(config: PaperConfig) -> dict:
    """The closed-loop work of the run: both suites, the main suite's paired comparisons and
    the temporal study, with the time of each [s] (one job: the compiled engine is loaded
    once, in one process)."""
    seconds = {}
    t0 = time.perf_counter()
    main = run_closedloop(config.closedloop())
    seconds["closedloop"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    sensitivity = run_closedloop(config.sensitivity())
    seconds["sensitivity"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    temporal = temporal_study(config.extension_studies())
    paired = comparisons(config.closedloop(), main)
    seconds["extensions"] = time.perf_counter() - t0
    return {
        "main": main,
        "sensitivity": sensitivity,
        "temporal": temporal,
        "comparisons": paired,
        "seconds": seconds,
    }


# Relative cost of a dependence cell: copulas solved on a grid, then t and uniform marginals.
_CELL_COST = {"frank": 8, "gumbel": 8, "clayton": 6, "t": 4, "uniform": 2, "laplace": 1}


def _cell_cost(cell: tuple[str, str]) -> int:
    return sum(_CELL_COST.get(name.partition(":")[0], 0) for name in cell)


def paper_jobs(config: PaperConfig) -> list[tuple[tuple, object, tuple]]:
    """Every job of the run as (key, function, arguments), longest first."""
    ol, calibration, beyond = config.openloop(), config.calibration(), config.extension_studies()
    cells = sorted(((m, d) for m in MARGINALS for d in COPULAS), key=_cell_cost, reverse=True)
    jobs = [(("closed loops",), closed_loops, (config,))]
    jobs += [(("dependence", m, d), dependence_cell, (beyond, m, d)) for m, d in cells]
    # one job: the study is memory-bound, two of its rhos at once would share the bandwidth
    jobs += [(("calibration",), calibration_stage, (calibration,))]
    # the checks before the open loop's parts: importing scipy.stats makes them the longer
    jobs += [(("analytic",), closed_form_checks, (config,))]
    parts = openloop_jobs(ol, config.check_rho, config.table_rho, config.response_ratios)
    # the parts with a variance response are about twice as long
    by_cost = sorted(parts.items(), key=lambda part: -len(part[1][3]))
    jobs += [(("openloop", rho), openloop_part, args) for rho, args in by_cost]
    jobs += [(("maps",), extension_maps, (beyond,))]
    return jobs


def compute(config: PaperConfig, executor: Executor, log: Stages | None = None) -> PaperRun:
    """Run every experiment of the paper and those beyond it, as jobs on `executor`.

    A stage's time is the sum of its jobs' wall times [s] (their work, wherever it ran).
    """
    log = log or Stages()
    log.start("closedloop")
    futures = {key: executor.submit(timed, fn, *args) for key, fn, args in paper_jobs(config)}
    done: dict[tuple, object] = {}
    seconds: dict[tuple, float] = {}

    def wait(*keys) -> float:
        for key in keys:
            if key not in done:
                done[key], seconds[key] = futures[key].result()
        return sum(seconds[k] for k in keys)

    timings: dict[str, float] = {}
    ol = config.openloop()
    keys = [k for k in futures if k[0] == "openloop"]
    timings["openloop"] = wait(*keys)
    openloop = merge_openloop(ol, config.table_rho, {k[1]: done[k] for k in keys})
    log.done("openloop", timings["openloop"], f"{len(openloop['rows'])} rows")
    timings["calibration"] = wait(("calibration",))
    calibration = done[("calibration",)]
    log.done("calibration", timings["calibration"], f"{len(calibration)} rows")
    timings["analytic"] = wait(("analytic",))
    checks = done[("analytic",)]
    log.done("analytic", timings["analytic"], "Eq. 5 coverage, Eq. 6/7 identity")
    wait(("closed loops",))
    loops = done[("closed loops",)]
    main, sens = loops["main"], loops["sensitivity"]
    timings["closedloop"] = loops["seconds"]["closedloop"]
    log.done("closedloop", timings["closedloop"], f"{len(main.conditions)} conditions")
    timings["sensitivity"] = loops["seconds"]["sensitivity"]
    log.done("sensitivity", timings["sensitivity"], f"{len(sens.conditions)} conditions")
    cells = [("dependence", m, d) for m in MARGINALS for d in COPULAS]
    timings["extensions"] = wait(*cells, ("maps",)) + loops["seconds"]["extensions"]
    maps = done[("maps",)]
    beyond = {
        "dependence": [row for key in cells for row in done[key]],
        "coverage_map": maps["coverage_map"],
        "budget_guarantee": maps["budget_guarantee"],
        "temporal": loops["temporal"],
    }
    log.done("extensions", timings["extensions"], ", ".join(beyond))
    trials, replays = _stage(
        log, timings, "trials", lambda tr: f"{len(tr[1])} instructive trials replayed"
    )(replay_instructive_trials, config, main)
    results, text = results_document(
        config, openloop, calibration, checks, main, sens, beyond, trials, loops["comparisons"]
    )
    return PaperRun(config, results, text, replays, timings, main, sens)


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


def results_document(
    config, openloop, calibration, checks, main, sens, beyond, trials, paired=None
) -> tuple[dict, str]:
    """Every number of the run as results.json holds it (JSON types only), and its text.

    `paired` is `comparisons` of the main suite when already computed.
    """
    cl_config, sens_config = config.closedloop(), config.sensitivity()
    paired = comparisons(cl_config, main) if paired is None else paired
    results = {
        "protocol": "quick" if config.quick else "paper",
        "label": protocol_label(config.quick),
        "config": config.as_dict(),
        "openloop": openloop["rows"],
        "components": openloop["components"],
        "reliability": openloop["reliability"],
        "variance_response": openloop["variance_response"],
        "closedloop": {
            "rows": closedloop_rows(cl_config, main),
            "contrasts": contrasts(cl_config, main, "oracle"),
        },
        "sensitivity": {
            "rows": closedloop_rows(sens_config, sens),
            "contrasts": contrasts(sens_config, sens, "oracle"),
        },
        "calibration": calibration,
        **checks,
        "instructive_trials": trials,
        "extensions": {
            **beyond,
            "comparisons": paired,
        },
    }
    # Through JSON and back, so what the tables are rendered from is what results.json holds.
    text = to_json(results)
    return json.loads(text), text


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
        codes = np.zeros(table.num_rows, dtype=np.int32)
        names = pa.DictionaryArray.from_arrays(codes, pa.array([suite], pa.string()))
        seeds = pa.array(np.full(table.num_rows, cfg.seed, dtype=np.int64))
        parts.append(table.add_column(0, "suite", names).add_column(1, "seed", seeds))
    return pa.concat_tables(parts)


def timed(fn, *args):
    """fn(*args) and its wall time [s] (a worker-process entry point)."""
    t0 = time.perf_counter()
    return fn(*args), time.perf_counter() - t0
