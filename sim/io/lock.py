"""One writer per run directory: an exclusive lock held for the whole run.

The lock is `fcntl.flock` on a file `.composim.lock` inside the run directory, holding the
writer's pid. The kernel releases it when the writer's process ends, however it ends
(SIGKILL included), so a lock file left behind is stale and the next writer takes it over.
A finished run removes its lock file. Worker processes forked while a lock is held close
their copy of it: only the writer holds the lock, and a killed writer's surviving workers
do not keep the directory locked.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import gc
import os
import stat
import warnings
import weakref
from pathlib import Path

from sim.errors import UsageError

LOCK = ".composim.lock"  # the lock file's name inside a run directory
UNSUPPORTED = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS}  # flock on some network mounts

# fd -> lock held by this process (weak: a lock whose run is dropped is released)
_HELD: weakref.WeakValueDictionary[int, RunLock] = weakref.WeakValueDictionary()


def _close_in_child() -> None:
    # a forked child shares the lock's open file description; closing its copy leaves the
    # parent's lock in place and ties the lock to the writer's life alone
    for fd, lock in list(_HELD.items()):
        lock.fd = None
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_close_in_child)


def holder_pid(directory: Path) -> int | None:
    """The pid written in a run directory's lock file, or None (no file, unreadable)."""
    try:
        fd = os.open(Path(directory) / LOCK, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        text = os.read(fd, 64).decode("ascii", "replace").strip()
    except OSError:
        return None
    finally:
        os.close(fd)
    return int(text) if text.isdigit() else None


def _flock(fd: int, directory: Path) -> None:
    """Lock `fd` exclusively, or raise BlockingIOError.

    The holder may be this process: a run that failed here (composim called from Python)
    whose objects wait in a reference cycle. Collecting them releases their lock; a run
    still alive keeps it.
    """
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        if holder_pid(directory) != os.getpid():
            raise
        gc.collect()
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)


class RunLock:
    """The exclusive lock on one run directory, taken on creation (never waiting).

    Args:
        directory: The run directory; it must exist.
        option: The option that named it, for messages (``--out``).

    Raises:
        UsageError: another process holds the lock (the message names its pid), or the
            lock file cannot be made (a link or special file in its place, no permission).
    """

    def __init__(self, directory: Path, option: str = "--out") -> None:
        self.directory = Path(directory)
        self.path = self.directory / LOCK
        self.fd: int | None = None
        for _ in range(100):  # retried only while finishing writers remove their lock file
            fd = self._open(option)
            try:
                _flock(fd, self.directory)
            except OSError as exc:
                if exc.errno in UNSUPPORTED:  # a file system without locks: run unlocked
                    warnings.warn(
                        f"{option}: '{self.directory}' cannot be locked ({exc.strerror}); "
                        "make sure no other composim writes it",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                    break
                os.close(fd)
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise
                pid = holder_pid(self.directory)
                holder = f"pid {pid}" if pid is not None else "a process that has not named itself"
                raise UsageError(
                    f"{option}: '{self.directory}' is being written by another composim "
                    f"({holder}); one writer per run directory: wait for it or stop it"
                ) from None
            if self._still_linked(fd):
                break
            os.close(fd)  # locked a file its holder removed on finishing: take the new one
        else:  # pragma: no cover - only under a stream of writers finishing in between
            raise UsageError(f"{option}: '{self.directory}': cannot take its lock")
        self.fd = fd
        _HELD[fd] = self
        # the pid only names the holder in messages: on a full disk the lock holds without it
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)

    def _open(self, option: str) -> int:
        flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
        try:
            fd = os.open(self.path, flags, 0o644)
        except OSError as exc:
            raise UsageError(
                f"{option}: cannot lock '{self.directory}' ({exc.strerror}: '{self.path}')"
            ) from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise UsageError(f"{option}: '{self.path}' is not a regular file; refusing to use it")
        return fd

    def _still_linked(self, fd: int) -> bool:
        try:
            now = os.stat(self.path, follow_symlinks=False)
        except FileNotFoundError:
            return False
        held = os.fstat(fd)
        return (now.st_dev, now.st_ino) == (held.st_dev, held.st_ino)

    @property
    def held(self) -> bool:
        return self.fd is not None

    def release(self, *, remove: bool = True) -> None:
        """Give the lock up (idempotent); `remove` deletes the lock file first."""
        fd, self.fd = self.fd, None
        if fd is None:
            return
        _HELD.pop(fd, None)
        if remove:
            with contextlib.suppress(OSError):
                if self._still_linked(fd):
                    os.unlink(self.path)
        os.close(fd)

    def __del__(self) -> None:  # a run that raised: its object goes, and the lock with it
        with contextlib.suppress(Exception):
            self.release()
