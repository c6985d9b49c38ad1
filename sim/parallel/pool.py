"""Worker processes for `composim paper` and `composim sweep`: one pool, one signal policy.

Workers leave signals to the driver: Ctrl-C and SIGTERM are the driver's to handle, and
on an interrupt the driver ends its workers at once (`abandon`, `end_descendants`) instead
of waiting for the work they hold. A worker also dies with its driver (killed with
SIGKILL): on Linux the kernel sends it SIGKILL when its parent ends (PR_SET_PDEATHSIG), and
everywhere a watcher thread ends it within a second of noticing that the driver is gone.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from concurrent.futures import Executor, Future, ProcessPoolExecutor

WATCH_INTERVAL_S = 1.0  # [s] how often a worker checks that its driver is alive
PR_SET_PDEATHSIG = 1  # prctl(2) option: the signal sent to this process when its parent ends
PR_GET_PDEATHSIG = 2  # prctl(2) option: read it back
STOP_WAIT_S = 0.5  # [s] at most that end_descendants waits for the processes it stops


class Inline(Executor):
    """Runs submitted work at once in this process (one worker)."""

    def submit(self, fn, /, *args, **kwargs):
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:
            future.set_exception(exc)
        return future


def worker_pool(workers: int, mp_context=None) -> Executor:
    """`workers` worker processes under the signal policy above, or `Inline` for one."""
    return Inline() if workers <= 1 else process_pool(workers, mp_context)


@contextlib.contextmanager
def pool_for(workers: int):
    """`worker_pool(workers)` for a `with` block: shut down (waiting for its work) when the
    block ends, abandoned (`abandon`: its workers ended at once) when the block is
    interrupted (Ctrl-C, SIGTERM) or fails."""
    executor = worker_pool(workers)
    try:
        yield executor
    except BaseException:
        abandon(executor)
        raise
    executor.shutdown()


def process_pool(workers: int, mp_context=None) -> ProcessPoolExecutor:
    """A pool of `workers` processes under the signal policy above."""
    start_helpers(mp_context)
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=mp_context,
        initializer=_worker_init,
        initargs=(os.getpid(), threading.main_thread().ident),
    )


def start_helpers(mp_context=None) -> None:
    """Start multiprocessing's resource tracker and, for a forkserver context, the
    forkserver with SIGINT blocked.

    The forkserver is a fresh interpreter that inherits the signal mask, and so does every
    worker it forks: Ctrl-C in a terminal, which signals the whole process group, then
    never raises KeyboardInterrupt in them (a traceback each, from the forkserver's preload
    or a worker being started, or from a Dask worker, which has no initializer of ours).
    Blocking, unlike ignoring, loses nothing in the driver: a SIGINT that comes meanwhile
    is delivered when the block ends. (The resource tracker blocks it around its own start,
    and unblocks it after: it is started first.)
    """
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    method = mp_context.get_start_method() if mp_context is not None else None
    if method != "forkserver" or not hasattr(signal, "pthread_sigmask"):
        return
    from multiprocessing import forkserver

    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        forkserver.ensure_running()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _worker_init(driver_pid: int, driver_main_thread: int | None = None) -> None:
    """Worker initializer: signals are the driver's; die with the driver.

    Forked workers inherit the driver's handlers: SIGINT would raise KeyboardInterrupt in
    every worker (a traceback per idle worker), and the command line's SIGTERM handler would
    turn the driver's `terminate()` into an exception the pool reports and survives.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    parent = os.getppid()  # the driver (fork) or the forkserver, which ends with the driver
    # The kernel signals when the forking *thread* ends: safe for a forkserver (one thread)
    # and for a fork from the driver's main thread (a fork keeps the thread's id); a pool
    # forked from another thread of the driver relies on the watcher alone.
    if parent != driver_pid or threading.get_ident() == driver_main_thread:
        _die_with_parent(parent)

    def watch() -> None:
        while True:
            time.sleep(WATCH_INTERVAL_S)
            if os.getppid() != parent:  # reparented: the parent ended (even if unreaped)
                os._exit(1)
            try:
                os.kill(driver_pid, 0)
            except (ProcessLookupError, PermissionError):  # gone, or the pid was reused
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="composim-driver-watch").start()


