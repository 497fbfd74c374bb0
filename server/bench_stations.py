"""Benchmark (in `make bench`): N trainees training at once, each in a station process.

Each trainee's attempt runs its exercise's scripted hand (no browser: four Chromiums would
measure Chromium on this 2-core machine, not the stations), with one viser WebSocket client
per station reading every scene message, as a trainee's tab would. Per station, over the
same window: the real-time factor (simulated / wall time), the share of control cycles
that finished after their deadline, and the lateness p99 and max [ms].
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.training.store import TrainingStore

from .station import IMAGE_RATE, RENDER_HZ
from .stations import StationPool, wait_until_live


def _drain_view(url: str, stop: threading.Event) -> None:
    """Read every message a station's view sends, as a browser tab would (until ``stop``)."""
    import viser
    from websockets.sync.client import connect
    from websockets.typing import Origin, Subprotocol

    ws_url = url.replace("http://", "ws://", 1)
    protocol = Subprotocol(f"viser-v{viser.__version__}")  # what the viser client offers
    with connect(ws_url, origin=Origin(url), subprotocols=[protocol], open_timeout=10) as ws:
        while not stop.is_set():
            try:
                ws.recv(timeout=0.2)
            except TimeoutError:
                continue


def bench_trainees(
    *,
    trainees: int = 4,
    seconds: float = 10.0,
    control_rate: int | None = None,
    image_rate: float = IMAGE_RATE,
    render_hz: float = RENDER_HZ,
) -> dict[str, Any]:
    """Run ``trainees`` attempts at once for ``seconds``; report each station's loop.

    Args:
        control_rate: Override the exercise's control rate [Hz] (None: its own, 500 Hz).
    """
    with tempfile.TemporaryDirectory() as folder, TrainingStore(Path(folder) / "b.db") as store:
        pool = StationPool(
            store,
            max_stations=trainees,
            image_rate=image_rate,
            render_hz=render_hz,
            control_rate=control_rate,
        )
        stop = threading.Event()
        clients: list[threading.Thread] = []
        try:
            attempts = []
            for i in range(trainees):
                trainee = store.add_trainee(f"trainee {i + 1}").id
                attempt_id, url = pool.start(trainee, "stratus_line", guided=True)
                attempts.append(attempt_id)
                assert url is not None
                client = threading.Thread(target=_drain_view, args=(url, stop), daemon=True)
                client.start()
                clients.append(client)
            for attempt_id in attempts:
                wait_until_live(pool, attempt_id, timeout=30.0)
            time.sleep(1.0)  # past the start-up transients of the last one
            before = {a: pool.stats(a) for a in attempts}
            wall0 = time.perf_counter()
            time.sleep(seconds)
            wall = time.perf_counter() - wall0
            rows = []
            for a in attempts:
                after = pool.stats(a, 16_384)
                cycles = after["cycles"] - before[a]["cycles"]
                overruns = after["overruns"] - before[a]["overruns"]
                lateness = np.asarray(after["lateness"][-cycles:]) if cycles else np.zeros(1)
                rows.append(
                    {
                        "realtime_factor": (after["t"] - before[a]["t"]) / wall,
                        "late_share": overruns / max(cycles, 1),
                        "late_p99_ms": float(np.percentile(lateness, 99) * 1e3),
                        "late_max_ms": float(np.max(lateness) * 1e3),
                        "cycles": int(cycles),
                    }
                )
        finally:
            stop.set()
            for client in clients:
                client.join(timeout=5.0)
            pool.close()
    factors = [r["realtime_factor"] for r in rows]
    late = [r["late_share"] for r in rows]
    return {
        "trainees": trainees,
        "seconds": seconds,
        "control_rate_hz": control_rate or 500,
        "image_rate_hz": image_rate,
        "render_hz": render_hz,
        "per_trainee": rows,
        "realtime_factor_min": min(factors),
        "late_share_max": max(late),
    }
