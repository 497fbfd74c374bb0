"""Recording a real Session as an attempt: what is stored, and how it ends."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from app.exercise import load_exercise
from app.session import Session
from app.training.attempts import AttemptRecording
from app.training.store import TrainingStore


@pytest.fixture()
def store(tmp_path: Path) -> Iterator[TrainingStore]:
    with TrainingStore(tmp_path / "records.db") as store:
        yield store


def _record(store: TrainingStore, *, guided: bool, steps: int, **kwargs: object) -> int:
    session = Session(load_exercise("stratus_line"), seed=3)
    trainee = store.add_trainee(f"t{len(store.trainees())}").id
    recording = AttemptRecording(store, session, trainee_id=trainee, guided=guided, **kwargs)  # type: ignore[arg-type]
    for _ in range(steps):
        session.step()
        recording.after_step()
    return recording.finish().id


def test_an_unguided_attempt_still_measures_every_fixture(store: TrainingStore) -> None:
    unguided = store.samples(_record(store, guided=False, steps=3000))
    guided = store.samples(_record(store, guided=True, steps=3000))
    names = {"lateral_line", "beam_axis", "skin"}
    assert set(unguided.fixture_errors) == names == set(guided.fixture_errors)
    for name in names:
        assert not np.isnan(unguided.fixture_errors[name]).any(), name
    # Off, the scripted pushes go unopposed: 10 mm off the line and into the skin; on, held.
    assert np.max(unguided.fixture_errors["lateral_line"]) > 5e-3
    assert np.max(guided.fixture_errors["lateral_line"]) < 0.3e-3
    assert np.max(unguided.fixture_errors["skin"]) > 1e-3 >= np.max(guided.fixture_errors["skin"])


def test_a_plan_step_is_kept_with_the_parameters(store: TrainingStore) -> None:
    attempt = store.attempt(
        _record(store, guided=True, steps=200, plan_step=("stratus", "hard_fixtures"))
    )
    assert (attempt.parameters["plan"], attempt.parameters["step"]) == ("stratus", "hard_fixtures")


def test_finished_before_two_samples_is_finished_unscored(store: TrainingStore) -> None:
    attempt = store.attempt(_record(store, guided=True, steps=5))
    assert attempt.outcome == "finished" and attempt.score is None


def test_interrupted_keeps_every_sample_and_ends_at_the_last(store: TrainingStore) -> None:
    session = Session(load_exercise("stratus_line"), seed=3)
    trainee = store.add_trainee("Ana").id
    recording = AttemptRecording(store, session, trainee_id=trainee)
    for _ in range(500):
        session.step()
        recording.after_step()
    attempt = recording.interrupt()
    samples = store.samples(attempt.id)
    assert attempt.outcome == "interrupted" and len(samples) == 500 // 5  # 500 Hz → 100 Hz
    assert attempt.ended == pytest.approx(attempt.started + float(samples.t[-1]))
