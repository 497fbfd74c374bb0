"""`scanguide serve`: the shared demo (the simulation thread, viser, FastAPI) and the training
stations (a process per running attempt, `server.stations`).

Browser access to both is checked by one `AccessPolicy` (server/security.py).

Both ports are checked before anything heavy starts (`scanguide serve` checks them with
`server.ports` even before importing this module): a taken port is a `PortInUseError` (exit
code 2, one line naming it). The API's socket is bound here and handed to uvicorn, so nothing can
take it in between; viser binds its own, so its port is checked again once it runs (it would
quietly move on to the next free one). SIGINT and SIGTERM both stop every part and exit with 0.
"""

from __future__ import annotations

import contextlib
import gc
import signal
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import FrameType

import uvicorn

from app.exercise import DEFAULT_EXERCISE
from app.runtime import SimulationRunner
from app.training.store import TrainingStore, default_db_path

from .api import create_app
from .imaging import ImagingService
from .limits import uvicorn_config
from .ports import API, VIEW, PortInUseError, bind_port
from .replays import ReplayPool
from .security import AccessPolicy
from .stations import StationPool
from .stratus_live import LiveReconstructions


def _stop_requested(signum: int, frame: FrameType | None) -> None:
    # The first SIGINT or SIGTERM unwinds serve() through every part's stop; more would only
    # interrupt that cleanup, so they are ignored from now on.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    raise KeyboardInterrupt


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[None]:
    """Make SIGTERM stop like Ctrl-C (KeyboardInterrupt), not kill; restore the handlers after.

    uvicorn installs its own handlers while it runs, shuts down gracefully on either signal and
    then raises the signal again: into `_stop_requested`.
    """
    if threading.current_thread() is not threading.main_thread():
        yield  # signals reach the main thread only
        return
    previous = {sig: signal.signal(sig, _stop_requested) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def serve(
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    api_port: int = 8000,
    exercise: str = DEFAULT_EXERCISE,
    allow_origins: Sequence[str] = (),
    db: Path | None = None,
    station_rate: int | None = None,
) -> None:
    """Run until Ctrl-C (SIGINT) or SIGTERM, then stop every part and free both ports.

    Args:
        allow_origins: Browser origins trusted besides the servers' own (`server.security`).
            Bound beyond loopback, a token is made and printed in both addresses.
        db: The training records (SQLite; default `app.training.store.default_db_path()`).
        station_rate: Control rate of every training attempt [Hz] (None: the exercise's).

    Raises:
        PortInUseError: ``port`` or ``api_port`` is taken (nothing is left running).
        AccessConfigError: a malformed origin.
    """
    access = AccessPolicy(host, ports=[port, api_port], allow_origins=allow_origins)
    bind_port(host, port, VIEW).close()  # viser binds it itself: checked again once it runs
    api_socket = bind_port(host, api_port, API)  # held from now on, and served by uvicorn
    with _stop_on_signals():
        try:
            with contextlib.ExitStack() as parts:  # each part stops in reverse order of start
                parts.callback(api_socket.close)
                from .viser_app import ViserApp  # (viser's import is slow: after the checks)

                store = TrainingStore(db or default_db_path())  # a bad file fails here
                parts.callback(store.close)
                # Each training attempt in a station process of its own (its own simulation
                # and 3-D view); the server's own simulation stays the shared demo.
                stations = StationPool(
                    store,
                    host=host,
                    server_ports=(port, api_port),
                    allow_origins=allow_origins,
                    token=access.token,
                    control_rate=station_rate,
                )
                parts.callback(stations.close)
                replays = ReplayPool(
                    store.path,
                    host=host,
                    server_ports=(port, api_port),
                    allow_origins=allow_origins,
                    token=access.token,
                )
                parts.callback(replays.close)
                runner = SimulationRunner(exercise)
                runner.start()
                parts.callback(runner.stop)
                imaging = ImagingService(runner)
                imaging.start()
                parts.callback(imaging.stop)
                # The panel's and the API's reconstructions: one at a time.
                reconstructions = LiveReconstructions(runner)
                viser_app = ViserApp(
                    runner,
                    host=host,
                    port=port,
                    imaging=imaging,
                    access=access,
                    reconstructions=reconstructions,
                )
                parts.callback(viser_app.stop)
                if port != 0 and viser_app.server.get_port() != port:
                    raise PortInUseError(port, VIEW, host)  # taken since the check above
                viser_app.start()
                api = create_app(
                    runner,
                    viser_url=viser_app.url,
                    imaging=imaging,
                    access=access,
                    viser_alive=lambda: viser_app.alive,
                    store=store,
                    attempts=stations,
                    replays=replays,
                    reconstructions=reconstructions,
                )
                config = uvicorn_config(api, host=host, port=api_port)
                view_url = access.url_with_token(viser_app.url)
                api_url = access.url_with_token(f"http://{host}:{api_socket.getsockname()[1]}")
                print(f"scanguide: 3-D view  {view_url}", flush=True)
                print(f"scanguide: API       {api_url}  (docs: /docs)", flush=True)
                if access.token:
                    print("scanguide: bound beyond loopback: the token is required", flush=True)
                # What exists now (imports, the servers, the session: ~150k objects) lives as
                # long as the process: kept out of the cyclic collector, whose full passes over
                # it held the GIL ~50 ms (a stalled loop) whenever a request's garbage happened
                # to trigger one. (A replaced session has no reference cycles: it is still freed.)
                gc.freeze()
                uvicorn.Server(config).run(sockets=[api_socket])
        except KeyboardInterrupt:
            pass  # Ctrl-C or SIGTERM: a requested stop; every part has been stopped above
    print("scanguide: stopped", flush=True)
