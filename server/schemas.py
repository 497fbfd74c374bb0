"""Request and response bodies of the HTTP API (pydantic, strict: a 422 names the bad field).

Every number is strict (no ``true`` for 1.0, no ``"0.1"`` for 0.1; a JSON integer is a valid
float), finite (no NaN or inf) and bounded, so that nothing a client sends can overflow inside the
controller:

- positions and points (m, world frame): every coordinate within :data:`WORKSPACE_BOUND`;
- directions, normals and quaternions (normalised by the engine): a norm within
  [:data:`MIN_NORM`, :data:`MAX_NORM`], so normalising neither divides by ~0 nor overflows to 0;
- ``eps`` in (0, :data:`MAX_EPS`], ``n`` an integer in [3, :data:`MAX_POLYGON_SIDES`], ``m`` in
  [3, :data:`MAX_SPHERE_LATITUDES`], curve ``points`` at most :data:`MAX_CURVE_POINTS`;
- unknown keys are a 422 naming the key (``extra="forbid"``).

The fixture's own validator (``FixtureParameterError`` → 422) stays the final check of what each
fixture type accepts (e.g. a direction fixture's ``eps`` < π/2, a cylinder needs a radius).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from app.exercise import list_exercises
from app.fixtures.validation import MAX_CURVE_POINTS, MAX_POLYGON_SIDES, MAX_SPHERE_LATITUDES
from app.runtime import LIVE_PARAMS

#: Bound on every coordinate of a position or point, [m] (the UR5 reaches 0.85 m).
WORKSPACE_BOUND = 2.0
#: Norm range of a vector the engine normalises (direction, normal, quaternion).
MIN_NORM = 1e-6
MAX_NORM = 1e6
#: Largest fixture tolerance ε, [m] or [rad].
MAX_EPS = 1.0
#: Largest magnitude of a commanded indentation `depth`, [m].
MAX_DEPTH = 0.1

_STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

#: A finite real number (a JSON integer is accepted; a bool or a string is not).
Real = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Coordinate = Annotated[Real, Field(ge=-WORKSPACE_BOUND, le=WORKSPACE_BOUND)]
#: A component of a vector the engine normalises (bounded so that its norm is at most MAX_NORM).
Component = Annotated[Real, Field(ge=-MAX_NORM / 2, le=MAX_NORM / 2)]


def _sane_norm(value: list[float]) -> list[float]:
    norm = math.sqrt(math.fsum(v * v for v in value))
    if not MIN_NORM <= norm <= MAX_NORM:
        raise ValueError(f"norm must be in [{MIN_NORM:g}, {MAX_NORM:g}], got {norm:.6g}")
    return value


_NORM_TEXT = f"norm in [{MIN_NORM:g}, {MAX_NORM:g}]"

#: A position in the world frame, [m].
Position = Annotated[
    list[Coordinate],
    Field(
        min_length=3,
        max_length=3,
        description=f"m, world frame, every coordinate within ±{WORKSPACE_BOUND} m",
    ),
]
#: A 3-vector that the engine normalises (direction, normal).
Direction = Annotated[
    list[Component],
    Field(min_length=3, max_length=3, description=f"unit vector (normalised; {_NORM_TEXT})"),
    AfterValidator(_sane_norm),
]
#: A quaternion wxyz that the engine normalises.
Quaternion = Annotated[
    list[Component],
    Field(min_length=4, max_length=4, description=f"quaternion wxyz (normalised; {_NORM_TEXT})"),
    AfterValidator(_sane_norm),
]
Samples = Annotated[int, Field(strict=True, ge=3, le=MAX_POLYGON_SIDES)]
Eps = Annotated[Real, Field(gt=0.0, le=MAX_EPS)]


def _exercise_names(schema: dict[str, Any]) -> None:
    # Documented as the exercises on disk when the schema is built; the handler checks the name
    # against the files at request time (422 listing them).
    schema["enum"] = list_exercises()


class ExerciseRequest(BaseModel):
    model_config = _STRICT
    name: str = Field(
        min_length=1,
        max_length=100,
        description="exercise name, see /api/exercises",
        json_schema_extra=_exercise_names,
    )


class HandleRequest(BaseModel):
    """The operator's handle pose, world frame: the same effect as a drag in the 3-D view."""

    model_config = _STRICT
    position: Position
    wxyz: Quaternion


