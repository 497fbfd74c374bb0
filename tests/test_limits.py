"""Bounded requests against a real uvicorn server over a real simulation thread.

Huge bodies are a 413 before they are read, slow (slowloris) and silent clients are dropped
within seconds, a WebSocket client that never reads is closed, and through all of it the 500 Hz
loop keeps its period.
"""

from __future__ import annotations

import contextlib
import gc
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import httpx
import pytest
import uvicorn
from runner_helpers import started

from app.runtime import SimulationRunner
from app.training.store import TrainingStore
from server.api import create_app
from server.browser import free_port
from server.imaging import ImagingService
from server.limits import (
    MAX_BODY_BYTES,
    REQUEST_TIMEOUT,
    WS_PING_INTERVAL,
    WS_PING_TIMEOUT,
    BodyLimitMiddleware,
    GuardedWebSocketProtocol,
    uvicorn_config,
)
from server.security import AccessPolicy

SESSION = {"X-Scanguide-Session": "limits-test"}
JSON = {**SESSION, "Content-Type": "application/json"}
PERIOD = 0.002  # s, the control period of every shipped exercise (500 Hz)
#: These tests catch a frozen loop (the bugs they guard against stalled it 0.5-3 s), not its
#: timing: speed is for `make bench` (`heavy_requests`: the worst cycle, measured in one run
#: beside an idle baseline). On this 2-core machine a cycle now and then ends tens of ms late
#: for reasons of its own (other processes, a page fault), so the bound is a freeze detector.
MARGIN = 0.25


@dataclass
class LiveServer:
    """A uvicorn server on a free loopback port, in a thread of this process."""

    runner: SimulationRunner
    server: uvicorn.Server
    port: int
    thread: threading.Thread = field(repr=False)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def connections(self) -> int:
        return len(self.server.server_state.connections)


@contextlib.contextmanager
def live_server(
    runner: SimulationRunner,
    imaging: ImagingService | None = None,
    store: TrainingStore | None = None,
    *,
    own_origin: bool = False,
) -> Iterator[LiveServer]:
    """Serve the real app over ``runner`` with the real uvicorn configuration (loopback only).

    ``own_origin``: trust browser requests from the server's own origin, its actual port (as
    `scanguide serve` does), for tests that drive it from a page.
    """
    port = free_port()
    access = AccessPolicy(ports=[port]) if own_origin else None
    app = create_app(runner, imaging=imaging, store=store, access=access)
    server = uvicorn.Server(uvicorn_config(app, host="127.0.0.1", port=port))
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    deadline = time.monotonic() + 10.0
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.01)
    try:
        yield LiveServer(runner, server, port, thread)
    finally:
        server.should_exit = True
        thread.join(10.0)


class CycleMonitor:
    """Watches every snapshot the simulation thread publishes; reports the worst gap.

    The gap between two published snapshots seen one after the other bounds the cycles between
    them from above (if a snapshot is missed, two cycles count as one), so it is conservative.

    Python's cyclic garbage collector is paused while it watches: a full collection of this
    process (pytest, FastAPI, MuJoCo: ~160k objects) holds the GIL 20-250 ms whenever it happens
    to fall (measured here, on 2 shared cores), which says nothing about the limits under test.
    """

    def __init__(self, runner: SimulationRunner) -> None:
        self.runner = runner
        self.samples: list[tuple[int, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="cycle-monitor", daemon=True)

    def _watch(self) -> None:
        def record(snapshot) -> bool:  # type: ignore[no-untyped-def]
            if not self.samples or snapshot.seq != self.samples[-1][0]:
                self.samples.append((snapshot.seq, snapshot.published))
            return self._stop.is_set()

        while not self._stop.is_set():
            with contextlib.suppress(TimeoutError):
                self.runner.wait_for(record, timeout=1.0)

    def __enter__(self) -> CycleMonitor:
        gc.collect()
        gc.disable()
        self.overruns0 = self.runner.latest.overruns
        self.cycles0 = self.runner.latest.cycles
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)
        gc.enable()
        self.overruns = self.runner.latest.overruns - self.overruns0
        self.cycles = self.runner.latest.cycles - self.cycles0

    @property
    def worst_gap(self) -> float:
        pairs = zip(self.samples, self.samples[1:], strict=False)
        return max((b[1] - a[1] for a, b in pairs), default=0.0)


