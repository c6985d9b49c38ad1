"""Running a sweep into its run directory, with progress, persistence and resume.

Each finished task is persisted atomically (`tasks/<id>.json`, after its part
`trials/part-<id>.parquet`), so `--resume` after a crash recomputes only the missing tasks.
The grid comes from `sim.parallel.sweepfile`, the tasks from `sim.parallel.tasks`, and
they run on an executor of `sim.parallel.executors`.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import stat
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sim.engines import DEFAULT_CHUNK_TRIALS
from sim.errors import UsageError
from sim.experiments.parameters import MAX_TRIALS
from sim.io.rundir import MANIFEST, RunDirectory, atomic_write_bytes, atomic_write_text
from sim.parallel.executors import Executor, connect_scheduler, run_tasks
from sim.parallel.sweepfile import Sweep
from sim.parallel.tasks import (
    Task,
    TaskResult,
    check_record,
    parquet_bytes,
    part_columns,
    plan_tasks,
    result_row,
    results_table,
    splits_trials,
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


MANIFEST_MAX_BYTES = 256 << 20  # a manifest lists a hash per part: ~100 bytes each
RECORD_MAX_BYTES = 4 << 20  # a task record is a few hundred bytes (a row: a few kB)
WRITTEN = ("config.toml", "results.csv", "results.parquet")  # files a resume (re)writes


class _ResumedDirectory(RunDirectory):
    """A sweep's run directory opened again for --resume (its manifest read back)."""

    def __init__(self, path: Path, manifest: dict):  # not RunDirectory.__init__: keep files
        from sim.io.rundir import lock_existing_run

        self.path = Path(path)
        self.lock = lock_existing_run(self.path)  # one writer: refused while another runs
        self.files = []
        self.manifest = manifest


