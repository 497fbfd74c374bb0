"""Score an attempt 0–100 with a breakdown: a rubric is a list of terms, each a measured raw value
mapped linearly between a full-marks and a zero-marks threshold, times a weight.

    plan = exercise_plan(load_exercise("stratus_line"))
    score = score_attempt(AttemptTrace.from_recorder(session.recorder), plan)
    score.total, score.breakdown()

**The planned path.** Whatever fixtures are on (an unguided attempt has them off, and is still
measured against the same plan), the plan is the stretch of the exercise's geometry that the
scripted hand's *nominal* route (waypoints, no tremor, no pushes; `Operator.nominal_pose`) sweeps,
starting from the tip's pose at q0:

1. a ``[stratus]`` table, or else a ``line`` fixture on ``probe_tip``: the segment of that line
   between the extreme projections of the route;
2. else a ``curve`` fixture on ``probe_tip``: the part of its B-spline between the extreme
   closest points of the route;
3. else a cylinder ``surface`` fixture on ``probe_tip``: the route projected radially onto the
   cylinder through the start tip (the arc the sweep follows);
4. else the route itself, lifted onto every ``above`` plane fixture it would go below.

The plan is a polyline resampled every :data:`PLAN_SPACING_M`; distances to it are exact
point-to-segment distances. The planned orientation is the start orientation. The planned time is
the time the nominal route itself needs to reach :data:`COMPLETE_SHARE` coverage.

**Terms** (:func:`default_terms`; raw values are measured on the samples at or after the
exercise's ``[stratus].start``, 0 s without one):

    term              raw value                                      full      zero      weight
    path_mean         mean distance of the tip to the plan [m]       ≤ 0.2 mm  ≥ 2 mm    20
    path_max          largest distance to the plan [m]               ≤ 0.5 mm  ≥ 5 mm    10
    orientation       mean angle from the planned orientation [rad]  ≤ 0.2°    ≥ 2°      10
    force_band        share of time with 2 N ≤ F ≤ 15 N              ≥ 0.9     ≤ 0.5     10
    force_peak        largest contact force [N]                      ≤ 15 N    ≥ 20 N    5
    smoothness        RMS jerk of the tip (app.training.motion)      ≤ 2       ≥ 10      15
                      [m/s³]
    time              time to complete [s] (see Plan.completion_time) ≤ 1.25 T ≥ 2.5 T   10
                      T = the planned time
    coverage          share of the planned length within 1 mm        ≥ 0.95    ≤ 0.5     20
    force_over_limit  time above 20 N [s]: a step penalty            0 s       > 0 s     −25

STRATUS exercises (a ``[stratus]`` table) add two image terms (:func:`image_terms`), measured on
the synthetic-aperture reconstruction of the attempt's recorded poses against that of the
*ideal* sweep, the plan's line at the planned orientation (`app.training.images`):

    image_width_gain  lateral −6 dB width gain (single / synthetic)  ≥ 0.95    ≤ 0.55    10
                      over the ideal sweep's gain
    image_peak        synthetic wire peak over the ideal sweep's     ≥ 0.89    ≤ 0.5     10

Measured (seed 0, L11-5v, poses every 0.3 mm within 9.6 mm of the wire; ideal: stratus_line
gain 2.91 (0.63 → 0.216 mm), stratus_force 2.72 (0.55 → 0.200 mm)):

    attempt                    stratus_line width, peak      stratus_force width, peak
    guided                     0.988, 1.05                   1.003, 0.99
    freehand (fixtures off,    0.694, 0.80  (0.315 mm)       0.870, 0.76  (0.231 mm)
      app.operators.freehand_operator: tremor, drift, 1.8–2.3° rms wander)
    scripted hand, unguided    1.04, 1.67                    1.21, 1.54

Full marks within 5 % of the ideal gain and within 1 dB of its peak (ultrasound.md: λ/26 of
unknown error costs 1 dB); zero at 6 dB of peak (0.5) and at the gain at which the synthetic
width is no longer ≤ 0.6× the single pose's (the issue's validation bound: 1.67 / 2.91 ≈ 0.57,
rounded to 0.55). The scripted hand's pushes are translations the tracking knows, along the wire
(elevation): they cost the image nothing (more path, more poses, a higher peak) and are charged
by the path terms instead. What the image terms charge is rotation and drift: the freehand hand.
While the reconstruction runs (a server does it in a worker process) the image terms are
*pending* and earn nothing; a reconstruction that fails (the sweep never reached the wire) scores
them 0 with its reason.

Points = weight × clip((raw − zero)/(full − zero), 0, 1) (linear); the penalty subtracts its
weight as soon as its raw value exceeds 0. Total = clip(Σ points, 0, 100); the positive weights
sum to 100. Per exercise (:data:`EXERCISE_WEIGHTS`) only the weights change:

- stratus_force: path_mean 10, coverage 10, image_width_gain 10, image_peak 10 (a contact
  sweep: every term applies; the image terms take 10 each from the path mean and the coverage,
  whose loss they also see: missed poses near the wire lower the peak and shorten the aperture).
- stratus_line: force_band 0, path_mean 15, coverage 15, image_width_gain 10, image_peak 10 (no
  contact; the image terms as in stratus_force).
- curve_follow, lkt2005_curve, plane_guard: force_band 0, path_mean 25, coverage 25
  (no contact is planned: the tip stays above the skin).
- free: force_band 0, orientation 0, path_mean 30, coverage 30 (no contact, and the hand's
  script turns the probe 0.2 rad).
- curved_sweep: orientation 0, force_band 20 (the probe follows the skin normal, which turns
  about 17° over the sweep).
- rcm_pivot: orientation 0, force_band 0, force_peak 10, smoothness 25, time 15 (the probe is
  planned to fan ±20°, with no contact).
- wrist_singularity: as rcm_pivot (the probe is planned to tilt 0.6 rad about a fixed tip point,
  through the wrist singularity, with no contact).

An exercise not listed gets the default if it has a ``[force]`` table, else the no-contact row.

The rubric is open: :func:`register_term` adds a measure to :data:`TERM_MEASURES` and a
:class:`Term` with its weight and thresholds goes into the list a rubric is made of. The image
terms read the attempt's image measures (``score_attempt(..., image=...)``; :data:`IMAGE_TERMS`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import UnknownNameError
from .motion import MotionDataError, motion_metrics

if TYPE_CHECKING:
    pass

from .plan import COMPLETE_SHARE, COVERAGE_TOLERANCE_M, ExercisePlan, Plan, exercise_plan
from .trace import AttemptTrace, ScoringError

#: Re-exported here: what a scorer needs comes from one module.
__all__ = [
    "COMPLETE_SHARE",
    "COVERAGE_TOLERANCE_M",
    "EXERCISE_WEIGHTS",
    "IMAGE_TERMS",
    "FORCE_BAND_N",
    "FORCE_LIMIT_N",
    "TERM_MEASURES",
    "AttemptTrace",
    "ExercisePlan",
    "Plan",
    "Score",
    "ScoringError",
    "Term",
    "TermScore",
    "default_terms",
    "exercise_plan",
    "image_terms",
    "register_term",
    "rubric_for",
    "score_attempt",
    "score_session",
]

#: Comfortable contact-force band [N], warning force [N] (ultrasound.md).
FORCE_BAND_N = (2.0, 15.0)
FORCE_LIMIT_N = 20.0
#: Time thresholds as multiples of the planned time.
TIME_FULL_FACTOR = 1.25
TIME_ZERO_FACTOR = 2.5


# ----- terms ---------------------------------------------------------------------------------


#: A measure: (scored window, the whole attempt, the plan) → raw value.
Measure = Callable[[AttemptTrace, AttemptTrace, ExercisePlan], float]

#: Every known measure by term name; :func:`register_term` adds to it.
TERM_MEASURES: dict[str, Measure] = {}


def register_term(name: str) -> Callable[[Measure], Measure]:
    """Decorator: register ``measure`` under ``name`` (a term of that name can then be used)."""

    def decorator(measure: Measure) -> Measure:
        if name in TERM_MEASURES:
            raise ScoringError(f"term {name!r}: already registered")
        TERM_MEASURES[name] = measure
        return measure

    return decorator


@dataclass(frozen=True)
class Term:
    """One rubric term: a raw value mapped to points.

    Attributes:
        name: A registered measure (:data:`TERM_MEASURES`).
        weight: Points at full marks (a penalty: points subtracted), ≥ 0.
        full: Raw value at or beyond which the term earns full marks (a penalty: no penalty).
        zero: Raw value at or beyond which it earns zero (linear in between). Full < zero means
            lower is better; full > zero, higher is better.
        unit: The raw value's unit, for the breakdown.
        scale: "linear" or "step" (full marks up to ``full``, zero past it).
        penalty: Subtracts ``weight`` when past ``full`` instead of adding up to it.
        description: One line for the breakdown.
    """

    name: str
    weight: float
    full: float
    zero: float
    unit: str = ""
    scale: Literal["linear", "step"] = "linear"
    penalty: bool = False
    description: str = ""

    def __post_init__(self) -> None:
        for key in ("weight", "full", "zero"):
            value = getattr(self, key)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise ScoringError(
                    f"term {self.name}: {key} must be a finite number, got {value!r}"
                )
        if self.weight < 0:
            raise ScoringError(f"term {self.name}: weight must be ≥ 0, got {self.weight!r}")
        if self.scale == "linear" and self.full == self.zero:
            raise ScoringError(f"term {self.name}: full and zero thresholds must differ")
        if self.scale not in ("linear", "step"):
            raise ScoringError(f"term {self.name}: scale must be 'linear' or 'step'")

    @property
    def max_points(self) -> float:
        return 0.0 if self.penalty else float(self.weight)

    def fraction(self, raw: float) -> float:
        """Share of full marks, 0..1, for a raw value (NaN counts as zero marks)."""
        if not math.isfinite(raw):
            return 0.0
        lower_better = self.full <= self.zero
        if self.scale == "step":
            ok = raw <= self.full if lower_better else raw >= self.full
            return 1.0 if ok else 0.0
        return float(np.clip((raw - self.zero) / (self.full - self.zero), 0.0, 1.0))

    def points(self, raw: float) -> float:
        f = self.fraction(raw)
        return -self.weight * (1.0 - f) if self.penalty else self.weight * f


@register_term("path_mean")
def _path_mean(window: AttemptTrace, whole: AttemptTrace, plan: ExercisePlan) -> float:
    return float(plan.plan.distance(window.tip_position).mean())


@register_term("path_max")
def _path_max(window: AttemptTrace, whole: AttemptTrace, plan: ExercisePlan) -> float:
    return float(plan.plan.distance(window.tip_position).max())


@register_term("orientation")
def _orientation(window: AttemptTrace, whole: AttemptTrace, plan: ExercisePlan) -> float:
    rot = Rotation.from_quat(window.tip_wxyz, scalar_first=True)
    rel = Rotation.from_matrix(plan.R_world_planned).inv() * rot
    return float(np.mean(rel.magnitude()))


@register_term("force_band")
def _force_band(window: AttemptTrace, whole: AttemptTrace, plan: ExercisePlan) -> float:
    low, high = FORCE_BAND_N
    return float(np.mean((window.force >= low) & (window.force <= high)))


@register_term("force_peak")
def _force_peak(window: AttemptTrace, whole: AttemptTrace, plan: ExercisePlan) -> float:
    return float(window.force.max())


@register_term("force_over_limit")
def _force_over_limit(window: AttemptTrace, whole: AttemptTrace, plan: ExercisePlan) -> float:
    dt = float(np.median(np.diff(whole.t))) if len(whole) > 1 else 0.0
    return float(np.count_nonzero(whole.force > FORCE_LIMIT_N)) * dt


@register_term("smoothness")
def _smoothness(window: AttemptTrace, whole: AttemptTrace, plan: ExercisePlan) -> float:
    try:
        return motion_metrics(window.t, window.tip_position).rms_jerk_m_s3
    except MotionDataError:
        return math.nan  # too short to tell: zero marks


@register_term("time")
def _time(window: AttemptTrace, whole: AttemptTrace, plan: ExercisePlan) -> float:
    return plan.plan.completion_time(whole.t, whole.tip_position)


@register_term("coverage")
def _coverage(window: AttemptTrace, whole: AttemptTrace, plan: ExercisePlan) -> float:
    return plan.plan.coverage(whole.tip_position)


def default_terms(plan: ExercisePlan | None = None) -> list[Term]:
    """The default rubric (weights sum to 100); time thresholds scale with the planned time."""
    planned = plan.planned_time if plan is not None else 1.0
    deg = math.pi / 180.0
    return [
        Term("path_mean", 20, 0.2e-3, 2e-3, "m", description="mean distance to the planned path"),
        Term("path_max", 10, 0.5e-3, 5e-3, "m", description="largest distance to the plan"),
        Term("orientation", 10, 0.2 * deg, 2 * deg, "rad", description="mean rotation from plan"),
        Term("force_band", 10, 0.9, 0.5, "share", description="time share in 2–15 N"),
        Term("force_peak", 5, 15.0, 20.0, "N", description="largest contact force"),
        Term("smoothness", 15, 2.0, 10.0, "m/s³", description="RMS jerk of the tip"),
        Term(
            "time",
            10,
            TIME_FULL_FACTOR * planned,
            TIME_ZERO_FACTOR * planned,
            "s",
            description=f"time to complete (planned {planned:.2f} s)",
        ),
        Term("coverage", 20, 0.95, 0.5, "share", description="planned length visited within 1 mm"),
        Term(
            "force_over_limit",
            25,
            0.0,
            0.0,
            "s",
            scale="step",
            penalty=True,
            description="time above 20 N: any is a 25-point penalty",
        ),
    ]


#: Image terms → the key of the image measures they read (`app.training.images`).
IMAGE_TERMS: dict[str, str] = {
    "image_width_gain": "width_gain_ratio",
    "image_peak": "peak_ratio",
}


def image_terms() -> list[Term]:
    """The image terms of a STRATUS exercise (see the module docstring for the thresholds)."""
    return [
        Term(
            "image_width_gain",
            10,
            0.95,
            0.55,
            "ratio",
            description="lateral width gain of the synthetic aperture over the ideal sweep's",
        ),
        Term(
            "image_peak",
            10,
            0.89,
            0.5,
            "ratio",
            description="synthetic-aperture wire peak over the ideal sweep's",
        ),
    ]


_NO_CONTACT = {"force_band": 0.0, "path_mean": 25.0, "coverage": 25.0}

#: Per-exercise weights (changes to :func:`default_terms`); see the module docstring.
EXERCISE_WEIGHTS: dict[str, dict[str, float]] = {
    "stratus_force": {"path_mean": 10.0, "coverage": 10.0},
    "stratus_line": {"force_band": 0.0, "path_mean": 15.0, "coverage": 15.0},
    "curve_follow": _NO_CONTACT,
    "lkt2005_curve": _NO_CONTACT,
    "plane_guard": _NO_CONTACT,
    "free": {"force_band": 0.0, "orientation": 0.0, "path_mean": 30.0, "coverage": 30.0},
    "curved_sweep": {"orientation": 0.0, "force_band": 20.0},
    "rcm_pivot": {
        "orientation": 0.0,
        "force_band": 0.0,
        "force_peak": 10.0,
        "smoothness": 25.0,
        "time": 15.0,
    },
    "wrist_singularity": {
        "orientation": 0.0,
        "force_band": 0.0,
        "force_peak": 10.0,
        "smoothness": 25.0,
        "time": 15.0,
    },
}


def rubric_for(plan: ExercisePlan) -> list[Term]:
    """The rubric of an exercise: the default terms, and the image terms of a STRATUS
    exercise, with its weights (EXERCISE_WEIGHTS)."""
    weights = EXERCISE_WEIGHTS.get(plan.exercise, {} if plan.contact else _NO_CONTACT)
    terms = default_terms(plan) + (image_terms() if plan.imaging else [])
    return [dataclasses.replace(term, weight=weights.get(term.name, term.weight)) for term in terms]


# ----- scoring -------------------------------------------------------------------------------


@dataclass(frozen=True)
class TermScore:
    """One line of the breakdown.

    Attributes:
        raw: The measured value; None for an image term without a value (pending, failed).
        pending: An image term whose reconstruction has not finished (0 points meanwhile).
        note: Why an image term has no value (pending, or the reconstruction's error).
    """

    name: str
    raw: float | None
    unit: str
    points: float
    max_points: float
    full: float
    zero: float
    description: str
    pending: bool = False
    note: str = ""


@dataclass(frozen=True)
class Score:
    """A scored attempt: total 0–100 and the breakdown, plus the motion metrics.

    Attributes:
        image: The image measures the image terms read (STRATUS exercises), with their
            ``state`` (pending, done, failed); None without image terms.
    """

    exercise: str
    total: float
    terms: tuple[TermScore, ...]
    motion: dict[str, float | int] | None
    image: dict[str, Any] | None = None

    @property
    def pending(self) -> bool:
        """Whether image terms wait for their reconstruction (the total lacks them)."""
        return any(term.pending for term in self.terms)

    def term(self, name: str) -> TermScore:
        for term in self.terms:
            if term.name == name:
                return term
        raise UnknownNameError(f"unknown term {name!r}; terms: {[t.name for t in self.terms]}")

    def breakdown(self) -> list[dict[str, Any]]:
        return [dataclasses.asdict(term) for term in self.terms]

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "exercise": self.exercise,
            "total": self.total,
            "terms": self.breakdown(),
            "motion": self.motion,
        }
        if self.image is not None:
            out["image"] = self.image
            out["pending"] = self.pending
        return out


def _image_line(term: Term, image: Mapping[str, Any] | None) -> TermScore:
    """An image term's line: from the image measures, or pending / failed (0 points)."""
    state = None if image is None else image.get("state")
    raw: float | None = None
    pending, note = False, ""
    if state == "done":
        value = image.get(IMAGE_TERMS[term.name]) if image is not None else None
        raw = None if value is None else float(value)
        if raw is None or not math.isfinite(raw):
            raw, note = None, "not measurable on the image (no −6 dB width)"
    elif state == "failed":
        error = "" if image is None else str(image.get("error") or "")
        note = f"no image: {error}" if error else "no image"
    else:
        pending, note = True, "pending: the synthetic aperture is being reconstructed"
    return TermScore(
        name=term.name,
        raw=raw,
        unit=term.unit,
        points=term.points(math.nan if raw is None else raw),
        max_points=term.max_points,
        full=term.full,
        zero=term.zero,
        description=term.description,
        pending=pending,
        note=note,
    )


def score_attempt(
    trace: AttemptTrace,
    plan: ExercisePlan,
    terms: Sequence[Term] | None = None,
    *,
    image: Mapping[str, Any] | None = None,
) -> Score:
    """Score an attempt against its exercise's plan (``terms``: default :func:`rubric_for`).

    Args:
        image: The attempt's image measures (`app.training.images.image_measures`, with
            ``state`` "done", or ``{"state": "failed", "error": ...}``); None or
            ``{"state": "pending"}``: the image terms are pending (0 points until rescored).

    Raises:
        ScoringError: A term names no registered measure.
    """
    terms = rubric_for(plan) if terms is None else list(terms)
    window = trace.window(plan.start)
    lines = []
    for term in terms:
        if term.name in IMAGE_TERMS:
            lines.append(_image_line(term, image))
            continue
        measure = TERM_MEASURES.get(term.name)
        if measure is None:
            raise ScoringError(
                f"term {term.name!r}: no such measure; registered: "
                f"{sorted([*TERM_MEASURES, *IMAGE_TERMS])}"
            )
        raw = float(measure(window, trace, plan))
        lines.append(
            TermScore(
                name=term.name,
                raw=raw,
                unit=term.unit,
                points=term.points(raw),
                max_points=term.max_points,
                full=term.full,
                zero=term.zero,
                description=term.description,
            )
        )
    total = float(np.clip(sum(line.points for line in lines), 0.0, 100.0))
    try:
        motion: dict[str, float | int] | None = motion_metrics(
            trace.t, trace.tip_position
        ).as_dict()
    except MotionDataError:
        motion = None
    has_image = any(term.name in IMAGE_TERMS for term in terms)
    summary = None
    if has_image:
        summary = {"state": "pending"} if image is None else _jsonable(image)
    return Score(
        exercise=plan.exercise, total=total, terms=tuple(lines), motion=motion, image=summary
    )


def _jsonable(image: Mapping[str, Any]) -> dict[str, Any]:
    """The image measures as kept in the score: non-finite numbers as None."""
    return {
        key: None if isinstance(value, float) and not math.isfinite(value) else value
        for key, value in image.items()
    }


def score_session(session: Any, plan: ExercisePlan | None = None) -> Score:
    """Score a live (or finished) Session's trace against its exercise's plan."""
    plan = exercise_plan(session.exercise) if plan is None else plan
    return score_attempt(AttemptTrace.from_recorder(session.recorder), plan)
