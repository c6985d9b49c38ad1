"""Hostile peers at `sweep --scheduler`: whatever listens there, one line and exit 2.

A peer that is not a Dask scheduler (garbage of any size, an HTTP server, silence, a close
at once or a reset, a length prefix of 2**60 bytes, a TLS alert, an answer a byte at a
time) is refused with one line `composim: error: --scheduler: ...` that names the address
and what went wrong, within the bound, with no traceback and nothing written, and without
composim allocating what the peer announces. A real scheduler, over TCP or TLS, is still
reached.

Every peer here is a thread with a socket bound to 127.0.0.1 on a port the OS picks; each
stops by itself after a few seconds at most.
"""

from __future__ import annotations

import contextlib
import http.server
import random
import socket
import struct
import subprocess
import sys
import threading
import time
import tracemalloc
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack
import pytest

import sim.parallel.executors as executors

SWEEP = """\
experiment = "closedloop"

[params]
trials = 2000
seed = 7

[grid]
rho = [-0.9, 0.9]
interface = ["independence", "oracle"]
"""

HOLD_S = 4.0  # [s] at most that a peer keeps a connection or runs
SILENT_BOUND_S = 1.5  # [s] SCHEDULER_TIMEOUT_S in the tests of peers that do not answer
QUICK_S = 4.0  # [s] within which a peer that answers at once is refused (2 loaded cores)

# a Dask handshake as a scheduler sends it: length, frame count, frame length, msgpack map
HANDSHAKE = msgpack.packb({"compression": None, "python": (3, 11, 7), "pickle-protocol": 5})


def dask_message(payload: bytes) -> bytes:
    return struct.pack("QQQ", 16 + len(payload), 1, len(payload)) + payload


def hold(conn: socket.socket, stop: threading.Event) -> None:
    """Keep `conn` open, reading what comes, until the client closes it, `stop` or HOLD_S."""
    deadline = time.monotonic() + HOLD_S
    conn.settimeout(0.1)
    while not stop.is_set() and time.monotonic() < deadline:
        try:
            if not conn.recv(4096):
                return
        except TimeoutError:
            continue


def sends(data: bytes, *, first_read: bool = False, close: bool = False) -> Callable:
    """A peer that sends `data` (after the client's first bytes with `first_read`), then
    holds the connection (or closes it, with `close`)."""

    def behave(conn, stop):
        if first_read:
            conn.settimeout(HOLD_S)
            conn.recv(4096)
        conn.sendall(data)
        if not close:
            hold(conn, stop)

    return behave


def trickles(data: bytes, every: float) -> Callable:
    """A peer that sends `data` a byte every `every` seconds."""

    def behave(conn, stop):
        for i in range(len(data)):
            if stop.wait(every):
                return
            conn.sendall(data[i : i + 1])
        hold(conn, stop)

    return behave


def closes(conn, stop) -> None:
    """A peer that closes at once (the `with` in `peer` closes it)."""


def resets(conn, stop) -> None:
    """A peer that resets the connection at once (SO_LINGER 0: RST, not FIN)."""
    conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))


def http_answer(conn, stop) -> None:
    """What most web servers answer to bytes that are not a request."""
    conn.settimeout(HOLD_S)
    conn.recv(4096)
    conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")


PEERS = {
    "ff-64": sends(b"\xff" * 64),
    "ff-1-and-close": sends(b"\xff", close=True),
    "ff-4": sends(b"\xff" * 4),  # a length's high bytes are 0: known from the 4th byte
    "ff-7": sends(b"\xff" * 7),
    "ff-9": sends(b"\xff" * 9),
    "random-100": sends(random.Random(1).randbytes(100)),
    "random-70000": sends(random.Random(2).randbytes(70_000)),
    "zeros-64": sends(b"\0" * 64),
    "http-answer": http_answer,
    "http-at-once": sends(b"HTTP/1.0 200 OK\r\nContent-Type: text/html\r\n\r\n<html></html>"),
    "tls-alert": sends(b"\x15\x03\x03\x00\x02\x02\x28", first_read=True),
    "tls-server-hello": sends(b"\x16\x03\x03\x00\x31\x02\x00\x00\x2d\x03\x03" + b"\0" * 32),
    "closes-at-once": closes,
    "resets-at-once": resets,
    "prefix-2**60": sends(struct.pack("Q", 2**60)),
    "prefix-2**31": sends(struct.pack("Q", 2**31)),
    "prefix-2**64-1": sends(struct.pack("Q", 2**64 - 1)),
    "prefix-then-close": sends(struct.pack("Q", 58) + b"\x01", close=True),
    "handshake-then-close": sends(dask_message(HANDSHAKE)[:-1], close=True),
    "not-msgpack": sends(dask_message(b"\xc1" * 42)),  # 0xc1: never used by msgpack
    "msgpack-list": sends(dask_message(msgpack.packb([1, 2, 3]))),
    "map-without-keys": sends(dask_message(msgpack.packb({"op": "x"}))),
    "two-frames": sends(struct.pack("QQQQ", 24 + 2, 2, 1, 1) + b"\x80\x80"),
    "frame-lengths-lie": sends(struct.pack("QQQ", 16 + 4, 1, 2**62) + b"\x80\x80\x80\x80"),
}


