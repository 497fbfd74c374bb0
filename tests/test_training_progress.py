"""A trainee's progress: scores over attempts per exercise, the curriculum ladder (passed, current,
locked) from attempts made at plan steps, and the trainee's page."""

from __future__ import annotations

import io
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from app.cli import main
from app.training.curriculum import load_plan
from app.training.errors import UnknownTraineeError
from app.training.progress import (
    ScorePoint,
    plan_attempts,
    progress_figure,
    score_series,
    trainee_page_html,
    trainee_progress,
)
from app.training.store import Attempt, TrainingStore

STEPS = [s.name for s in load_plan("stratus").steps]


def score_dict(total: float, exercise: str = "stratus_line") -> dict[str, Any]:
    """A score shaped like `Score.as_dict()`."""
    return {
        "exercise": exercise,
        "total": total,
        "terms": [
            {
                "name": "path_mean",
                "raw": 1e-4,
                "unit": "m",
                "points": total / 4,
                "max_points": 25.0,
                "full": 2e-4,
                "zero": 3e-3,
                "description": "mean distance to the plan",
            }
        ],
        "motion": {"duration_s": 6.5},
    }


def made(
    store: TrainingStore,
    trainee_id: int,
    total: float | None,
    *,
    exercise: str = "stratus_line",
    guided: bool = True,
    plan: str | None = "stratus",
    step: str | None = None,
    outcome: str = "finished",
) -> Attempt:
    """An attempt written straight into the store with a chosen score (None: unscored)."""
    parameters: dict[str, Any] = {"overrides": []}
    if plan is not None and step is not None:
        parameters |= {"plan": plan, "step": step}
    attempt = store.start_attempt(
        trainee_id, exercise, guided=guided, parameters=parameters, seed=0
    )
    if outcome == "aborted":
        return store.abort_attempt(attempt.id)
    if outcome == "running":
        return attempt
    return store.finish_attempt(
        attempt.id, score=None if total is None else score_dict(total, exercise)
    )


@pytest.fixture
def store(tmp_path: Path) -> Iterator[TrainingStore]:
    with TrainingStore(tmp_path / "records.db") as s:
        yield s


def test_the_ladder_marks_the_first_step_not_passed_as_current(store: TrainingStore) -> None:
    ana = store.add_trainee("Ana").id
    made(store, ana, 95.0, step="hard_fixtures")  # pass mark 90: passed
    made(store, ana, 80.0, step="wider_line")  # pass mark 85: not yet
    made(store, ana, 88.0, step="wider_line")  # … now passed, best 88
    made(store, ana, 70.0, step="widest_line")  # pass mark 80: the current step
    made(store, ana, 72.0, step="widest_line", guided=False)
    made(store, ana, 99.0, step="widest_line", plan="another")  # another plan: does not count
    made(store, ana, 100.0)  # no plan step: does not count
    made(store, ana, None, step="widest_line", outcome="aborted")  # unscored: does not count
    made(store, ana, None, step="widest_line", outcome="running")
    made(store, ana, 100.0, step="no_such_step")  # a step the plan does not have

    where = trainee_progress(store, ana, "stratus")
    assert where.plan == "stratus" and len(where.steps) == 7
    assert [s.state for s in where.steps] == ["passed", "passed", "current"] + ["locked"] * 4
    assert (where.current, where.current_index) == ("widest_line", 2)
    assert where.step_label == "3/7 widest_line" and not where.complete
    best = {s.name: (s.best, s.attempts) for s in where.steps}
    assert best["hard_fixtures"] == (95.0, 1)
    assert best["wider_line"] == (88.0, 2)
    assert best["widest_line"] == (72.0, 2)
    assert best["line_off"] == (None, 0)
    assert [s.pass_mark for s in where.steps[:3]] == [90.0, 85.0, 80.0]


def test_a_later_step_passed_early_shows_passed_but_does_not_move_the_current_one(
    store: TrainingStore,
) -> None:
    bo = store.add_trainee("Bo").id
    made(store, bo, 91.0, step="hard_fixtures")
    made(store, bo, 75.0, step="unguided", guided=False)  # pass mark 70, out of order
    where = trainee_progress(store, bo)
    states = {s.name: s.state for s in where.steps}
    assert states["unguided"] == "passed" and states["wider_line"] == "current"
    assert states["widest_line"] == "locked"
    assert where.step_label == "2/7 wider_line"


def test_passing_every_step_completes_the_plan(store: TrainingStore) -> None:
    cy = store.add_trainee("Cy").id
    plan = load_plan("stratus")
    for step in plan.steps:
        made(store, cy, step.pass_mark, step=step.name)  # exactly the pass mark passes
    where = trainee_progress(store, cy, plan)
    assert where.complete and where.current is None and where.step_label == "complete"
    assert {s.state for s in where.steps} == {"passed"}
    assert len(plan_attempts(plan, store.attempts(cy))) == len(plan.steps)


