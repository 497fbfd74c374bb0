"""The training API and pages: trainees, attempts (recorded live), scores, samples, reports.

An attempt runs and records from the moment it is created: a new session of its exercise (the
scripted hand drives it until a client takes the handle) runs with an `AttemptRecording` (100 Hz
samples, written off the loop). Finishing it scores it from what was stored. Where it runs is
the `AttemptHost`'s business (`server.stations`): in `scanguide serve`, a station process per
attempt with the trainee's own 3-D view (``view_url``); one attempt per trainee at a time.

A STRATUS attempt's image terms (`app.training.images`) are reconstructed here, never next to the
simulation: a station (or the server's own simulation thread) finishes the attempt with them
*pending*, and this router hands them to an `ImageScorer`, which runs the reconstruction in the
server's one reconstruction worker process (`app.stratus_sa.jobs.shared_jobs`) and rescores the
attempt when it is done. The report shows them pending until then. Images left pending when the
server last stopped are queued when the router is made (and again by their report or
``GET .../image``, should one be dropped).
"""

from __future__ import annotations

import html
import math
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi import Path as FastAPIPath
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from app.errors import UnknownNameError
from app.exercise import list_exercises
from app.training.attempts import report_data
from app.training.compare import compare, comparison_html
from app.training.curriculum import load_plan
from app.training.errors import (
    AttemptEndedError,
    TraineeNameError,
    UnknownAttemptError,
    UnknownTraineeError,
)
from app.training.images import ImageScorer
from app.training.report import ReportError, report_html
from app.training.store import Attempt, Trainee, TrainingStore

from .http_errors import COMMAND_RESPONSES, error_responses, unprocessable
from .pages import PAGE_404, RecordId, for_browser, not_found, page, page_not_found
from .replays import ReplayError, ReplayPool
from .stations import AttemptConflictError, AttemptHost, StationError

#: The training plan whose steps `POST /api/attempts` accepts (scenes/plans/).
PLAN = "stratus"
_TRAINING_PAGE = Path(__file__).resolve().parent.parent / "static" / "training.html"

_STRICT = ConfigDict(extra="forbid", strict=True)


class TraineeRequest(BaseModel):
    model_config = _STRICT
    name: str = Field(min_length=1, max_length=100, description="the trainee's name")


class TraineeOut(BaseModel):
    id: int
    name: str
    created: float = Field(description="Unix time, s")


class AttemptRequest(BaseModel):
    model_config = _STRICT
    trainee_id: Annotated[int, Field(ge=1, le=2**62)]
    exercise: str = Field(min_length=1, max_length=100, description="see /api/exercises")
    guided: bool = Field(description="virtual fixtures on (true) or off (false, still scored)")
    step: str | None = Field(
        default=None,
        min_length=1,
        max_length=100,
        description=f"a step of the {PLAN!r} training plan (its overrides apply; its exercise "
        "must be `exercise`); see GET /api/plan",
    )


class AttemptOut(BaseModel):
    id: int
    trainee_id: int
    exercise: str
    guided: bool
    seed: int
    started: float = Field(description="Unix time, s")
    ended: float | None = Field(description="Unix time, s; null while running")
    outcome: str = Field(description="running | finished | interrupted | aborted")
    score: dict[str, Any] | None = Field(description="total 0-100, terms and motion metrics")
    parameters: dict[str, Any]
    view_url: str | None = Field(
        default=None, description="while it runs: the trainee's own 3-D view of this attempt"
    )


class LiveAttemptOut(BaseModel):
    attempt_id: int
    trainee_id: int
    exercise: str
    guided: bool
    running_score: float | None = Field(description="0-100 so far; null until scorable")
    view_url: str | None
    time: float = Field(description="the attempt's simulated time, s (its samples' clock)")
    station_pid: int | None = Field(description="the process that runs it")


class PlanStepOut(BaseModel):
    name: str
    exercise: str
    pass_mark: float
    description: str
    overrides: list[str]


class PlanOut(BaseModel):
    name: str
    description: str
    steps: list[PlanStepOut]


