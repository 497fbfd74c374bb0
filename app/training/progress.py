"""A trainee's progress: scores over attempts per exercise, and where they are in a plan.

- `score_series`: per exercise, the total (0–100) of each scored attempt in the order they were
  made, guided and unguided told apart; `progress_figure` draws one exercise's as a PNG.
- `trainee_progress`: the curriculum ladder of a training plan (`curriculum.progress`): each
  step's pass mark, best score and attempt count, and whether it is passed, current or locked.
  An attempt counts toward a step when it was made at it: ``attempt.parameters["plan"]`` names
  the plan and ``attempt.parameters["step"]`` the step (written when an attempt is started from
  a plan step). Attempts without them, of another plan, or naming a step the plan no longer
  has, do not count.
- `trainee_page_html`: the trainee's page (attempts, progress plots, the ladder, links).

A scored attempt is a finished one with a score; running, aborted and interrupted attempts are
listed but neither plotted nor counted.
"""

from __future__ import annotations

import base64
import html
import io
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal
from urllib.parse import quote

from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from . import curriculum
from .curriculum import TrainingPlan, load_plan
from .store import Attempt, Trainee, TrainingStore

#: The state of a plan step for a trainee.
StepState = Literal["passed", "current", "locked"]
#: How the ladder marks each state.
STATE_MARKS: dict[str, str] = {"passed": "✓", "current": "▶", "locked": "○"}

_DPI = 100
_PLOT_SIZE = (6.4, 3.0)  # [in]


@dataclass(frozen=True)
class ScorePoint:
    """One scored attempt on a progress plot.

    Attributes:
        attempt_id: The attempt.
        number: Its place among the trainee's scored attempts at this exercise (1, 2, …).
        started: When it started, Unix time [s].
        score: Its total, 0–100.
        guided: Whether the virtual fixtures were on.
    """

    attempt_id: int
    number: int
    started: float
    score: float
    guided: bool


@dataclass(frozen=True)
class StepProgress:
    """One rung of the curriculum ladder for one trainee.

    Attributes:
        index: The step's place in the plan (0-based).
        best: The best score of the attempts made at it (None: not attempted).
        attempts: How many scored attempts were made at it.
        state: "passed" (best ≥ pass mark), "current" (the first step not passed) or "locked".
    """

    index: int
    name: str
    exercise: str
    pass_mark: float
    best: float | None
    attempts: int
    state: StepState
    description: str = ""


@dataclass(frozen=True)
class TraineeProgress:
    """Where one trainee stands: the ladder of one plan and the score series per exercise."""

    trainee: Trainee
    plan: str
    steps: tuple[StepProgress, ...]
    current: str | None
    current_index: int | None
    series: dict[str, tuple[ScorePoint, ...]]

    @property
    def complete(self) -> bool:
        """Whether every step of the plan is passed."""
        return self.current is None

    @property
    def step_label(self) -> str:
        """The current step as "3/7 widest_line" (1-based), or "complete"."""
        if self.current_index is None:
            return "complete"
        return f"{self.current_index + 1}/{len(self.steps)} {self.current}"


def scored(attempt: Attempt) -> float | None:
    """An attempt's total (0–100) if it finished with a score, else None."""
    if attempt.outcome != "finished" or not attempt.score:
        return None
    total = attempt.score.get("total")
    if isinstance(total, bool) or not isinstance(total, int | float) or not math.isfinite(total):
        return None
    return float(total)


def score_series(attempts: Iterable[Attempt]) -> dict[str, tuple[ScorePoint, ...]]:
    """Per exercise (sorted by name), the scored attempts in the order they were made."""
    series: dict[str, list[ScorePoint]] = {}
    for attempt in sorted(attempts, key=lambda a: (a.started, a.id)):
        total = scored(attempt)
        if total is None:
            continue
        points = series.setdefault(attempt.exercise, [])
        points.append(
            ScorePoint(
                attempt_id=attempt.id,
                number=len(points) + 1,
                started=attempt.started,
                score=total,
                guided=attempt.guided,
            )
        )
    return {name: tuple(series[name]) for name in sorted(series)}


