"""Where a sweep's tasks run: in this process, in worker processes, or on a Dask cluster.

Every executor calls `on_done` in the driver as each task finishes, with at most
IN_FLIGHT_PER_WORKER tasks per worker submitted ahead, so the driver's memory stays bounded
whatever the sweep's size.
"""

from __future__ import annotations

import contextlib
import itertools
import os
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from sim.errors import UsageError
from sim.experiments.registry import sweepable
from sim.parallel.pool import abandon, end_descendants, process_pool, start_helpers
from sim.parallel.tasks import Task, TaskResult, execute_task, trial_conditions

IN_FLIGHT_PER_WORKER = 2  # tasks submitted ahead per worker (bounds driver memory)


MAX_POOL_RESTARTS = 3  # worker-process deaths survived by the processes executor


# Preloaded by the forkserver, so that each worker starts with them imported: the tasks and
# every experiment that sweeps may run.
WORKER_PRELOAD = ("sim.parallel.tasks", *(e.module for e in sweepable().values()))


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
    client=None,
) -> None:
    """Run `tasks` on `executor`, calling `on_done` in this process as each one finishes.

    At most IN_FLIGHT_PER_WORKER tasks per worker are submitted ahead, so the results held
    here stay bounded whatever the sweep's size.

    Args:
        client: For `--scheduler`, the Client of `connect_scheduler` (the caller closes it).
    """
    tasks = list(tasks)
    compiled = compiled_pays(tasks, 1 if executor.kind == "serial" else executor.workers)
    if executor.kind == "serial":
        for task in tasks:
            on_done(task, execute_task(task, compiled))
    elif executor.kind == "processes":
        _run_processes(tasks, executor.workers, on_done, log, compiled)
    elif executor.kind == "dask":
        _run_dask(iter(tasks), executor, on_done, client, compiled)
    else:
        raise ValueError(f"unknown executor '{executor.kind}'")


def compiled_pays(tasks: list[Task], workers: int) -> bool:
    """Whether each of `workers` processes runs enough closed-loop trial-conditions of
    `tasks` for loading the compiled kernel to pay (a task alone is usually too small)."""
    from sim.engines.compiled import COMPILE_WORTH

    return sum(map(trial_conditions, tasks)) >= COMPILE_WORTH * max(1, workers)


def _mp_context():
    import multiprocessing

    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        # workers fork from a server that has numpy, scipy and composim imported already
        ctx.set_forkserver_preload(list(WORKER_PRELOAD))
        return ctx
    return multiprocessing.get_context("spawn")


def _run_processes(tasks: list[Task], workers: int, on_done, log, compiled: bool) -> None:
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
                        running[pool.submit(execute_task, task, compiled)] = task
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


SCHEDULER_TIMEOUT_S = 10.0  # [s] to reach a --scheduler and hear its handshake
PICKLE_PROTOCOL = 5  # pickle.HIGHEST_PROTOCOL since Python 3.8, as distributed's handshake says
HANDSHAKE_MAX_BYTES = 1 << 16  # [B] a scheduler's handshake has some 70; more is refused unread
CLOSED_AT_ONCE = "it closed the connection without answering"
ABANDON_WAIT_S = 0.5  # [s] at most for the local cluster's event loop to stop


def cluster_settings() -> dict:
    """The Dask settings of composim's local cluster, in force while it runs (a worker it
    restarts starts as the first ones did)."""
    import multiprocessing

    settings = {
        # Nannies export MALLOC_TRIM_THRESHOLD_=65536 to their workers by default, which
        # turns every large numpy temporary into an mmap/munmap pair: ~1.6x slower batches.
        "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
        "distributed.scheduler.http.routes": [],
        "distributed.worker.http.routes": [],
    }
    if "forkserver" in multiprocessing.get_all_start_methods():
        settings["distributed.worker.multiprocessing-method"] = "forkserver"
    return settings


def start_local_cluster(workers: int, *, secure: bool = True):
    """A Dask LocalCluster of `workers` single-threaded processes, on loopback only.

    Scheduler, nannies and workers bind 127.0.0.1. With `secure` (composim's own cluster)
    they speak TLS with mutual authentication under a self-signed certificate made for this
    cluster, held in memory and handed to the workers only: another user of the machine can
    reach the ports but cannot submit work. The HTTP servers serve no routes (no dashboard,
    no metrics), on a free port instead of 8787.
    """
    import dask
    from distributed import LocalCluster

    settings = cluster_settings()
    security = {}
    if secure:
        from distributed.security import Security

        security = {"security": Security.temporary(), "protocol": "tls://"}
    with dask.config.set(settings):
        if "forkserver" in settings.values():
            from distributed.utils import get_mp_context

            # workers fork from a server with distributed and composim imported (~1 s each)
            context = get_mp_context()
            context.set_forkserver_preload(["distributed", *WORKER_PRELOAD])
            start_helpers(context)
        return LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
            worker_dashboard_address=None,
            **security,
        )


