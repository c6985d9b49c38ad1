"""Running a sweep into its run directory, with progress, persistence and resume.

Each finished task is persisted atomically (`tasks/<id>.json`, after its part
`trials/part-<id>.parquet`), so `--resume` after a crash recomputes only the missing tasks.
The grid comes from `sim.parallel.sweepfile`, the tasks from `sim.parallel.tasks`, and
they run on an executor of `sim.parallel.executors`.
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sim.engines import DEFAULT_CHUNK_TRIALS
from sim.errors import UsageError
from sim.io.rundir import MANIFEST, RunDirectory, atomic_write_bytes, atomic_write_text
from sim.parallel.executors import Executor, run_tasks
from sim.parallel.sweepfile import Sweep
from sim.parallel.tasks import (
    Task,
    TaskResult,
    parquet_bytes,
    plan_tasks,
    result_row,
    results_table,
    trial_part,
)


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


class Progress:
    """Tasks done, trials per second and ETA on stderr.

    A `\\r`-updated line on a terminal; otherwise one line per ~10% of the tasks.
    """

    def __init__(self, total_tasks, total_work, done_tasks, done_work, unit, stream=None):
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.total_tasks, self.total_work = total_tasks, total_work
        self.done_tasks, self.done_work = done_tasks, done_work
        self.unit = unit
        self.session_work = 0
        self.t0 = time.perf_counter()
        self.last_decile = 10 * done_tasks // max(total_tasks, 1)
        self.last_draw = 0.0

    def update(self, work: int) -> None:
        self.done_tasks += 1
        self.done_work += work
        self.session_work += work
        now = time.perf_counter()
        finished = self.done_tasks >= self.total_tasks
        if self.tty:
            if finished or now - self.last_draw >= 0.2:
                self.last_draw = now
                end = "\n" if finished else ""
                print(f"\r{self.line()}\033[K", end=end, file=self.stream, flush=True)
        else:
            decile = 10 * self.done_tasks // max(self.total_tasks, 1)
            if decile > self.last_decile or finished:
                self.last_decile = decile
                print(self.line(), file=self.stream, flush=True)

    def line(self) -> str:
        elapsed = max(time.perf_counter() - self.t0, 1e-9)
        rate = self.session_work / elapsed
        left = self.total_work - self.done_work
        eta = _clock(left / rate) if rate > 0 else "?"
        pct = 100 * self.done_tasks // max(self.total_tasks, 1)
        return (
            f"sweep: {self.done_tasks}/{self.total_tasks} tasks ({pct}%), "
            f"{rate:,.0f} {self.unit}/s, ETA {eta}"
        )


def _clock(seconds: float) -> str:
    s = math.ceil(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class _ResumedDirectory(RunDirectory):
    """A sweep's run directory opened again for --resume (its manifest read back)."""

    def __init__(self, path: Path):  # deliberately not RunDirectory.__init__: keep the files
        from sim.io.rundir import lock_existing_run

        self.path = Path(path)
        self.lock = lock_existing_run(self.path)  # one writer: refused while another runs
        self.files = []
        self.manifest = json.loads((self.path / MANIFEST).read_text())


@dataclass(frozen=True)
class SweepOutcome:
    """What `run_sweep` returns: the rows and what was (re)computed."""

    rows: list[dict]
    tasks: int
    reused: int
    seconds: float
    path: Path


def open_run(
    sweep: Sweep,
    out: Path,
    *,
    resume: bool,
    force: bool,
    chunk_trials: int | None,
    no_trials: bool = False,
) -> tuple[RunDirectory, int, bool]:
    """Create the run directory, or reopen it for --resume (same sweep, same version).

    Returns:
        (run directory, chunk_trials in force, whether per-trial parts are written).
    """
    out = Path(out)
    if resume and force:
        raise UsageError("--resume and --force exclude each other")
    if out.exists() and not force:
        if not resume:
            raise UsageError(
                f"run directory '{out}' already exists "
                "(use --resume to continue it or --force to replace it)"
            )
        return _reopen(sweep, out, chunk_trials, no_trials)
    chunk = DEFAULT_CHUNK_TRIALS if chunk_trials is None else chunk_trials
    head = {k: sweep.resolved[k] for k in ("experiment", "params", "grid")}
    run = RunDirectory(out, command="sweep", config=head, force=force)
    run.write_text("config.toml", sweep.config_toml())
    run.manifest["seed"] = sweep.resolved["params"].get("seed", sweep.resolved["grid"].get("seed"))
    run.manifest["sweep"] = {
        "file": str(sweep.path),
        "config_hash": sweep.config_hash(),
        "experiment": sweep.experiment,
        "points": len(sweep.points),
        "chunk_trials": chunk,
        "trial_parts": not no_trials,
    }
    run._write_manifest()
    return run, chunk, not no_trials


