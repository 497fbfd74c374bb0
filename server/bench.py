"""Server benchmarks (in `make bench`): handle-to-state latency, real time with a browser open."""

from __future__ import annotations

import gc
import json
import random
import time
from functools import partial
from typing import Any

import numpy as np

from app.runtime import SimulationRunner, Snapshot


def _reflects(snapshot: Snapshot, *, seq: int) -> bool:
    return snapshot.handle_seq >= seq


def bench_handle_latency(runner: SimulationRunner, *, samples: int) -> dict[str, float]:
    """From a handle command reaching the server to the first snapshot that reflects it, [ms]."""
    rng = random.Random(0)
    base = runner.latest
    latencies = []
    for i in range(samples):
        time.sleep(rng.uniform(0.0, 0.01))  # arrive at a random phase of the control cycle
        offset = 0.002 * np.sin(i)
        position = np.array(base.tip_position) + [0.0, offset, 0.0]
        t0 = time.perf_counter()
        seq = runner.set_handle(position, base.tip_wxyz, holder="api-bench")
        snapshot = runner.wait_for(partial(_reflects, seq=seq))
        latencies.append((snapshot.published - t0) * 1e3)
    values = np.asarray(latencies)
    return {"p50": float(np.percentile(values, 50)), "p95": float(np.percentile(values, 95))}


def bench_realtime_with_browser(*, seconds: float) -> dict[str, Any]:
    """Share of 500 Hz control cycles that overran while one Chromium renders the 3-D view."""
    from playwright.sync_api import sync_playwright

    from .browser import free_port, launch_chromium
    from .viser_app import ViserApp

    runner = SimulationRunner("stratus_line")
    runner.start()
    app = ViserApp(runner, port=free_port())
    app.start()
    try:
        with sync_playwright() as playwright:
            browser = launch_chromium(playwright)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(app.url)
            page.wait_for_selector("canvas", timeout=30_000)
            time.sleep(2.0)  # let the client load the scene
            before = runner.latest
            wall0 = time.perf_counter()
            time.sleep(seconds)
            after = runner.latest
            wall = time.perf_counter() - wall0
            browser.close()
    finally:
        app.stop()
        runner.stop()
    cycles = after.cycles - before.cycles
    overruns = after.overruns - before.overruns
    return {
        "seconds": wall,
        "cycles": cycles,
        "control_rate_hz": cycles / wall,
        "overrun_share": overruns / cycles if cycles else 1.0,
        "sim_time_per_wall_time": (after.time - before.time) / wall,
    }


def bench_imaging_with_simulation(*, seconds: float) -> dict[str, Any]:
    """The imaging thread at 30 Hz beside the real-time simulation of `stratus_force`."""
    from .imaging import ImagingService

    runner = SimulationRunner("stratus_force")
    runner.start()
    runner.wait_for(lambda s: s.contact_force > 3.0, timeout=10.0)
    imaging = ImagingService(runner, rate=30.0)
    imaging.start()
    try:
        time.sleep(0.5)
        before, frames0 = runner.latest, imaging.frames
        wall0 = time.perf_counter()
        time.sleep(seconds)
        after, frames1 = runner.latest, imaging.frames
        wall = time.perf_counter() - wall0
    finally:
        imaging.stop()
        runner.stop()
    cycles = after.cycles - before.cycles
    return {
        "image_frames_per_s": (frames1 - frames0) / wall,
        "control_rate_hz": cycles / wall,
        "overrun_share": (after.overruns - before.overruns) / cycles if cycles else 1.0,
    }


def _worst_late_ms(runner: SimulationRunner, since: int) -> float:
    """The latest any cycle finished after its deadline since cycle ``since``, [ms]."""
    lateness = runner.cycle_lateness()
    recent = lateness[-max(1, runner.latest.seq - since) :]
    return float(max(0.0, recent.max()) * 1e3)


def _largest_curve(points: int) -> list[list[float]]:
    """A smooth curve of ``points`` samples over the flat phantom (world frame, m)."""
    s = np.linspace(0.0, 1.0, points)
    x = -0.45 + 0.03 * np.sin(2 * np.pi * s)
    y = -0.17 + 0.12 * s
    z = np.full_like(s, 0.102)
    return np.column_stack([x, y, z]).round(6).tolist()