def _die_with_parent(parent: int) -> None:
    """Ask the kernel for SIGKILL when the parent ends (Linux; elsewhere a no-op)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # no prctl: the watcher thread still ends the worker
        return
    if os.getppid() != parent:  # the parent ended before the request: the kernel won't signal
        os._exit(1)


def parent_death_signal() -> int:
    """The signal this process gets when its parent ends (0: none; Linux only, else 0)."""
    if not sys.platform.startswith("linux"):
        return 0
    import ctypes

    value = ctypes.c_int(0)
    ctypes.CDLL(None, use_errno=True).prctl(PR_GET_PDEATHSIG, ctypes.byref(value), 0, 0, 0)
    return value.value


def abandon(executor: Executor) -> None:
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


def end_descendants() -> None:
    """SIGKILL every process descended from this one, now (after an interrupt).

    Each process is stopped (SIGSTOP) before any is killed, so that none can start another
    in between (a forkserver forking a worker the driver asked for an instant before), and
    orphans of a killed process cannot escape the search. multiprocessing's resource tracker
    is spared: it removes the named semaphores that this process leaves behind.

    Why each search waits until the processes signalled are stopped: SIGSTOP takes effect
    only when a process next returns to user mode, so one inside fork() (a forkserver
    copying its large address space for a Dask worker) completes it first. Searched again
    at once, its new child could still be missing; killed with its parent, that child was
    orphaned, escaped every later search and, once this process had removed the named
    semaphores of the worker's queues, printed a `SemLock._rebuild` FileNotFoundError
    traceback on the user's stderr.
    """
    spared = set()
    tracker = sys.modules.get("multiprocessing.resource_tracker")
    if tracker is not None and getattr(tracker._resource_tracker, "_pid", None):
        spared.add(tracker._resource_tracker._pid)
    stopped: set[int] = set()
    deadline = time.monotonic() + STOP_WAIT_S
    for _ in range(8):  # until a search finds nothing new (stopped processes cannot fork)
        found = _descendants(os.getpid()) - spared - stopped
        if not found:
            break
        for pid in found:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGSTOP)
        _wait_stopped(found, deadline)  # a fork() under way ends first (see above)
        stopped |= found
    for pid in stopped:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)


def _wait_stopped(pids: set[int], deadline: float) -> None:
    """Wait (until `deadline`) until every thread of `pids` is stopped, a zombie or gone
    (Linux: from /proc; elsewhere there is nothing to read, and no wait)."""
    waiting = set(pids) if os.path.isdir("/proc/self") else set()
    while waiting and time.monotonic() < deadline:
        waiting = {pid for pid in waiting if not _is_stopped(pid)}
        if waiting:
            time.sleep(0.001)


def _is_stopped(pid: int) -> bool:
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:  # gone
        return True
    for task in tasks:
        try:
            with open(f"/proc/{pid}/task/{task}/stat", "rb") as f:
                state = f.read().rsplit(b")", 1)[1].split()[0]
        except (OSError, IndexError):  # this thread is gone
            continue
        if state not in (b"T", b"t", b"Z", b"X"):
            return False
    return True


def _descendants(pid: int) -> set[int]:
    """Live descendants of `pid`: from /proc on Linux, else this process's children."""
    if not os.path.isdir("/proc/self"):
        import multiprocessing

        return {p.pid for p in multiprocessing.active_children() if p.pid}
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if fields[0] != b"Z":
            children.setdefault(int(fields[1]), []).append(int(entry))
    found: set[int] = set()
    todo = [pid]
    while todo:
        for child in children.get(todo.pop(), ()):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found
