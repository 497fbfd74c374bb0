"""The image terms of a STRATUS attempt: its synthetic aperture against the ideal sweep's.

A STRATUS exercise (a ``[stratus]`` table) is scored on the image its sweep makes, too
(`app.training.scoring`, the ``image_*`` terms). The attempt's stored poses from
``[stratus].start`` on are reconstructed (`app.stratus_sa.run.reconstruct_recording`: pymust
channel data at the recorded poses near the phantom's wire, synthetic-aperture DAS with the
tracked poses) and so is the **ideal sweep**: the plan's line (`app.training.plan`) at the
planned orientation, a pose every :data:`IDEAL_SPACING_M` (a 10 mm/s hand sampled at 100 Hz),
reconstructed the same way. The measures (:func:`image_measures`):

- ``width_gain_ratio``: the attempt's lateral −6 dB width gain (single pose / synthetic) over
  the ideal sweep's gain;
- ``peak_ratio``: the attempt's synthetic wire peak (``peak_at_wire``) over the ideal sweep's.

The ideal sweep is the same for every attempt at the same exercise settings: its reconstruction
is cached, in the process and in the store (``image_references``, by :func:`reference_key`).

**Where it runs.** A reconstruction is seconds of numpy and pymust. Next to a 500 Hz simulation
thread in the same process it would hold the GIL against it, so:

- `AttemptRecording.finish` scores an attempt at once when the thread finishing it is the one
  that stepped it (the CLI, a test: no simulation runs alongside), and reconstructs here
  (:func:`complete_image`);
- when another live thread stepped it (a server's or a station's simulation thread), the image
  terms are stored *pending* (0 points, flagged) and the server completes them in its
  reconstruction worker process (`app.stratus_sa.jobs.shared_jobs`) with :class:`ImageScorer`:
  its thread only waits for the worker (a sleep), then rescores the stored attempt.

A reconstruction that fails (e.g. the attempt never reached the wire) is recorded as
``failed`` with its reason, and the image terms score 0: scoring never raises for it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation

from .plan import ExercisePlan, exercise_plan
from .scoring import Score, score_attempt
from .store import AttemptImage, TrainingStore

if TYPE_CHECKING:
    from app.exercise import Exercise
    from app.stratus_sa.jobs import ReconstructionJobs, ReconstructionRequest
    from app.stratus_sa.poses import Sweep

log = logging.getLogger(__name__)

#: Pose spacing of the ideal sweep along the planned line [m] (10 mm/s at 100 Hz).
IDEAL_SPACING_M = 1e-4
#: Planned speed the ideal sweep's times assume [m/s] (only its velocity depends on it).
IDEAL_SPEED_M_S = 0.01
#: Bump when the ideal sweep or the reconstruction changes: cached references are then stale.
REFERENCE_VERSION = 1
#: The image measures' keys kept from a reconstruction, per image.
_KEPT = ("fwhm_lateral_mm", "fwhm_axial_mm", "sidelobe_db", "peak_at_wire", "peak_ratio")

# In-process cache of the ideal sweep's reconstruction, by reference key.
_REFERENCES: dict[str, tuple[dict[str, Any], dict[str, bytes]]] = {}
_REFERENCES_LOCK = threading.Lock()


def ideal_sweep(plan: ExercisePlan, *, spacing: float = IDEAL_SPACING_M) -> Sweep:
    """The ideal sweep: the planned line at the planned orientation, a pose every ``spacing``."""
    from app.stratus_sa.poses import Sweep

    v = np.asarray(plan.plan.vertices, dtype=float)
    s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(v, axis=0), axis=1))))
    along = np.arange(0.0, s[-1] + 1e-12, spacing)
    points = np.column_stack([np.interp(along, s, v[:, k]) for k in range(3)])
    wxyz = Rotation.from_matrix(plan.R_world_planned).as_quat(scalar_first=True)
    return Sweep(along / IDEAL_SPEED_M_S, points, np.tile(wxyz, (len(along), 1)))


def attempt_sweep(store: TrainingStore, attempt_id: int, plan: ExercisePlan) -> Sweep:
    """An attempt's stored poses from ``[stratus].start`` on (as the scoring window)."""
    from app.stratus_sa.poses import Sweep

    samples = store.samples(attempt_id)
    if samples.t.size == 0:
        return Sweep(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)))
    keep = samples.t >= samples.t[0] + plan.start - 1e-12
    return Sweep(
        np.asarray(samples.t[keep]),
        np.asarray(samples.tip_position[keep]),
        np.asarray(samples.tip_wxyz[keep]),
        np.asarray(samples.q[keep]),
    )


