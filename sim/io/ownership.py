"""What `--force` may replace: only an output composim wrote, never anything else.

A single-file output (`--rrd`, `--example`) may be replaced when it is a regular file that
is empty or begins as composim writes it (a Rerun recording; the example log's header).
A link, a directory, a device, a FIFO or a socket is never replaced, with or without
`--force`.

A run directory (`--out`) may be replaced when all of this holds:

- it is a directory, not a link to one, and neither the working directory nor one of
  its parents;
- it is empty, or its `manifest.json` is a regular file holding composim's manifest: a
  JSON object with `status` ("incomplete" or "complete"), `version`, `command`, `argv`,
  `start_time`, `timings_s` and `files` (file name -> SHA-256, or null while the run is
  incomplete);
- every entry below it is a regular file or a directory (no link, device, FIFO or
  socket); every file is the manifest, `config.toml` (written beside it at creation, so
  also in runs of versions that listed files only when complete), the lock file, a file
  the manifest lists, the temporary file of an atomic write (`.NAME.XXXXXXXX.part`) or,
  in a sweep's directory, a task record `tasks/N.json` or a trial part
  `trials/part-N.parquet`; every directory is the folder of one of those;
- if the run is complete, every listed file still has its listed SHA-256 (a file changed
  since composim wrote it is someone's work now).

Replacing removes exactly those files and then the folders left empty, through directory
descriptors that never follow a link; the run directory itself stays. Anything else makes
the whole directory refused, untouched, in one line naming the first foreign entry.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from sim.errors import UsageError
from sim.io.lock import LOCK

MANIFEST = "manifest.json"
CONFIG = "config.toml"  # every run directory's resolved config, written with its manifest
MANIFEST_MAX_BYTES = 256 * 2**20  # a sweep of 10^5 tasks lists ~10 MB
STATUSES = ("incomplete", "complete")
_PART = re.compile(r"\..+\.part")  # temporary file of an atomic write: .NAME.XXXXXXXX.part
# Folders a command fills without listing each file in the manifest (it lists only what a
# complete run keeps): the sweep's task records and trial parts.
UNLISTED = {
    "sweep": {"tasks": re.compile(r"\d+\.json"), "trials": re.compile(r"part-\d+\.parquet")}
}
_SHA256 = re.compile(r"[0-9a-f]{64}")
_DIR = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC

_KINDS = (
    (stat.S_ISLNK, "a symbolic link"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISDIR, "a directory"),
)


def kind_of(mode: int) -> str:
    """What an `lstat` mode is, in words: "a regular file", "a FIFO", ..."""
    return next((name for test, name in _KINDS if test(mode)), "a regular file")


def check_regular_target(path: Path, option: str = "") -> None:
    """Refuse to write over `path` unless it is absent or a regular file (not a link).

    Every write of composim renames a temporary file over its target; renaming over a
    device, a FIFO or a link would replace that entry (as root, `/dev/null` itself).

    Raises:
        UsageError: `path` is a link, a directory, a device, a FIFO or a socket.
    """
    try:
        mode = os.lstat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):  # absent: the place is checked apart
        return
    if not stat.S_ISREG(mode):
        where = f"{option}: " if option else ""
        raise UsageError(
            f"{where}'{path}' is {kind_of(mode)}, not a regular file; "
            "composim never replaces it, even with --force"
        )


def check_output_file(
    path: Path, *, force: bool, what: str, option: str, signature: bytes = b""
) -> None:
    """Refuse, before any work, a single-file output that --force may not replace.

    Args:
        path: The output file (`--rrd`, `--example`).
        force: Whether --force was given.
        what: The file's kind in messages ("recording").
        option: The option naming it ("--rrd").
        signature: The first bytes of every file composim writes there; an existing
            non-empty file is replaced only if it begins with them.

    Raises:
        UsageError: one line; the target is left as it was.
    """
    path = Path(path)
    try:
        st = os.lstat(path)
    except (FileNotFoundError, NotADirectoryError):  # absent: the place is checked apart
        return
    if stat.S_ISDIR(st.st_mode):
        raise UsageError(f"{option}: '{path}' is a directory, not a file")
    check_regular_target(path, option)
    if not force:
        raise UsageError(f"{what} '{path}' already exists (use --force to replace it)")
    if st.st_size and signature and _head(path, len(signature)) != signature:
        raise UsageError(
            f"{option}: '{path}' is not a file composim wrote (it holds no {what}); "
            "refusing to replace it, even with --force"
        )


def _head(path: Path, n: int) -> bytes:
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        return os.read(fd, n)
    finally:
        os.close(fd)


def inside_working_directory(path: Path) -> bool:
    """Whether `path` is the working directory or one of its parents."""
    try:
        here = Path.cwd().resolve()
    except OSError:  # the working directory was removed: nothing can be inside it
        return False
    return here.is_relative_to(Path(path).resolve())


def read_manifest(path: Path) -> dict | None:
    """A run directory's manifest if it is composim's (its keys and format), else None."""
    try:
        fd = os.open(Path(path) / MANIFEST, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return None
        with os.fdopen(os.dup(fd), "rb") as f:
            data = f.read(MANIFEST_MAX_BYTES + 1)
    except OSError:
        return None
    finally:
        os.close(fd)
    try:
        manifest = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    return manifest if len(data) <= MANIFEST_MAX_BYTES and _composims(manifest) else None


def _composims(m) -> bool:
    """Whether a parsed manifest has composim's keys, each of its type."""
    if not isinstance(m, dict):
        return False
    typed = (
        isinstance(m.get("version"), str)
        and isinstance(m.get("command"), str)
        and isinstance(m.get("argv"), list)
        and isinstance(m.get("start_time"), str)
        and isinstance(m.get("timings_s"), dict)
        and isinstance(m.get("files"), dict)
    )
    if not typed or m.get("status") not in STATUSES:
        return False
    return all(
        _member_name(name) and (h is None or (isinstance(h, str) and _SHA256.fullmatch(h)))
        for name, h in m["files"].items()
    )


