"""The HTTP API (FastAPI): state, handle, fixtures, exercise; a WebSocket stream; the pages.

Handlers only translate: they validate input (pydantic), queue a command for the simulation thread
and wait for it, or read the latest immutable snapshot. They never touch MuJoCo.
"""

from __future__ import annotations

import asyncio
import contextlib
import html
import json
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

from fastapi import FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.openapi.docs import get_redoc_html
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

from app.errors import FixtureParameterError, InvalidPoseError, UnknownNameError
from app.exercise import list_exercises, load_exercise
from app.runtime import (
    CommandTimeoutError,
    HandleBusyError,
    SimulationRunner,
    Snapshot,
    StaleCommandError,
)
from app.training.store import TrainingStore

from .api_stratus import stratus_router
from .api_training import training_router
from .health import HEALTH_RESPONSES, HealthMonitor, health_response
from .http_errors import (
    COMMAND_RESPONSES,
    error_responses,
    install_error_handlers,
    unprocessable,
)
from .imaging import IMAGE_RESPONSES, ImagingService, image_response, imaging_router
from .limits import MAX_BODY_BYTES, BodyLimitMiddleware
from .pages import for_browser
from .replays import ReplayPool
from .schemas import (
    ControllerOut,
    ControllerPatch,
    ExerciseRequest,
    ExercisesOut,
    FixtureOut,
    FixturePatch,
    HandleRequest,
    HandleSeqOut,
    HolderOut,
    PauseOut,
    PauseRequest,
    StateOut,
)
from .security import AccessMiddleware, AccessPolicy, session_id
from .stations import AttemptHost, SharedRunnerHost
from .stratus_live import LiveReconstructions
from .training_pages import training_pages_router

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
#: Where fastapi-offline serves Swagger UI's and ReDoc's files (from its package, not a CDN).
DOCS_ASSETS = "/static-offline-docs"
#: ReDoc's page may show images of this server only: its bundle's sidebar draws a logo from
#: cdn.redoc.ly, which the browser then never asks for (and ReDoc drops the logo).
REDOC_CSP = "img-src 'self' data:"
#: Swagger UI from the files above. Its requests carry a session header of this page's own, as
#: the app's pages' do (`server.security`: state-changing requests need one), so that "Try it
#: out" works for every operation. (fastapi-offline's page is the same without that.)
SWAGGER_PAGE = """<!doctype html>
<html lang="en">
<head>
  <meta charset="utf-8">
  <meta name="viewport" content="width=device-width, initial-scale=1">
  <title>{title} - Swagger UI</title>
  <link rel="stylesheet" href="{assets}/swagger-ui.css">
  <link rel="icon" href="{assets}/favicon.png">
</head>
<body>
  <div id="swagger-ui"></div>
  <script src="{assets}/swagger-ui-bundle.js"></script>
  <script>
    const session = "docs-" + Math.random().toString(36).slice(2, 12);
    SwaggerUIBundle({{
      url: {openapi_url},
      dom_id: "#swagger-ui",
      layout: "BaseLayout",
      deepLinking: true,
      showExtensions: true,
      showCommonExtensions: true,
      presets: [SwaggerUIBundle.presets.apis, SwaggerUIBundle.SwaggerUIStandalonePreset],
      requestInterceptor: (request) => {{
        request.headers["X-Scanguide-Session"] = session;
        return request;
      }},
    }});
  </script>
</body>
</html>
"""
STREAM_HZ = 50.0


def snapshot_json(snapshot: Snapshot) -> dict[str, Any]:
    """The public JSON form of a snapshot (units: m, rad, s; quaternions wxyz).

    Its schema is `server.schemas.StateOut` (what /api/state documents): keep the two alike.
    """
    return {
        "exercise": snapshot.exercise,
        "time": snapshot.time,
        "seq": snapshot.seq,
        "paused": snapshot.paused,
        "q": list(snapshot.q),
        "tip": {"position": list(snapshot.tip_position), "wxyz": list(snapshot.tip_wxyz)},
        "handle": {
            "position": list(snapshot.handle_position),
            "wxyz": list(snapshot.handle_wxyz),
            "holder": snapshot.handle_holder,
            "seq": snapshot.handle_seq,
            "scripted": snapshot.scripted,
        },
        "status": snapshot.status,
        "yielded": [list(pair) for pair in snapshot.yielded],
        "solve_time_us": snapshot.solve_time * 1e6,
        "force": {
            "contact_n": snapshot.contact_force,
            "target_n": snapshot.force_target,
            "warning": snapshot.force_warning,
        },
        "stratus": dict(snapshot.stratus) if snapshot.stratus is not None else None,
        "orientation_error_rad": snapshot.orientation_error,
        "controller": dict(snapshot.controller),
        "fixtures": [
            {
                "id": f.name,
                "type": f.type,
                "frame": f.frame,
                "enabled": f.enabled,
                "state": f.state,
                "error": f.error,
                "violation": f.violation,
                "tolerance": f.tolerance,
                "alarm_threshold": f.alarm_threshold,
                "params": dict(f.params),
            }
            for f in snapshot.fixtures
        ],
        "cycles": snapshot.cycles,
        "overruns": snapshot.overruns,
    }


