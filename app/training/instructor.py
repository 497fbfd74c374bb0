"""The instructor's page: every trainee in one sortable table.

One row per trainee: their attempt count; their last attempt (exercise, mode, outcome, score,
linked to its report); the score trend (the last TREND_COUNT scored totals as an inline SVG
sparkline, and its slope in points per attempt); their current step of the training plan
("3/7 widest_line" or "complete"); and, when they have a live attempt, a link to watch it and its
running score.

Live attempts come from the caller (the server knows what is running): anything with the
attributes of `LiveView`. Sorting is done in the browser by ``/static/sortable.js``: each header
says how its column sorts (``data-sort="number" | "text"``) and each cell carries its key in
``data-sort`` (numbers as plain decimals; empty: no value, always last).
"""

from __future__ import annotations

import html
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .curriculum import TrainingPlan, load_plan
from .progress import ladder, page, scored
from .store import Attempt, Trainee, TrainingStore

#: Scored attempts shown in the trend.
TREND_COUNT = 5
#: Sparkline size [CSS px].
SPARK_WIDTH = 80
SPARK_HEIGHT = 20


class LiveView(Protocol):
    """A running attempt, as the server reports it (running_score 0..100, None: not yet)."""

    @property
    def attempt_id(self) -> int: ...
    @property
    def trainee_id(self) -> int: ...
    @property
    def exercise(self) -> str: ...
    @property
    def guided(self) -> bool: ...
    @property
    def running_score(self) -> float | None: ...


@dataclass(frozen=True)
class InstructorRow:
    """One trainee's line of the instructor's table.

    Attributes:
        attempts: How many attempts they have made (any outcome).
        last: Their latest attempt (None: none yet).
        trend: The last TREND_COUNT scored totals (0–100), oldest first.
        slope: Least-squares slope of ``trend`` [points per attempt]; None with fewer than two.
        step_label: "3/7 widest_line" (1-based), "complete", or "" for a plan without steps.
        step_rank: Sort key of the step: steps passed in order (the plan's length: complete).
        live: Their live attempt, if any.
    """

    trainee: Trainee
    attempts: int
    last: Attempt | None
    trend: tuple[float, ...]
    slope: float | None
    step_label: str
    step_rank: int
    live: LiveView | None


def trend_slope(scores: Sequence[float]) -> float | None:
    """Least-squares slope of scores over attempt number [points per attempt] (None if < 2)."""
    if len(scores) < 2:
        return None
    x = np.arange(len(scores), dtype=float)
    return float(np.polyfit(x, np.asarray(scores, dtype=float), 1)[0])


def instructor_rows(
    store: TrainingStore, live: Iterable[LiveView] = (), plan: TrainingPlan | str = "stratus"
) -> list[InstructorRow]:
    """Every trainee's row, by trainee id (see the module docstring)."""
    the_plan = plan if isinstance(plan, TrainingPlan) else load_plan(plan)
    running: dict[int, LiveView] = {}
    for item in live:
        previous = running.get(item.trainee_id)
        if previous is None or item.attempt_id > previous.attempt_id:
            running[item.trainee_id] = item
    by_trainee: dict[int, list[Attempt]] = {}
    for attempt in store.attempts():
        by_trainee.setdefault(attempt.trainee_id, []).append(attempt)
    rows = []
    for trainee in store.trainees():
        mine = sorted(by_trainee.get(trainee.id, []), key=lambda a: (a.started, a.id))
        totals = [t for t in (scored(a) for a in mine) if t is not None]
        trend = tuple(totals[-TREND_COUNT:])
        where = ladder(the_plan, mine)
        if where.current_index is None:
            label, rank = "complete", len(the_plan.steps)
        else:
            label = f"{where.current_index + 1}/{len(the_plan.steps)} {where.current}"
            rank = where.current_index
        rows.append(
            InstructorRow(
                trainee=trainee,
                attempts=len(mine),
                last=mine[-1] if mine else None,
                trend=trend,
                slope=trend_slope(trend),
                step_label=label,
                step_rank=rank,
                live=running.get(trainee.id),
            )
        )
    return rows


