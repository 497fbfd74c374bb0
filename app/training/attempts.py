"""Recording a Session as a trainee's attempt: 100 Hz samples into the store while it runs.

The same recording serves a headless scripted attempt (`scanguide run … --trainee NAME`) and,
on the simulation thread, a live one: `after_step()` after every control step costs a queue
append every tenth step at 500 Hz (the writer thread does the disk work).

An unguided attempt has every fixture off: they still define the plan it is scored against.

A STRATUS exercise's attempt is scored on its synthetic-aperture image too (`app.training.images`):
`AttemptRecording.finish` reconstructs it at once where no simulation runs alongside, and
otherwise leaves the image terms pending for the server's worker process.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping, Sequence
from typing import Any, Literal

from app.alarms import disabled_fixture_errors
from app.exercise import Exercise, load_exercise
from app.session import Session

from .errors import UnknownTraineeError
from .report import ImageSection, ReportData, Term, bmode_frames
from .sample_writer import SampleRow, SampleWriter
from .scoring import AttemptTrace, Score, exercise_plan, score_attempt
from .store import Attempt, TrainingStore, exercise_parameters
from .trace import ScoringError

log = logging.getLogger(__name__)

#: Samples per second kept of an attempt [Hz].
SAMPLE_RATE = 100.0


def stored_trace(store: TrainingStore, attempt_id: int) -> AttemptTrace:
    """An attempt's stored samples as a trace to score or draw."""
    samples = store.samples(attempt_id)
    return AttemptTrace(
        t=samples.t,
        tip_position=samples.tip_position,
        tip_wxyz=samples.tip_wxyz,
        force=samples.force_n,
        fixture_errors=samples.fixture_errors,
    )


def score_stored_attempt(store: TrainingStore, attempt_id: int, exercise: Exercise) -> Score:
    """Score an attempt from what was stored of it (the record, not the live session)."""
    return score_attempt(stored_trace(store, attempt_id), exercise_plan(exercise))


def trainee_id_for(store: TrainingStore, name: str) -> int:
    """The id of the trainee called ``name``, who is added if new."""
    try:
        return store.trainee_by_name(name).id
    except UnknownTraineeError:
        return store.add_trainee(name).id