# The client of `bench_heavy_requests`, in its own process: one JSON request per line in
# ({"method", "path", "body"} or, for a large synthetic body, "fill": its size), the status out.
_CLIENT_SCRIPT = """
import json, sys, httpx
client = httpx.Client(base_url=f"http://127.0.0.1:{sys.argv[1]}", timeout=30)
print("ready", flush=True)
def slow_clients(count, hold):  # half-sent requests and a never-reading stream client
    import socket, time
    port = int(sys.argv[1])
    sockets = []
    for _ in range(count):
        sock = socket.create_connection(("127.0.0.1", port))
        sock.sendall(b"POST /api/handle HTTP/1.1\\r\\nHost: 127.0.0.1\\r\\nContent-Le")
        sockets.append(sock)
    stream = socket.create_connection(("127.0.0.1", port))
    stream.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stream.sendall(
        f"GET /api/stream HTTP/1.1\\r\\nHost: 127.0.0.1:{port}\\r\\nUpgrade: websocket\\r\\n"
        "Connection: Upgrade\\r\\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\\r\\n"
        "Sec-WebSocket-Version: 13\\r\\n\\r\\n".encode()
    )
    time.sleep(hold)
    for sock in [*sockets, stream]:
        sock.close()
for line in sys.stdin:
    request = json.loads(line)
    if "slow" in request:
        slow_clients(request["slow"], request["hold"])
        print(0, flush=True)
        continue
    if "fill" in request:  # built here: building it in the benchmarked process would stall it
        body = b'{"position": "' + b"x" * (request["fill"] - 16) + b'"}'
    else:
        body = request["body"].encode()
    headers = {"Content-Type": "application/json", "X-Scanguide-Session": "bench"}
    response = client.request(request["method"], request["path"], content=body, headers=headers)
    print(response.status_code, flush=True)
"""


def bench_heavy_requests(*, repeats: int) -> dict[str, Any]:
    """The loop's worst cycle while the API takes the largest allowed PATCH and bodies.

    A real-time `curve_follow` behind uvicorn on loopback. Each phase reports how late the
    latest control cycle finished after its deadline (0: never late; the budget is one period).
    """
    import subprocess
    import sys
    import threading

    import uvicorn

    from app.fixtures.validation import MAX_CURVE_POINTS, MAX_POLYGON_SIDES

    from .api import create_app
    from .browser import free_port
    from .limits import MAX_BODY_BYTES, uvicorn_config

    runner = SimulationRunner("curve_follow")
    runner.start()
    port = free_port()
    server = uvicorn.Server(uvicorn_config(create_app(runner), "127.0.0.1", port))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    result: dict[str, Any] = {"control_period_ms": 1e3 / runner.latest.controller["rate_hz"]}
    try:
        while not server.started:
            time.sleep(0.01)
        gc.freeze()  # as `scanguide serve` does once every part is up
        time.sleep(1.0)

        def phase(name: str, action: Any) -> None:
            since = runner.latest.seq
            codes = [action(i) for i in range(repeats)]
            time.sleep(0.1)
            result[name] = {"worst_late_ms": _worst_late_ms(runner, since), "status": codes[-1]}

        def idle(_: int) -> int:
            time.sleep(0.2)
            return 0

        phase("idle", idle)

        # Requests come from another process, as a client's or an attacker's would (building,
        # sending and parsing them is not this process's work). It is started before anything
        # is measured: forking this large process stalls it for a moment.
        client = subprocess.Popen(
            [sys.executable, "-c", _CLIENT_SCRIPT, str(port)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
        )
        assert client.stdin is not None and client.stdout is not None
        client.stdout.readline()  # ready

        def from_another_process(**request: Any) -> int:
            assert client.stdin is not None and client.stdout is not None
            client.stdin.write(json.dumps(request).encode() + b"\n")
            client.stdin.flush()
            return int(client.stdout.readline())

        curve = {"params": {"points": _largest_curve(MAX_CURVE_POINTS), "n": MAX_POLYGON_SIDES}}
        patch = json.dumps(curve)
        result["largest_patch_bytes"] = len(patch)
        patch_curve = {"method": "PATCH", "path": "/api/fixtures/tip_curve", "body": patch}
        phase("patch_largest_curve", lambda i: from_another_process(**patch_curve))

        phase("slow_clients", lambda i: from_another_process(slow=50, hold=1.0))
        result["largest_body_bytes"] = MAX_BODY_BYTES
        for name, size in (
            ("largest_invalid_body", MAX_BODY_BYTES),
            ("oversized_50mb_body", 50 * 1024 * 1024),
        ):
            post = {"method": "POST", "path": "/api/handle", "fill": size}
            phase(name, lambda i, post=post: from_another_process(**post))
        client.stdin.close()
        client.wait(10.0)
    finally:
        server.should_exit = True
        thread.join(10.0)
        runner.stop()
    return result


def run_server_benchmarks(*, quick: bool = False) -> dict[str, Any]:
    runner = SimulationRunner("stratus_line")
    runner.start()
    try:
        time.sleep(0.5)
        latency = bench_handle_latency(runner, samples=50 if quick else 500)
    finally:
        runner.stop()
    result: dict[str, Any] = {"handle_to_state_latency_ms": latency}
    result["imaging_beside_simulation"] = bench_imaging_with_simulation(
        seconds=2.0 if quick else 10.0
    )
    result["heavy_requests"] = bench_heavy_requests(repeats=2 if quick else 10)
    result["browser_realtime"] = bench_realtime_with_browser(seconds=3.0 if quick else 20.0)
    from .bench_stations import bench_trainees

    seconds = 2.0 if quick else 10.0
    result["trainees_at_once"] = bench_trainees(trainees=4, seconds=seconds)
    if not quick:  # the CB3's own control rate
        result["trainees_at_once_125hz"] = bench_trainees(
            trainees=4, seconds=seconds, control_rate=125
        )
    return result
