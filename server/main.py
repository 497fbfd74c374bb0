"""`scanguide serve`: one process, three parts: the simulation thread, viser, FastAPI."""

from __future__ import annotations

import contextlib

import uvicorn

from app.runtime import SimulationRunner

from .api import create_app
from .imaging import ImagingService


def serve(
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    api_port: int = 8000,
    exercise: str = "stratus_line",
) -> None:
    """Run until Ctrl-C (SIGINT) or SIGTERM, then stop every part and free both ports."""
    from .viser_app import ViserApp  # viser starts its own server thread on construction

    runner = SimulationRunner(exercise)
    runner.start()
    imaging = ImagingService(runner)
    imaging.start()
    viser_app = ViserApp(runner, host=host, port=port, imaging=imaging)
    try:
        viser_app.start()
        api = create_app(runner, viser_url=viser_app.url, imaging=imaging)
        print(f"scanguide: 3-D view  {viser_app.url}", flush=True)
        print(f"scanguide: API       http://{host}:{api_port}  (docs: /docs)", flush=True)
        config = uvicorn.Config(api, host=host, port=api_port, log_level="warning")
        # uvicorn handles SIGINT/SIGTERM with a graceful shutdown, then re-raises the signal
        # (KeyboardInterrupt for Ctrl-C): a requested stop, so it ends here with exit code 0.
        with contextlib.suppress(KeyboardInterrupt):
            uvicorn.Server(config).run()
    finally:
        viser_app.stop()
        imaging.stop()
        runner.stop()
        print("scanguide: stopped", flush=True)