def connect_scheduler(address: str):
    """A Dask Client of the scheduler at `address`, reached within SCHEDULER_TIMEOUT_S.

    A refused connection is reported at once (distributed would retry it until its
    timeout), and a listener that never answers when the bound expires. One deadline covers
    every step. The peer's handshake is read by composim first, not by distributed, whose
    reader allocates whatever length the first 8 bytes announce (2**60 bytes from a peer
    that is not Dask) and unpickles what the handshake holds: here at most
    HANDSHAKE_MAX_BYTES are read, as msgpack data only, and a peer that is not a Dask
    scheduler (a web server, a TLS port, one that closes at once or sends garbage) is named
    as such.

    Raises:
        UsageError: one line naming the address and why it cannot be reached.
    """
    import socket
    import ssl
    import time

    from distributed import Client

    scheme, _, location = address.partition("://")
    host, _, port = location.rpartition(":")
    host = host.strip("[]")
    deadline = time.monotonic() + SCHEDULER_TIMEOUT_S

    def left() -> float:
        return max(deadline - time.monotonic(), 0.01)

    def refuse(why: str):
        raise UsageError(f"--scheduler: cannot connect to {address} ({why})") from None

    silent = f"no Dask scheduler answered within {SCHEDULER_TIMEOUT_S:g} s"

    context = None
    if scheme == "tls":
        from distributed.security import Security

        context = Security().get_connection_args("client")["ssl_context"]
        if context is None:
            refuse(
                "a tls:// address needs distributed's TLS settings: distributed.comm.tls."
                "ca-file, distributed.comm.tls.client.cert and distributed.comm.tls.client.key"
            )
    try:
        with socket.create_connection((host, int(port)), left()) as raw:
            raw.settimeout(left())
            sock = context.wrap_socket(raw, server_hostname=host) if context else raw
            with sock:
                problem = _handshake_problem(sock, deadline)
    except TimeoutError:
        refuse(silent)
    except ssl.SSLError as exc:
        refuse(f"TLS: {getattr(exc, 'verify_message', None) or exc.reason or exc}")
    except ConnectionResetError:  # accepted, then reset before a word (however it raced)
        problem = CLOSED_AT_ONCE
    except OSError as exc:
        refuse(exc.strerror or str(exc) or type(exc).__name__)
    if problem == CLOSED_AT_ONCE and scheme == "tcp":
        problem += "; a TLS scheduler's address is tls://HOST:PORT"
    if problem is not None:
        raise UsageError(f"--scheduler: {address} is not a Dask scheduler ({problem})")
    try:  # it shook hands as a scheduler does: distributed's own connection from here on
        return Client(address, timeout=left())
    except TimeoutError:
        refuse(silent)
    except OSError as exc:
        refuse(exc.strerror or str(exc) or type(exc).__name__)
    except Exception as exc:  # what distributed raised while connecting, on one line
        refuse(f"after its handshake: {type(exc).__name__}: {exc}")