def reference_key(exercise: Exercise, plan: ExercisePlan) -> str:
    """What the ideal sweep's reconstruction depends on, hashed: its cache key."""
    spec = {
        "version": REFERENCE_VERSION,
        "stratus": exercise.stratus,
        "ends": np.round(plan.plan.vertices[[0, -1]], 7).tolist(),
        "R": np.round(plan.R_world_planned, 9).tolist(),
        "spacing": IDEAL_SPACING_M,
    }
    digest = hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()
    return f"{exercise.name}:{digest[:24]}"


def request_for(
    sweep: Sweep, exercise: Exercise, plan: ExercisePlan, *, source: str
) -> ReconstructionRequest:
    """A reconstruction of ``sweep`` as the exercise's STRATUS sweep (default options)."""
    from app.stratus_sa.jobs import ReconstructionRequest

    return ReconstructionRequest(
        t=np.asarray(sweep.t),
        p_world_probe=np.asarray(sweep.p_world_probe),
        q_world_probe=np.asarray(sweep.q_world_probe),
        q_joints=None if sweep.q_joints is None else np.asarray(sweep.q_joints),
        stratus=dict(exercise.stratus),
        R_world_ideal=np.asarray(plan.R_world_planned, dtype=float),
        options={"seed": 0},
        source=source,
    )


def _run(request: ReconstructionRequest) -> tuple[dict[str, Any], dict[str, bytes]]:
    from app.stratus_sa.jobs import run_request

    return run_request(request)


def cached_reference(
    store: TrainingStore | None, key: str
) -> tuple[dict[str, Any], dict[str, bytes]] | None:
    """The ideal sweep's reconstruction if it is cached (in this process, or in the store)."""
    with _REFERENCES_LOCK:
        found = _REFERENCES.get(key)
    if store is None:
        return found
    stored = store.image_reference(key)
    if stored is not None:
        if found is None:
            with _REFERENCES_LOCK:
                _REFERENCES[key] = stored
        return stored
    if found is not None:  # made here for another store: this one keeps it too
        store.put_image_reference(key, key.partition(":")[0], *found)
    return found


def keep_reference(
    store: TrainingStore | None,
    key: str,
    exercise: str,
    result: dict[str, Any],
    images: dict[str, bytes],
) -> None:
    """Cache the ideal sweep's reconstruction (in this process and in the store)."""
    with _REFERENCES_LOCK:
        _REFERENCES[key] = (result, images)
    if store is not None:
        store.put_image_reference(key, exercise, result, images)


def ideal_reference(
    exercise: Exercise, plan: ExercisePlan, store: TrainingStore | None = None
) -> tuple[dict[str, Any], dict[str, bytes]]:
    """The ideal sweep's reconstruction (result, PNGs), reconstructed here unless cached.

    Raises:
        ExerciseError: The ideal sweep cannot be reconstructed (no pose sees the wire).
    """
    key = reference_key(exercise, plan)
    found = cached_reference(store, key)
    if found is None:
        request = request_for(ideal_sweep(plan), exercise, plan, source=f"{exercise.name} ideal")
        found = _run(request)
        keep_reference(store, key, exercise.name, *found)
    return found


def _side(result: Mapping[str, Any], name: str) -> dict[str, Any]:
    return {key: result[name].get(key) for key in _KEPT}


def _ratio(a: Any, b: Any) -> float | None:
    if a is None or b is None or not float(b) > 0:
        return None
    return float(a) / float(b)


def image_measures(result: Mapping[str, Any], ideal: Mapping[str, Any]) -> dict[str, Any]:
    """The image terms' measures of an attempt's reconstruction against the ideal sweep's.

    Returns:
        state "done"; width_gain (single / synthetic lateral −6 dB width), ideal_width_gain,
        width_gain_ratio (their ratio), peak_ratio (synthetic peak_at_wire over the ideal's);
        single, synthetic, ideal_single, ideal_synthetic: each image's widths [mm], side-lobe
        level [dB] and peaks; poses, ideal_poses: how many poses were summed. A width that
        cannot be measured gives None (the term then scores 0).
    """
    gain = _ratio(result["single"]["fwhm_lateral_mm"], result["synthetic"]["fwhm_lateral_mm"])
    ideal_gain = _ratio(ideal["single"]["fwhm_lateral_mm"], ideal["synthetic"]["fwhm_lateral_mm"])
    return {
        "state": "done",
        "width_gain": gain,
        "ideal_width_gain": ideal_gain,
        "width_gain_ratio": _ratio(gain, ideal_gain),
        "peak_ratio": _ratio(
            result["synthetic"]["peak_at_wire"], ideal["synthetic"]["peak_at_wire"]
        ),
        "single": _side(result, "single"),
        "synthetic": _side(result, "synthetic"),
        "ideal_single": _side(ideal, "single"),
        "ideal_synthetic": _side(ideal, "synthetic"),
        "poses": result.get("poses"),
        "ideal_poses": ideal.get("poses"),
    }