def _member_name(name: str) -> bool:
    """A relative name below the directory: no '..', no absolute path, no odd characters."""
    if not name or "\\" in name or "\x00" in name or name.startswith("/"):
        return False
    parts = name.split("/")
    return all(p not in ("", ".", "..") for p in parts)


@dataclass(frozen=True)
class Removal:
    """What replacing a run directory removes: files, then folders (deepest first)."""

    files: tuple[str, ...]
    folders: tuple[str, ...]


def plan_replacement(path: Path, option: str = "--out", *, check_hashes: bool = True) -> Removal:
    """Check that `--force` may replace the run directory `path`; what it would remove.

    Raises:
        UsageError: one line naming why (the first foreign entry); nothing is touched.
    """
    path = Path(path)
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode) or not stat.S_ISDIR(st.st_mode):
        raise UsageError(
            f"{option} '{path}' exists and is {kind_of(st.st_mode)}, not a directory; "
            "composim never replaces it, even with --force"
        )
    if inside_working_directory(path):
        raise UsageError(
            f"{option} '{path}' is the working directory or one of its parents; "
            "refusing to replace it, even with --force"
        )
    try:
        entries = _entries(path)
    except OSError as exc:  # an unreadable folder: what it holds cannot be known to be ours
        raise UsageError(
            f"{option} '{path}': cannot read '{exc.filename}' ({exc.strerror}): refusing to "
            "replace the directory"
        ) from None
    lock = [(rel, mode) for rel, mode in entries if rel == LOCK and stat.S_ISREG(mode)]
    if len(entries) == len(lock):  # empty, but for a lock file (a writer's, or stale)
        return Removal(tuple(rel for rel, _ in lock), ())
    manifest = read_manifest(path)
    if manifest is None:
        raise UsageError(
            f"{option} '{path}' is a directory that is not a composim run (no composim "
            "manifest.json): refusing to replace it, even with --force"
        )
    listed = manifest["files"]
    unlisted = UNLISTED.get(manifest["command"], {})
    folders = {str(p) for name in listed for p in PurePosixPath(name).parents if str(p) != "."}
    folders |= set(unlisted)
    files, dirs = [], []
    for rel, mode in entries:
        where = PurePosixPath(rel)
        parent, name = str(where.parent), where.name
        if stat.S_ISDIR(mode) and rel in folders:
            dirs.append(rel)
            continue
        ours = stat.S_ISREG(mode) and (
            rel in listed
            or (parent == "." and name in (MANIFEST, CONFIG, LOCK))
            or (_PART.fullmatch(name) and (parent == "." or parent in folders))
            or (parent in unlisted and unlisted[parent].fullmatch(name))
        )
        if not ours:
            if stat.S_ISDIR(mode):
                why = "is a folder composim did not create"
            elif stat.S_ISREG(mode):
                why = "is not a file composim wrote (its manifest does not list it)"
            else:
                why = f"is {kind_of(mode)}, which composim never writes"
            raise UsageError(
                f"{option} '{path}': '{rel}' {why}: refusing to replace the directory, "
                "even with --force"
            )
        files.append(rel)
    if check_hashes and manifest["status"] == "complete":
        for rel in files:
            digest = listed.get(rel)
            if digest is not None and _sha256_below(path, rel) != digest:
                raise UsageError(
                    f"{option} '{path}': '{rel}' changed since composim wrote it (its SHA-256 "
                    "differs from the manifest): refusing to replace the directory, even with "
                    "--force"
                )
    dirs.sort(key=lambda d: d.count("/"), reverse=True)
    return Removal(tuple(files), tuple(dirs))