#: Timed attempts: the machine is shared, so one attempt's worst gap can be another job's doing.
#: A stall caused by the request under test recurs every time; the best attempt must be in bound.
ATTEMPTS = 3


def best_of(attempt, label: str) -> float:  # type: ignore[no-untyped-def]
    """Run ``attempt() -> worst gap [s]`` until one is within one period plus the margin."""
    gaps = []
    for _ in range(ATTEMPTS):
        gaps.append(attempt())
        if gaps[-1] < PERIOD + MARGIN:
            break
    print(f"{label}: worst cycle gap per attempt {[round(g * 1e3, 2) for g in gaps]} ms")
    return min(gaps)


@pytest.fixture(scope="module")
def runner() -> Iterator[SimulationRunner]:
    with started("stratus_line") as runner:
        yield runner


@pytest.fixture(scope="module")
def live(runner: SimulationRunner) -> Iterator[LiveServer]:
    with live_server(runner) as server:
        yield server


def _connect(live: LiveServer) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", live.port), timeout=10.0)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def _head(method: str, path: str, live: LiveServer, extra: str = "") -> bytes:
    return (
        f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{live.port}\r\n"
        f"X-Scanguide-Session: limits-test\r\nContent-Type: application/json\r\n{extra}\r\n"
    ).encode()