def _next_snapshot(runner: SimulationRunner) -> Snapshot:
    """The first snapshot published after now: it reflects every command that has returned.

    If none comes in time (a stalled loop), the latest: the command was applied all the same.
    """
    seq = runner.latest.seq
    try:
        return runner.wait_for(lambda s: s.seq > seq)
    except TimeoutError:
        return runner.latest


#: What a command that failed on the simulation thread answers: replaced meanwhile (409), not
#: taken in time (503), or the simulation thread is not running (RuntimeError, 503). None of
#: them applied anything.
_COMMAND_ERROR_STATUS: dict[type[Exception], int] = {
    StaleCommandError: 409,
    CommandTimeoutError: 503,
    RuntimeError: 503,
}


def _detail_handler(status: int) -> Any:
    async def handler(_: Request, exc: Exception) -> JSONResponse:
        return JSONResponse(status_code=status, content={"detail": str(exc)})

    return handler


def _holder(request: Request) -> str:
    """The handle-holder id of an API client: ``api-`` + its X-Scanguide-Session."""
    return f"api-{session_id(request.headers)}"


def create_app(
    runner: SimulationRunner,
    *,
    viser_url: str | None = None,
    imaging: ImagingService | None = None,
    access: AccessPolicy | None = None,
    viser_alive: Callable[[], bool] | None = None,
    store: TrainingStore | None = None,
    attempts: AttemptHost | None = None,
    replays: ReplayPool | None = None,
    reconstructions: LiveReconstructions | None = None,
) -> FastAPI:
    """The FastAPI application over a running SimulationRunner (and its imaging service).

    Args:
        access: Who may call it (`server.security`); by default loopback clients without an
            ``Origin`` or from ``http://127.0.0.1:8000`` / ``localhost:8000``.
        viser_alive: Whether the 3-D view's server runs, for ``/api/health`` (None: no view).
        store: The training records (None: no trainees or attempts in this server).
        attempts: Where attempts run (`server.stations`; None: in ``runner``, one at a time).
        replays: Where recorded attempts replay (`server.replays`; None: a pool of this app's
            own, stopped when the app shuts down).
        reconstructions: The live STRATUS reconstructions (`server.stratus_live`), shared
            with the 3-D view's panel (None: this app's own, over ``runner``).
    """
    # Replays run in processes of their own: one made here is stopped with the app.
    own_replays = None if replays is not None or store is None else ReplayPool(store.path)

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        try:
            yield
        finally:
            if own_replays is not None:
                own_replays.close()

    # Swagger UI (/docs) and ReDoc (/redoc), both below, from files fastapi-offline serves here,
    # not from a CDN: the docs work on a machine without network.
    api = FastAPIOffline(
        docs_url=None,
        redoc_url=None,
        static_url=DOCS_ASSETS,
        title="scanguide",
        description="Robot-guided ultrasound with constrained-optimization virtual fixtures",
        version="0.1.0",
        # Any request may be refused by the access checks (server.security) or the size limit.
        responses=error_responses(400, 401, 403),
        lifespan=lifespan,
    )

    install_error_handlers(api)
    # Starlette runs the last added outermost: the size limit first, then the access checks.
    api.add_middleware(AccessMiddleware, policy=access or AccessPolicy(ports=[8000]))
    api.add_middleware(BodyLimitMiddleware, max_bytes=MAX_BODY_BYTES)

    @api.exception_handler(HandleBusyError)
    async def _busy(_: Request, exc: HandleBusyError) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(exc), "holder": exc.holder})

    for error, status in _COMMAND_ERROR_STATUS.items():
        api.add_exception_handler(error, _detail_handler(status))

    health_monitor = HealthMonitor(runner, imaging=imaging, viser_alive=viser_alive)

    def view_url(request: Request) -> str | None:
        """The 3-D view's address as this request's browser reaches it (its Host)."""
        return for_browser(viser_url, request.headers.get("host"))

    @api.get("/api/health", responses=HEALTH_RESPONSES)
    def health(request: Request) -> Response:
        """Each part (simulation loop, imaging, viser): 200 when all are ok, else 503."""
        return health_response(health_monitor, viser_url=view_url(request))

    @api.get("/api/exercises", response_model=ExercisesOut)
    def exercises() -> dict[str, Any]:
        """The exercises on disk (scenes/exercises/), and the one running."""
        items = [{"name": n, "description": load_exercise(n).description} for n in list_exercises()]
        return {"current": runner.latest.exercise, "exercises": items}

    @api.post("/api/exercise", response_model=StateOut, responses=COMMAND_RESPONSES)
    def set_exercise(request: ExerciseRequest) -> dict[str, Any]:
        """Load an exercise (its robot pose, fixtures and controller): the state once loaded."""
        if request.name not in list_exercises():
            raise unprocessable(
                "name", f"unknown exercise {request.name!r}; known: {list_exercises()}"
            )
        runner.load_exercise(request.name)
        return snapshot_json(_next_snapshot(runner))

    @api.get("/api/state", response_model=StateOut)
    def state() -> dict[str, Any]:
        """The latest state: joints, probe tip and handle poses, fixtures, force, solver."""
        return snapshot_json(runner.latest)

    @api.post("/api/handle/take", response_model=HolderOut, responses=COMMAND_RESPONSES)
    def take_handle(request: Request) -> dict[str, Any]:
        """Hold the handle (409 naming the holder if another client holds it). An idle hold
        lapses after HANDLE_HOLD_TIMEOUT (2 s); every handle command of the holder renews it."""
        holder = _holder(request)
        runner.take_handle(holder)
        return {"holder": holder}

    @api.post("/api/handle/release", response_model=HolderOut, responses=COMMAND_RESPONSES)
    def release_handle(request: Request) -> dict[str, Any]:
        """Let go of the handle (if this client holds it): who holds it now."""
        runner.release_handle(_holder(request))
        # (the next snapshot: the latest may predate the release and still name this client)
        return {"holder": _next_snapshot(runner).handle_holder}

    @api.post("/api/handle", response_model=HandleSeqOut, responses=COMMAND_RESPONSES)
    def set_handle(request: Request, body: HandleRequest) -> dict[str, Any]:
        """Move the handle (position m, wxyz; world frame), taking it if it is free (409 naming
        the holder if not). The probe follows within the fixtures; a state whose
        ``handle.seq`` is at least ``handle_seq`` reflects the move."""
        try:
            seq = runner.set_handle(body.position, body.wxyz, holder=_holder(request))
        except InvalidPoseError as exc:
            raise unprocessable("position", str(exc)) from None
        return {"handle_seq": seq}

    @api.post("/api/handle/snap", response_model=HandleSeqOut, responses=COMMAND_RESPONSES)
    def snap_handle(request: Request) -> dict[str, Any]:
        """Put the handle back on the probe tip (the probe stops where it is), holding it (409
        naming the holder if another client holds it)."""
        runner.snap_handle(_holder(request))
        return {"handle_seq": _next_snapshot(runner).handle_seq}

    @api.patch(
        "/api/fixtures/{fixture_id}",
        response_model=FixtureOut,
        responses=error_responses(404, 409, 413, 415, 503),
    )
    def patch_fixture(fixture_id: str, patch: FixturePatch) -> dict[str, Any]:
        """Turn a fixture on or off and change its parameters (only the keys sent): the fixture
        as the next control cycle has it. 404 naming the fixtures for an unknown id."""
        names = [f.name for f in runner.latest.fixtures]
        if fixture_id not in names:
            raise HTTPException(
                status_code=404, detail=f"unknown fixture {fixture_id!r}; fixtures: {names}"
            )
        try:
            runner.patch_fixture(fixture_id, enabled=patch.enabled, params=patch.param_values())
        except (FixtureParameterError, UnknownNameError) as exc:  # e.g. axis "w"
            raise unprocessable("params", str(exc)) from None
        return snapshot_json(_next_snapshot(runner))["fixtures"][names.index(fixture_id)]

    @api.patch("/api/controller", response_model=ControllerOut, responses=COMMAND_RESPONSES)
    def patch_controller(patch: ControllerPatch) -> dict[str, Any]:
        """Change live controller parameters (only the keys sent): all of them, as now set."""
        values = patch.model_dump(exclude_none=True)
        try:
            runner.set_controller(**values)
        except FixtureParameterError as exc:
            raise unprocessable("controller", str(exc)) from None
        return dict(_next_snapshot(runner).controller)

    @api.post("/api/reset", response_model=StateOut, responses=COMMAND_RESPONSES)
    def reset() -> dict[str, Any]:
        """Restart the exercise from its initial state (fixtures as in its file)."""
        runner.reset()
        return snapshot_json(_next_snapshot(runner))

    @api.post("/api/pause", response_model=PauseOut, responses=COMMAND_RESPONSES)
    def pause(request: PauseRequest) -> dict[str, Any]:
        """Stop (true) or restart (false) the simulation clock."""
        runner.pause(request.paused)
        return {"paused": request.paused}

    @api.get("/api/image", responses=IMAGE_RESPONSES)
    def image() -> Response:
        """The live B-mode PNG (headers: frame age), 204 without contact, 503 without a worker
        or with a stale frame."""
        return image_response(imaging)

    encoded: list[tuple[int, str]] = [(-1, "")]  # the newest snapshot's JSON, for every client

    def snapshot_text(snapshot: Snapshot) -> str:
        if encoded[0][0] != snapshot.seq:
            encoded[0] = (snapshot.seq, json.dumps(snapshot_json(snapshot)))
        return encoded[0][1]

    @api.websocket("/api/stream")
    async def stream(websocket: WebSocket) -> None:
        await websocket.accept()
        last_seq = -1
        try:
            while True:
                snapshot = runner.latest
                if snapshot.seq != last_seq:
                    last_seq = snapshot.seq
                    # A client that stops reading is cut off by the server's protocol
                    # (server/limits.py: write stall and ping time-outs), which ends this send.
                    await websocket.send_text(snapshot_text(snapshot))
                await asyncio.sleep(1.0 / STREAM_HZ)
        except (WebSocketDisconnect, RuntimeError):
            return

    # POST /api/stratus/reconstruct and its job's status and images.
    api.include_router(stratus_router(reconstructions or LiveReconstructions(runner)))

    # GET/PUT /api/image/settings: gain, depth and TGC of the live image.
    api.include_router(imaging_router(imaging), responses=COMMAND_RESPONSES)

    if store is not None:
        host = attempts or SharedRunnerHost(runner, store, view_url=viser_url)
        replay_pool = replays or own_replays
        assert replay_pool is not None  # (made above whenever there is a store)
        api.include_router(training_router(host, store, replay_pool))
        api.include_router(training_pages_router(store, live_attempts=host.live))

    @api.get("/docs", include_in_schema=False)
    def swagger_ui() -> HTMLResponse:
        """The API's operations, to read and try, from this server's files only."""
        return HTMLResponse(
            SWAGGER_PAGE.format(
                title=html.escape(api.title),
                assets=DOCS_ASSETS,
                openapi_url=json.dumps(api.openapi_url or "/openapi.json"),
            )
        )

    @api.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        """The API's reference, drawn by ReDoc from this server's files only."""
        page = get_redoc_html(
            openapi_url=api.openapi_url or "/openapi.json",
            title=f"{api.title} - ReDoc",
            redoc_js_url=f"{DOCS_ASSETS}/redoc.standalone.js",
            redoc_favicon_url=f"{DOCS_ASSETS}/favicon.png",
            with_google_fonts=False,
        )
        page.headers["Content-Security-Policy"] = REDOC_CSP
        return page

    @api.get("/", response_class=HTMLResponse)
    def index(request: Request) -> str:
        """The landing page: a link to the 3-D view (on the host the browser used), the
        training pages and these docs."""
        page = (STATIC_DIR / "index.html").read_text(encoding="utf-8")
        return page.replace("{{VISER_URL}}", html.escape(view_url(request) or "", quote=True))

    api.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return api
