"""Request and response bodies of the HTTP API (pydantic: 422 names the bad field)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)


class ExerciseRequest(BaseModel):
    model_config = _STRICT
    name: str = Field(min_length=1, max_length=100, description="exercise name, see /api/exercises")


class HandleRequest(BaseModel):
    """The operator's handle pose, world frame: the same effect as a drag in the 3-D view."""

    model_config = _STRICT
    position: list[float] = Field(min_length=3, max_length=3, description="m, world frame")
    wxyz: list[float] = Field(
        min_length=4, max_length=4, description="unit quaternion (normalised)"
    )

    @field_validator("position")
    @classmethod
    def _within_workspace(cls, value: list[float]) -> list[float]:
        # The UR5 reaches 0.85 m: a handle 2 m away is a typo, not a command.
        if max(abs(v) for v in value) > 2.0:
            raise ValueError(f"position must be within 2 m of the robot base, got {value}")
        return value

    @field_validator("wxyz")
    @classmethod
    def _nonzero(cls, value: list[float]) -> list[float]:
        if sum(v * v for v in value) < 1e-12:
            raise ValueError(f"wxyz must be a non-zero quaternion, got {value}")
        return value


class FixturePatch(BaseModel):
    model_config = _STRICT
    enabled: bool | None = None
    params: dict[str, Any] | None = Field(
        default=None, description="fixture parameters to change, e.g. {'eps': 0.0005, 'n': 8}"
    )


class ControllerPatch(BaseModel):
    model_config = _STRICT
    gain: float | None = Field(default=None, gt=0, le=500, description="1/s")
    max_linear_speed: float | None = Field(default=None, gt=0, le=1.0, description="m/s")
    max_angular_speed: float | None = Field(default=None, gt=0, le=6.0, description="rad/s")
    recovery_speed: float | None = Field(default=None, gt=0, le=0.5, description="m/s")
    weights: list[float] | None = Field(default=None, min_length=6, max_length=6)

    @field_validator("weights")
    @classmethod
    def _nonnegative(cls, value: list[float] | None) -> list[float] | None:
        if value is not None and any(v < 0 or v > 1000 for v in value):
            raise ValueError(f"weights must be in [0, 1000], got {value}")
        return value


class PauseRequest(BaseModel):
    model_config = _STRICT
    paused: bool
