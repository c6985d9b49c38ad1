"""What `--force` may replace: only an output composim wrote, never anything else.

A single-file output (`--rrd`, `--example`) may be replaced when it is a regular file that
is empty or that composim wrote: a Rerun recording (its first bytes), the example log (its
exact bytes, `sim.audit.example.is_example_log`). A link, a directory, a device, a FIFO or
a socket is never replaced, with or without `--force`.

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
  the manifest lists, the temporary file of an atomic write of one of those
  (`.NAME.XXXXXXXX.part`: NAME one of those names in the same folder, XXXXXXXX eight
  characters of [a-z0-9_]), in a sweep's directory a task record `tasks/N.json` or a
  trial part `trials/part-N.parquet` of one of the sweep's tasks (N zero-padded as the
  sweep names them and below its task count, which its manifest records; in a manifest
  of a version that did not record it, a record must hold its own task id and the
  sweep's config hash, and a part must be listed or have such a record), or what an
  interrupted replacement left in a folder `.composim-old.XXXXXXXX`: its index
  `index.json` (number -> the file's relative path) and the numbered files it lists (a
  folder holding numbered files without a valid index, or one the index does not list,
  is not composim's); every directory is the folder of one of those;
- if the run is complete, every listed file still has its listed SHA-256 (a file changed
  since composim wrote it is someone's work now).

Replacing is all or nothing (`remove`): every file is first moved aside, by a rename
through directory descriptors that never follow a link, into a new folder
`.composim-old.XXXXXXXX` of the run directory (its index written and synced before the
first move), then the emptied folders are removed and the manifest is moved last: the
commit point. Only then is that folder deleted, to its end even if interrupted. Where
the system refuses a step before it (an immutable or append-only file, a read-only
folder, a mount point), or an interrupt comes, everything is put back and the directory
stays as it was, still composim's. Anything else makes the whole directory refused,
untouched, in one line naming the first foreign entry.

Paths the system cannot use at all (a name over its length limit, a loop of symbolic
links, a component that is a file, no permission) are refused in one line naming the
option and the reason, before any work (`check_path`, `check_place`).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import secrets
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from sim.errors import UsageError
from sim.io.lock import LOCK

MANIFEST = "manifest.json"
CONFIG = "config.toml"  # every run directory's resolved config, written with its manifest
MANIFEST_MAX_BYTES = 256 * 2**20  # a sweep of 10^5 tasks lists ~10 MB
RECORD_MAX_BYTES = 4 << 20  # a sweep's task record is a few hundred bytes
STATUSES = ("incomplete", "complete")
# The temporary file of an atomic write of NAME: .NAME.XXXXXXXX.part, XXXXXXXX hexadecimal
# (`sim.io.rundir.temporary_name`; versions before it used mkstemp: [a-z0-9_]).
_TEMPORARY = re.compile(r"\.(.+)\.[a-z0-9_]{8}\.part")
TEMPORARY_EXTRA = len(".") + len(".XXXXXXXX.part")  # what a temporary name adds [bytes]
# Where `remove` sets an old run aside while it replaces it: numbered files, at the top.
STAGING = re.compile(r"\.composim-old\.[0-9a-f]{8}")
_STAGED = re.compile(r"\d+")
INDEX = "index.json"  # in a folder set aside: number -> relative path, before any move
_INDEX_PART = "index.json.part"  # the index while it is written (then renamed)
# Folders a command fills without listing each file in the manifest (it lists only what a
# complete run keeps): the sweep's task records and trial parts, named by task id.
TASK_RECORD = re.compile(r"(\d+)\.json")
TRIAL_PART = re.compile(r"part-(\d+)\.parquet")
UNLISTED = {"sweep": {"tasks": TASK_RECORD, "trials": TRIAL_PART}}
_SHA256 = re.compile(r"[0-9a-f]{64}")
_DIR = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC
NAME_MAX = 255  # bytes of a file name on Linux's file systems (pathconf says where not)
PATH_MAX = 4096  # bytes of a path given to the system, its final NUL included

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


def temporary_target(name: str) -> str | None:
    """NAME if `name` is the temporary file of an atomic write of NAME, else None."""
    m = _TEMPORARY.fullmatch(name)
    return m.group(1) if m else None


# ------------------------------------------------------------------------ paths in general


def check_path(path: Path, option: str, *, output: bool) -> None:
    """Refuse, in one line naming `option` and the reason, a path the system cannot use.

    An output is looked up without following its last part (a link there is refused by
    the output's own check); an input is followed. An absent path, or (for an output) one
    under a file, is left to the command's own check, which says so in its words.

    Raises:
        UsageError: a name over the length limit, a loop of symbolic links, a part that is
            not a directory (an input), no permission, an I/O error.
    """
    try:
        os.lstat(path) if output else os.stat(path)
    except FileNotFoundError:
        return
    except NotADirectoryError:
        if output:
            return
        raise UsageError(f"{option}: cannot read '{path}' ({os.strerror(errno.ENOTDIR)})") from None
    except OSError as exc:
        verb = "write" if output else "read"
        raise UsageError(f"{option}: cannot {verb} '{path}' ({exc.strerror})") from None
    except ValueError:  # a NUL byte: not a path at all
        raise UsageError(f"{option}: '{path}' is not a path (it holds a NUL byte)") from None


def _nearest_existing(path: str, option: str, shown: Path) -> tuple[str, os.stat_result]:
    """The nearest ancestor of `path` (itself included) that exists, and its stat."""
    here = path
    while True:
        try:
            return here, os.stat(here)
        except (FileNotFoundError, NotADirectoryError):
            up = os.path.dirname(here)
            if up == here:
                raise
            here = up or "."
        except OSError as exc:
            raise UsageError(f"{option}: cannot write '{shown}' ({exc.strerror})") from None


def check_place(path: Path, option: str) -> None:
    """Refuse, before any work, a single-file output that cannot be written where it is.

    Its folder (or the nearest one that exists, when composim is to make the rest) must
    be a writable directory, and the temporary name the file is written under
    (`.NAME.XXXXXXXX.part`, beside it) must fit the file system's limits.

    Raises:
        UsageError: one line naming `option` and the reason.
    """
    text = os.fspath(path)
    folder = os.path.dirname(text) or "."
    where, st = _nearest_existing(folder, option, path)
    if not stat.S_ISDIR(st.st_mode):
        raise UsageError(f"{option}: cannot write '{path}': '{where}' is not a directory")
    if not os.access(where, os.W_OK | os.X_OK):
        raise UsageError(f"{option}: cannot write '{path}': '{where}' is not writable")
    try:
        name_max = os.pathconf(where, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = NAME_MAX
    name = os.path.basename(text)
    temporary = os.path.join(folder, f".{name}.00000000.part")
    long_name = len(os.fsencode(name)) + TEMPORARY_EXTRA > min(name_max, NAME_MAX)
    if not long_name and len(os.fsencode(temporary)) < PATH_MAX and where == folder:
        try:  # the file system's own verdict, where its limit is another
            os.lstat(temporary)
        except FileNotFoundError:
            pass
        except OSError as exc:
            long_name = exc.errno == errno.ENAMETOOLONG
            if not long_name:
                raise UsageError(f"{option}: cannot write '{path}' ({exc.strerror})") from None
    if long_name or len(os.fsencode(temporary)) >= PATH_MAX:
        raise UsageError(
            f"{option}: cannot write '{path}' ({os.strerror(errno.ENAMETOOLONG)}: composim "
            f"writes it under a temporary name {TEMPORARY_EXTRA} bytes longer, "
            f"'.NAME.XXXXXXXX.part', and a name has at most {min(name_max, NAME_MAX)} bytes, "
            f"a path {PATH_MAX - 1})"
        )


# ---------------------------------------------------------------------------- single files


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
    path: Path,
    *,
    force: bool,
    what: str,
    option: str,
    signature: bytes = b"",
    ours: Callable[[Path], bool] | None = None,
    unlike: str = "",
) -> None:
    """Refuse, before any work, a single-file output that may not be written or replaced.

    Args:
        path: The output file (`--rrd`, `--example`).
        force: Whether --force was given.
        what: The file's kind in messages ("recording").
        option: The option naming it ("--rrd").
        signature: The first bytes of every file composim writes there; an existing
            non-empty file is replaced only if it begins with them.
        ours: Whether an existing non-empty file is one composim wrote (its proof; checked
            after `signature`).
        unlike: Why a file is not composim's, for the message (default: it holds no
            `what` of composim's).

    Raises:
        UsageError: one line, which gives the true reason first (a file that --force would
            not replace is never answered "use --force"); the target is left as it was.
    """
    path = Path(path)
    check_path(path, option, output=True)
    try:
        st = os.lstat(path)
    except (FileNotFoundError, NotADirectoryError):  # absent: the place is checked below
        st = None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise UsageError(f"{option}: '{path}' is a directory, not a file")
        check_regular_target(path, option)
        if st.st_size and (
            (signature and _head(path, len(signature)) != signature)
            or (ours is not None and not ours(path))
        ):
            why = unlike or f"it holds no {what} of composim's"
            raise UsageError(
                f"{option}: '{path}' is not a file composim wrote ({why}); refusing to "
                "replace it, even with --force"
            )
        if _attribute_forbids(path):
            raise UsageError(
                f"{option}: cannot replace '{path}' ({os.strerror(errno.EPERM)}: it is "
                "immutable or append-only, see lsattr)"
            )
        if not force:
            raise UsageError(f"{what} '{path}' already exists (use --force to replace it)")
    check_place(path, option)


FS_IOC_GETFLAGS = 0x80086601  # Linux: a file's attributes (lsattr)
FS_UNCHANGEABLE = 0x10 | 0x20  # FS_IMMUTABLE_FL, FS_APPEND_FL: no rename, no removal


def _attribute_forbids(path: Path) -> bool:
    """Whether the file's attributes (chattr +i, +a) forbid replacing it, where the file
    system tells (elsewhere: False, and the write's own error says so)."""
    import fcntl
    import struct

    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        flags = struct.unpack("l", fcntl.ioctl(fd, FS_IOC_GETFLAGS, bytes(8)))[0]
    except OSError:
        return False
    finally:
        os.close(fd)
    return bool(flags & FS_UNCHANGEABLE)


def _head(path: Path, n: int) -> bytes:
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        return os.read(fd, n)
    finally:
        os.close(fd)


def read_regular(path: Path, limit: int, dir_fd: int | None = None) -> bytes | None:
    """The bytes of a regular file (never through a link, never blocking on a FIFO), or
    None: absent, not a regular file, unreadable, or more than `limit` bytes."""
    try:
        fd = os.open(
            path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, dir_fd=dir_fd
        )
    except OSError:
        return None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size > limit:
            return None
        with os.fdopen(os.dup(fd), "rb") as f:
            data = f.read(limit + 1)
    except OSError:
        return None
    finally:
        os.close(fd)
    return data if len(data) <= limit else None


def inside_working_directory(path: Path) -> bool:
    """Whether `path` is the working directory or one of its parents."""
    try:
        here = Path.cwd().resolve()
    except OSError:  # the working directory was removed: nothing can be inside it
        return False
    return here.is_relative_to(Path(path).resolve())


# ---------------------------------------------------------------------------- run directories


def read_manifest(path: Path) -> dict | None:
    """A run directory's manifest if it is composim's (its keys and format), else None."""
    data = read_regular(Path(path) / MANIFEST, MANIFEST_MAX_BYTES)
    if data is None:
        return None
    try:
        manifest = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    return manifest if _composims(manifest) else None


def manifest_problem(path: Path) -> str:
    """Why a directory's manifest.json is not composim's, for a refusal's message (the
    first reason `read_manifest` finds)."""
    target = Path(path) / MANIFEST
    if not os.path.lexists(target):
        return "it has no manifest.json"
    data = read_regular(target, MANIFEST_MAX_BYTES)
    if data is None:
        return (
            "its manifest.json is not a regular file it can read of at most "
            f"{MANIFEST_MAX_BYTES >> 20} MiB"
        )
    try:
        m = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return "its manifest.json is not valid JSON"
    if not isinstance(m, dict):
        return "its manifest.json is not a JSON object"
    kinds = {"version": str, "command": str, "argv": list, "start_time": str}
    kinds |= {"timings_s": dict, "files": dict}
    for key, kind in kinds.items():
        if not isinstance(m.get(key), kind):
            return f"its manifest.json has no '{key}' {kind.__name__} of composim's"
    if m.get("status") not in STATUSES:
        return f"its manifest.json's status is not one of {', '.join(STATUSES)}"
    for name, h in m["files"].items():
        if not _member_name(name):
            return f"its manifest.json lists {name!r}, not a file name inside the directory"
        if not (h is None or (isinstance(h, str) and _SHA256.fullmatch(h))):
            return f"its manifest.json gives {str(h)!r} as the SHA-256 of {name!r}"
    return "its manifest.json is not composim's"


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


def _read_index(root: Path, folder: str) -> dict[str, str] | None:
    """The index of a folder set aside (number -> relative path), if it is composim's."""
    data = read_regular(Path(root) / folder / INDEX, MANIFEST_MAX_BYTES)
    if data is None:
        return None
    try:
        index = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    if not isinstance(index, dict) or not all(
        _STAGED.fullmatch(k) and isinstance(v, str) and _member_name(v) for k, v in index.items()
    ):
        return None
    return index


def _staged_entries(root: Path, entries: list[tuple[str, int]], option: str) -> set[str]:
    """The entries that an interrupted replacement set aside (`remove`): each folder
    `.composim-old.XXXXXXXX` at the top, its index and the numbered regular files the
    index lists (an empty such folder too: made, nothing moved yet).

    Raises:
        UsageError: such a folder holds anything else, or numbered files without a valid
            index: it is not composim's (one line naming it).
    """
    found: set[str] = set()
    for folder, mode in entries:
        if "/" in folder or not stat.S_ISDIR(mode) or not STAGING.fullmatch(folder):
            continue
        inside = [(rel, m) for rel, m in entries if rel.startswith(folder + "/")]
        index = _read_index(root, folder) if inside else {}
        for rel, m in inside:
            name = rel[len(folder) + 1 :]
            if index is None:
                why = f"it holds no valid index ({INDEX}) of what composim set aside there"
                rel = folder
            elif stat.S_ISREG(m) and (name == INDEX or (_STAGED.fullmatch(name) and name in index)):
                continue
            elif stat.S_ISREG(m) and _STAGED.fullmatch(name):
                why = f"its folder's index ({INDEX}) does not list it"
            else:
                why = f"it is {kind_of(m)}, not a numbered file or the index"
            raise UsageError(
                f"{option} '{root}': '{rel}' is not what composim set aside when it replaced "
                f"a run ({why}): refusing to replace the directory, even with --force"
            )
        found.add(folder)
        found.update(rel for rel, _ in inside)
    return found


def task_count(manifest: dict) -> int | None:
    """The number of tasks a sweep's manifest records (`sweep.tasks`), else None."""
    sweep = manifest.get("sweep")
    count = sweep.get("tasks") if isinstance(sweep, dict) else None
    if isinstance(count, int) and not isinstance(count, bool) and 0 <= count <= 10**12:
        return count
    return None


def task_id_width(count: int) -> int:
    """The digits of the task ids of a sweep of `count` tasks (`plan_tasks` pads them)."""
    return max(5, len(str(count - 1)))


class _Members:
    """Which names below a run directory its manifest makes composim's."""

    def __init__(self, root: Path, manifest: dict) -> None:
        self.root = root
        self.listed = manifest["files"]
        self.unlisted = UNLISTED.get(manifest["command"], {})
        self.folders = {
            str(p) for name in self.listed for p in PurePosixPath(name).parents if str(p) != "."
        }
        self.folders |= set(self.unlisted)
        self.tasks = task_count(manifest)
        sweep = manifest.get("sweep") if isinstance(manifest.get("sweep"), dict) else {}
        self.trial_parts = sweep.get("trial_parts", True) is not False
        digest = sweep.get("config_hash")
        self.config_hash = digest if isinstance(digest, str) and _SHA256.fullmatch(digest) else None
        self._proven: dict[str, bool] = {}

    def writes(self, folder: str, name: str, *, temporary: bool = False) -> bool:
        """Whether composim writes a file `name` in `folder` ("." the top) of this run."""
        rel = name if folder == "." else f"{folder}/{name}"
        if rel in self.listed:
            return True
        if folder == ".":
            return name in (MANIFEST, CONFIG) or (name == LOCK and not temporary)
        pattern = self.unlisted.get(folder)
        m = pattern.fullmatch(name) if pattern is not None else None
        if m is None or (pattern is TRIAL_PART and not self.trial_parts):
            return False
        task = m.group(1)
        if self.tasks is not None:  # the sweep's own task ids, no other
            return len(task) == task_id_width(self.tasks) and int(task) < self.tasks
        if temporary:  # a version that did not record the count: the temporary name's form
            return True
        return self._record_proves(task)

    def unnamed(self, folder: str) -> str:
        """Why a file in `folder` that `writes` refused is not composim's, in words."""
        if folder not in self.unlisted:
            return "its manifest does not name it"
        if self.tasks is not None:
            return f"not a file of one of the sweep's {self.tasks} tasks"
        return "not a file of the sweep's tasks: no record of its task with the sweep's hash"

    def _record_proves(self, task: str) -> bool:
        """Whether `tasks/TASK.json` is this sweep's record of the task: its own id and the
        sweep's config hash, which no other file holds by accident."""
        if task not in self._proven:
            data = read_regular(self.root / "tasks" / f"{task}.json", RECORD_MAX_BYTES)
            try:
                record = json.loads(data) if data is not None else None
            except (UnicodeDecodeError, ValueError, RecursionError):
                record = None
            self._proven[task] = (
                isinstance(record, dict)
                and self.config_hash is not None
                and record.get("task") == task
                and record.get("config_hash") == self.config_hash
            )
        return self._proven[task]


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
    try:
        st = os.lstat(path)
    except OSError as exc:
        raise UsageError(f"{option} '{path}': cannot read it ({exc.strerror})") from None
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
    staged = _staged_entries(path, entries, option)
    left = [
        (rel, mode)
        for rel, mode in entries
        if (rel == LOCK and stat.S_ISREG(mode)) or rel in staged
    ]
    if len(entries) == len(left):  # empty, but for a lock file and an old run set aside
        return Removal(
            tuple(rel for rel, mode in left if stat.S_ISREG(mode)),
            tuple(rel for rel, mode in left if stat.S_ISDIR(mode)),
        )
    manifest = read_manifest(path)
    if manifest is None:
        raise UsageError(
            f"{option} '{path}' is a directory that is not a composim run "
            f"({manifest_problem(path)}): refusing to replace it, even with --force"
        )
    members = _Members(path, manifest)
    files, dirs = [], []
    for rel, mode in entries:
        where = PurePosixPath(rel)
        parent, name = str(where.parent), where.name
        if rel in staged or (stat.S_ISDIR(mode) and rel in members.folders):
            (dirs if stat.S_ISDIR(mode) else files).append(rel)
            continue
        target = temporary_target(name)
        ours = stat.S_ISREG(mode) and (
            members.writes(parent, name)
            or (target is not None and members.writes(parent, target, temporary=True))
        )
        if not ours:
            if stat.S_ISDIR(mode):
                why = "is a folder composim did not create"
            elif stat.S_ISREG(mode):
                why = f"is not a file composim wrote ({members.unnamed(parent)})"
            else:
                why = f"is {kind_of(mode)}, which composim never writes"
            raise UsageError(
                f"{option} '{path}': '{rel}' {why}: refusing to replace the directory, "
                "even with --force"
            )
        files.append(rel)
    if check_hashes and manifest["status"] == "complete":
        for rel in files:
            digest = members.listed.get(rel)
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


def remove(root: Path, removal: Removal, keep: tuple[str, ...] = (), option: str = "--out") -> None:
    """Remove the planned files (except `keep`) and then the planned folders: all or none.

    Each file is moved aside into a new folder `.composim-old.XXXXXXXX` at the top of
    `root` (a rename, which the system refuses where it would refuse the removal: an
    immutable or append-only file, a read-only folder, a mount point), as a number that
    the folder's index (`index.json`, written and synced before the first move) maps to
    its relative path; the emptied folders are removed (deepest first) and the manifest is
    moved last, so that until the end the directory is still recognised as composim's.
    That last move is the commit point: if a step before it is refused or interrupted,
    everything is put back where it was; after it, the folder set aside is deleted to its
    end, even if interrupted (the interrupt is raised again once it is gone).

    Raises:
        UsageError: a step was refused (one line naming the entry and the reason); the
            directory is as it was, or (putting back failed too) the line names what is
            left in the folder set aside.
    """
    root = Path(root)
    files = [rel for rel in removal.files if rel not in keep]
    if not files and not removal.folders:
        return
    # what an earlier replacement set aside: its index leaves its folder last
    last = [rel for rel in files if rel != MANIFEST and _is_index(rel)]
    steps = [("file", rel) for rel in files if rel != MANIFEST and not _is_index(rel)]
    steps += [("file", rel) for rel in last]
    steps += [("folder", rel) for rel in removal.folders]
    steps += [("file", rel) for rel in files if rel == MANIFEST]
    numbers: dict[str, str] = {}
    for kind, rel in steps:
        if kind == "file":
            numbers[rel] = str(len(numbers))
    top = os.open(root, _DIR)
    made: list[str] = []  # the folder set aside, named before it is made
    aside_fd = None
    done: list[tuple[str, str, object]] = []  # (kind, rel, its number or its stat)
    kept = False  # the folder set aside holds what could not be put back
    try:
        aside = _set_aside_folder(top, root, option, made)
        aside_fd = os.open(aside, _DIR, dir_fd=top)
        _write_index(top, aside_fd, {n: rel for rel, n in numbers.items()}, root, option)
        committed = False
        rel = ""
        try:
            for kind, rel in steps:
                # in the journal before it is done: an interrupt may come as it returns
                if kind == "file":
                    done.append((kind, rel, numbers[rel]))
                    if not _move(root, rel, aside_fd, numbers[rel]):
                        done.pop()
                else:
                    st = _folder_stat(root, rel)
                    if st is not None:
                        done.append((kind, rel, st))
                        _remove_folder(root, rel)
            committed = True  # the manifest has left: the old run is gone
            _delete_aside(top, aside, aside_fd, numbers.values())
        except BaseException as exc:
            if committed:  # finish the deletion, then let the interrupt or error go on
                if isinstance(exc, OSError):
                    kept = True
                    raise UsageError(
                        f"{option} '{root}': cannot delete the old run set aside in '{aside}' "
                        f"({exc.strerror}); a later --force removes what is left"
                    ) from None
                try:
                    _delete_aside(top, aside, aside_fd, numbers.values())
                except OSError:
                    kept = True
                raise
            trouble = _put_back(root, aside_fd, done)
            left = [(rel_, n) for kind, rel_, n in done if kind == "file" and _exists(n, aside_fd)]
            if trouble is not None or left:
                kept = True
            if not isinstance(exc, OSError):  # an interrupt: on its way, all being back
                raise
            raise _refusal(root, option, rel, exc, aside, trouble, left) from None
    finally:
        if aside_fd is not None:
            os.close(aside_fd)
        if made and not kept:  # nothing of the old run in it: not left behind
            _discard_aside(top, made[0])
        os.close(top)


def _is_index(rel: str) -> bool:
    """Whether `rel` is the index of a folder an earlier replacement set aside."""
    parts = rel.split("/")
    return len(parts) == 2 and STAGING.fullmatch(parts[0]) is not None and parts[1] == INDEX


def _exists(name: str, dir_fd: int) -> bool:
    try:
        os.stat(name, dir_fd=dir_fd, follow_symlinks=False)
    except FileNotFoundError:
        return False
    except OSError:
        return True
    return True


def _set_aside_folder(top: int, root: Path, option: str, made: list[str]) -> str:
    """A new folder `.composim-old.XXXXXXXX` at the top of the run directory; its name,
    recorded in `made` before it is made (an interrupt may come as mkdir returns)."""
    while True:
        name = f".composim-old.{secrets.token_hex(4)}"
        made.append(name)
        try:
            os.mkdir(name, 0o700, dir_fd=top)
            return name
        except FileExistsError:
            made.pop()
            continue
        except OSError as exc:
            made.pop()
            raise UsageError(
                f"{option} '{root}': cannot set the old run aside to replace it "
                f"({exc.strerror}): it is left as it was"
            ) from None


def _write_index(top: int, aside_fd: int, index: dict[str, str], root: Path, option: str) -> None:
    """Write the folder's index (number -> relative path) atomically, synced with the
    folder itself, before any file is moved into it."""
    data = (json.dumps(index, indent=0) + "\n").encode("utf-8")
    try:
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
        fd = os.open(_INDEX_PART, flags, 0o600, dir_fd=aside_fd)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.rename(_INDEX_PART, INDEX, src_dir_fd=aside_fd, dst_dir_fd=aside_fd)
        os.fsync(aside_fd)
        os.fsync(top)
    except OSError as exc:
        raise UsageError(
            f"{option} '{root}': cannot set the old run aside to replace it "
            f"({exc.strerror}): it is left as it was"
        ) from None


def _delete_aside(top: int, aside: str, aside_fd: int, numbers) -> None:
    """Delete the folder set aside: its numbered files, then its index, then itself
    (what is gone already is skipped, so that it may be done again)."""
    for name in (*numbers, _INDEX_PART, INDEX):
        with contextlib.suppress(FileNotFoundError):
            os.unlink(name, dir_fd=aside_fd)
    os.rmdir(aside, dir_fd=top)


def _discard_aside(top: int, aside: str) -> None:
    """Remove the folder set aside if it holds nothing but its index (all put back, or
    nothing moved yet); never a file of the old run."""
    with contextlib.suppress(OSError):
        fd = os.open(aside, _DIR, dir_fd=top)
        try:
            if not set(os.listdir(fd)) <= {INDEX, _INDEX_PART}:
                return
            for name in (_INDEX_PART, INDEX):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(name, dir_fd=fd)
        finally:
            os.close(fd)
        os.rmdir(aside, dir_fd=top)


def _move(root: Path, rel: str, aside_fd: int, number: str) -> bool:
    """Move the file `rel` into the folder set aside, as `number`; False if it is gone."""
    where = PurePosixPath(rel)
    try:
        with _folder(root, str(where.parent)) as dfd:
            os.rename(where.name, number, src_dir_fd=dfd, dst_dir_fd=aside_fd)
    except FileNotFoundError:
        return False
    return True


def _folder_stat(root: Path, rel: str) -> os.stat_result | None:
    """The stat of the folder `rel` (to make it again as it was), or None if it is gone."""
    where = PurePosixPath(rel)
    try:
        with _folder(root, str(where.parent)) as dfd:
            return os.stat(where.name, dir_fd=dfd, follow_symlinks=False)
    except FileNotFoundError:
        return None


def _remove_folder(root: Path, rel: str) -> None:
    """Remove the (emptied) folder `rel`, if it is still there."""
    where = PurePosixPath(rel)
    with _folder(root, str(where.parent)) as dfd, contextlib.suppress(FileNotFoundError):
        os.rmdir(where.name, dir_fd=dfd)


def _put_back(root: Path, aside_fd: int, done: list) -> str | None:
    """Undo `remove`'s steps, last first (never over an entry made meanwhile); the first
    trouble met, or None when everything is back."""
    trouble = None
    for kind, rel, what in reversed(done):
        where = PurePosixPath(rel)
        try:
            with _folder(root, str(where.parent)) as dfd:
                if kind == "folder":
                    try:
                        os.mkdir(where.name, 0o700, dir_fd=dfd)
                    except FileExistsError:
                        continue  # still there: its removal was the step refused
                    fd = os.open(where.name, _DIR, dir_fd=dfd)
                    try:
                        os.fchmod(fd, stat.S_IMODE(what.st_mode))
                        with contextlib.suppress(OSError):
                            os.fchown(fd, what.st_uid, what.st_gid)
                    finally:
                        os.close(fd)
                    continue
                try:
                    os.stat(what, dir_fd=aside_fd, follow_symlinks=False)
                except FileNotFoundError:
                    continue  # never moved: interrupted before its rename
                try:
                    os.stat(where.name, dir_fd=dfd, follow_symlinks=False)
                except FileNotFoundError:
                    os.rename(what, where.name, src_dir_fd=aside_fd, dst_dir_fd=dfd)
                else:
                    trouble = trouble or f"'{rel}' was made again meanwhile"
        except OSError as exc:
            trouble = trouble or f"'{rel}': {exc.strerror}"
    return trouble


def _refusal(
    root: Path, option: str, rel: str, exc: OSError, aside: str, trouble, left=()
) -> UsageError:
    """The one line of a replacement that the system refused at `rel`."""
    if exc.errno == errno.ENOTEMPTY:
        why = f"something was written into '{rel}' while composim replaced the directory"
    elif exc.errno in (errno.EXDEV, errno.EBUSY):
        why = f"cannot remove '{rel}' ({exc.strerror}: a mount point inside the directory)"
    else:
        why = f"cannot remove '{rel}' ({exc.strerror})"
    if trouble is None and not left:
        return UsageError(
            f"{option} '{root}': {why}: refusing to replace the directory; it is left as it "
            "was (nothing removed)"
        )
    return UsageError(
        f"{option} '{root}': {why}: refusing to replace the directory; putting the old run "
        f"back failed ({trouble or 'not all of it could be moved back'}): what is left of it "
        f"is in '{aside}' ({_names(left)}; {INDEX} there maps each number to its name)"
    )


def _names(left, most: int = 20) -> str:
    """The files that could not be put back, in words: 'rel' as N, ..."""
    shown = ", ".join(f"'{rel}' as {n}" for rel, n in left[:most])
    more = f" and {len(left) - most} more" if len(left) > most else ""
    return f"not put back: {shown}{more}" if left else "no file of it"