class FixtureParams(BaseModel):
    """Fixture parameters to change; each type accepts its own subset (see the exercise format).

    Which keys a fixture takes: point: point, eps, n, m; line: point, direction, eps, n;
    direction: direction, eps, n, axis; rcm: point, eps, n, axis; plane: point, normal, mode,
    eps; curve: points, eps, n, degree, offset, curvature_fraction, lookahead; surface: shape,
    point, direction, radius, eps, depth; surface_normal: shape, point, direction, radius, eps,
    n, axis; and every type: priority.

    Reads as a mapping of the keys the client sent (``**params`` gives exactly those), so that
    ``{"eps": null}`` (a plane without a slab) differs from leaving ``eps`` out.
    """

    model_config = _STRICT

    point: Position | None = Field(default=None, description="point on the fixture, m")
    direction: Direction | None = Field(
        default=None, description="line / target / surface-axis direction (normalised)"
    )
    normal: Direction | None = Field(default=None, description="plane normal (normalised)")
    eps: Eps | None = Field(
        default=None,
        description=f"tolerance ε in (0, {MAX_EPS:g}]: m (point, line, rcm, plane, curve, "
        "surface) or rad (direction, surface_normal: also < π/2); null: a plane without a slab",
    )
    n: Samples | None = Field(
        default=None, description=f"polyhedral sampling, integer in [3, {MAX_POLYGON_SIDES}]"
    )
    m: Annotated[int, Field(strict=True, ge=3, le=MAX_SPHERE_LATITUDES)] | None = Field(
        default=None, description=f"point fixture latitudes, integer in [3, {MAX_SPHERE_LATITUDES}]"
    )
    axis: Literal["x", "y", "z"] | None = Field(
        default=None, description="the frame axis the fixture constrains"
    )
    mode: Literal["above", "within"] | None = Field(default=None, description="plane mode")
    priority: Literal["safety", "guidance"] | None = Field(
        default=None,
        description="never traded against guidance (safety), or yields to it (guidance); any"
        " fixture type",
    )
    points: Annotated[list[Position], Field(min_length=2, max_length=MAX_CURVE_POINTS)] | None = (
        Field(default=None, description=f"curve sample points, m: 2 to {MAX_CURVE_POINTS} × 3")
    )
    degree: Annotated[int, Field(strict=True, ge=1, le=5)] | None = Field(
        default=None, description="B-spline degree, 1 to 5"
    )
    offset: Position | None = Field(default=None, description="curve offset, m")
    curvature_fraction: Annotated[Real, Field(ge=0.0, le=1.0)] | None = Field(
        default=None,
        description="curve: cap the tube's radius at this fraction of the local radius of"
        " curvature, in [0, 1] (0: off, the paper's constant ε)",
    )
    lookahead: Annotated[Real, Field(ge=0.0, le=WORKSPACE_BOUND)] | None = Field(
        default=None, description="curve: arc length ahead and behind for that cap, m"
    )
    shape: Literal["plane", "cylinder"] | None = Field(default=None, description="skin shape")
    radius: Annotated[Real, Field(gt=0.0, le=WORKSPACE_BOUND)] | None = Field(
        default=None, description="cylinder radius, m"
    )
    depth: Annotated[Real, Field(ge=-MAX_DEPTH, le=MAX_DEPTH)] | None = Field(
        default=None, description=f"commanded indentation, m (into tissue > 0), within ±{MAX_DEPTH}"
    )

    # ----- the keys the client sent, as a read-only mapping -------------------------------

    def keys(self) -> list[str]:
        return [k for k in type(self).model_fields if k in self.model_fields_set]

    def __getitem__(self, key: str) -> Any:
        if key not in self.model_fields_set:
            raise KeyError(key)
        return getattr(self, key)

    def items(self) -> Iterator[tuple[str, Any]]:
        return ((k, getattr(self, k)) for k in self.keys())

    def __len__(self) -> int:
        return len(self.model_fields_set)

    def values_set(self) -> dict[str, Any]:
        """The parameters the client sent, as a plain dict (for ``Fixture.set_params``)."""
        return dict(self.items())


class FixturePatch(BaseModel):
    model_config = _STRICT
    enabled: bool | None = Field(default=None, description="use the fixture (true) or not")
    params: FixtureParams | None = Field(
        default=None, description="fixture parameters to change, e.g. {'eps': 0.0005, 'n': 8}"
    )

    def param_values(self) -> dict[str, Any] | None:
        """The parameters to set (only the keys sent), or None."""
        return None if self.params is None else self.params.values_set()


def _live(key: str, unit: str) -> Any:
    lo, hi = LIVE_PARAMS[key]
    return Field(default=None, ge=lo, le=hi, description=f"{unit}, in [{lo:g}, {hi:g}]")


class ControllerPatch(BaseModel):
    model_config = _STRICT
    gain: Real | None = _live("gain", "1/s")
    max_linear_speed: Real | None = _live("max_linear_speed", "m/s")
    max_angular_speed: Real | None = _live("max_angular_speed", "rad/s")
    recovery_speed: Real | None = _live("recovery_speed", "m/s")
    weights: (
        Annotated[
            list[Annotated[Real, Field(ge=0.0, le=1000.0)]], Field(min_length=6, max_length=6)
        ]
        | None
    ) = Field(
        default=None, description="objective weights [x, y, z, rx, ry, rz], each in [0, 1000]"
    )


class PauseRequest(BaseModel):
    model_config = _STRICT
    paused: bool = Field(description="true: stop the simulation clock; false: run")


# ----- responses ------------------------------------------------------------------------------
# What the routes answer, for OpenAPI (and checked by FastAPI against every answer). The fields
# mirror `server.api.snapshot_json` exactly: a key added there must be added here, or it is
# dropped from the answer (tests/test_api_docs.py compares the two).

