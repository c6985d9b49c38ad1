"""Where a sweep's tasks run: in this process, in worker processes, or on a Dask cluster.

Every executor calls `on_done` in the driver as each task finishes, with at most
IN_FLIGHT_PER_WORKER tasks per worker submitted ahead, so the driver's memory stays bounded
whatever the sweep's size.
"""

from __future__ import annotations

import itertools
import os
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from sim.errors import UsageError
from sim.parallel.pool import abandon, process_pool
from sim.parallel.tasks import Task, TaskResult, execute_task

IN_FLIGHT_PER_WORKER = 2  # tasks submitted ahead per worker (bounds driver memory)


MAX_POOL_RESTARTS = 3  # worker-process deaths survived by the processes executor


# Preloaded by the forkserver, so that each worker starts with them imported.
WORKER_MODULES = (
    "sim.parallel.tasks",
    "sim.experiments.closedloop",
    "sim.experiments.openloop",
    "sim.experiments.calibration",
)


@dataclass(frozen=True)
class Executor:
    """Where tasks run.

    Attributes:
        kind: serial | processes | dask.
        workers: Worker processes (processes; dask without a scheduler).
        scheduler: Address of a running Dask scheduler (tcp://HOST:PORT), else None.
    """

    kind: str = "serial"
    workers: int = 1
    scheduler: str | None = None

    def describe(self) -> str:
        if self.kind == "serial":
            return "serial"
        if self.scheduler:
            return f"dask at {self.scheduler}"
        return f"{self.kind} x{self.workers}"


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def run_tasks(
    tasks: Iterable[Task],
    executor: Executor,
    on_done: Callable[[Task, TaskResult], None],
    log: Callable[[str], None] = print,
) -> None:
    """Run `tasks` on `executor`, calling `on_done` in this process as each one finishes.

    At most IN_FLIGHT_PER_WORKER tasks per worker are submitted ahead, so the results held
    here stay bounded whatever the sweep's size.
    """
    if executor.kind == "serial":
        for task in tasks:
            on_done(task, execute_task(task))
    elif executor.kind == "processes":
        _run_processes(list(tasks), executor.workers, on_done, log)
    elif executor.kind == "dask":
        _run_dask(iter(tasks), executor, on_done)
    else:
        raise ValueError(f"unknown executor '{executor.kind}'")


def _mp_context():
    import multiprocessing

    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        # workers fork from a server that has numpy, scipy and composim imported already
        ctx.set_forkserver_preload(list(WORKER_MODULES))
        return ctx
    return multiprocessing.get_context("spawn")


def _run_processes(tasks: list[Task], workers: int, on_done, log) -> None:
    """Tasks on a pool of `workers` processes; a pool whose worker died is replaced, and on
    an interrupt or failure the workers are ended at once (what is finished stays)."""
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    queue = deque(tasks)
    limit = IN_FLIGHT_PER_WORKER * workers
    ctx = _mp_context()
    restarts = 0
    while queue:
        broken = False
        pool = process_pool(workers, ctx)
        running: dict = {}
        try:
            while (queue and not broken) or running:
                while queue and not broken and len(running) < limit:
                    task = queue.popleft()
                    try:
                        running[pool.submit(execute_task, task)] = task
                    except BrokenProcessPool:
                        queue.appendleft(task)
                        broken = True
                if not running:
                    break
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in done:
                    task = running.pop(future)
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        queue.appendleft(task)  # run it again in the next pool
                        broken = True
                        continue
                    on_done(task, result)
        except BaseException:
            abandon(pool)
            raise
        pool.shutdown(wait=True, cancel_futures=True)
        if broken:
            restarts += 1
            if restarts > MAX_POOL_RESTARTS:
                raise RuntimeError(f"worker processes died {restarts} times; giving up")
            log(f"sweep: a worker process died; restarting the pool ({len(queue)} tasks left)")


def start_local_cluster(workers: int):
    """A Dask LocalCluster of `workers` single-threaded processes, on loopback only.

    Scheduler, nannies and workers bind 127.0.0.1; the scheduler's HTTP server (the
    dashboard, which needs bokeh) takes a free port on 127.0.0.1 instead of 8787.
    """
    import multiprocessing

    import dask
    from distributed import LocalCluster

    settings = {
        # Nannies export MALLOC_TRIM_THRESHOLD_=65536 to their workers by default, which
        # turns every large numpy temporary into an mmap/munmap pair: ~1.6x slower batches.
        "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    }
    if "forkserver" in multiprocessing.get_all_start_methods():
        settings["distributed.worker.multiprocessing-method"] = "forkserver"
    with dask.config.set(settings):
        if "forkserver" in settings.values():
            from distributed.utils import get_mp_context

            # workers fork from a server with distributed and composim imported (~1 s each)
            get_mp_context().set_forkserver_preload(["distributed", *WORKER_MODULES])
        return LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
            worker_dashboard_address=None,
        )


def _run_dask(tasks, executor: Executor, on_done) -> None:
    import uuid

    from distributed import Client, as_completed

    cluster = None
    try:
        if executor.scheduler is None:
            cluster = start_local_cluster(executor.workers)
            client = Client(cluster)
        else:
            try:
                client = Client(executor.scheduler, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise UsageError(
                    f"--scheduler: cannot connect to {executor.scheduler} ({exc})"
                ) from None
        try:
            slots = IN_FLIGHT_PER_WORKER * max(1, sum(client.nthreads().values()))
            token = uuid.uuid4().hex[:12]
            pending: dict[str, Task] = {}

            def submit(task: Task):
                key = f"composim-sweep-{token}-{task.task_id}"
                pending[key] = task
                return client.submit(execute_task, task, key=key, pure=False)

            # with_results: results are gathered in the background while on_done writes
            completed = as_completed(
                [submit(t) for t in itertools.islice(tasks, slots)], with_results=True
            )
            for future, result in completed:
                task = pending.pop(future.key)
                future.release()
                on_done(task, result)
                following = next(tasks, None)
                if following is not None:
                    completed.add(submit(following))
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()
