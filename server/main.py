"""`scanguide serve`: one process, three parts: the simulation thread, viser, FastAPI."""

from __future__ import annotations

import uvicorn

from app.runtime import SimulationRunner

from .api import create_app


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
    viser_app = ViserApp(runner, host=host, port=port)
    try:
        viser_app.start()
        api = create_app(runner, viser_url=viser_app.url)
        print(f"scanguide: 3-D view  {viser_app.url}", flush=True)
        print(f"scanguide: API       http://{host}:{api_port}  (docs: /docs)", flush=True)
        config = uvicorn.Config(api, host=host, port=api_port, log_level="warning")
        # uvicorn handles SIGINT/SIGTERM: run() returns after a graceful shutdown.
        uvicorn.Server(config).run()
    finally:
        viser_app.stop()
        runner.stop()
        print("scanguide: stopped", flush=True)