def _handshake_problem(sock, deadline: float) -> str | None:
    """Send distributed's client handshake on `sock` and read the peer's: None if it is a
    Dask scheduler's, else why not.

    A message of distributed's TCP protocol is its length (8 bytes), the number of its
    frames and their lengths (8 bytes each), then the frames; a handshake is one frame, a
    msgpack map with "compression" and "pickle-protocol". At most 8 + HANDSHAKE_MAX_BYTES
    bytes are read, each read bounded by `deadline`, and decoded as msgpack data only.

    Raises:
        TimeoutError: nothing arrived before `deadline`.
    """
    import struct
    import sys
    import time

    import msgpack

    ours = msgpack.packb(
        {
            "compression": None,
            "python": tuple(sys.version_info)[:3],
            "pickle-protocol": PICKLE_PROTOCOL,
        }
    )
    received = bytearray()

    def fill(n: int, until: Callable[[], object] = lambda: False) -> bool:
        """Read until `received` holds `n` bytes or `until()`; False if the peer closed."""
        while len(received) < n and not until():
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError
            sock.settimeout(left)
            try:
                chunk = sock.recv(min(n - len(received), 1 << 16))
            except ConnectionError:  # reset: closed, for what it says
                return False
            if not chunk:
                return False
            received.extend(chunk)
        return True

    def foreign() -> str | None:
        """The protocol that the peer's first bytes are of, if they are HTTP's or TLS's."""
        if received.startswith(b"HTTP/"):
            return "it answered in HTTP: a scheduler's own port is not its dashboard's"
        record, version, length = received[:1], received[1:3], received[3:5]
        tls = record in (b"\x15", b"\x16") and version in (b"\x03\x01", b"\x03\x02", b"\x03\x03")
        if tls and any(length):
            return "it answered in TLS: a TLS scheduler's address is tls://HOST:PORT"
        return None

    garbled = "it answered with data that is not Dask's protocol"

    def alien() -> str | None:
        """Why the bytes received so far cannot begin a handshake, as soon as they show
        it: its length, below 2**24, has 0 in its 5 high bytes (native order, as Dask's)."""
        high = received[3:8] if sys.byteorder == "little" else received[:5]
        return foreign() or (garbled if any(high) else None)

    try:
        with contextlib.suppress(ConnectionError):  # if closed, what it sent is still read
            sock.sendall(struct.pack("QQQ", 16 + len(ours), 1, len(ours)) + ours)
        if not fill(8, until=alien):
            if not received:
                return CLOSED_AT_ONCE
            return alien() or "it closed the connection in mid-answer"
        if foreign() or len(received) < 8:
            return alien()
        (size,) = struct.unpack_from("Q", received)
        if not 16 <= size <= HANDSHAKE_MAX_BYTES:
            return f"{garbled}: it announced a message of {size} bytes"
        if not fill(8 + size):
            return "it closed the connection in mid-answer"
    except TimeoutError:
        if not received:
            raise
        return foreign() or f"its answer was not complete within {SCHEDULER_TIMEOUT_S:g} s"
    frames, length = struct.unpack_from("QQ", received, 8)  # a handshake is one frame
    if frames != 1 or length != size - 16:
        return garbled
    try:
        info = msgpack.unpackb(received[24:], use_list=False, strict_map_key=False)
    except Exception:  # any failure to decode is the peer's
        return garbled
    if not isinstance(info, dict) or not {"compression", "pickle-protocol"} <= info.keys():
        return garbled
    return None


def abandon_dask() -> None:
    """End composim's Dask local cluster now, without its orderly close (after Ctrl-C or
    SIGTERM: the close takes seconds and logs the tasks it cancels).

    Its nannies are marked closing (so that none starts its worker again), its processes
    are ended, its event loop is stopped and briefly waited for (a worker being started in
    its threads meanwhile is ended with the rest), and the cluster is marked so that
    distributed's exit handler does not close it again.
    """
    from distributed.core import Status
    from distributed.deploy.spec import SpecCluster

    clusters = list(SpecCluster._instances)
    for cluster in clusters:
        cluster.shutdown_on_close = False  # read by distributed's atexit close_clusters
        for nanny in list(getattr(cluster, "workers", {}).values()):
            nanny.status = Status.closing  # read by Nanny._on_worker_exit before a restart
    end_descendants()
    for cluster in clusters:
        thread = getattr(getattr(cluster, "_loop_runner", None), "_loop_thread", None)
        loop = getattr(getattr(cluster, "loop", None), "asyncio_loop", None)
        if loop is not None and thread is not None and thread.is_alive():
            loop.call_soon_threadsafe(loop.stop)
            thread.join(timeout=ABANDON_WAIT_S)
    end_descendants()


def _run_dask(tasks, executor: Executor, on_done, client, compiled: bool) -> None:
    import dask

    if client is not None or executor.scheduler is not None:
        _dask_tasks(tasks, executor, on_done, client, compiled)
        return
    with dask.config.set(cluster_settings()):
        _dask_tasks(tasks, executor, on_done, None, compiled)


def _dask_tasks(tasks, executor: Executor, on_done, client, compiled: bool) -> None:
    import uuid

    from distributed import Client, as_completed

    cluster = None
    own_client = client is None
    try:
        if client is None and executor.scheduler is not None:
            client = connect_scheduler(executor.scheduler)
        elif client is None:
            cluster = start_local_cluster(executor.workers)
            client = Client(cluster)
        slots = IN_FLIGHT_PER_WORKER * max(1, sum(client.nthreads().values()))
        token = uuid.uuid4().hex[:12]
        pending: dict[str, Task] = {}

        def submit(task: Task):
            key = f"composim-sweep-{token}-{task.task_id}"
            pending[key] = task
            return client.submit(execute_task, task, compiled, key=key, pure=False)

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
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM
        if executor.scheduler is None:
            abandon_dask()
        raise
    except BaseException:
        _close(client if own_client else None, cluster)
        raise
    _close(client if own_client else None, cluster)


def _close(client, cluster) -> None:
    if client is not None:
        client.close()
    if cluster is not None:
        cluster.close()
