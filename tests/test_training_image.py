"""The training score's image terms (app/training/images.py): real sessions, real pymust.

Each reconstruction takes seconds: the attempts are made once per module, and the ideal sweep's
reconstruction is cached by the code itself (in the process and in the store).
"""

from __future__ import annotations

import dataclasses
import re
import sqlite3
import threading
from pathlib import Path

import numpy as np
import pytest

from app.exercise import load_exercise
from app.operators import freehand_operator
from app.session import Session
from app.stratus_sa.jobs import ReconstructionJobs, run_request
from app.training.attempts import AttemptRecording, report_data, stored_trace, trainee_id_for
from app.training.images import (
    ImageScorer,
    ideal_reference,
    ideal_sweep,
    image_measures,
    reference_key,
    request_for,
)
from app.training.migrations import MIGRATIONS, apply_migrations
from app.training.plan import exercise_plan
from app.training.report import report_document, report_html, report_png
from app.training.scoring import IMAGE_TERMS, score_attempt
from app.training.store import Attempt, TrainingStore

EXERCISE = "stratus_line"


def _attempt(
    store: TrainingStore,
    *,
    guided: bool,
    freehand: bool = False,
    seconds: float | None = None,
    image: str = "auto",
) -> Attempt:
    """A real attempt at stratus_line: the scripted hand, or the freehand hand (fixtures off)."""
    session = Session.load(EXERCISE)
    if freehand:
        session.operator = freehand_operator(
            session.exercise.operator,
            start_position=session.handle.position,
            start_wxyz=session.start_wxyz,
            seed=session.seed,
        )
    recording = AttemptRecording(
        store, session, trainee_id=trainee_id_for(store, "Ana"), guided=guided
    )
    duration = session.duration if seconds is None else seconds
    for _ in range(int(round(duration / session.sim.control_dt))):
        session.step()
        recording.after_step()
    return recording.finish(image=image)  # type: ignore[arg-type]


def _image_points(attempt: Attempt) -> float:
    assert attempt.score is not None
    return sum(t["points"] for t in attempt.score["terms"] if t["name"] in IMAGE_TERMS)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory):
    with TrainingStore(tmp_path_factory.mktemp("image") / "records.db") as s:
        yield s


@pytest.fixture(scope="module")
def guided(store: TrainingStore) -> Attempt:
    return _attempt(store, guided=True)


@pytest.fixture(scope="module")
def freehand(store: TrainingStore) -> Attempt:
    return _attempt(store, guided=False, freehand=True)


def test_guided_and_unguided_attempts_are_scored_on_their_image_and_guided_scores_higher(
    store: TrainingStore, guided: Attempt, freehand: Attempt
):
    for attempt in (guided, freehand):
        assert attempt.outcome == "finished" and attempt.score is not None
        assert attempt.score["image"]["state"] == "done"
        assert attempt.score["pending"] is False
        terms = {t["name"]: t for t in attempt.score["terms"]}
        assert set(IMAGE_TERMS) <= set(terms)
        assert sum(t["max_points"] for t in terms.values()) == pytest.approx(100.0)
        for name in IMAGE_TERMS:
            assert terms[name]["raw"] is not None and terms[name]["max_points"] == 10
        record = store.attempt_image(attempt.id)
        assert record is not None and record.state == "done"
        assert set(record.images) == {"single", "synthetic"}
        assert all(png.startswith(b"\x89PNG") for png in record.images.values())
    g, f = store.attempt_image(guided.id), store.attempt_image(freehand.id)
    assert g is not None and f is not None
    # Measured: guided 0.22 mm wide, freehand (1.8° rms of wander) 0.31 mm.
    assert g.measures["synthetic"]["fwhm_lateral_mm"] < 0.25
    assert f.measures["synthetic"]["fwhm_lateral_mm"] > 0.28
    assert g.measures["width_gain_ratio"] > 0.95 and g.measures["peak_ratio"] > 0.9
    assert f.measures["width_gain_ratio"] < 0.8 and f.measures["peak_ratio"] < 0.85
    assert _image_points(guided) == pytest.approx(20.0)
    assert _image_points(freehand) < 15.0
    assert _image_points(guided) - _image_points(freehand) > 5.0


def test_the_ideal_sweep_gets_full_marks_on_the_image_terms(store: TrainingStore, guided: Attempt):
    exercise = load_exercise(EXERCISE)
    plan = exercise_plan(exercise)
    cached, _ = ideal_reference(exercise, plan, store)  # made by the first attempt's scoring
    assert store.image_reference(reference_key(exercise, plan)) is not None
    sweep = ideal_sweep(plan)
    assert np.allclose(sweep.p_world_probe[:, [0, 2]], plan.plan.vertices[0, [0, 2]])
    assert np.ptp(sweep.p_world_probe[:, 1]) == pytest.approx(plan.plan.length, abs=1e-4)
    # Reconstructed afresh (not from the cache), scored as an attempt's image.
    again, _ = run_request(request_for(sweep, exercise, plan, source="ideal again"))
    measures = image_measures(again, cached)
    assert measures["width_gain_ratio"] == pytest.approx(1.0, abs=1e-9)
    assert measures["peak_ratio"] == pytest.approx(1.0, abs=1e-9)
    assert measures["ideal_width_gain"] > 2.5  # 0.63 mm → 0.22 mm
    score = score_attempt(stored_trace(store, guided.id), plan, image=measures)
    for name in IMAGE_TERMS:
        line = score.term(name)
        assert line.points == line.max_points == 10