def failed_measures(error: BaseException | str) -> dict[str, Any]:
    """The image measures of a reconstruction that failed: its reason, no values."""
    message = error if isinstance(error, str) else f"{type(error).__name__}: {error}"
    return {"state": "failed", "error": message}


def _image_input(image: AttemptImage | None) -> dict[str, Any] | None:
    """What `score_attempt` reads of an image record (None: pending)."""
    if image is None or image.state == "pending":
        return None
    if image.state == "failed":
        return {"state": "failed", "error": image.error or ""}
    return dict(image.measures)


def rescore(store: TrainingStore, attempt_id: int, exercise: Exercise) -> Score:
    """Score a stored attempt with its stored image record (pending: image terms pending)."""
    from .attempts import stored_trace

    plan = exercise_plan(exercise)
    image = store.attempt_image(attempt_id) if plan.imaging else None
    return score_attempt(stored_trace(store, attempt_id), plan, image=_image_input(image))


def record_image(
    store: TrainingStore,
    attempt_id: int,
    exercise: Exercise,
    *,
    result: Mapping[str, Any] | None,
    images: Mapping[str, bytes] | None,
    ideal: Mapping[str, Any] | None,
    error: BaseException | str | None = None,
) -> AttemptImage:
    """Store an attempt's reconstruction (or its failure) and rescore it with the image terms.

    A finished attempt's stored score is replaced; any other keeps its outcome and no score.
    """
    if error is None and result is not None and ideal is not None:
        measures = image_measures(result, ideal)
        record = store.set_attempt_image(attempt_id, "done", measures=measures, images=images)
    else:
        failed = failed_measures(error if error is not None else "no reconstruction")
        record = store.set_attempt_image(
            attempt_id, "failed", measures=failed, error=str(failed["error"])
        )
    if store.attempt(attempt_id).outcome == "finished":
        from .trace import ScoringError

        try:
            store.rescore_attempt(attempt_id, rescore(store, attempt_id, exercise).as_dict())
        except ScoringError as exc:  # too few samples: it was never scored either
            log.info("attempt %d: image recorded, not rescored: %s", attempt_id, exc)
    return record


def complete_image(store: TrainingStore, attempt_id: int, exercise: Exercise) -> AttemptImage:
    """Reconstruct an attempt's sweep and the ideal sweep *here*, record and rescore it.

    For a process with no simulation running alongside (the CLI, a test); a server uses
    :class:`ImageScorer`. A failing reconstruction is recorded as failed, never raised.
    """
    plan = exercise_plan(exercise)
    try:
        ideal, _ = ideal_reference(exercise, plan, store)
        sweep = attempt_sweep(store, attempt_id, plan)
        result, images = _run(request_for(sweep, exercise, plan, source=f"attempt {attempt_id}"))
    except Exception as exc:  # recorded: the image terms score 0 with the reason
        log.info("attempt %d: no synthetic-aperture image: %s", attempt_id, exc)
        return record_image(store, attempt_id, exercise, result=None, images=None, ideal=None,
                            error=exc)  # fmt: skip
    return record_image(store, attempt_id, exercise, result=result, images=images, ideal=ideal)