def progress_figure(exercise: str, points: Sequence[ScorePoint]) -> bytes:
    """PNG: score (0–100) against attempt number at ``exercise``, guided and unguided apart."""
    figure = Figure(figsize=_PLOT_SIZE, layout="constrained")
    ax = figure.add_subplot()
    for guided, color, marker, style in (
        (True, "#1f77b4", "o", "-"),
        (False, "#ff7f0e", "s", "--"),
    ):
        mine = [p for p in points if p.guided == guided]
        if mine:
            ax.plot(
                [p.number for p in mine],
                [p.score for p in mine],
                color=color,
                marker=marker,
                ls=style,
                lw=1.2,
                label=f"{'guided' if guided else 'unguided'} ({len(mine)})",
            )
    ax.set_title(exercise, loc="left", fontsize=10)
    ax.set_xlabel("attempt at this exercise (n-th scored)")
    ax.set_ylabel("score [points of 100]")
    ax.set_ylim(0, 105)
    ax.set_xlim(0.5, max([p.number for p in points], default=1) + 0.5)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.grid(alpha=0.3)
    if points:
        ax.legend(loc="lower right")
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=_DPI)
    return buffer.getvalue()


def plan_attempts(plan: TrainingPlan, attempts: Iterable[Attempt]) -> list[curriculum.Attempt]:
    """The scored attempts made at a step of ``plan`` (see the module docstring)."""
    steps = {step.name for step in plan.steps}
    made: list[curriculum.Attempt] = []
    for attempt in attempts:
        total = scored(attempt)
        step = attempt.parameters.get("step")
        if total is None or attempt.parameters.get("plan") != plan.name or step not in steps:
            continue
        made.append(curriculum.Attempt(step=str(step), score=min(max(total, 0.0), 100.0)))
    return made


def ladder(plan: TrainingPlan, attempts: Iterable[Attempt]) -> curriculum.Progress:
    """`curriculum.progress` of the attempts made at the plan's steps."""
    return curriculum.progress(plan, plan_attempts(plan, attempts))


def trainee_progress(
    store: TrainingStore, trainee_id: int, plan: TrainingPlan | str = "stratus"
) -> TraineeProgress:
    """Where a trainee stands in ``plan`` (a plan or its name), and their score series.

    Raises:
        UnknownTraineeError: No such trainee.
        UnknownNameError, PlanError: No such plan, or a malformed one.
    """
    trainee = store.trainee(trainee_id)
    the_plan = plan if isinstance(plan, TrainingPlan) else load_plan(plan)
    attempts = store.attempts(trainee.id)
    where = ladder(the_plan, attempts)
    steps = tuple(
        StepProgress(
            index=i,
            name=step.name,
            exercise=step.exercise,
            pass_mark=step.pass_mark,
            best=where.best[step.name],
            attempts=where.attempts[step.name],
            state=(
                "passed"
                if step.name in where.passed
                else "current"
                if step.name == where.current
                else "locked"
            ),
            description=step.description,
        )
        for i, step in enumerate(the_plan.steps)
    )
    return TraineeProgress(
        trainee=trainee,
        plan=the_plan.name,
        steps=steps,
        current=where.current,
        current_index=where.current_index,
        series=score_series(attempts),
    )


# ----- the page ------------------------------------------------------------------------------


def _img(png: bytes, alt: str) -> str:
    encoded = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{encoded}">'


def _score(value: float | None) -> str:
    return "–" if value is None else f"{value:.1f}"