def _sa_section(page: str) -> str:
    return page[page.index("Synthetic-aperture image of the wire") :]


def test_the_report_shows_both_images_with_their_numbers(
    store: TrainingStore, guided: Attempt, freehand: Attempt
):
    for attempt in (guided, freehand):
        page = report_html(report_data(store, attempt.id, frames=1))
        section = _sa_section(page)
        images = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,', section)
        assert images == ["single pose", "synthetic aperture"]
        record = store.attempt_image(attempt.id)
        assert record is not None
        width = record.measures["synthetic"]["fwhm_lateral_mm"]
        assert f"{width:.3f} mm" in section
        assert f"{record.measures['peak_ratio']:.3f}" in section
        assert "Pending" not in page
        assert "image_width_gain" in page and "image_peak" in page


def test_the_printable_report_draws_both_images_too(store: TrainingStore, guided: Attempt):
    data = report_data(store, guided.id, frames=1)

    def pictures(figure: object) -> int:
        return sum(len(ax.images) for ax in figure.axes)  # type: ignore[attr-defined]

    with_image = pictures(report_document(data))
    without = pictures(report_document(dataclasses.replace(data, image=None)))
    assert with_image == without + 2
    assert report_png(data).startswith(b"\x89PNG")


def test_a_failing_reconstruction_is_recorded_and_scores_zero_not_raised(store: TrainingStore):
    # 1.5 s: the probe has moved 10 mm of the 60 mm, and no pose is within 9.6 mm of the wire.
    attempt = _attempt(store, guided=True, seconds=1.5)
    assert attempt.outcome == "finished" and attempt.score is not None
    record = store.attempt_image(attempt.id)
    assert record is not None and record.state == "failed"
    assert "of the wire" in (record.error or "")
    terms = {t["name"]: t for t in attempt.score["terms"]}
    for name in IMAGE_TERMS:
        assert terms[name]["points"] == 0 and terms[name]["raw"] is None
        assert "of the wire" in terms[name]["note"]
    assert attempt.score["image"]["state"] == "failed"
    page = report_html(report_data(store, attempt.id, frames=0))
    assert "No image:" in _sa_section(page)


def test_a_simulation_thread_alongside_leaves_the_image_pending_for_the_worker(
    store: TrainingStore, guided: Attempt
):
    """Stepped by another live thread (a server's simulation), finish() does not reconstruct:
    the image terms are pending, and `ImageScorer` completes them in a worker process."""
    session = Session.load(EXERCISE)
    recording = AttemptRecording(store, session, trainee_id=trainee_id_for(store, "Bo"))
    stepped, release = threading.Event(), threading.Event()

    def simulation() -> None:
        for _ in range(int(round(session.duration / session.sim.control_dt))):
            session.step()
            recording.after_step()
        stepped.set()
        release.wait(60)

    thread = threading.Thread(target=simulation, name="simulation", daemon=True)
    thread.start()
    try:
        assert stepped.wait(120)
        attempt = recording.finish()
    finally:
        release.set()
        thread.join()
    assert attempt.score is not None and attempt.score["pending"] is True
    terms = {t["name"]: t for t in attempt.score["terms"]}
    assert all(terms[n]["pending"] and terms[n]["points"] == 0 for n in IMAGE_TERMS)
    pending_total = attempt.score["total"]
    page = report_html(report_data(store, attempt.id, frames=0))
    assert "Pending" in _sa_section(page) and "reload the page" in page
    assert attempt.id in store.pending_images()

    jobs = ReconstructionJobs()
    try:
        scorer = ImageScorer(store, jobs=jobs)
        assert scorer.submit(attempt.id)
        assert not scorer.submit(attempt.id)  # already under way
        scorer.wait(attempt.id, timeout=180)
    finally:
        jobs.close()
    done = store.attempt(attempt.id)
    assert done.score is not None and done.score["pending"] is False
    assert store.attempt_image(attempt.id).state == "done"  # type: ignore[union-attr]
    # The same sweep as the guided attempt's (same seed): the same image and score.
    assert done.score["total"] == pytest.approx(guided.score["total"], abs=1e-6)  # type: ignore[index]
    assert done.score["total"] == pytest.approx(pending_total + 20.0, abs=1e-6)
    assert attempt.id not in store.pending_images()


def test_a_store_of_the_first_schema_opens_and_gains_the_image_tables(tmp_path: Path):
    path = tmp_path / "old.db"
    conn = sqlite3.connect(path, isolation_level=None)
    apply_migrations(conn, MIGRATIONS[:1])
    conn.execute("INSERT INTO trainees (name, created) VALUES ('Ana', 0)")
    conn.execute(
        "INSERT INTO attempts (trainee_id, exercise, guided, parameters, seed, started, ended, "
        "outcome, score) VALUES (1, 'stratus_line', 1, '{}', 0, 0, 1, 'finished', "
        '\'{"total": 80.0, "terms": []}\')'
    )
    conn.close()
    with TrainingStore(path) as store:
        assert store.applied_migrations == [m.version for m in MIGRATIONS[1:]]
        assert store.attempt(1).score == {"total": 80.0, "terms": []}
        assert store.attempt_image(1) is None
        assert store.pending_images() == []