def _reopen(
    sweep: Sweep, out: Path, chunk_trials: int | None, no_trials: bool
) -> tuple[RunDirectory, int, bool]:
    """The run directory of an earlier run of the same sweep and version, for --resume."""
    from sim import __version__

    try:
        run = _ResumedDirectory(out)
        manifest = run.manifest
        command = manifest["command"]
    except (OSError, ValueError, KeyError, TypeError):
        raise UsageError(
            f"--resume: '{out}' is not a sweep's run directory (no readable manifest)"
        ) from None
    if command != "sweep" or not isinstance(manifest.get("sweep"), dict):
        raise UsageError(f"--resume: '{out}' holds a '{command}' run, not a sweep")
    stored_hash, digest = manifest["sweep"].get("config_hash", ""), sweep.config_hash()
    if manifest.get("version") != __version__:
        raise UsageError(
            f"--resume: '{out}' was written by composim {manifest.get('version')}, "
            f"this is {__version__} (use --force to start over)"
        )
    if stored_hash != digest:
        raise UsageError(
            f"--resume: '{out}' was made from a different sweep (config hash "
            f"{stored_hash[:12]}, {sweep.path} has {digest[:12]}; use --force to start over)"
        )
    stored_chunk = manifest["sweep"]["chunk_trials"]
    if chunk_trials is not None and chunk_trials != stored_chunk:
        raise UsageError(
            f"--chunk-trials: {chunk_trials} differs from the run's {stored_chunk} "
            "(its tasks would not match; omit --chunk-trials to resume)"
        )
    parts = manifest["sweep"].get("trial_parts", True)
    if no_trials and parts:
        raise UsageError("--no-trials: the run being resumed writes per-trial parts")
    manifest["status"] = "incomplete"
    manifest["end_time"] = None
    manifest.setdefault("resumed", []).append({"argv": sys.argv[1:], "time": _now()})
    run._write_manifest()
    return run, stored_chunk, parts


def _now() -> str:
    import datetime as _dt

    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _finished_records(run: RunDirectory, tasks: list[Task]) -> dict[str, dict]:
    """Records of the tasks a previous run finished (its task file, and part if needed)."""
    for folder in ("tasks", "trials"):  # temporary files of writes cut short
        for leftover in (run.path / folder).glob(".*.part"):
            with contextlib.suppress(FileNotFoundError):
                leftover.unlink()
    done = {}
    for task in tasks:
        path = run.path / "tasks" / f"{task.task_id}.json"
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        expected = (task.task_id, task.point, task.first_trial, task.trials)
        if tuple(record.get(k) for k in ("task", "point", "first_trial", "trials")) != expected:
            continue
        part = run.path / "trials" / f"part-{task.task_id}.parquet"
        if task.with_trials and not part.is_file():
            continue
        done[task.task_id] = record
    return done