@contextlib.contextmanager
def peer(behave: Callable, accept_s: float = HOLD_S) -> Iterator[str]:
    """A listener on 127.0.0.1 that treats each connection with `behave(conn, stop)`:
    yields its address tcp://127.0.0.1:PORT; stops when the block ends, or `accept_s`
    after it started, whichever is first."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    listener.settimeout(0.05)
    stop = threading.Event()
    handlers: list[threading.Thread] = []

    def handle(conn):
        with conn, contextlib.suppress(OSError):
            conn.settimeout(HOLD_S)
            behave(conn, stop)

    def serve():
        deadline = time.monotonic() + accept_s
        while not stop.is_set() and time.monotonic() < deadline:
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            handler = threading.Thread(target=handle, args=(conn,), daemon=True)
            handler.start()
            handlers.append(handler)

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    try:
        yield f"tcp://127.0.0.1:{listener.getsockname()[1]}"
    finally:
        stop.set()
        server.join(HOLD_S)
        for handler in handlers:
            handler.join(HOLD_S)
        listener.close()


@pytest.fixture
def sweep_file(tmp_path, monkeypatch) -> Path:
    """The sweep file, alone in the working directory (so that anything written shows)."""
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "s.toml"
    path.write_text(SWEEP)
    return path


def refuse(address: str, sweep_file: Path, cli_here) -> tuple[str, float]:
    """Run the sweep against `address` in this process: its one error line and seconds."""
    out = sweep_file.parent / "out"
    t0 = time.perf_counter()
    status, stdout, err = cli_here(
        "sweep", sweep_file, "--out", out, "--executor", "dask", "--scheduler", address
    )
    seconds = time.perf_counter() - t0
    assert status == 2, err
    assert err.startswith("composim: error: --scheduler: ") and err.count("\n") == 1, err
    assert address in err and "Traceback" not in err and "out of memory" not in err, err
    assert stdout == ""
    assert sorted(p.name for p in sweep_file.parent.iterdir()) == ["s.toml"], "wrote"
    return err, seconds


@pytest.mark.parametrize("name", list(PEERS))
def test_a_peer_that_is_not_a_scheduler_is_one_line_at_once(name, sweep_file, cli_here):
    with peer(PEERS[name]) as address:
        err, seconds = refuse(address, sweep_file, cli_here)
    assert seconds < QUICK_S, f"{seconds:.1f} s to refuse: {err}"
    assert f"--scheduler: {address} is not a Dask scheduler (" in err, err
    if name.startswith("http"):
        assert "it answered in HTTP" in err, err
    elif name.startswith("tls"):
        assert "it answered in TLS" in err and "tls://HOST:PORT" in err, err
    elif name.endswith("at-once"):
        assert "it closed the connection without answering" in err, err


@pytest.mark.parametrize("claim", [2**60, 2**31])
def test_a_huge_length_prefix_is_not_allocated(claim, sweep_file, cli_here):
    """A peer announcing a message of 2**60 (or 2**31) bytes: refused from the 8 bytes,
    nothing of that size allocated (distributed's reader would ask numpy for all of it)."""
    import distributed  # noqa: F401 - imported before memory is traced

    with peer(sends(struct.pack("Q", claim))) as address:
        tracemalloc.start()
        try:
            err, seconds = refuse(address, sweep_file, cli_here)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    assert f"it announced a message of {claim} bytes" in err, err
    assert peak < 64 * 2**20, f"{peak / 2**20:.0f} MiB allocated"
    assert seconds < QUICK_S, f"{seconds:.1f} s to refuse"


SLOW_PEERS = {
    "silent": (lambda conn, stop: hold(conn, stop), "no Dask scheduler answered within 1.5 s"),
    "trickles-a-handshake": (
        trickles(dask_message(HANDSHAKE), every=0.2),
        "its answer was not complete within 1.5 s",
    ),
    "sends-one-byte": (sends(b"\x3a"), "its answer was not complete within 1.5 s"),
}


@pytest.mark.parametrize("name", list(SLOW_PEERS))
def test_a_peer_that_does_not_answer_in_time_is_refused_within_the_bound(
    name, sweep_file, cli_here, monkeypatch
):
    behave, said = SLOW_PEERS[name]
    monkeypatch.setattr(executors, "SCHEDULER_TIMEOUT_S", SILENT_BOUND_S)
    with peer(behave) as address:
        err, seconds = refuse(address, sweep_file, cli_here)
    assert said in err, err
    assert SILENT_BOUND_S - 0.1 < seconds < SILENT_BOUND_S + 3.0, f"{seconds:.1f} s: {err}"


def test_garbage_a_byte_at_a_time_is_refused_as_soon_as_it_shows(sweep_file, cli_here, monkeypatch):
    """0xff every 0.2 s: not a length of Dask's from its 4th byte on, well before the bound."""
    monkeypatch.setattr(executors, "SCHEDULER_TIMEOUT_S", 5.0)
    with peer(trickles(b"\xff" * 64, every=0.2)) as address:
        err, seconds = refuse(address, sweep_file, cli_here)
    assert "it answered with data that is not Dask's protocol" in err, err
    assert 0.5 < seconds < 3.0, f"{seconds:.1f} s: {err}"


def test_a_web_server_is_refused_within_the_bound(sweep_file, cli_here, monkeypatch):
    """A real `http.server`: refused when it answers our bytes (400) or, if it waits for
    the end of a request line, when the bound expires."""

    class Quiet(http.server.BaseHTTPRequestHandler):
        timeout = HOLD_S

        def log_message(self, *args):
            pass

    monkeypatch.setattr(executors, "SCHEDULER_TIMEOUT_S", SILENT_BOUND_S)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05})
    thread.start()
    try:
        address = f"tcp://127.0.0.1:{server.server_address[1]}"
        err, seconds = refuse(address, sweep_file, cli_here)
    finally:
        server.shutdown()
        thread.join(HOLD_S)
        server.server_close()
    assert "it answered in HTTP" in err or "answered within 1.5 s" in err, err
    assert seconds < SILENT_BOUND_S + 3.0, f"{seconds:.1f} s to refuse"