def _when(unix_s: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M", time.localtime(unix_s))


def page(title: str, body: str) -> str:
    """A full HTML page with the site's stylesheet and the sortable tables' script (local)."""
    return (
        f'<!doctype html><html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape(title)}</title>"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        '<link rel="stylesheet" href="/static/style.css">'
        '<script src="/static/sortable.js" defer></script></head>'
        f"<body>{body}</body></html>"
    )


def ladder_html(where: TraineeProgress) -> str:
    """The curriculum ladder as a table: each step, its pass mark, best, attempts and state."""
    rows = "".join(
        f'<tr class="step {s.state}" data-step="{html.escape(s.name)}" data-state="{s.state}">'
        f"<td>{s.index + 1}</td><td>{html.escape(s.name)}</td><td>{html.escape(s.exercise)}</td>"
        f"<td>{s.pass_mark:g}</td><td>{_score(s.best)}</td><td>{s.attempts}</td>"
        f"<td>{STATE_MARKS[s.state]} {s.state}</td></tr>"
        for s in where.steps
    )
    where_now = (
        "plan complete: every step passed"
        if where.complete
        else f"current step {html.escape(where.step_label)}"
    )
    return (
        f"<h2>Curriculum: {html.escape(where.plan)}</h2><p>{where_now}</p>"
        '<table class="ladder"><thead><tr><th>#</th><th>step</th><th>exercise</th>'
        "<th>pass mark</th><th>best</th><th>attempts</th><th>state</th></tr></thead>"
        f"<tbody>{rows}</tbody></table>"
    )


def _attempt_row(attempt: Attempt) -> str:
    total = scored(attempt)
    mode = "guided" if attempt.guided else "unguided"
    step = attempt.parameters.get("step")
    step_text = html.escape(str(step)) if isinstance(step, str) else ""
    return (
        f'<tr><td data-sort="{attempt.id}"><a href="/attempts/{attempt.id}">{attempt.id}</a></td>'
        f"<td>{html.escape(attempt.exercise)}</td><td>{step_text}</td><td>{mode}</td>"
        f"<td>{html.escape(attempt.outcome)}</td>"
        f'<td data-sort="{"" if total is None else f"{total:.3f}"}">{_score(total)}</td>'
        f'<td data-sort="{attempt.started:.3f}">{_when(attempt.started)}</td>'
        f'<td><a href="/attempts/{attempt.id}/replay">replay</a></td></tr>'
    )


def trainee_page_html(store: TrainingStore, trainee_id: int, plan_name: str = "stratus") -> str:
    """The trainee's page: attempts, progress per exercise, the curriculum ladder, links.

    Raises:
        UnknownTraineeError: No such trainee.
        UnknownNameError, PlanError: No such plan, or a malformed one.
    """
    where = trainee_progress(store, trainee_id, plan_name)
    trainee = where.trainee
    attempts = store.attempts(trainee.id)
    name = html.escape(trainee.name)
    plots = []
    for exercise, points in where.series.items():
        modes = {p.guided for p in points}
        compare = (
            f'<p><a href="/trainees/{trainee.id}/compare/{quote(exercise, safe="")}">'
            f"{html.escape(exercise)}: guided against unguided</a></p>"
            if modes == {True, False}
            else ""
        )
        plots.append(
            f'<section class="progress" data-exercise="{html.escape(exercise)}">'
            f"<h3>{html.escape(exercise)}</h3>"
            f"{_img(progress_figure(exercise, points), f'score over attempts at {exercise}')}"
            f"{compare}</section>"
        )
    progress_html = "".join(plots) or "<p>No scored attempt yet.</p>"
    rows = "".join(_attempt_row(a) for a in reversed(attempts))
    table = (
        '<table class="sortable attempts"><thead><tr>'
        '<th data-sort="number">attempt</th><th data-sort="text">exercise</th>'
        '<th data-sort="text">step</th><th data-sort="text">mode</th>'
        '<th data-sort="text">outcome</th><th data-sort="number">score</th>'
        '<th data-sort="number">started</th><th data-sort="none">replay</th></tr></thead>'
        f"<tbody>{rows}</tbody></table>"
        if attempts
        else "<p>No attempt yet.</p>"
    )
    body = (
        f'<p><a href="/instructor">All trainees</a></p><h1>{name}</h1>'
        f'<p><a class="train" href="/training/{trainee.id}">Train</a> · '
        f"{len(attempts)} attempts · trainee since {_when(trainee.created)}</p>"
        f"{ladder_html(where)}<h2>Progress over attempts</h2>{progress_html}"
        f"<h2>Attempts</h2>{table}"
    )
    return page(trainee.name, body)