def run_sweep(
    sweep: Sweep,
    out: Path,
    executor: Executor,
    *,
    resume: bool = False,
    force: bool = False,
    chunk_trials: int | None = None,
    no_trials: bool = False,
    log: Callable[[str], None] = log,
) -> SweepOutcome:
    """Run (or resume) a sweep into the run directory `out`; returns its rows in grid order.

    Args:
        chunk_trials: Closed-loop trials per task (default DEFAULT_CHUNK_TRIALS, or on
            resume the run's own).
        no_trials: Write no per-trial parts; tasks then send back only their totals.
    """
    t0 = time.perf_counter()
    run, chunk, parts = open_run(
        sweep, out, resume=resume, force=force, chunk_trials=chunk_trials, no_trials=no_trials
    )
    tasks = plan_tasks(sweep, chunk, with_trials=parts)
    done = _finished_records(run, tasks) if resume else {}
    records: dict[int, list[dict]] = {p.index: [] for p in sweep.points}
    for task in tasks:
        if task.task_id in done:
            records[task.point].append(done[task.task_id])
    todo = [t for t in tasks if t.task_id not in done]
    log(
        f"sweep: {len(sweep.points)} grid points, {len(tasks)} tasks"
        + (f" ({len(done)} already done)" if resume else "")
        + f", executor {executor.describe()}, into {run.path}"
    )
    run.manifest["sweep"]["executor"] = executor.describe()
    run._write_manifest()
    on_done = _TaskWriter(sweep, run, records, _progress(sweep, tasks, done))
    try:
        if todo:
            run_tasks(todo, executor, on_done, log)
    except UsageError:
        raise
    except BaseException:  # a failure or an interrupt: what is finished stays finished
        log(f"sweep: stopped; {run.path} keeps the finished tasks (rerun with --resume)")
        raise
    rows = [result_row(sweep, p, records[p.index]) for p in sweep.points]
    _write_results(run, rows, tasks, time.perf_counter() - t0)
    return SweepOutcome(rows, len(tasks), len(done), time.perf_counter() - t0, run.path)


def _work(sweep: Sweep):
    """The work of a task, for progress: its trials (closed loop) or 1."""
    return (lambda t: t.trials) if sweep.experiment == "closedloop" else (lambda t: 1)


def _progress(sweep: Sweep, tasks: list[Task], done: dict) -> Progress:
    work = _work(sweep)
    unit = "trials" if sweep.experiment == "closedloop" else "tasks"
    finished = sum(work(t) for t in tasks if t.task_id in done)
    return Progress(len(tasks), sum(work(t) for t in tasks), len(done), finished, unit)


class _TaskWriter:
    """Persists each finished task (its part, then its record) as the executor reports it."""

    def __init__(self, sweep: Sweep, run: RunDirectory, records: dict, progress: Progress):
        self.sweep, self.run, self.records, self.progress = sweep, run, records, progress
        self.work = _work(sweep)

    def __call__(self, task: Task, result: TaskResult) -> None:
        from sim import __version__

        if result.version != __version__:
            raise RuntimeError(
                f"a worker runs composim {result.version}, this driver {__version__}: "
                "results would not be comparable"
            )
        if result.outcomes is not None:
            table = trial_part(self.sweep, task, result.outcomes)
            atomic_write_bytes(
                self.run.path / "trials" / f"part-{task.task_id}.parquet", parquet_bytes(table)
            )
        text = json.dumps(result.record)
        atomic_write_text(self.run.path / "tasks" / f"{task.task_id}.json", text)
        # keep what was written, so a fresh and a resumed run aggregate the same values
        self.records[task.point].append(json.loads(text))
        self.progress.update(self.work(task))


def _write_results(run: RunDirectory, rows: list[dict], tasks: list[Task], elapsed: float):
    """results.csv and results.parquet; the manifest lists them with every part."""
    from sim.io.formats import flatten, to_csv

    run.write_text("results.csv", to_csv(rows, lists="columns"))  # one value per cell
    flat = [flatten(r, lists="columns") for r in rows]
    run.write_bytes("results.parquet", parquet_bytes(results_table(flat)))
    run.files = ["config.toml", "results.csv", "results.parquet"]
    if any(t.with_trials for t in tasks):
        run.files += [f"trials/part-{t.task_id}.parquet" for t in tasks]
    resumed = len(run.manifest.get("resumed", []))
    run.timing(f"sweep_resumed_{resumed}" if resumed else "sweep", elapsed)
    run.finish()


def default_out(sweep_file: Path) -> Path:
    """Default run directory of a sweep file: runs/paper.toml -> runs/paper-sweep."""
    sweep_file = Path(sweep_file)
    return sweep_file.with_name(f"{sweep_file.stem}-sweep")


def read_part_tables(path: Path):
    """All trial parts of a sweep's run directory as one pyarrow Table (in task order)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = sorted((Path(path) / "trials").glob("part-*.parquet"))
    return pa.concat_tables([pq.read_table(p) for p in parts])
