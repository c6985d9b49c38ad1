"""`composim paper`: run the reproduction and write its run directory.

The experiments come from `sim.experiments.paper.compute`; this module writes what they
return: results.json, the tables and the report (`sim.report`), the per-trial Parquet, the
figures (rendered in the worker pool while the rest is written) and the recordings (viz).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from sim import options as opt
from sim.errors import shown
from sim.experiments import parameters
from sim.experiments.extensions import EXTENSIONS_DIR
from sim.experiments.paper import PaperConfig, PaperRun, compute, timed
from sim.io.formats import to_csv
from sim.io.results import RESULTS
from sim.io.rundir import RunDirectory
from sim.parallel.pool import pool_for


class StageLog:
    """One line per stage on stderr with its wall time; `\\r` updates only on a TTY.

    What the lines quote (a path, a file name) is escaped (`shown`): it stays on its line
    and reaches the terminal as text, never as an escape sequence.
    """

    def __init__(self, stream=None, quiet: bool = False) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.quiet = quiet
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def start(self, stage: str) -> None:
        if not self.quiet and self.tty:
            print(f"\rpaper: {shown(stage)} ...", end="", file=self.stream, flush=True)

    def done(self, stage: str, seconds: float, detail: str = "") -> None:
        if self.quiet:
            return
        line = f"paper: {stage:<12} {seconds:6.2f} s" + (f"  {detail}" if detail else "")
        prefix = "\r\033[K" if self.tty else ""
        print(prefix + shown(line), file=self.stream, flush=True)

    def note(self, message: str) -> None:
        if not self.quiet:
            print(f"paper: {shown(message)}", file=self.stream, flush=True)

    def warn(self, message: str) -> None:
        """Shown even with --quiet: something the user asked for was not produced."""
        print(f"paper: warning: {shown(message)}", file=self.stream, flush=True)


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


def write_results(paper: PaperRun, run: RunDirectory, log: StageLog) -> None:
    """results.json, the tables, the report, the summaries and trials.parquet."""
    from sim import report
    from sim.experiments.paper import trials_parquet

    results, timings = paper.results, paper.timings
    t0 = time.perf_counter()
    run.write_text(RESULTS, paper.results_json)
    for name, text in report.render_tables(results).items():
        run.write_text(name, text)
    timings["tables"] = time.perf_counter() - t0
    log.done("tables", timings["tables"], "results.json, table1, sensitivity, calibration")
    t0 = time.perf_counter()
    for name, text in report.render_comparison(results).items():
        run.write_text(name, text)
    run.write_text("summary.csv", to_csv(summary_rows(results), lists="columns"))
    for name, text in report.render_extension_tables(results["extensions"], results).items():
        run.write_text(f"{EXTENSIONS_DIR}/{name}", text)
    timings["report"] = time.perf_counter() - t0
    log.done("report", timings["report"], "report.md, summary.md, summary.csv")
    t0 = time.perf_counter()
    run.write_parquet("trials.parquet", trials_parquet(paper.config, paper.main, paper.sensitivity))
    timings["parquet"] = time.perf_counter() - t0
    log.done("parquet", timings["parquet"], "trials.parquet")


def write_recordings(paper: PaperRun, run: RunDirectory) -> int:
    """The batch recordings and those of the instructive trials; returns how many."""
    from viz.recordings.batch import record_closedloop, record_openloop
    from viz.recordings.trial import record_trial

    config, results = paper.config, paper.results
    names = recording_names(results)
    record_openloop(run.file(names["openloop"]), config.openloop(), results["openloop"])
    run.add(names["openloop"])
    for key, suite in (("closedloop", config.closedloop()), ("sensitivity", config.sensitivity())):
        record_closedloop(run.file(names[key]), suite, results[key]["rows"])
        run.add(names[key])
    for key, replay in paper.replays.items():
        record_trial(run.file(names[key]), replay)
        run.add(names[key])
    return 3 + len(paper.replays)


def render_paper_figures(results: dict) -> dict[str, bytes]:
    """The paper's figures: name -> PNG bytes (a worker-process job: matplotlib loads, and
    its fonts and caches warm up, once for the whole set)."""
    from viz.figures.paper import render_figures

    return render_figures(results)


def render_extension_figures(results: dict) -> dict[str, bytes]:
    """The extension studies' figures: name -> PNG bytes (a worker-process job)."""
    from viz.figures.extensions import render_extension_figures as render

    return render(results["extensions"], results)


def run_paper(
    config: PaperConfig,
    run: RunDirectory,
    *,
    workers: int = 2,
    log: StageLog | None = None,
    recordings: bool = True,
    paper_figures: bool = True,
    extension_figures: bool = True,
) -> PaperRun:
    """Run the reproduction into the run directory `run`; the caller calls `run.finish()`.

    The experiments' jobs, then the figures, run in the worker pool while this process
    writes the results, tables, report, trials.parquet and the recordings. Results do
    not depend on `workers`. Stage timings (a stage's jobs' wall times, summed) go to the
    manifest.
    """
    log = log or StageLog(quiet=True)
    with pool_for(workers) as executor:  # interrupted or failed: workers not waited for
        paper = compute(config, executor, log)
        results = paper.results
        # the longer job first: the extension figures, then the paper's
        figures = []
        if extension_figures:
            job = executor.submit(timed, render_extension_figures, results)
            figures.append(("extension figures", f"{EXTENSIONS_DIR}/", job))
        if paper_figures:
            job = executor.submit(timed, render_paper_figures, results)
            figures.insert(0, ("figures", "", job))
        write_results(paper, run, log)
        if recordings:
            t0 = time.perf_counter()
            written = write_recordings(paper, run)
            paper.timings["recordings"] = time.perf_counter() - t0
            log.done("recordings", paper.timings["recordings"], f"{written} recordings")
        for stage, folder, figure_job in figures:
            log.start(stage)
            pngs, paper.timings[stage] = figure_job.result()
            for name, data in pngs.items():
                run.write_bytes(f"{folder}{name}", data)
            log.done(stage, paper.timings[stage], ", ".join(pngs))
    for stage, seconds in paper.timings.items():
        run.timing(stage, seconds)
    return paper


def cmd_paper(args) -> int:
    workers = opt.number("--workers", args.workers, lo=1, hi=64, kind=int)
    seed = parameters.SEED.read(args.seed)
    config = PaperConfig.protocol(quick=args.quick, seed=seed)
    stages = StageLog(quiet=args.quiet)
    run = RunDirectory(Path(args.out), command="paper", config=config.as_dict(), force=args.force)
    t0 = time.perf_counter()
    run_paper(config, run, workers=workers, log=stages)
    run.timing("total", time.perf_counter() - t0)
    run.finish()
    stages.note(
        f"wrote {len(run.files) + 1} files to {run.path} in {time.perf_counter() - t0:.1f} s: "
        + ", ".join(["manifest.json", *run.files])
    )
    return 0
