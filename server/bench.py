"""Server benchmarks (in `make bench`): handle-to-state latency, real time with a browser open."""

from __future__ import annotations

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
        seq = runner.set_handle(position, base.tip_wxyz, holder="bench")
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
    result["browser_realtime"] = bench_realtime_with_browser(seconds=3.0 if quick else 20.0)
    return result