def test_tls_without_distributed_tls_settings_is_one_line(sweep_file, cli_here):
    import dask

    keys = ("ca-file", "client.cert", "client.key")
    with dask.config.set({f"distributed.comm.tls.{k}": None for k in keys}), peer(closes) as a:
        address = a.replace("tcp://", "tls://")
        err, _ = refuse(address, sweep_file, cli_here)
    assert "a tls:// address needs distributed's TLS settings" in err, err


def test_tls_to_a_peer_that_is_not_tls_is_one_line(sweep_file, cli_here):
    import dask
    from distributed.security import Security

    security = Security.temporary()
    settings = {
        "distributed.comm.tls.ca-file": security.tls_ca_file,
        "distributed.comm.tls.client.cert": security.tls_client_cert,
        "distributed.comm.tls.client.key": security.tls_client_key,
    }
    with dask.config.set(settings), peer(sends(b"\xff" * 64)) as address:
        address = address.replace("tcp://", "tls://")
        err, seconds = refuse(address, sweep_file, cli_here)
    assert f"--scheduler: cannot connect to {address} (TLS: " in err, err
    assert seconds < QUICK_S


def test_the_garbage_peer_in_a_real_process(sweep_file):
    """The reported case, as a user runs it: 64 bytes of 0xff, one line and exit 2. The
    peer keeps accepting while the command starts (its imports take seconds on a loaded
    machine), and stops when the command has ended."""
    with peer(sends(b"\xff" * 64), accept_s=60.0) as address:
        proc = subprocess.run(
            [sys.executable, "-m", "sim.cli", "sweep", str(sweep_file), "--out", "out",
             "--executor", "dask", "--scheduler", address],
            capture_output=True, text=True, timeout=60, cwd=sweep_file.parent,
        )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.startswith(f"composim: error: --scheduler: {address} is not a Dask")
    assert sorted(p.name for p in sweep_file.parent.iterdir()) == ["s.toml"]


@contextlib.contextmanager
def real_scheduler(**options) -> Iterator[str]:
    """A distributed Scheduler (no workers) on 127.0.0.1, in a thread of its own."""
    import asyncio

    from distributed import Scheduler

    ready, box = threading.Event(), {}

    async def run():
        async with Scheduler(
            host="127.0.0.1", port=0, dashboard=False, dashboard_address="127.0.0.1:0", **options
        ) as s:
            box["address"], box["stop"] = s.address, asyncio.Event()
            box["loop"] = asyncio.get_running_loop()
            ready.set()
            await asyncio.wait_for(box["stop"].wait(), 60)

    thread = threading.Thread(target=asyncio.run, args=(run(),), daemon=True)
    thread.start()
    assert ready.wait(30), "the scheduler did not start"
    try:
        yield box["address"]
    finally:
        box["loop"].call_soon_threadsafe(box["stop"].set)
        thread.join(30)


@pytest.mark.dask
@pytest.mark.parametrize("tls", [False, True], ids=["tcp", "tls"])
def test_a_real_scheduler_is_still_reached(tls):
    """The handshake read by composim is the one a scheduler sends, over TCP and TLS."""
    import dask
    from distributed.security import Security

    options, settings = {}, {}
    if tls:
        security = Security.temporary()
        options = {"security": security, "protocol": "tls://"}
        settings = {
            "distributed.comm.tls.ca-file": security.tls_ca_file,
            "distributed.comm.tls.client.cert": security.tls_client_cert,
            "distributed.comm.tls.client.key": security.tls_client_key,
        }
    with dask.config.set(settings), real_scheduler(**options) as address:
        client = executors.connect_scheduler(address)
        try:
            assert client.scheduler_info()["address"] == address
        finally:
            client.close()