class ImageScorer:
    """Completes pending image terms in a reconstruction worker process (a server's way).

    ``submit(attempt_id)`` queues the attempt's sweep (and, unless cached, the ideal sweep's)
    on the worker (`app.stratus_sa.jobs`); a daemon thread waits for them, sleeping between
    looks at their status, then records the images and rescores the stored attempt. The
    simulation threads of the process never wait for it, and it never holds the GIL for long.

    Args:
        store: The training records.
        jobs: The reconstruction worker (default: the process's `shared_jobs()`).
        load: Loads an attempt's exercise (default: with the overrides it ran with).
        poll_s: How often the thread looks at the jobs [s].
        timeout_s: A job not done by then is recorded as failed [s].
    """

    def __init__(
        self,
        store: TrainingStore,
        *,
        jobs: ReconstructionJobs | None = None,
        load: Callable[[int], Exercise] | None = None,
        poll_s: float = 0.2,
        timeout_s: float = 600.0,
    ) -> None:
        self.store = store
        self._jobs = jobs
        self._load = load or (lambda attempt_id: attempt_exercise(store, attempt_id))
        self.poll_s, self.timeout_s = poll_s, timeout_s
        self._lock = threading.Lock()
        self._busy: dict[int, threading.Thread] = {}
        self._progress: dict[int, float] = {}

    def jobs(self) -> ReconstructionJobs:
        if self._jobs is None:
            from app.stratus_sa.jobs import shared_jobs

            self._jobs = shared_jobs()
        return self._jobs

    def progress(self, attempt_id: int) -> float | None:
        """The attempt's reconstruction progress 0..1 (None: not being reconstructed here)."""
        with self._lock:
            return self._progress.get(attempt_id)

    def submit(self, attempt_id: int) -> bool:
        """Complete the attempt's pending image in the worker; False if nothing to do (no
        pending image, or already under way)."""
        image = self.store.attempt_image(attempt_id)
        if image is None or image.state != "pending":
            return False
        with self._lock:
            if attempt_id in self._busy:
                return False
            thread = threading.Thread(
                target=self._complete, args=(attempt_id,), name=f"image-{attempt_id}", daemon=True
            )
            self._busy[attempt_id] = thread
            self._progress[attempt_id] = 0.0
        thread.start()
        return True

    def wait(self, attempt_id: int, timeout: float | None = None) -> None:
        """Wait until the attempt's image is no longer under way here."""
        with self._lock:
            thread = self._busy.get(attempt_id)
        if thread is not None:
            thread.join(timeout)

    def _await(self, job: int, attempt_id: int, share: tuple[float, float]) -> Any:
        jobs, deadline = self.jobs(), time.monotonic() + self.timeout_s
        while True:
            status = jobs.status(job)
            if status is None:
                raise RuntimeError(f"reconstruction job {job} was dropped")
            with self._lock:
                self._progress[attempt_id] = share[0] + (share[1] - share[0]) * status.progress
            if status.state == "done":
                return status
            if status.state == "failed":
                raise RuntimeError(status.error or "the reconstruction failed")
            if time.monotonic() > deadline:
                raise TimeoutError(f"reconstruction not done in {self.timeout_s:g} s")
            time.sleep(self.poll_s)

    def _complete(self, attempt_id: int) -> None:
        exercise: Exercise | None = None
        try:
            exercise = self._load(attempt_id)
            plan = exercise_plan(exercise)
            key = reference_key(exercise, plan)
            jobs = self.jobs()
            found = cached_reference(self.store, key)
            ideal_job = None
            if found is None:
                ideal_request = request_for(
                    ideal_sweep(plan), exercise, plan, source=f"{exercise.name} ideal"
                )
                ideal_job = jobs.submit(ideal_request)
            sweep = attempt_sweep(self.store, attempt_id, plan)
            job = jobs.submit(request_for(sweep, exercise, plan, source=f"attempt {attempt_id}"))
            if ideal_job is not None:
                done = self._await(ideal_job, attempt_id, (0.0, 0.5))
                keep_reference(self.store, key, exercise.name, done.result, done.images)
                found = (done.result, done.images)
            assert found is not None
            status = self._await(job, attempt_id, (0.5 if ideal_job else 0.0, 1.0))
            record_image(
                self.store,
                attempt_id,
                exercise,
                result=status.result,
                images=status.images,
                ideal=found[0],
            )
        except Exception as exc:  # recorded as failed: the image terms score 0 with the reason
            log.info("attempt %d: no synthetic-aperture image: %s", attempt_id, exc)
            try:
                if exercise is None:
                    self.store.set_attempt_image(
                        attempt_id, "failed", measures=failed_measures(exc), error=str(exc)
                    )
                else:
                    record_image(
                        self.store,
                        attempt_id,
                        exercise,
                        result=None,
                        images=None,
                        ideal=None,
                        error=exc,
                    )
            except Exception:
                log.exception("attempt %d: the image's failure could not be recorded", attempt_id)
        finally:
            with self._lock:
                self._busy.pop(attempt_id, None)
                self._progress.pop(attempt_id, None)


def attempt_exercise(store: TrainingStore, attempt_id: int) -> Exercise:
    """The exercise an attempt ran, with the overrides it ran with."""
    from app.exercise import load_exercise

    from .errors import RecordValueError

    attempt = store.attempt(attempt_id)
    overrides = attempt.parameters.get("overrides", [])
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise RecordValueError(
            f"attempt {attempt.id}: parameters.overrides must be a list of key=value strings, "
            f"got {overrides!r:.200}"
        )
    return load_exercise(attempt.exercise, overrides)