class SamplesOut(BaseModel):
    """An attempt's 100 Hz samples as columns, oldest first (N rows each)."""

    t: list[float] = Field(description="time since the attempt started, s")
    q: list[list[float]] = Field(description="N × 6 joint angles, rad")
    tip_position: list[list[float]] = Field(description="N × 3 probe tip position, m, world")
    tip_wxyz: list[list[float]] = Field(description="N × 4 probe tip orientation, wxyz")
    handle_position: list[list[float]] = Field(description="N × 3 handle position, m, world")
    handle_wxyz: list[list[float]] = Field(description="N × 4 handle orientation, wxyz")
    force_n: list[float] = Field(description="probe contact force, N")
    status: list[str] = Field(description="solver status: optimal, relaxed, fallback, failed")
    fixture_errors: dict[str, list[float | None]] = Field(
        description="fixture name → error, m or rad (null: the sample lacks it)"
    )


class ImageOut(BaseModel):
    """A STRATUS attempt's synthetic-aperture image: its state and measures."""

    state: str = Field(description="pending | done | failed")
    progress: float | None = Field(description="0-1 while reconstructed here; else null")
    measures: dict[str, Any] = Field(
        description="width gains, ratios against the ideal sweep, widths in mm, peaks"
    )
    error: str | None = Field(description="why there is no image (failed)")
    images: list[str] = Field(description="PNG names: GET .../image/{name}.png")


class DifferenceOut(BaseModel):
    """One measure compared: unguided − guided over the pairs."""

    name: str
    unit: str = Field(description="the measure's unit (points for the total score)")
    mean: float | None = Field(description="mean difference, in `unit`; null: no pairs")
    spread: float | None = Field(description="spread of the differences; null: too few pairs")
    differences: list[float | None] = Field(description="per pair, in `unit`")


class ComparisonOut(BaseModel):
    """Guided against unguided attempts of one trainee at one exercise."""

    trainee: str
    exercise: str
    pairs: list[list[int]] = Field(description="[guided attempt id, unguided attempt id] pairs")
    differences: list[DifferenceOut]


def _trainee(trainee: Trainee) -> TraineeOut:
    return TraineeOut(id=trainee.id, name=trainee.name, created=trainee.created)


def _attempt(attempt: Attempt, view_url: str | None = None) -> AttemptOut:
    return AttemptOut(
        view_url=view_url,
        id=attempt.id,
        trainee_id=attempt.trainee_id,
        exercise=attempt.exercise,
        guided=attempt.guided,
        seed=attempt.seed,
        started=attempt.started,
        ended=attempt.ended,
        outcome=attempt.outcome,
        score=attempt.score,
        parameters=attempt.parameters,
    )


def _total(attempt: Attempt) -> str:
    return "" if attempt.score is None else f"{attempt.score['total']:.1f}"


_REPORT_PAGE: dict[int | str, dict[str, Any]] = {
    **PAGE_404,
    409: {"description": "too few samples for a report (a page)"},
}


def _finite(values: Any) -> Any:
    """Lists for JSON, NaN (a sample without that fixture's error) as null."""
    return [None if isinstance(v, float) and math.isnan(v) else v for v in values.tolist()]


def _browser_url(url: str | None, request: Request) -> str | None:
    """A view's address (bound to e.g. 0.0.0.0) on the host this request's browser used."""
    return for_browser(url, request.headers.get("host"))


def _conflict(exc: Exception) -> HTTPException:
    return HTTPException(status_code=409, detail=str(exc))


def _unavailable(exc: Exception) -> HTTPException:
    return HTTPException(status_code=503, detail=str(exc))