class AttemptRecording:
    """Records ``session`` as an attempt of ``trainee_id`` from now on.

    Args:
        store: The open training store.
        session: The session to record (its fixtures are turned off if not ``guided``).
        trainee_id: Who makes the attempt.
        guided: Whether the virtual fixtures are on.
        overrides: The ``key=value`` overrides the session was loaded with (kept with it).
        plan_step: ``(plan, step)`` names when the attempt is a step of a training plan
            (`app.training.curriculum`); kept as the parameters ``plan`` and ``step``.
    """

    def __init__(
        self,
        store: TrainingStore,
        session: Session,
        *,
        trainee_id: int,
        guided: bool = True,
        overrides: Sequence[str] = (),
        plan_step: tuple[str, str] | None = None,
    ) -> None:
        if not guided:
            for fixture in session.fixtures:
                fixture.enabled = False
        self.store = store
        self.session = session
        parameters = exercise_parameters(session.exercise, overrides)
        if plan_step is not None:
            parameters["plan"], parameters["step"] = plan_step
        self.attempt = store.start_attempt(
            trainee_id,
            session.exercise.name,
            guided=guided,
            parameters=parameters,
            seed=session.seed,
        )
        self._every = max(1, round(1.0 / (SAMPLE_RATE * session.sim.control_dt)))
        self._steps = 0
        self._stepper: threading.Thread | None = None  # the thread that steps the session
        self.t0 = session.sim.time  # [s]: the samples' t counts from here
        self._writer = SampleWriter(store, self.attempt.id)

    def after_step(self) -> None:
        """Call after each control step: every ``1/SAMPLE_RATE`` s a sample is queued."""
        if self._stepper is None:
            self._stepper = threading.current_thread()
        self._steps += 1
        if self._steps % self._every == 0:
            state = self.session.state_view()
            row = SampleRow.from_state(state, t=state.time - self.t0)
            off = self._errors_of_disabled_fixtures()
            if off:
                row = row._replace(fixture_errors={**row.fixture_errors, **off})
            self._writer.put(row)

    def _errors_of_disabled_fixtures(self) -> dict[str, float]:
        """The controller leaves a fixture that is off out of the QP and unmeasured; an attempt
        still measures it (m or rad), so that an unguided run shows what guidance would have
        held (at the configuration the state was read at)."""
        return disabled_fixture_errors(self.session.controller)

    def event(self, kind: str, detail: Mapping[str, Any] | None = None) -> None:
        """Record an event (a fixture toggled, a parameter changed, …) at the current time."""
        self._writer.put_event(self.session.sim.time - self.t0, kind, detail)

    def finish(self, *, image: Literal["auto", "here", "later"] = "auto") -> Attempt:
        """Flush every sample, score the attempt from them and mark it finished (with no
        score if it is too short to score: a finish right after the start).

        Args:
            image: For a STRATUS exercise, where its synthetic aperture is reconstructed:
                "here" (now, in this thread: seconds), "later" (the image terms stay pending
                for `app.training.images.ImageScorer`), or "auto": "here" unless another
                thread, still alive, stepped the session (a simulation thread: a
                reconstruction here would hold the GIL against it).
        """
        self._writer.close()
        exercise = self.session.exercise
        attempt_id = self.attempt.id
        imaging = bool(exercise.stratus)
        if imaging:
            self.store.set_attempt_image(attempt_id, "pending")
        try:
            score = score_stored_attempt(self.store, attempt_id, exercise)
        except ScoringError as exc:
            log.info("attempt %d finished unscored: %s", attempt_id, exc)
            if imaging:
                self.store.set_attempt_image(
                    attempt_id, "failed", measures={"state": "failed"}, error=f"not scored: {exc}"
                )
            return self.store.finish_attempt(attempt_id, score=None)
        finished = self.store.finish_attempt(attempt_id, score=score.as_dict())
        if imaging and self._image_here(image):
            from .images import complete_image

            complete_image(self.store, attempt_id, exercise)
            finished = self.store.attempt(attempt_id)
        return finished

    def _image_here(self, mode: str) -> bool:
        if mode not in ("auto", "here", "later"):
            raise ValueError(f"image must be 'auto', 'here' or 'later', got {mode!r}")
        if mode != "auto":
            return mode == "here"
        stepper = self._stepper
        return stepper is None or stepper is threading.current_thread() or not stepper.is_alive()

    def abort(self) -> Attempt:
        """Flush every sample and mark the attempt aborted (e.g. Ctrl-C)."""
        self._writer.close()
        return self.store.abort_attempt(self.attempt.id)

    def interrupt(self) -> Attempt:
        """Flush every sample and mark the attempt interrupted (its server went away)."""
        self._writer.close()
        return self.store.interrupt_attempt(self.attempt.id)


