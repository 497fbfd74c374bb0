"""The instructor's table: every trainee, their last attempt, score trend, curriculum step and
live status, with sort keys on every cell."""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from app.cli import main
from app.training.instructor import (
    TREND_COUNT,
    instructor_page_html,
    instructor_rows,
    sparkline_svg,
    trend_slope,
)
from app.training.store import Attempt, TrainingStore


@dataclass(frozen=True)
class Live:
    """What the server reports of a running attempt (the shape of server's LiveAttempt)."""

    attempt_id: int
    trainee_id: int
    exercise: str
    guided: bool
    running_score: float | None


def made(
    store: TrainingStore,
    trainee_id: int,
    total: float | None,
    *,
    exercise: str = "stratus_line",
    guided: bool = True,
    step: str | None = None,
    running: bool = False,
) -> Attempt:
    parameters: dict[str, Any] = {"overrides": []}
    if step is not None:
        parameters |= {"plan": "stratus", "step": step}
    attempt = store.start_attempt(
        trainee_id, exercise, guided=guided, parameters=parameters, seed=0
    )
    if running:
        return attempt
    score = None if total is None else {"exercise": exercise, "total": total, "terms": []}
    return store.finish_attempt(attempt.id, score=score)


@pytest.fixture
def store(tmp_path: Path) -> Iterator[TrainingStore]:
    """Ana: a real recorded attempt then six scored ones, three steps passed; Bo: one step
    passed and a live attempt; Cy: nothing yet."""
    path = tmp_path / "records.db"
    assert (
        main(["run", "stratus_line", "--seconds", "1", "--trainee", "Ana", "--db", str(path)]) == 0
    )
    with TrainingStore(path) as s:
        ana = s.trainee_by_name("Ana").id
        for total, step in [
            (92.0, "hard_fixtures"),
            (60.0, "wider_line"),
            (86.0, "wider_line"),
            (81.0, "widest_line"),
            (70.0, "line_off"),
            (74.0, "line_off"),
        ]:
            made(s, ana, total, step=step)
        bo = s.add_trainee("Bo").id
        made(s, bo, 95.0, step="hard_fixtures")
        made(s, bo, 40.0, guided=False, exercise="stratus_force")
        made(s, bo, None, running=True)
        s.add_trainee("Cy")
        yield s


def test_every_trainee_has_a_row_with_the_right_last_attempt_trend_and_step(
    store: TrainingStore,
) -> None:
    ana, bo, cy = store.trainees()
    bo_running = store.attempts(bo.id)[-1]
    live = [Live(bo_running.id, bo.id, "stratus_line", True, 63.25)]
    rows = instructor_rows(store, live)
    assert [r.trainee.name for r in rows] == ["Ana", "Bo", "Cy"]
    a, b, c = rows
    assert a.attempts == 7 and a.last is not None and a.last.id == store.attempts(ana.id)[-1].id
    assert a.trend == (60.0, 86.0, 81.0, 70.0, 74.0) and len(a.trend) == TREND_COUNT
    assert a.slope == pytest.approx(1.2)  # least squares over the five
    assert (a.step_label, a.step_rank) == ("4/7 line_off", 3)
    assert a.live is None
    assert b.attempts == 3 and b.last == bo_running and b.last.outcome == "running"
    assert b.trend == (95.0, 40.0) and b.slope == pytest.approx(-55.0)
    assert b.step_label == "2/7 wider_line" and b.live == live[0]
    assert c.attempts == 0 and c.last is None and c.trend == () and c.slope is None
    assert c.step_label == "1/7 hard_fixtures" and c.live is None


def test_the_page_links_every_trainee_their_last_attempt_and_live_watch(
    store: TrainingStore,
) -> None:
    ana, bo, cy = store.trainees()
    ana_last = store.attempts(ana.id)[-1]
    bo_running = store.attempts(bo.id)[-1]
    page = instructor_page_html(store, [Live(bo_running.id, bo.id, "stratus_line", True, 63.25)])
    assert page.startswith("<!doctype html>")
    rows = re.findall(r'<tr data-trainee="(\d+)">(.*?)</tr>', page)
    assert [int(i) for i, _ in rows] == [ana.id, bo.id, cy.id]
    cells = {int(i): re.findall(r"<td[^>]*>(.*?)</td>", row) for i, row in rows}
    assert f'<a href="/trainees/{ana.id}">Ana</a>' in cells[ana.id][0]
    assert (
        f'<a href="/attempts/{ana_last.id}">stratus_line, guided, finished, 74.0</a>'
        in (cells[ana.id][2])
    )
    assert (
        cells[ana.id][3].startswith('<svg class="sparkline"')
        and "+1.2/attempt" in (cells[ana.id][3])
    )
    assert cells[ana.id][4] == "4/7 line_off"
    assert cells[ana.id][5] == "–"
    assert f'href="/attempts/{bo_running.id}/watch">watch live</a>' in cells[bo.id][5]
    assert "running 63.2" in cells[bo.id][5] or "running 63.3" in cells[bo.id][5]
    assert (
        f'<a href="/attempts/{bo_running.id}">stratus_line, guided, running</a>'
        in (cells[bo.id][2])
    )
    assert cells[cy.id][2] == "none yet" and cells[cy.id][4] == "1/7 hard_fixtures"
    # Sortable: a type on every header, a key on every cell, the script served locally.
    headers = re.findall(r"<th ([^>]*)>", page)
    assert len(headers) == 6 and all(re.fullmatch(r'data-sort="(number|text)"', h) for h in headers)
    keys = re.findall(r'<td[^>]* data-sort="([^"]*)"', page)
    assert len(keys) == 6 * 3
    assert f'data-sort="{4 - 1}">4/7 line_off' in page  # steps sort by their place in the plan
    assert '<script src="/static/sortable.js" defer></script>' in page
    assert not re.search(r'(src|href)="(https?:)?//', page)


def test_a_live_attempt_not_yet_scorable_says_so(store: TrainingStore) -> None:
    bo = store.trainees()[1]
    running = store.attempts(bo.id)[-1]
    page = instructor_page_html(store, [Live(running.id, bo.id, "stratus_line", False, None)])
    assert "not yet scorable" in page and "unguided" in page
    assert f'data-sort="-1"><a href="/attempts/{running.id}/watch">' in page


def test_trend_slope_and_sparkline() -> None:
    assert trend_slope([]) is None and trend_slope([50.0]) is None
    assert trend_slope([60.0, 70.0, 80.0]) == pytest.approx(10.0)
    assert trend_slope([90.0, 80.0]) == pytest.approx(-10.0)
    svg = sparkline_svg([0.0, 50.0, 100.0])
    (coords,) = re.findall(r'points="([^"]+)"', svg)
    xy = [tuple(map(float, p.split(","))) for p in coords.split()]
    assert [x for x, _ in xy] == sorted(x for x, _ in xy)  # oldest on the left
    assert xy[0][1] > xy[1][1] > xy[2][1]  # higher scores higher up (SVG y grows downward)
    assert 'aria-label="last scores: 0, 50, 100"' in svg
    assert "polyline" not in sparkline_svg([70.0]) and "<circle" in sparkline_svg([70.0])
    assert sparkline_svg([]) == ""