def training_router(
    attempts: AttemptHost,
    store: TrainingStore,
    replays: ReplayPool,
    *,
    images: ImageScorer | None = None,
) -> APIRouter:
    """Routes over where attempts run, the open training store and where replays run.

    ``images`` completes STRATUS attempts' image terms (default: an `ImageScorer` on the
    process's shared reconstruction worker, started on the first such attempt).
    """
    router = APIRouter()
    plan = load_plan(PLAN)
    scorer = ImageScorer(store) if images is None else images
    for pending in store.pending_images():  # left pending when this server last stopped
        scorer.submit(pending)

    @router.post("/api/trainees", status_code=201, responses=COMMAND_RESPONSES)
    def add_trainee(body: TraineeRequest) -> TraineeOut:
        """Add a trainee (422 if the name is taken, empty, too long or has control characters)."""
        try:
            return _trainee(store.add_trainee(body.name))
        except TraineeNameError as exc:
            raise unprocessable("name", str(exc)) from None

    @router.get("/api/trainees")
    def trainees() -> list[TraineeOut]:
        """Every trainee, oldest first."""
        return [_trainee(t) for t in store.trainees()]

    @router.get("/api/plan")
    def training_plan() -> PlanOut:
        """The training plan's steps, in order (guidance fading), each with its pass mark."""
        return PlanOut(
            name=plan.name,
            description=plan.description,
            steps=[
                PlanStepOut(
                    name=step.name,
                    exercise=step.exercise,
                    pass_mark=step.pass_mark,
                    description=step.description,
                    overrides=list(step.overrides),
                )
                for step in plan.steps
            ],
        )

    @router.post(
        "/api/attempts", status_code=201, responses=error_responses(404, 409, 413, 415, 503)
    )
    def start_attempt(request: Request, body: AttemptRequest) -> AttemptOut:
        """Start an attempt: a fresh session of the exercise, recorded from now on.

        It runs in a simulation of its own (``view_url``, on the host the client used) until
        finished; a trainee has one attempt running at a time (409).
        """
        try:
            store.trainee(body.trainee_id)
        except UnknownTraineeError as exc:
            raise not_found(exc) from None
        if body.exercise not in list_exercises():
            raise unprocessable(
                "exercise", f"unknown exercise {body.exercise!r}; known: {list_exercises()}"
            )
        overrides: tuple[str, ...] = ()
        plan_step = None
        if body.step is not None:
            try:
                step = plan.step(body.step)
            except UnknownNameError as exc:
                raise unprocessable("step", str(exc)) from None
            if step.exercise != body.exercise:
                raise unprocessable(
                    "step",
                    f"step {step.name!r} is an attempt at {step.exercise!r}, not {body.exercise!r}",
                )
            overrides, plan_step = step.overrides, (plan.name, step.name)
        try:
            attempt_id, view_url = attempts.start(
                body.trainee_id,
                body.exercise,
                guided=body.guided,
                overrides=overrides,
                plan_step=plan_step,
            )
        except AttemptConflictError as exc:
            raise _conflict(exc) from None
        except StationError as exc:
            raise _unavailable(exc) from None
        return _attempt(store.attempt(attempt_id), _browser_url(view_url, request))

    @router.post(
        "/api/attempts/{attempt_id}/finish", responses=error_responses(404, 409, 413, 415, 503)
    )
    def finish_attempt(attempt_id: RecordId) -> AttemptOut:
        """Stop recording, score the attempt from its samples and mark it finished.

        A STRATUS attempt's image terms are pending in the reply (``score.pending``): they are
        reconstructed in a worker process and the attempt rescored (``GET .../image``)."""
        try:
            finished = attempts.finish(attempt_id)
        except UnknownAttemptError as exc:
            raise not_found(exc) from None
        except (AttemptConflictError, AttemptEndedError) as exc:
            raise _conflict(exc) from None
        except StationError as exc:
            raise _unavailable(exc) from None
        scorer.submit(attempt_id)  # nothing unless its image is pending
        return _attempt(finished)

    @router.get("/api/attempts/{attempt_id}/image", responses=error_responses(404))
    def attempt_image(attempt_id: RecordId) -> ImageOut:
        """A STRATUS attempt's synthetic-aperture image: pending (with progress), done (its
        measures) or failed (why); 404 for an attempt without one."""
        try:
            record = store.attempt_image(attempt_id)
        except UnknownAttemptError as exc:
            raise not_found(exc) from None
        if record is None:
            raise HTTPException(404, f"attempt {attempt_id} has no synthetic-aperture image")
        if record.state == "pending":
            scorer.submit(attempt_id)
        return ImageOut(
            state=record.state,
            progress=scorer.progress(attempt_id),
            measures=record.measures,
            error=record.error,
            images=sorted(record.images),
        )

    @router.get(
        "/api/attempts/{attempt_id}/image/{name}.png",
        response_class=Response,
        responses={200: {"content": {"image/png": {}}}, **error_responses(404)},
    )
    def attempt_image_png(
        attempt_id: RecordId, name: Annotated[str, FastAPIPath(pattern="^(single|synthetic)$")]
    ) -> Response:
        """The single-pose or synthetic-aperture image of a STRATUS attempt (PNG, mm axes)."""
        try:
            record = store.attempt_image(attempt_id)
        except UnknownAttemptError as exc:
            raise not_found(exc) from None
        png = None if record is None else record.images.get(name)
        if png is None:
            raise HTTPException(404, f"attempt {attempt_id} has no {name} image (yet)")
        return Response(png, media_type="image/png")

    @router.get("/api/live")
    def live_attempts(request: Request) -> list[LiveAttemptOut]:
        """The attempts running now, with their running scores (``view_url`` on the host the
        client used)."""
        return [
            LiveAttemptOut(
                attempt_id=a.attempt_id,
                trainee_id=a.trainee_id,
                exercise=a.exercise,
                guided=a.guided,
                running_score=a.running_score,
                view_url=_browser_url(a.view_url, request),
                time=a.time,
                station_pid=a.pid,
            )
            for a in attempts.live()
        ]

    @router.get(
        "/attempts/{attempt_id}/watch",
        response_class=RedirectResponse,
        status_code=303,
        responses={**PAGE_404, 409: {"description": "the attempt is not running (a page)"}},
    )
    def watch_attempt(request: Request, attempt_id: RecordId) -> Any:
        """Watch a running attempt, read-only: its probe, fixtures, image and running score
        (a redirect to its view, on the host the browser used)."""
        try:
            url = attempts.watch_url(attempt_id)
        except UnknownAttemptError as exc:
            return page_not_found(exc)
        except (AttemptConflictError, StationError) as exc:
            message = html.escape(str(exc))
            body = f"<h1>Nothing to watch</h1><p>{message}</p>"
            return HTMLResponse(page("not running", body), status_code=409)
        return RedirectResponse(_browser_url(url, request) or url, status_code=303)

    @router.get("/api/trainees/{trainee_id}/attempts", responses=error_responses(404))
    def trainee_attempts(trainee_id: RecordId) -> list[AttemptOut]:
        """A trainee's attempts, oldest first."""
        try:
            store.trainee(trainee_id)
        except UnknownTraineeError as exc:
            raise not_found(exc) from None
        return [_attempt(a) for a in store.attempts(trainee_id)]

    @router.get(
        "/attempts/{attempt_id}/replay",
        response_class=RedirectResponse,
        status_code=303,
        responses={
            **PAGE_404,
            409: {"description": "too few samples to replay (a page)"},
            503: {"description": "the replay could not start (a page)"},
        },
    )
    def replay_attempt(request: Request, attempt_id: RecordId) -> Any:
        """Replay a recorded attempt in the 3-D view: play, pause, scrub, speed; the fixtures
        in their state at each moment and the B-mode re-synthesised from the recorded poses.
        It runs in a process of its own and never touches a live simulation."""
        try:
            count = len(store.samples(attempt_id))
        except UnknownAttemptError as exc:
            return page_not_found(exc)
        if count < 2:
            body = f"<h1>Nothing to replay</h1><p>attempt {attempt_id} has {count} samples</p>"
            return HTMLResponse(page("nothing to replay", body), status_code=409)
        try:
            url = replays.url(attempt_id)
        except ReplayError as exc:
            body = f"<h1>No replay</h1><p>{html.escape(str(exc))}</p>"
            return HTMLResponse(page("no replay", body), status_code=503)
        return RedirectResponse(_browser_url(url, request) or url, status_code=303)

    @router.get("/training", response_class=FileResponse, include_in_schema=False)
    @router.get("/training/{trainee_id}", response_class=FileResponse, include_in_schema=False)
    def training_desk() -> FileResponse:
        """The trainee's desk: enter a name, start attempts, see them scored."""
        return FileResponse(_TRAINING_PAGE, media_type="text/html")

    @router.get("/api/attempts/{attempt_id}", responses=error_responses(404))
    def attempt(attempt_id: RecordId) -> AttemptOut:
        """One attempt: its exercise, mode, outcome and score (null while it runs)."""
        try:
            return _attempt(store.attempt(attempt_id))
        except UnknownAttemptError as exc:
            raise not_found(exc) from None

    @router.get(
        "/api/attempts/{attempt_id}/samples",
        response_model=SamplesOut,
        responses=error_responses(404),
    )
    def samples(attempt_id: RecordId) -> dict[str, Any]:
        """The attempt's 100 Hz samples as columns (s, m, wxyz, N; errors in m or rad)."""
        try:
            s = store.samples(attempt_id)
        except UnknownAttemptError as exc:
            raise not_found(exc) from None
        return {
            "t": s.t.tolist(),
            "q": s.q.tolist(),
            "tip_position": s.tip_position.tolist(),
            "tip_wxyz": s.tip_wxyz.tolist(),
            "handle_position": s.handle_position.tolist(),
            "handle_wxyz": s.handle_wxyz.tolist(),
            "force_n": s.force_n.tolist(),
            "status": s.status.tolist(),
            "fixture_errors": {k: _finite(v) for k, v in s.fixture_errors.items()},
        }

    @router.get("/attempts/{attempt_id}", response_class=HTMLResponse, responses=_REPORT_PAGE)
    def attempt_page(attempt_id: RecordId) -> HTMLResponse:
        """An attempt's report: score breakdown, error, force and path plots, B-mode frames,
        and a STRATUS attempt's single-pose and synthetic-aperture images."""
        try:
            data = report_data(store, attempt_id)
            if data.image is not None and data.image.state == "pending":
                scorer.submit(attempt_id)  # e.g. finished before a restart: queue it now
            return HTMLResponse(report_html(data))
        except UnknownAttemptError as exc:
            return page_not_found(exc)
        except ReportError as exc:  # e.g. finished right after it started: nothing to draw
            body = f"<h1>No report</h1><p>{html.escape(str(exc))}</p>"
            return HTMLResponse(page("no report", body), status_code=409)

    @router.get(
        "/api/trainees/{trainee_id}/compare",
        response_model=ComparisonOut,
        responses=error_responses(404),
    )
    def compare_attempts(
        trainee_id: RecordId,
        exercise: Annotated[str, Query(min_length=1, max_length=100)],
    ) -> dict[str, Any]:
        """Guided against unguided: paired attempts, unguided − guided per measure, spread."""
        try:
            comparison = compare(store, trainee_id, exercise)
        except UnknownTraineeError as exc:
            raise not_found(exc) from None
        return {
            "trainee": comparison.trainee,
            "exercise": comparison.exercise,
            "pairs": [[g.id, u.id] for g, u in comparison.pairs],
            "differences": [
                {
                    "name": d.name,
                    "unit": d.unit,
                    "mean": None if math.isnan(d.mean) else d.mean,
                    "spread": None if math.isnan(d.spread) else d.spread,
                    "differences": [None if math.isnan(v) else v for v in d.differences.tolist()],
                }
                for d in comparison.differences
            ],
        }

    @router.get(
        "/trainees/{trainee_id}/compare/{exercise}",
        response_class=HTMLResponse,
        responses=PAGE_404,
    )
    def compare_page(
        trainee_id: RecordId, exercise: Annotated[str, FastAPIPath(max_length=100)]
    ) -> HTMLResponse:
        """Guided against unguided for one trainee at one exercise."""
        try:
            comparison = compare(store, trainee_id, exercise)
        except UnknownTraineeError as exc:
            return page_not_found(exc)
        return HTMLResponse(page("comparison", comparison_html(comparison)))

    return router
