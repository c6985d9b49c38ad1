"""The run directory: resolved config, manifest, summaries, per-trial table, figures.

Every file is written under a temporary name and renamed into place, and never over a
link, a device or a FIFO. The manifest says `"status": "incomplete"` from the moment the
directory exists until the last file is in place, so an interrupted run never looks
complete; while the run is incomplete it lists each file before the file is written, so
that `--force` can tell composim's files from anyone else's (`sim.io.ownership`). One
process writes a run directory at a time (`sim.io.lock`). A full disk, a quota or a
read-only file system is reported in one line naming the file (`OutputError`).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import hashlib
import json
import os
import secrets
import sys
from pathlib import Path

from sim.errors import UsageError
from sim.io.environment import environment
from sim.io.lock import LOCK, RunLock
from sim.io.ownership import (
    MANIFEST,
    PATH_MAX,
    check_regular_target,
    manifest_problem,
    plan_replacement,
    read_manifest,
    remove,
)

# Errors of the place written to, not of composim: reported in one line naming the file.
FULL_OR_READ_ONLY = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG})
# The longest path composim writes below a run directory, a temporary name's included: a
# recorded collision, recordings/collision_rho+0.9_alpha0.05_trial00123.rrd, is 52 [bytes]
MEMBER_DEPTH = 160


class OutputError(UsageError):
    """A file could not be written: the disk is full, a quota is reached, or read-only."""


def output_error(path: Path, exc: BaseException) -> OutputError | None:
    """The one-line error for a write that failed on a full or read-only disk, else None.

    Args:
        path: The file being written.
        exc: What the write raised (an OSError, or pyarrow's OSError without an errno).
    """
    code = getattr(exc, "errno", None)
    if code is None and isinstance(exc, OSError):  # pyarrow: the errno only in the text
        text = str(exc)
        code = next((c for c in FULL_OR_READ_ONLY if os.strerror(c) in text), None)
    if code not in FULL_OR_READ_ONLY:
        return None
    return OutputError(
        f"cannot write '{path}': {os.strerror(code)}; no partial file is left (a run "
        "directory stays marked incomplete): make room, then run again"
    )


def _file_mode() -> int:
    """The mode a plain open() would give a new file (0666 less the umask)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def temporary_name(path: Path) -> Path:
    """A new name for the temporary file of a write to `path`: `.NAME.XXXXXXXX.part` beside
    it. Named before the file exists, so that whatever interrupts the write (a signal at
    any moment, even within the creation) finds the name to remove."""
    return path.parent / f".{path.name}.{secrets.token_hex(4)}.part"


def create_temporary(tmp: Path) -> int:
    """Create `tmp` (absent until now) for writing, readable by its owner only; its fd."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    return os.open(tmp, flags, 0o600)


def atomic_write_bytes(path: Path, data: bytes, *, sync: bool = True) -> None:
    """Write `data` to `path` through a temporary file in the same directory and a rename.

    Args:
        path: The target: absent or a regular file (never a link, a device or a FIFO).
        data: The file's bytes.
        sync: fsync before the rename (off only for files rewritten moments later).

    Raises:
        UsageError: the target is not a regular file.
        OutputError: the disk is full or read-only; the target is left as it was.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        check_regular_target(path)
    except OSError as exc:
        raise output_error(path, exc) or exc from None
    with replacing(path) as (fd, _), os.fdopen(fd, "wb") as f:
        f.write(data)
        f.flush()
        if sync:
            os.fsync(f.fileno())


@contextlib.contextmanager
def replacing(path: Path):
    """A new temporary file for a write to `path`, as (fd, name): renamed onto `path` when
    the block ends, removed if it raises (a full or read-only disk: `OutputError`)."""
    tmp = temporary_name(path)
    try:
        try:
            fd = create_temporary(tmp)
        except OSError as exc:
            tmp = None  # not created (O_EXCL): nothing of ours to remove
            raise output_error(path, exc) or exc from None
        yield fd, tmp
        os.chmod(tmp, _file_mode())  # created 0600; results are for everyone to read
        check_regular_target(path)  # again: a link or FIFO made meanwhile is not replaced
        os.replace(tmp, path)
    except BaseException as exc:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        failure = output_error(path, exc)
        if failure is not None:
            raise failure from None
        raise


def atomic_write_text(path: Path, text: str, *, sync: bool = True) -> None:
    atomic_write_bytes(path, text.encode("utf-8"), sync=sync)


def _toml_value(value) -> str:
    if hasattr(value, "item") and not isinstance(value, list | tuple | dict):
        value = value.item()  # NumPy scalars: plain Python values
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _toml_line(key: str, value) -> str:
    # TOML has no null: an unset value is written as a comment, so the file still parses
    return f"# {key} is not set" if value is None else f"{key} = {_toml_value(value)}"


def to_toml(config: dict) -> str:
    """A flat-or-nested dict as TOML (scalars first, then tables, nested tables dotted; a
    list of dicts as an array of tables)."""

    def tables(v) -> bool:  # a list of tables: TOML's array of tables
        return isinstance(v, list | tuple) and bool(v) and all(isinstance(x, dict) for x in v)

    def table(prefix: str, d: dict) -> list[str]:
        lines = [_toml_line(k, v) for k, v in d.items() if not (isinstance(v, dict) or tables(v))]
        for k, v in d.items():
            name = f"{prefix}.{k}" if prefix else k
            if isinstance(v, dict):
                lines.append(f"\n[{name}]")
                lines.extend(table(name, v))
            elif tables(v):
                for item in v:
                    lines.append(f"\n[[{name}]]")
                    lines.extend(table(name, item))
        return lines

    return "\n".join(table("", config)) + "\n"


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def member_path(root: Path, name: str) -> Path:
    """`root / name` for a file of a run directory, refusing a name that leads outside it.

    File names come from code, but also back from a manifest or a results document, which
    anyone may have edited: an absolute path, a '..' part, a backslash or NUL, or a symbolic
    link inside the directory that leads out of it is refused.

    Raises:
        UsageError: the name does not stay inside `root`.
    """
    text = str(name)
    parts = Path(text).parts
    bad = (
        not text
        or "\x00" in text
        or "\\" in text
        or Path(text).is_absolute()
        or not parts
        or any(part in ("..", "") for part in parts)
    )
    root = Path(root)
    path = root / text
    if not bad:
        real_root = os.path.realpath(root)
        bad = os.path.commonpath([real_root, os.path.realpath(path)]) != real_root
    if bad:
        raise UsageError(f"'{text}' is not a file name inside the run directory '{root}'")
    return path


def check_new_output(
    path: Path,
    force: bool,
    what: str = "run directory",
    option: str = "--out",
    hint: str = "use --force to replace it",
) -> None:
    """Refuse to overwrite an existing output (a dangling link included) unless --force.

    What --force would not replace either (a link, a file, someone else's directory, the
    working directory) is refused with that reason first, not sent to --force.
    """
    if os.path.lexists(path):
        plan_replacement(path, option, check_hashes=False)
        if not force:
            raise UsageError(f"{what} '{path}' already exists ({hint})")


def check_run_path(path: Path, option: str = "--out") -> None:
    """Refuse a run directory whose files' paths would be too long for the system.

    Raises:
        UsageError: one line, before anything is made.
    """
    length = len(os.fsencode(os.fspath(path)))
    if length + MEMBER_DEPTH >= PATH_MAX:
        raise UsageError(
            f"{option} '{path}': cannot create the directory "
            f"({os.strerror(errno.ENAMETOOLONG)}: its path has {length} bytes, composim "
            f"writes files up to {MEMBER_DEPTH} bytes below it, and a path has at most "
            f"{PATH_MAX - 1})"
        )


def lock_existing_run(path: Path, option: str = "--resume") -> RunLock:
    """The lock of an existing run directory that a command writes into again (--resume).

    Raises:
        UsageError: the directory is not a composim run, or another process writes it.
    """
    if read_manifest(path) is None:  # no lock file is made in someone else's directory
        raise UsageError(
            f"{option}: '{path}' is not a composim run directory ({manifest_problem(path)})"
        )
    return RunLock(Path(path), option)


class RunDirectory:
    """A run directory being written; `finish()` marks it complete.

    Args:
        path: The directory. A new one is created; an existing one is replaced only with
            `force` and only if composim wrote it (`sim.io.ownership`).
        command: The command writing it (recorded in the manifest).
        config: The resolved config, written as config.toml.
        force: Replace an existing run directory.
        option: The option naming the directory, for messages.

    Raises:
        UsageError: the directory exists (without `force`), is not composim's, is being
            written by another process, or cannot be created.
    """

    lock: RunLock | None = None  # held from creation to finish(); released if the run fails

    def __init__(
        self,
        path: Path,
        *,
        command: str,
        config: dict,
        force: bool = False,
        option: str = "--out",
    ):
        self.path = Path(path)
        self._creating = False  # this object may be making the directory: see _abandon
        try:
            self.lock = self._claim(force, option)
            self._start(command, config)
        except BaseException:
            self._abandon()
            raise

    def _start(self, command: str, config: dict) -> None:
        from sim import __version__

        self.files: list[str] = []
        self.manifest = {
            "status": "incomplete",
            "version": __version__,
            "command": command,
            "argv": sys.argv[1:],
            "seed": config.get("seed"),
            "start_time": _now(),
            "end_time": None,
            "timings_s": {},
            "files": {},
        }
        self._write_manifest()
        self._creating = False  # the manifest is in: an interrupted run is one from now on
        self.write_text("config.toml", to_toml(config))

    def _abandon(self) -> None:
        """Undo a directory made here whose manifest was never written (a signal during
        its creation): without it an empty folder would stand where the run was asked for,
        which no later run could tell from anyone else's. Anything else in it stays."""
        if self.lock is not None:
            self.lock.release()
        if self._creating and not os.path.lexists(self.path / MANIFEST):
            with contextlib.suppress(OSError):
                os.unlink(self.path / LOCK)  # a lock file made before its lock was held
            with contextlib.suppress(OSError):
                os.rmdir(self.path)  # only if empty

    def _claim(self, force: bool, option: str) -> RunLock:
        """Create the directory, or empty an existing one of composim's; lock it either way."""
        path = self.path
        check_run_path(path, option)
        if not os.path.lexists(path):
            self._creating = True  # before mkdir: a signal may land the moment it returns
            try:
                path.mkdir(parents=True)
                return RunLock(path, option)
            except OSError as exc:
                self._creating = False
                if not (isinstance(exc, FileExistsError) and os.path.lexists(path)):
                    raise UsageError(
                        f"{option} '{path}': cannot create the directory ({exc.strerror})"
                    ) from None
                # made by someone else this instant: handled as an existing directory
        check_new_output(path, force, option=option)  # checked before a lock file goes in
        lock = RunLock(path, option)
        try:
            # checked again under the lock: what is there now is what gets removed, all
            # of it or (refused by the system somewhere) none of it
            remove(path, plan_replacement(path, option), keep=(LOCK,), option=option)
        except BaseException:
            lock.release()
            raise
        return lock

    def _write_manifest(self, *, sync: bool = True) -> None:
        text = json.dumps(self.manifest, indent=2) + "\n"
        atomic_write_text(self.path / MANIFEST, text, sync=sync)

    def _list(self, name: str) -> None:
        """List `name` in the manifest before it is written (a replaced run's own file)."""
        if name not in self.files:
            self.files.append(name)
        files = self.manifest["files"]
        if name not in files:
            files[name] = None  # hashed by finish()
            self._write_manifest(sync=False)

    def file(self, name: str) -> Path:
        """Path of a file inside the run directory (listed, parents made; never outside it)."""
        p = member_path(self.path, name)
        check_regular_target(p)  # before it is listed: a link or FIFO there is not ours
        self._list(name)
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise output_error(p, exc) or exc from None
        return p

    def add(self, name: str) -> None:
        """Register a file written into the directory by other code (e.g. a recording)."""
        member_path(self.path, name)
        self._list(name)

    def write_text(self, name: str, text: str) -> Path:
        p = self.file(name)
        atomic_write_text(p, text)
        return p

    def write_bytes(self, name: str, data: bytes) -> Path:
        p = self.file(name)
        atomic_write_bytes(p, data)
        return p

    def write_parquet(self, name: str, table) -> Path:
        import pyarrow.parquet as pq

        p = self.file(name)
        with replacing(p) as (fd, tmp):
            os.close(fd)
            pq.write_table(table, str(tmp))
        return p

    def timing(self, stage: str, seconds: float) -> None:
        self.manifest["timings_s"][stage] = round(seconds, 3)

    def finish(self) -> None:
        """Hash every file, mark the run complete, and give up the directory's lock."""
        self.manifest["files"] = {n: sha256(member_path(self.path, n)) for n in self.files}
        # once, at the end: by then every BLAS library the run used is loaded
        self.manifest["environment"] = environment()
        self.manifest["end_time"] = _now()
        self.manifest["status"] = "complete"
        self._write_manifest()
        if self.lock is not None:
            self.lock.release()