def _read_response(sock: socket.socket) -> tuple[int, dict[str, str], bytes]:
    """Status, headers and body of one response (Content-Length framed)."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        assert chunk, f"connection closed before a response: {data!r}"
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines[1:])}
    length = int(headers.get("content-length", "0"))
    while len(body) < length:
        chunk = sock.recv(65536)
        if not chunk:
            break
        body += chunk
    return status, headers, body[:length]


def _closed_by_server(sock: socket.socket, timeout: float) -> float | None:
    """Seconds until the server closes the connection (EOF or reset), or None."""
    t0 = time.monotonic()
    sock.settimeout(0.2)
    while time.monotonic() - t0 < timeout:
        try:
            if sock.recv(65536) == b"":
                return time.monotonic() - t0
        except TimeoutError:
            continue
        except OSError:  # reset
            return time.monotonic() - t0
    return None


def test_uvicorn_config_uses_the_guarded_protocols() -> None:
    config = uvicorn_config(object(), "127.0.0.1", 1)
    assert config.ws_ping_interval == WS_PING_INTERVAL and config.ws_ping_timeout == WS_PING_TIMEOUT
    assert config.ws is GuardedWebSocketProtocol
    assert config.limit_concurrency is not None and config.h11_max_incomplete_event_size
    assert config.log_level == "warning"


def test_body_limit_rejects_bad_sizes() -> None:
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="max_bytes"):
            BodyLimitMiddleware(lambda *a: None, max_bytes=bad)  # type: ignore[arg-type]


def test_body_under_the_limit_is_served(live: LiveServer) -> None:
    body = json.dumps({"paused": False, "pad": " " * 1000})
    response = httpx.post(f"{live.url}/api/pause", content=body, headers=JSON)
    # Through to the app (an unknown key is a 422 there), not stopped by the limit.
    assert response.status_code == 422 and "pad" in response.text
    assert httpx.post(f"{live.url}/api/pause", json={"paused": False}, headers=SESSION).is_success


@pytest.mark.parametrize("megabytes", [10, 50])
def test_declared_huge_body_is_413_before_it_is_read(live: LiveServer, megabytes: int) -> None:
    size = megabytes * 1024 * 1024
    with _connect(live) as sock:
        t0 = time.monotonic()
        sock.sendall(
            _head("PATCH", "/api/fixtures/lateral_line", live, f"Content-Length: {size}\r\n")
        )
        sock.sendall(b'{"params": {"eps": [' + b"1," * 1000)  # a little of it, never the rest
        status, headers, body = _read_response(sock)
        elapsed = time.monotonic() - t0
    assert status == 413 and headers.get("connection") == "close"
    assert str(MAX_BODY_BYTES) in json.loads(body)["detail"]
    assert elapsed < 0.5


#: A client in a process of its own (its GIL and its copies of the body are not ours to count):
#: sends a body of argv[2] MB to argv[1] and prints the status (or "closed") and the seconds.
_SENDER = r"""
import sys, time, httpx
url, megabytes = sys.argv[1], int(sys.argv[2])
payload = b'{"params": {"points": [' + b"[0.1, 0.2, 0.3], " * (megabytes * 1024 * 1024 // 17)
headers = {"X-Scanguide-Session": "limits-test", "Content-Type": "application/json"}
print("ready", flush=True)
sys.stdin.readline()
t0 = time.monotonic()
try:
    status = httpx.patch(url, content=payload, headers=headers, timeout=30.0).status_code
except httpx.TransportError:
    status = "closed"
print(status, time.monotonic() - t0, flush=True)
"""


@pytest.mark.parametrize("megabytes", [10, 50])
def test_huge_body_sent_in_full_is_413_and_the_loop_keeps_its_period(
    live: LiveServer, megabytes: int
) -> None:
    def attempt() -> float:
        sender = subprocess.Popen(
            [
                sys.executable,
                "-c",
                _SENDER,
                f"{live.url}/api/fixtures/lateral_line",
                str(megabytes),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert sender.stdin is not None and sender.stdout is not None
        try:
            assert sender.stdout.readline().strip() == "ready"
            with CycleMonitor(live.runner) as monitor:
                time.sleep(0.1)
                sender.stdin.write("go\n")
                sender.stdin.flush()
                status, elapsed = sender.stdout.readline().split()
                time.sleep(0.1)
        finally:
            sender.kill()
            sender.wait()
        print(
            f"\n{megabytes} MB body: {status} in {float(elapsed) * 1e3:.0f} ms; worst cycle gap "
            f"{monitor.worst_gap * 1e3:.2f} ms, overruns {monitor.overruns}/{monitor.cycles}"
        )
        assert status in ("413", "closed")
        assert float(elapsed) < 5.0
        return monitor.worst_gap

    assert best_of(attempt, f"{megabytes} MB") < PERIOD + MARGIN
    assert httpx.get(f"{live.url}/api/state").status_code == 200


def test_chunked_body_is_counted_and_stopped_at_the_limit(live: LiveServer) -> None:
    with _connect(live) as sock:
        sock.sendall(
            _head("PATCH", "/api/fixtures/lateral_line", live, "Transfer-Encoding: chunked\r\n")
        )
        chunk = b"x" * 16384
        sent = 0
        status = None
        sock.settimeout(0.05)
        with contextlib.suppress(OSError):
            while sent <= 4 * MAX_BODY_BYTES:
                sock.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                sent += len(chunk)
                try:
                    if sock.recv(1, socket.MSG_PEEK):
                        break
                except TimeoutError:
                    continue
        sock.settimeout(5.0)
        status, headers, body = _read_response(sock)
    assert status == 413
    assert str(MAX_BODY_BYTES) in json.loads(body)["detail"]
    assert MAX_BODY_BYTES < sent <= MAX_BODY_BYTES + 4 * 16384  # stopped soon after the limit


def test_slowloris_is_dropped_and_others_are_served(live: LiveServer) -> None:
    def attempt() -> float:
        sockets: list[socket.socket] = []
        try:
            with CycleMonitor(live.runner) as monitor:
                for i in range(50):
                    sock = _connect(live)
                    if i % 2:  # half-sent headers
                        sock.sendall(
                            f"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1:{live.port}\r\nX-".encode()
                        )
                    else:  # complete headers, half-sent body
                        sock.sendall(
                            _head("POST", "/api/pause", live, "Content-Length: 100\r\n")
                            + b'{"paused": '
                        )
                    sockets.append(sock)
                t0 = time.monotonic()
                with httpx.Client(base_url=live.url) as client:
                    response = client.get("/api/state", timeout=5.0)
                served = time.monotonic() - t0
                times = [_closed_by_server(s, REQUEST_TIMEOUT + 5.0) for s in sockets]
                dropped = time.monotonic() - t0
        finally:
            for sock in sockets:
                sock.close()
        print(
            f"\nslowloris x50: normal request in {served * 1e3:.0f} ms, all dropped after "
            f"{dropped:.2f} s; worst cycle gap {monitor.worst_gap * 1e3:.2f} ms"
        )
        assert response.status_code == 200 and served < 1.0
        assert all(t is not None for t in times)
        assert dropped < REQUEST_TIMEOUT + 2.0
        assert live.runner.latest.paused is False  # no half-sent pause was applied
        return monitor.worst_gap

    assert best_of(attempt, "slowloris") < PERIOD + MARGIN


def test_silent_connection_gets_408_and_is_closed(live: LiveServer) -> None:
    with _connect(live) as sock:
        t0 = time.monotonic()
        status, _, _ = _read_response(sock)
        assert status == 408
        assert _closed_by_server(sock, 3.0) is not None
        assert REQUEST_TIMEOUT - 0.5 < time.monotonic() - t0 < REQUEST_TIMEOUT + 2.0


def test_keep_alive_connection_serves_requests_in_a_row(live: LiveServer) -> None:
    # The request deadline is per request: a client that keeps talking is not cut off.
    with httpx.Client(base_url=live.url, headers=SESSION) as client:
        t0 = time.monotonic()
        while time.monotonic() - t0 < REQUEST_TIMEOUT + 1.0:
            assert client.get("/api/health").status_code == 200
            time.sleep(0.5)


def _stream_protocols(live: LiveServer) -> set[GuardedWebSocketProtocol]:
    return {
        p
        for p in list(live.server.server_state.connections)
        if isinstance(p, GuardedWebSocketProtocol)
    }


def test_stream_client_that_never_reads_is_closed_and_the_loop_keeps_its_rate(
    live: LiveServer,
) -> None:
    def attempt() -> float:
        before = _stream_protocols(live)
        sock = _connect(live)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # fill up quickly, then stall
        sock.sendall(
            (
                f"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1:{live.port}\r\n"
                "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        assert b" 101 " in sock.recv(200)
        try:
            t0 = time.monotonic()
            (stream,) = _stream_protocols(live) - before
            most_buffered = 0
            with CycleMonitor(live.runner) as monitor:
                while stream in live.server.server_state.connections and time.monotonic() - t0 < 20:
                    if stream.transport is not None:
                        size = stream.transport.get_write_buffer_size()
                        most_buffered = max(most_buffered, size)
                    time.sleep(0.05)
                closed = time.monotonic() - t0
            rate = monitor.cycles / closed
        finally:
            sock.close()
        print(
            f"\nnever-reading stream client closed after {closed:.2f} s (server buffer at most "
            f"{most_buffered} B); loop {rate:.0f} Hz, worst gap {monitor.worst_gap * 1e3:.2f} ms"
        )
        assert closed < WS_PING_INTERVAL + WS_PING_TIMEOUT + 2.0
        assert most_buffered < 256 * 1024  # no pile-up: bounded by the transport's high-water mark
        assert rate > 0.8 / PERIOD
        return monitor.worst_gap

    assert best_of(attempt, "stream") < PERIOD + MARGIN
