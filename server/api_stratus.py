"""HTTP routes of the live STRATUS reconstruction (`server.stratus_live`).

- ``POST /api/stratus/reconstruct`` (optional body ``{"tracking_error_um": σ ≥ 0, "seed": n ≥
  0}``): reconstruct the running session's sweep so far in the worker process → ``{"job": id}``;
  409 when the exercise has no ``[stratus]`` table or a reconstruction is still running.
- ``GET /api/stratus/reconstruct/{job}``: where it is (state, progress, stage), then its result
  (stratus.json's content) or its error; 404 for a job this server did not start.
- ``GET /api/stratus/reconstruct/{job}/{single|synthetic}.png``: the images, once done.

Submitting only copies the trace (the simulation thread hands over a view of it); the 500 Hz loop
never waits for a reconstruction.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

from fastapi import APIRouter, HTTPException
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field

from .http_errors import COMMAND_RESPONSES, error_responses
from .stratus_live import LiveReconstructions, NoStratusError, ReconstructionBusyError

if TYPE_CHECKING:
    from app.stratus_sa.jobs import JobStatus

#: Largest unknown tracking error accepted, [µm] (beyond ~100 µm at 5–8 MHz nothing is coherent).
MAX_TRACKING_ERROR_UM = 10_000.0
#: Largest seed (numpy's generators take 0..2**63 − 1; this is plenty).
MAX_SEED = 2**32 - 1

#: The images of a finished reconstruction.
IMAGE_NAMES = ("single", "synthetic")


class ReconstructIn(BaseModel):
    """What to reconstruct with (both optional)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    tracking_error_um: float = Field(
        default=0.0,
        ge=0.0,
        le=MAX_TRACKING_ERROR_UM,
        description="iid unknown tracking error σ per pose and axis, [µm] (finite, ≥ 0)",
    )
    seed: int = Field(default=0, ge=0, le=MAX_SEED, description="seed of the pose-error model")


class JobOut(BaseModel):
    job: int = Field(description="the reconstruction's id, for GET /api/stratus/reconstruct/{id}")


class JobStatusOut(BaseModel):
    state: Literal["queued", "running", "done", "failed"]
    progress: float = Field(description="fraction done, 0..1")
    stage: str = Field(description="what runs now: queued, simulate, beamform, cyst, done, failed")
    result: dict[str, Any] | None = Field(
        description="stratus.json's content once done (single, synthetic, reference, poses, …;"
        " widths in mm, levels in dB)"
    )
    images: list[str] = Field(description="image names ready: single, synthetic (once done)")
    error: str | None = Field(description="why it failed, naming the value (failed only)")


def _status(live: LiveReconstructions, job: int) -> JobStatus:
    status = live.status(job)
    if status is None:
        raise HTTPException(
            status_code=404, detail=f"unknown reconstruction {job}: not started by this server"
        )
    return status


def stratus_router(live: LiveReconstructions) -> APIRouter:
    """The routes over the live session's reconstructions."""
    router = APIRouter()

    @router.post(
        "/api/stratus/reconstruct",
        status_code=202,
        response_model=JobOut,
        responses=COMMAND_RESPONSES,
    )
    def reconstruct(body: ReconstructIn | None = None) -> dict[str, Any]:
        """Reconstruct the synthetic aperture of the sweep recorded so far (from the exercise's
        ``[stratus].start`` on), in the worker process: the job's id, to poll. 409 if the
        exercise has no ``[stratus]`` table, or while another reconstruction runs (its id
        named)."""
        options = body or ReconstructIn()
        try:
            job = live.submit(tracking_error_um=options.tracking_error_um, seed=options.seed)
        except (NoStratusError, ReconstructionBusyError) as exc:
            raise HTTPException(status_code=409, detail=str(exc)) from None
        return {"job": job}

    @router.get(
        "/api/stratus/reconstruct/{job}",
        response_model=JobStatusOut,
        responses=error_responses(404),
    )
    def reconstruction(job: int) -> dict[str, Any]:
        """Where a reconstruction is (queued, running with its progress and stage), then its
        result (single-pose and synthetic-aperture widths, peak ratio, side-lobe level, cyst
        CNR, poses) or, failed, its error. 404 for an unknown id."""
        return _status(live, job).public()

    @router.get(
        "/api/stratus/reconstruct/{job}/{name}.png",
        response_class=Response,
        responses={
            200: {"content": {"image/png": {}}, "description": "the image, with a mm scale"},
            **error_responses(404),
        },
    )
    def reconstruction_image(job: int, name: str) -> Response:
        """The single-pose or the synthetic-aperture image (PNG, dB scale, mm axes) of a
        finished reconstruction: ``single.png`` or ``synthetic.png``. 404 for an unknown id or
        name, or a reconstruction not done."""
        if name not in IMAGE_NAMES:
            raise HTTPException(
                status_code=404,
                detail=f"unknown image {name!r}.png; images: {', '.join(IMAGE_NAMES)}",
            )
        status = _status(live, job)
        image = status.images.get(name)
        if image is None:
            raise HTTPException(
                status_code=404,
                detail=f"reconstruction {job} has no {name} image yet: it is {status.state}",
            )
        return Response(content=image, media_type="image/png")

    return router