def sparkline_svg(scores: Sequence[float]) -> str:
    """An inline SVG sparkline of scores (0–100 bottom to top), oldest on the left."""
    if not scores:
        return ""
    w, h, pad = SPARK_WIDTH, SPARK_HEIGHT, 2.0
    step = (w - 2 * pad) / max(len(scores) - 1, 1)
    points = [
        (pad + i * step, h - pad - (min(max(s, 0.0), 100.0) / 100.0) * (h - 2 * pad))
        for i, s in enumerate(scores)
    ]
    coords = " ".join(f"{x:.1f},{y:.1f}" for x, y in points)
    label = "last scores: " + ", ".join(f"{s:.0f}" for s in scores)
    x_end, y_end = points[-1]
    line = (
        f'<polyline fill="none" stroke="#1f77b4" stroke-width="1.5" points="{coords}"/>'
        if len(points) > 1
        else ""
    )
    return (
        f'<svg class="sparkline" width="{w}" height="{h}" viewBox="0 0 {w} {h}" role="img" '
        f'aria-label="{label}"><title>{label}</title>{line}'
        f'<circle cx="{x_end:.1f}" cy="{y_end:.1f}" r="2" fill="#1f77b4"/></svg>'
    )


def _key(value: float | None) -> str:
    return "" if value is None else f"{value:.6g}"


def _last_cell(attempt: Attempt | None) -> str:
    if attempt is None:
        return '<td data-sort="">none yet</td>'
    total = scored(attempt)
    mode = "guided" if attempt.guided else "unguided"
    score = "" if total is None else f", {total:.1f}"
    text = f"{attempt.exercise}, {mode}, {attempt.outcome}{score}"
    return (
        f'<td data-sort="{attempt.started:.3f}"><a href="/attempts/{attempt.id}">'
        f"{html.escape(text)}</a></td>"
    )


def _live_cell(live: LiveView | None) -> str:
    if live is None:
        return '<td data-sort="">–</td>'
    score = (
        "not yet scorable" if live.running_score is None else f"running {live.running_score:.1f}"
    )
    mode = "guided" if live.guided else "unguided"
    return (
        f'<td class="live" data-sort="{_key(live.running_score) or "-1"}">'
        f'<a href="/attempts/{live.attempt_id}/watch">watch live</a> '
        f"({html.escape(live.exercise)}, {mode}; {score})</td>"
    )


def _row_html(row: InstructorRow) -> str:
    trainee = row.trainee
    slope = "" if row.slope is None else f"{row.slope:+.1f}/attempt"
    return (
        f'<tr data-trainee="{trainee.id}">'
        f'<td data-sort="{html.escape(trainee.name.casefold())}">'
        f'<a href="/trainees/{trainee.id}">{html.escape(trainee.name)}</a></td>'
        f'<td data-sort="{row.attempts}">{row.attempts}</td>'
        f"{_last_cell(row.last)}"
        f'<td data-sort="{_key(row.slope)}">{sparkline_svg(row.trend)} {slope}</td>'
        f'<td data-sort="{row.step_rank}">{html.escape(row.step_label)}</td>'
        f"{_live_cell(row.live)}</tr>"
    )


def instructor_html(rows: Sequence[InstructorRow], plan_name: str = "stratus") -> str:
    """The instructor's page for these rows (a full HTML page)."""
    body_rows = "".join(_row_html(row) for row in rows)
    live = sum(row.live is not None for row in rows)
    table = (
        '<table class="sortable instructor"><thead><tr>'
        '<th data-sort="text">trainee</th>'
        '<th data-sort="number">attempts</th>'
        '<th data-sort="number">last attempt</th>'
        f'<th data-sort="number">trend (last {TREND_COUNT})</th>'
        f'<th data-sort="number">step of {html.escape(plan_name)}</th>'
        '<th data-sort="number">live</th>'
        f"</tr></thead><tbody>{body_rows}</tbody></table>"
        if rows
        else "<p>No trainee yet.</p>"
    )
    body = (
        f"<h1>Trainees</h1><p>{len(rows)} trainees, {live} training now. "
        "Click a column's header to sort by it.</p>"
        f"{table}"
    )
    return page("Trainees", body)


def instructor_page_html(
    store: TrainingStore, live: Iterable[LiveView] = (), plan_name: str = "stratus"
) -> str:
    """The instructor's page from the store and the live attempts."""
    return instructor_html(instructor_rows(store, live, plan_name), plan_name)
