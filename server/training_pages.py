"""Training pages over the store: the instructor's table, the trainee's page, report downloads
(PNG, PDF) and a trainee's progress in a training plan as JSON.

    app.include_router(training_pages_router(store, live_attempts=stations.live_attempts))

What is running is not the store's to know: ``live_attempts()`` is called on every instructor
page and returns the live attempts (`LiveAttempt`). The pages (`app.training.progress`,
`app.training.instructor`) use only ``/static/style.css`` and ``/static/sortable.js``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

from fastapi import APIRouter, HTTPException
from fastapi.responses import HTMLResponse, Response
from pydantic import BaseModel, Field

from app.training.attempts import report_data
from app.training.curriculum import load_plan
from app.training.errors import UnknownAttemptError, UnknownTraineeError
from app.training.instructor import LiveView, instructor_page_html
from app.training.progress import trainee_page_html, trainee_progress
from app.training.report import ReportData, ReportError, report_pdf, report_png
from app.training.store import TrainingStore

from .http_errors import ErrorMessage, error_responses
from .pages import PAGE_404, RecordId, page_not_found

#: A record id in a path (SQLite's integers are 64-bit).

_REPORT_ERRORS: dict[int | str, dict[str, object]] = {
    **error_responses(404),
    409: {"description": "the attempt has too few samples for a report", "model": ErrorMessage},
}


@dataclass(frozen=True)
class LiveAttempt:
    """An attempt running now, as the instructor's page shows it.

    Attributes:
        running_score: The score so far, 0..100; None while not yet scorable.
    """

    attempt_id: int
    trainee_id: int
    exercise: str
    guided: bool
    running_score: float | None


class StepOut(BaseModel):
    name: str
    exercise: str
    pass_mark: float = Field(description="0-100: a score at or above it passes the step")
    best: float | None = Field(description="best score at this step, 0-100; null: not tried")
    attempts: int = Field(description="scored attempts made at this step")
    state: Literal["passed", "current", "locked"]


class ScorePointOut(BaseModel):
    attempt_id: int
    number: int = Field(description="1, 2, ...: n-th scored attempt at this exercise")
    started: float = Field(description="Unix time, s")
    score: float = Field(description="total, 0-100")
    guided: bool


class ProgressOut(BaseModel):
    trainee_id: int
    trainee: str
    plan: str
    steps: list[StepOut]
    current: str | None = Field(description="the first step not passed; null: plan complete")
    current_index: int | None = Field(description="its index in steps (0-based)")
    complete: bool
    series: dict[str, list[ScorePointOut]] = Field(
        description="per exercise, the scored attempts in the order they were made"
    )


def _report_data(store: TrainingStore, attempt_id: int) -> ReportData:
    """The attempt's report data; 404 for an unknown attempt, 409 for one without samples."""
    try:
        return report_data(store, attempt_id)
    except UnknownAttemptError as exc:
        raise HTTPException(status_code=404, detail=str(exc)) from None
    except ReportError as exc:
        raise HTTPException(status_code=409, detail=str(exc)) from None


def _download(body: bytes, media_type: str, filename: str) -> Response:
    return Response(
        body,
        media_type=media_type,
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


def training_pages_router(
    store: TrainingStore,
    live_attempts: Callable[[], Sequence[LiveView]] = lambda: (),
    plan_name: str = "stratus",
) -> APIRouter:
    """The instructor's and trainees' pages, report downloads and progress JSON.

    Args:
        store: The open training store.
        live_attempts: Called per instructor page: the attempts running now.
        plan_name: The training plan the pages place trainees in (``scenes/plans/NAME.toml``).

    Raises:
        UnknownNameError, PlanError: No such plan, or a malformed one (checked now).
    """
    load_plan(plan_name)  # A bad plan fails when the app is built, not on the first page.
    router = APIRouter()

    @router.get("/instructor", response_class=HTMLResponse)
    def instructor_page() -> HTMLResponse:
        """Every trainee: attempts, last attempt, score trend, curriculum step, live status."""
        return HTMLResponse(instructor_page_html(store, live_attempts(), plan_name))

    @router.get("/trainees/{trainee_id}", response_class=HTMLResponse, responses=PAGE_404)
    def trainee_page(trainee_id: RecordId) -> HTMLResponse:
        """A trainee's attempts, progress per exercise and place in the curriculum."""
        try:
            return HTMLResponse(trainee_page_html(store, trainee_id, plan_name))
        except UnknownTraineeError as exc:
            return page_not_found(exc)

    @router.get(
        "/attempts/{attempt_id}/report.png",
        response_class=Response,
        responses={
            200: {"content": {"image/png": {}}, "description": "the report, one A4 page"},
            **_REPORT_ERRORS,
        },
    )
    def report_png_file(attempt_id: RecordId) -> Response:
        """The attempt's report as a PNG (one A4 page), to download."""
        data = _report_data(store, attempt_id)
        return _download(report_png(data), "image/png", f"attempt-{attempt_id}-report.png")

    @router.get(
        "/attempts/{attempt_id}/report.pdf",
        response_class=Response,
        responses={
            200: {"content": {"application/pdf": {}}, "description": "the report, one A4 page"},
            **_REPORT_ERRORS,
        },
    )
    def report_pdf_file(attempt_id: RecordId) -> Response:
        """The attempt's report as a PDF (one A4 page), to download."""
        data = _report_data(store, attempt_id)
        return _download(report_pdf(data), "application/pdf", f"attempt-{attempt_id}-report.pdf")

    @router.get("/api/trainees/{trainee_id}/progress", responses=error_responses(404))
    def progress(trainee_id: RecordId) -> ProgressOut:
        """Where the trainee is in the training plan, and their scores per exercise."""
        try:
            where = trainee_progress(store, trainee_id, plan_name)
        except UnknownTraineeError as exc:
            raise HTTPException(status_code=404, detail=str(exc)) from None
        return ProgressOut(
            trainee_id=where.trainee.id,
            trainee=where.trainee.name,
            plan=where.plan,
            steps=[
                StepOut(
                    name=s.name,
                    exercise=s.exercise,
                    pass_mark=s.pass_mark,
                    best=s.best,
                    attempts=s.attempts,
                    state=s.state,
                )
                for s in where.steps
            ],
            current=where.current,
            current_index=where.current_index,
            complete=where.complete,
            series={
                exercise: [
                    ScorePointOut(
                        attempt_id=p.attempt_id,
                        number=p.number,
                        started=p.started,
                        score=p.score,
                        guided=p.guided,
                    )
                    for p in points
                ]
                for exercise, points in where.series.items()
            },
        )

    return router
