"""Worker processes for `composim paper` and `composim sweep`: one pool, one signal policy.

Workers leave signals to the driver: Ctrl-C and SIGTERM are the driver's to handle, and
on an interrupt the driver ends its workers at once (`abandon`) instead of waiting for the
work they hold. A worker also leaves when its driver is gone (killed with SIGKILL).
"""

from __future__ import annotations

import os
import signal
import threading
import time
from concurrent.futures import Executor, Future, ProcessPoolExecutor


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


def process_pool(workers: int, mp_context=None) -> ProcessPoolExecutor:
    """A pool of `workers` processes under the signal policy above."""
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=mp_context,
        initializer=_worker_init,
        initargs=(os.getpid(),),
    )


def _worker_init(driver_pid: int) -> None:
    """Worker initializer: signals are the driver's; leave when the driver is gone.

    Forked workers inherit the driver's handlers: SIGINT would raise KeyboardInterrupt in
    every worker (a traceback per idle worker), and the command line's SIGTERM handler would
    turn the driver's `terminate()` into an exception the pool reports and survives.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)

    def watch() -> None:
        while True:
            time.sleep(1.0)
            try:
                os.kill(driver_pid, 0)
            except (ProcessLookupError, PermissionError):  # gone, or the pid was reused
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="composim-driver-watch").start()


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