def test_score_series_per_exercise_in_order_guided_and_unguided_apart(
    store: TrainingStore,
) -> None:
    ana = store.add_trainee("Ana").id
    a1 = made(store, ana, 60.0)
    a2 = made(store, ana, 30.0, guided=False)
    made(store, ana, None, outcome="aborted")
    a4 = made(store, ana, 70.0, exercise="stratus_force")
    a5 = made(store, ana, 80.0)
    series = score_series(store.attempts(ana))
    assert list(series) == ["stratus_force", "stratus_line"]
    assert series["stratus_line"] == (
        ScorePoint(a1.id, 1, a1.started, 60.0, True),
        ScorePoint(a2.id, 2, a2.started, 30.0, False),
        ScorePoint(a5.id, 3, a5.started, 80.0, True),
    )
    assert [(p.attempt_id, p.number) for p in series["stratus_force"]] == [(a4.id, 1)]


def test_the_progress_plot_draws_guided_and_unguided(store: TrainingStore) -> None:
    ana = store.add_trainee("Ana").id
    for total, guided in [(60, True), (20, False), (75, True), (35, False), (90, True)]:
        made(store, ana, float(total), guided=guided)
    points = score_series(store.attempts(ana))["stratus_line"]
    png = progress_figure("stratus_line", points)
    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=int)
    assert image.shape[0] > 250 and image.shape[1] > 500
    blue = (image[..., 2] > 150) & (image[..., 0] < 80)  # guided, #1f77b4
    orange = (image[..., 0] > 220) & (image[..., 1] > 100) & (image[..., 2] < 60)  # #ff7f0e
    assert blue.sum() > 200 and orange.sum() > 200
    # The unguided line lies below the guided one (lower scores are lower on the plot).
    assert np.mean(np.nonzero(orange)[0]) > np.mean(np.nonzero(blue)[0])
    empty = np.asarray(Image.open(io.BytesIO(progress_figure("free", ()))).convert("L"))
    assert empty.std() > 5  # axes and labels even without a point


@pytest.fixture
def recorded(tmp_path: Path) -> Path:
    """A real scripted attempt (1 s of stratus_line, guided) of Ana's, recorded by the CLI."""
    path = tmp_path / "recorded.db"
    assert (
        main(["run", "stratus_line", "--seconds", "1", "--trainee", "Ana", "--db", str(path)]) == 0
    )
    return path


def test_the_trainee_page_lists_attempts_plots_progress_and_shows_the_ladder(
    recorded: Path,
) -> None:
    with TrainingStore(recorded) as store:
        ana = store.trainee_by_name("Ana").id
        (real,) = store.attempts(ana)
        assert real.outcome == "finished" and real.score is not None
        made(store, ana, 95.0, step="hard_fixtures")
        made(store, ana, 40.0, step="wider_line", guided=False)
        forced = made(store, ana, 50.0, exercise="stratus_force")
        aborted = made(store, ana, None, outcome="aborted")
        page = trainee_page_html(store, ana)
        bo = store.add_trainee("Bo <b>").id
        other = trainee_page_html(store, bo)
    assert page.startswith("<!doctype html>") and "<h1>Ana</h1>" in page
    for attempt in (real, forced, aborted):
        assert f'href="/attempts/{attempt.id}"' in page
        assert f'href="/attempts/{attempt.id}/replay"' in page
    assert f'href="/training/{ana}">Train</a>' in page
    assert f"{real.score['total']:.1f}" in page
    # One plot per exercise with a scored attempt.
    assert (
        len(re.findall(r'<img alt="score over attempts at [^"]+" src="data:image/png', page)) == 2
    )
    # Both modes at stratus_line only: one comparison link.
    assert re.findall(r'href="(/trainees/\d+/compare/[^"]+)"', page) == [
        f"/trainees/{ana}/compare/stratus_line"
    ]
    states = re.findall(r'data-step="([^"]+)" data-state="([^"]+)"', page)
    assert states == [
        ("hard_fixtures", "passed"),
        ("wider_line", "current"),
        *((name, "locked") for name in STEPS[2:]),
    ]
    assert "✓" in page and "▶" in page and "current step 2/7 wider_line" in page
    # Only the site's own stylesheet and script, nothing from elsewhere.
    assert re.findall(r'(?:href|src)="(/static/[^"]+)"', page) == [
        "/static/style.css",
        "/static/sortable.js",
    ]
    assert not re.search(r'(src|href)="(https?:)?//', page)
    assert "Bo &lt;b&gt;" in other and "<b>" not in other.split("<body>")[1]
    assert "No attempt yet" in other and "No scored attempt yet" in other


def test_an_unknown_trainee_is_named(store: TrainingStore) -> None:
    with pytest.raises(UnknownTraineeError, match="unknown trainee id 42"):
        trainee_page_html(store, 42)