def report_data(store: TrainingStore, attempt_id: int, *, frames: int = 4) -> ReportData:
    """What the report of a stored attempt shows: its samples against its exercise's plan.

    The exercise is loaded with the overrides the attempt was run with (kept in its parameters
    by `exercise_parameters`), so that the plan and the tolerance band are the ones it ran.
    """
    from .errors import RecordValueError
    from .report import ReportError

    attempt = store.attempt(attempt_id)
    trainee = store.trainee(attempt.trainee_id)
    overrides = attempt.parameters.get("overrides", [])
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise RecordValueError(
            f"attempt {attempt.id}: parameters.overrides must be a list of key=value strings, "
            f"got {overrides!r:.200}"
        )
    exercise = load_exercise(attempt.exercise, overrides)
    plan = exercise_plan(exercise)
    samples = store.samples(attempt_id)
    if samples.t.size < 2:
        raise ReportError(
            f"attempt {attempt.id} has {samples.t.size} samples: too few for a report (at least 2)"
        )
    trace = stored_trace(store, attempt_id)
    tolerance = _guiding_tolerance(exercise) if attempt.guided else None
    score = attempt.score
    breakdown = [
        Term(
            name=term["name"],
            points=float(term["points"]),
            maximum=float(term["max_points"]),
            detail=_detail(term),
        )
        for term in (score or {}).get("terms", [])
    ]
    mode = "guided" if attempt.guided else "unguided"
    return ReportData(
        title=f"{trainee.name}: {attempt.exercise}, {mode}, attempt {attempt.id}",
        t=trace.t,
        path_error=plan.plan.distance(trace.tip_position),
        tip_xy=trace.tip_position[:, :2],
        plan_xy=plan.plan.vertices[:, :2],
        force=trace.force,
        path_tolerance=tolerance,
        score=None if score is None else float(score["total"]),
        breakdown=breakdown,
        frames=bmode_frames(trace.t, trace.tip_position, trace.tip_wxyz, trace.force, count=frames),
        facts=[
            ("outcome", attempt.outcome),
            ("seed", str(attempt.seed)),
            ("samples", f"{samples.t.size} over {float(samples.t[-1] - samples.t[0]):.1f} s"),
        ],
        image=_image_section(store, attempt) if exercise.stratus else None,
    )


def _detail(term: Mapping[str, Any]) -> str:
    """A breakdown line's measured value (an image term without one: why)."""
    raw = term.get("raw")
    if raw is None:
        return str(term.get("note") or "no value")
    return f"{raw:.4g} {term['unit']}".strip()


def _image_section(store: TrainingStore, attempt: Attempt) -> ImageSection:
    """The report's synthetic-aperture section from the attempt's image record."""
    record = store.attempt_image(attempt.id)
    if record is None:
        if attempt.outcome == "running":
            why = "the attempt is still running"
        elif attempt.outcome == "finished":
            why = "the attempt was scored before its image was"
        else:
            why = f"the attempt was {attempt.outcome}, not finished"
        return ImageSection(state="none", error=why)
    m = record.measures
    if record.state != "done":
        return ImageSection(state=record.state, error=record.error)

    def mm(side: str, key: str) -> str:
        value = (m.get(side) or {}).get(key)
        return "—" if value is None else f"{value:.3f} mm"

    def number(key: str, fmt: str = ".3f") -> str:
        value = m.get(key)
        return "—" if value is None else format(value, fmt)

    rows = [
        ("lateral −6 dB width, single pose", mm("single", "fwhm_lateral_mm")),
        ("lateral −6 dB width, synthetic aperture", mm("synthetic", "fwhm_lateral_mm")),
        ("axial −6 dB width, synthetic aperture", mm("synthetic", "fwhm_axial_mm")),
        ("width gain (single / synthetic)", number("width_gain", ".2f")),
        ("ideal sweep's width gain", number("ideal_width_gain", ".2f")),
        ("width gain over the ideal's", number("width_gain_ratio")),
        ("wire peak over the ideal sweep's", number("peak_ratio")),
        ("poses summed (ideal sweep)", f"{m.get('poses')} ({m.get('ideal_poses')})"),
    ]
    return ImageSection(
        state="done",
        single_png=record.images.get("single"),
        synthetic_png=record.images.get("synthetic"),
        rows=rows,
    )


def _guiding_tolerance(exercise: Exercise) -> float | None:
    """The tolerance [m] of the exercise's first enabled tip-position fixture (the band to draw).

    A fixture turned off (e.g. by an override, ``fixtures.lateral_line.enabled=false``) guides
    nothing: it draws no band.
    """
    from app.fixtures.registry import make_fixture

    for spec in exercise.fixtures:
        if spec.get("frame") != "probe_tip" or spec.get("type") not in ("line", "curve", "surface"):
            continue
        fixture = make_fixture(spec)
        if fixture.enabled:
            return float(fixture.tolerance)
    return None