def read_member(path: Path, limit: int) -> bytes:
    """The bytes of a regular file of a run directory, never through a symbolic link.

    Raises:
        OSError: a link (ELOOP), not a regular file (a FIFO is never waited on), larger
            than `limit` bytes, or unreadable.
    """
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    with os.fdopen(fd, "rb") as f:
        info = os.fstat(f.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise OSError(errno.EINVAL, "not a regular file", str(path))
        if info.st_size > limit:
            raise OSError(errno.EFBIG, f"larger than {limit} bytes", str(path))
        return f.read(limit + 1)


@dataclass(frozen=True)
class SweepOutcome:
    """What `run_sweep` returns: the rows and what was (re)computed."""

    rows: list[dict]
    tasks: int
    reused: int
    seconds: float
    path: Path


@dataclass(frozen=True)
class RunPlan:
    """A run directory checked, before anything is written (see `check_run`).

    Attributes:
        out: The run directory.
        chunk_trials: Closed-loop trials per task in force.
        trial_parts: Whether per-trial parts are written.
        manifest: The manifest read back for --resume (validated), else None (a new run).
        force: Replace an existing run directory.
    """

    out: Path
    chunk_trials: int
    trial_parts: bool
    manifest: dict | None = None
    force: bool = False

    def open(self, sweep: Sweep, tasks: int) -> RunDirectory:
        """Create the run directory, or mark the resumed one incomplete again; `tasks` is
        the number of its tasks, recorded so that --force knows their files."""
        if self.manifest is not None:
            run = _ResumedDirectory(self.out, self.manifest)
            run.manifest["sweep"].setdefault("tasks", tasks)
            run.manifest["status"] = "incomplete"
            run.manifest["end_time"] = None
            run.manifest.setdefault("resumed", []).append({"argv": sys.argv[1:], "time": _now()})
            run._write_manifest()
            return run
        head = {k: sweep.resolved[k] for k in ("experiment", "params", "grid")}
        run = RunDirectory(self.out, command="sweep", config=head, force=self.force)
        run.write_text("config.toml", sweep.config_toml())
        params, grid = sweep.resolved["params"], sweep.resolved["grid"]
        run.manifest["seed"] = params.get("seed", grid.get("seed"))
        run.manifest["sweep"] = {
            "file": str(sweep.path),
            "config_hash": sweep.config_hash(),
            "experiment": sweep.experiment,
            "points": len(sweep.points),
            "chunk_trials": self.chunk_trials,
            "trial_parts": self.trial_parts,
            "tasks": tasks,
        }
        run._write_manifest()
        return run


def check_run(
    sweep: Sweep,
    out: Path,
    *,
    resume: bool,
    force: bool,
    chunk_trials: int | None,
    no_trials: bool = False,
) -> RunPlan:
    """Check the run directory to create, or the one to resume (same sweep, same version),
    writing nothing.

    Raises:
        UsageError: one line: an existing directory without --resume or --force, or, for
            --resume, a directory that is not this sweep's run, a damaged manifest, or a
            folder or file of the run that is a link or of the wrong type.
    """
    out = Path(out)
    if resume and force:
        raise UsageError("--resume and --force exclude each other")
    if resume and not out.exists():
        raise UsageError(_nothing_to_resume(out))
    if os.path.lexists(out) and not force:
        if not resume:
            from sim.io.rundir import check_new_output

            # what --force would not replace either is refused with its reason
            hint = "use --resume to continue it or --force to replace it"
            check_new_output(out, False, hint=hint)
        return _check_resume(sweep, out, chunk_trials, no_trials)
    chunk = DEFAULT_CHUNK_TRIALS if chunk_trials is None else chunk_trials
    return RunPlan(out, chunk, not no_trials, force=force)


def _nothing_to_resume(out: Path) -> str:
    """Why --resume has no run at `out` (a path that does not lead to a directory)."""
    try:
        os.stat(out)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return f"--resume: '{out}' is a symbolic link loop; nothing to resume"
        if exc.errno == errno.ENOENT and os.path.islink(out):
            return f"--resume: '{out}' is a symbolic link to nothing; nothing to resume"
        if exc.errno not in (errno.ENOENT, errno.ENOTDIR):
            return f"--resume: '{out}': cannot read it ({exc.strerror or exc})"
    return (
        f"--resume: run directory '{out}' does not exist; nothing to resume "
        "(run without --resume to start the sweep)"
    )


def _check_resume(sweep: Sweep, out: Path, chunk_trials: int | None, no_trials: bool) -> RunPlan:
    """The plan of resuming `out`: its manifest read back and validated."""
    from sim import __version__

    try:
        manifest = json.loads(read_member(out / MANIFEST, MANIFEST_MAX_BYTES))
        command = manifest["command"]
    except (OSError, ValueError, RecursionError, KeyError, TypeError):
        raise UsageError(
            f"--resume: '{out}' is not a sweep's run directory (no readable manifest)"
        ) from None
    if command != "sweep" or not isinstance(manifest.get("sweep"), dict):
        raise UsageError(f"--resume: '{out}' holds a {_shown(command)} run, not a sweep")
    if manifest.get("version") != __version__:
        raise UsageError(
            f"--resume: '{out}' was written by composim {_shown(manifest.get('version'))}, "
            f"this is {__version__} (use --force to start over)"
        )
    stored_hash, digest = manifest["sweep"].get("config_hash"), sweep.config_hash()
    if stored_hash != digest:
        shown = stored_hash[:12] if isinstance(stored_hash, str) else _shown(stored_hash)
        raise UsageError(
            f"--resume: '{out}' was made from a different sweep (config hash "
            f"{shown}, {sweep.path} has {digest[:12]}; use --force to start over)"
        )
    stored_chunk, parts = _check_manifest(out, manifest)
    if chunk_trials is not None and chunk_trials != stored_chunk:
        raise UsageError(
            f"--chunk-trials: {chunk_trials} differs from the run's {stored_chunk} "
            "(its tasks would not match; omit --chunk-trials to resume)"
        )
    if no_trials and parts:
        raise UsageError("--no-trials: the run being resumed writes per-trial parts")
    _check_members(out)
    return RunPlan(out, stored_chunk, parts, manifest=manifest)


def _shown(value) -> str:
    return f"'{value}'" if isinstance(value, str) else json.dumps(value)[:40]


def _check_manifest(out: Path, manifest: dict) -> tuple[int, bool]:
    """(chunk_trials, trial_parts) of a resumed run's manifest, each field of it that a
    resume uses checked; refuses a damaged one in one line."""

    def damaged(field: str, expected: str):
        raise UsageError(
            f"--resume: '{out / MANIFEST}' is damaged ({field}: expected {expected}); "
            "use --force to start over"
        )

    chunk = manifest["sweep"].get("chunk_trials")
    if not (isinstance(chunk, int) and not isinstance(chunk, bool) and 1 <= chunk <= MAX_TRIALS):
        damaged("sweep.chunk_trials", f"an integer in [1, {MAX_TRIALS}]")
    parts = manifest["sweep"].get("trial_parts", True)
    if not isinstance(parts, bool):
        damaged("sweep.trial_parts", "true or false")
    if not isinstance(manifest.get("resumed", []), list):
        damaged("resumed", "a list")
    if not isinstance(manifest.get("timings_s", {}), dict):
        damaged("timings_s", "a table")
    return chunk, parts


def _check_members(out: Path) -> None:
    """The folders and files that a resume reads, writes or removes are the run's own: a
    real folder or regular file (or absent), never a link that would lead out of it."""
    for name, folder in [("tasks", True), ("trials", True), (MANIFEST, False)] + [
        (n, False) for n in WRITTEN
    ]:
        try:
            mode = os.lstat(out / name).st_mode
        except FileNotFoundError:
            continue
        if stat.S_ISLNK(mode):
            raise UsageError(
                f"--resume: '{out / name}' is a symbolic link; a run directory's files must "
                "be its own (refusing to follow it out of the run)"
            )
        if (folder and not stat.S_ISDIR(mode)) or (not folder and not stat.S_ISREG(mode)):
            kind = "folder" if folder else "regular file"
            raise UsageError(f"--resume: '{out / name}' is not a {kind}")


def _now() -> str:
    import datetime as _dt

    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _finished_records(
    sweep: Sweep, run: RunDirectory, tasks: list[Task], log: Callable[[str], None]
) -> dict[str, dict]:
    """Records of the tasks a previous run finished, each validated (`check_record`) with
    its part; a record that fails is reported and its task computed again.

    Only the run's own folders are read (`_check_members`), and no link is followed.
    """
    remove_partial_writes(run.path)
    digest = sweep.config_hash()
    columns = part_columns(sweep) if any(t.with_trials for t in tasks) else []
    done: dict[str, dict] = {}
    corrupt: list[str] = []
    for task in tasks:
        path = run.path / "tasks" / f"{task.task_id}.json"
        if task.with_trials:
            _make_room(run.path / "trials" / f"part-{task.task_id}.parquet")
        if _make_room(path):
            corrupt.append(f"tasks/{task.task_id}.json: a link or special file (removed)")
            continue
        try:
            record = json.loads(read_member(path, RECORD_MAX_BYTES))
        except FileNotFoundError:
            continue
        except (OSError, ValueError, RecursionError):
            why = "not a readable JSON file"
        else:
            why = check_record(task, sweep.points[task.point], record, digest)
            if why is None and task.with_trials:
                part = run.path / "trials" / f"part-{task.task_id}.parquet"
                why = _check_part(part, task, columns)
        if why is None:
            done[task.task_id] = record
        else:
            corrupt.append(f"tasks/{task.task_id}.json: {why}")
    if corrupt:
        more = f" and {len(corrupt) - 1} more" if len(corrupt) > 1 else ""
        log(
            f"sweep: {len(corrupt)} finished task{'s' if len(corrupt) > 1 else ''} cannot be "
            f"trusted ({corrupt[0]}{more}); computing {'them' if more else 'it'} again"
        )
    return done


def remove_partial_writes(path: Path) -> None:
    """Remove the temporary files of writes cut short in a sweep's run directory: any in
    `tasks/` and `trials/`, and those of the files the run writes at its top (atomic writes
    name them `.<name>.XXXXXXXX.part`): only those names, never another file ending in
    `.part`. A link among them is removed, never followed."""
    from sim.io.ownership import TASK_RECORD, TRIAL_PART, temporary_target

    own = {MANIFEST, *WRITTEN}
    for folder, ours in (
        ("tasks", TASK_RECORD.fullmatch),
        ("trials", TRIAL_PART.fullmatch),
        ("", own.__contains__),
    ):
        with contextlib.suppress(FileNotFoundError, NotADirectoryError):
            for entry in os.scandir(path / folder):
                name = temporary_target(entry.name)
                if name is not None and ours(name):
                    with contextlib.suppress(OSError):
                        os.unlink(entry.path)


def _make_room(path: Path) -> bool:
    """Remove a link, FIFO or other special file where a task writes a file (the link
    itself, never what it leads to), so that the task's new file takes its place; returns
    whether one was removed. A folder there is refused."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return False
    if stat.S_ISDIR(mode):
        raise UsageError(f"--resume: '{path}' is a folder, where a task writes a file")
    if stat.S_ISREG(mode):
        return False
    os.unlink(path)
    return True


def _check_part(path: Path, task: Task, columns: list[str]) -> str | None:
    """Why a task's trial part cannot be trusted (missing, a link, not its Parquet), or None."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        return "its trial part is missing"
    except OSError:
        return "its trial part is not a regular file"
    try:
        with os.fdopen(fd, "rb") as f:
            if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
                return "its trial part is not a regular file"
            meta = pq.read_metadata(pa.PythonFile(f, mode="r"))
    except (OSError, ValueError, pa.ArrowException):
        return "its trial part is not a readable Parquet file"
    if meta.num_rows != task.trials or meta.schema.names != columns:
        return "its trial part does not hold the task's trials"
    return None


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

    The run directory is checked first, then a `--scheduler` is reached, and only then is
    anything written: bad input or an unreachable scheduler leaves no directory behind.

    Args:
        chunk_trials: Closed-loop trials per task (default DEFAULT_CHUNK_TRIALS, or on
            resume the run's own).
        no_trials: Write no per-trial parts; tasks then send back only their totals.
    """
    t0 = time.perf_counter()
    plan = check_run(
        sweep, out, resume=resume, force=force, chunk_trials=chunk_trials, no_trials=no_trials
    )
    client = connect_scheduler(executor.scheduler) if executor.scheduler else None
    try:
        return _run(sweep, plan, executor, client, log, t0)
    finally:
        if client is not None:
            with contextlib.suppress(Exception):  # closing is best effort after a failure
                client.close()


def _run(sweep, plan: RunPlan, executor, client, log, t0) -> SweepOutcome:
    tasks = plan_tasks(sweep, plan.chunk_trials, with_trials=plan.trial_parts)
    run = plan.open(sweep, len(tasks))
    finished = [0]  # tasks finished, for the note of a run cut short
    try:
        rows, reused = _run_tasks(sweep, run, plan, tasks, executor, client, log, finished)
        _write_results(run, rows, tasks, time.perf_counter() - t0)
    except UsageError:
        raise
    except BaseException as exc:  # a failure or an interrupt: what is finished stays finished
        # a signal can come between a temporary file's creation and the write's own clean-up
        remove_partial_writes(run.path)
        exc.add_note(
            f"{run.path} keeps {finished[0]} of {len(tasks)} tasks finished (rerun with --resume)"
        )
        raise
    return SweepOutcome(rows, len(tasks), reused, time.perf_counter() - t0, run.path)


def _run_tasks(sweep, run, plan, tasks, executor, client, log, finished) -> tuple[list, int]:
    """The rows of every grid point, running the tasks not finished yet; and how many
    finished tasks were reused."""
    done = _finished_records(sweep, run, tasks, log) if plan.manifest is not None else {}
    finished[0] = len(done)
    records: dict[int, list[dict]] = {p.index: [] for p in sweep.points}
    for task in tasks:
        if task.task_id in done:
            records[task.point].append(done[task.task_id])
    todo = [t for t in tasks if t.task_id not in done]
    for note in sweep.notes:  # what the file leaves to defaults, once all input is checked
        log(note)
    log(
        f"sweep: {len(sweep.points)} grid points, {len(tasks)} tasks"
        + (f" ({len(done)} already done)" if plan.manifest is not None else "")
        + f", executor {executor.describe()}, into {run.path}"
    )
    run.manifest["sweep"]["executor"] = executor.describe()
    run._write_manifest()
    on_done = _TaskWriter(sweep, run, records, _progress(sweep, tasks, done), finished)
    if todo:
        run_tasks(todo, executor, on_done, log, client)
    return [result_row(sweep, p, records[p.index]) for p in sweep.points], len(done)


def _work(sweep: Sweep):
    """The work of a task, for progress: its trials (closed loop) or 1."""
    return (lambda t: t.trials) if splits_trials(sweep.experiment) else (lambda t: 1)


def _progress(sweep: Sweep, tasks: list[Task], done: dict) -> Progress:
    work = _work(sweep)
    unit = "trials" if splits_trials(sweep.experiment) else "tasks"
    finished = sum(work(t) for t in tasks if t.task_id in done)
    return Progress(len(tasks), sum(work(t) for t in tasks), len(done), finished, unit)


class _TaskWriter:
    """Persists each finished task (its part, then its record) as the executor reports it.

    A record carries the sweep's config hash, so that a resume can tell it from a record of
    another sweep (`check_record`).
    """

    def __init__(self, sweep, run: RunDirectory, records: dict, progress: Progress, finished):
        self.sweep, self.run, self.records, self.progress = sweep, run, records, progress
        self.work = _work(sweep)
        self.config_hash = sweep.config_hash()
        self.finished = finished  # [count] of the tasks finished, shared with the caller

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
        text = json.dumps({**result.record, "config_hash": self.config_hash})
        atomic_write_text(self.run.path / "tasks" / f"{task.task_id}.json", text)
        # keep what was written, so a fresh and a resumed run aggregate the same values
        self.records[task.point].append(json.loads(text))
        self.finished[0] += 1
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