#: A 3-vector in the world frame, [m].
Vec3Out = Annotated[list[float], Field(min_length=3, max_length=3, description="m, world frame")]
#: A unit quaternion wxyz, world frame.
WxyzOut = Annotated[
    list[float], Field(min_length=4, max_length=4, description="unit quaternion wxyz, world frame")
]


class PoseOut(BaseModel):
    """A pose in the world frame."""

    position: Vec3Out
    wxyz: WxyzOut


class HandleOut(BaseModel):
    """The operator's handle: where the hand wants the probe, and who holds it."""

    position: Vec3Out
    wxyz: WxyzOut
    holder: str | None = Field(
        description="who holds the handle (``api-<session>`` or a browser); null: nobody"
    )
    seq: int = Field(description="id of the newest handle command this state reflects")
    scripted: bool = Field(
        description="the exercise's scripted operator drives the handle (until someone takes it)"
    )


class ForceOut(BaseModel):
    """The probe's contact force along its beam axis."""

    contact_n: float = Field(description="contact force now, N")
    target_n: float | None = Field(description="the force law's target, N; null: no force law")
    warning: bool = Field(description="the contact force is above the warning threshold")


class ControllerOut(BaseModel):
    """The controller's live parameters (PATCH /api/controller changes them)."""

    gain: float = Field(description="task gain, 1/s")
    max_linear_speed: float = Field(description="probe speed limit, m/s")
    max_angular_speed: float = Field(description="probe angular speed limit, rad/s")
    recovery_speed: float = Field(description="speed back into a violated fixture, m/s")
    weights: list[float] = Field(
        min_length=6, max_length=6, description="objective weights [x, y, z, rx, ry, rz]"
    )
    rate_hz: float = Field(description="control rate, Hz (one QP per cycle)")


class FixtureOut(BaseModel):
    """One virtual fixture: its parameters and its state at the last control cycle."""

    id: str = Field(description="the fixture's name in the exercise, used in /api/fixtures/{id}")
    type: str = Field(
        description="point, line, direction, rcm, plane, curve, surface or surface_normal"
    )
    frame: str = Field(description="the frame the fixture constrains (e.g. the probe tip)")
    enabled: bool
    state: Literal["satisfied", "active", "violated", "disabled"] = Field(
        description="active: a row at its bound; violated: error beyond the tolerance by more"
        " than alarm_threshold"
    )
    error: float = Field(description="current error: m, or rad for direction and surface_normal")
    violation: float = Field(description="error beyond the tolerance (≥ 0), m or rad")
    tolerance: float = Field(description="tolerance ε, m or rad")
    alarm_threshold: float = Field(
        description="a violation beyond this is flagged 'violated' (the readouts' last digit:"
        " 1 µm, or 0.01° in rad), m or rad"
    )
    params: dict[str, Any] = Field(
        description="the fixture's parameters (see FixtureParams: m, rad; directions normalised)"
    )


class StateOut(BaseModel):
    """The simulation's latest state (units: m, rad, s, N; quaternions wxyz)."""

    exercise: str = Field(description="the exercise running, see /api/exercises")
    time: float = Field(description="simulated time since the exercise was loaded, s")
    seq: int = Field(description="control-cycle counter since the server started")
    paused: bool
    q: list[float] = Field(description="joint angles, rad (UR5: six)")
    tip: PoseOut = Field(description="the probe tip's pose")
    handle: HandleOut
    status: Literal["optimal", "relaxed", "fallback", "failed"] = Field(
        description="the last QP: every fixture met (optimal), relaxed, fixtures dropped "
        "(fallback) or no motion (failed)"
    )
    yielded: list[Annotated[list[str], Field(min_length=2, max_length=2)]] = Field(
        description="strict priorities: [guidance fixture, safety fixture] pairs, the guidance"
        " fixture left short in the last QP because the safety fixture holds"
    )
    solve_time_us: float = Field(description="wall time of the last QP solve, µs")
    force: ForceOut
    stratus: dict[str, Any] | None = Field(
        description="sweep quality so far (m, rad); null: the exercise has no sweep to grade"
    )
    orientation_error_rad: float = Field(description="probe orientation error to the plan, rad")
    controller: ControllerOut
    fixtures: list[FixtureOut]
    cycles: int = Field(description="control cycles run")
    overruns: int = Field(description="control cycles that missed their deadline")


class ExerciseOut(BaseModel):
    """An exercise file (scenes/exercises/NAME.toml)."""

    name: str = Field(description="the name POST /api/exercise takes")
    description: str


class ExercisesOut(BaseModel):
    """The exercises on disk, and the one running."""

    current: str = Field(description="the exercise running now")
    exercises: list[ExerciseOut]


class HolderOut(BaseModel):
    """Who holds the handle after the command."""

    holder: str | None = Field(description="``api-<X-Scanguide-Session>`` or another; null: free")


class HandleSeqOut(BaseModel):
    """The id of a handle command: a state whose ``handle.seq`` is at least it reflects it."""

    handle_seq: int


class PauseOut(BaseModel):
    """Whether the simulation clock is stopped."""

    paused: bool