def _entries(root: Path) -> list[tuple[str, int]]:
    """(relative path, lstat mode) of every entry below `root`, never following a link."""
    found: list[tuple[str, int]] = []

    def walk(fd: int, prefix: str) -> None:
        with os.scandir(fd) as it:
            names = sorted(e.name for e in it)
        for name in names:
            mode = os.stat(name, dir_fd=fd, follow_symlinks=False).st_mode
            rel = prefix + name
            found.append((rel, mode))
            if stat.S_ISDIR(mode):
                sub = os.open(name, _DIR, dir_fd=fd)
                try:
                    walk(sub, rel + "/")
                finally:
                    os.close(sub)

    top = os.open(root, _DIR)
    try:
        walk(top, "")
    finally:
        os.close(top)
    return found


@contextlib.contextmanager
def _folder(root: Path, rel: str):
    """A descriptor of the folder `rel` below `root`, opened one part at a time, no links."""
    fd = os.open(root, _DIR)
    try:
        for part in PurePosixPath(rel).parts if rel != "." else ():
            sub = os.open(part, _DIR, dir_fd=fd)
            os.close(fd)
            fd = sub
        yield fd
    finally:
        os.close(fd)


def _sha256_below(root: Path, rel: str) -> str:
    where = PurePosixPath(rel)
    h = hashlib.sha256()
    with _folder(root, str(where.parent)) as dfd:
        fd = os.open(where.name, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC, dir_fd=dfd)
        with os.fdopen(fd, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def remove(root: Path, removal: Removal, keep: tuple[str, ...] = ()) -> None:
    """Remove the planned files (except `keep`) and then the planned folders."""
    for rel in removal.files:
        if rel in keep:
            continue
        where = PurePosixPath(rel)
        with _folder(root, str(where.parent)) as dfd, contextlib.suppress(FileNotFoundError):
            os.unlink(where.name, dir_fd=dfd)
    for rel in removal.folders:
        where = PurePosixPath(rel)
        with _folder(root, str(where.parent)) as dfd, contextlib.suppress(FileNotFoundError):
            try:
                os.rmdir(where.name, dir_fd=dfd)
            except OSError as exc:
                if exc.errno != errno.ENOTEMPTY:
                    raise
                raise UsageError(
                    f"'{root}': something was written into '{rel}' while composim replaced "
                    "the directory; it keeps what is there"
                ) from None
