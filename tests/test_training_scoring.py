"""Scoring rubric: known answers on synthetic traces, monotonicity, adapters, a real closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from app.exercise import list_exercises, load_exercise
from app.session import Session
from app.training.scoring import (
    EXERCISE_WEIGHTS,
    TERM_MEASURES,
    AttemptTrace,
    ExercisePlan,
    Plan,
    ScoringError,
    Term,
    default_terms,
    exercise_plan,
    register_term,
    rubric_for,
    score_attempt,
    score_session,
)

START = np.array([-0.45, -0.14, 0.102])
AXIS = np.array([0.0, 1.0, 0.0])
LENGTH = 0.06
PLAN = ExercisePlan(
    exercise="synthetic",
    plan=Plan(np.vstack((START, START + LENGTH * AXIS)), kind="line"),
    R_world_planned=np.eye(3),
    planned_time=6.0,
    start=0.0,
    contact=True,
)
TERMS = default_terms(PLAN)
DEG = math.pi / 180


def trace(
    *,
    offset: float = 0.0,
    spike: float = 0.0,
    angle_deg: float = 0.0,
    reach: float = 1.0,
    slowness: float = 1.0,
    wobble: float = 0.0,
) -> AttemptTrace:
    """A sweep along the plan at 10 mm/s (÷ slowness), at 5 N, 100 Hz.

    offset: constant sideways error [m]; spike: one sample of this force [N] (0: none);
    angle_deg: constant rotation about z; reach: share of the plan swept (then held);
    wobble: amplitude [m] of a 5 Hz oscillation along the line.
    """
    duration = 6.0 * slowness
    t = np.arange(0.0, duration + 1e-9, 0.01)
    s = np.minimum(t / duration, reach) * LENGTH
    s = s + wobble * np.sin(2 * np.pi * 5.0 * t)
    p = START + np.outer(s, AXIS) + np.array([offset, 0.0, 0.0])
    wxyz = np.tile(
        Rotation.from_rotvec([0, 0, angle_deg * DEG]).as_quat(scalar_first=True), (len(t), 1)
    )
    force = np.full(len(t), 5.0)
    if spike:
        force[len(t) // 2] = spike
    return AttemptTrace(t=t, tip_position=p, tip_wxyz=wxyz, force=force)


def points(score: object) -> dict[str, float]:
    return {term.name: term.points for term in score.terms}  # type: ignore[attr-defined]


def test_weights_sum_to_100_in_every_rubric() -> None:
    assert sum(t.max_points for t in TERMS) == pytest.approx(100.0)
    for name in list_exercises():
        plan = exercise_plan(load_exercise(name))
        assert sum(t.max_points for t in rubric_for(plan)) == pytest.approx(100.0), name
    assert set(EXERCISE_WEIGHTS) == set(list_exercises())


def test_perfect_trace_scores_100() -> None:
    score = score_attempt(trace(), PLAN, TERMS)
    assert score.total == pytest.approx(100.0)
    assert all(t.points == pytest.approx(t.max_points) for t in score.terms)
    assert score.motion is not None and score.motion["path_length_m"] == pytest.approx(0.06)
    names = [line["name"] for line in score.breakdown()]
    assert names == [t.name for t in TERMS]


def test_half_a_millimetre_off_costs_its_share() -> None:
    score = score_attempt(trace(offset=0.5e-3), PLAN, TERMS)
    # path_mean: 20 × (2 − 0.5)/(2 − 0.2) = 16.667; path_max 0.5 mm is still full marks.
    assert points(score)["path_mean"] == pytest.approx(20 * 1.5 / 1.8, abs=1e-6)
    assert points(score)["path_max"] == pytest.approx(10.0, abs=1e-6)
    assert score.total == pytest.approx(100 - 20 * 0.3 / 1.8, abs=1e-6)


def test_a_25_newton_spike_costs_the_peak_term_and_the_penalty() -> None:
    score = score_attempt(trace(spike=25.0), PLAN, TERMS)
    assert points(score)["force_peak"] == 0.0
    assert points(score)["force_over_limit"] == -25.0
    assert points(score)["force_band"] == 10.0  # one sample out of 601: still ≥ 90 % in band
    assert score.total == pytest.approx(70.0)


def test_one_degree_of_rotation_costs_its_share() -> None:
    score = score_attempt(trace(angle_deg=1.0), PLAN, TERMS)
    assert score.term("orientation").raw == pytest.approx(DEG)
    assert score.total == pytest.approx(100 - 10 * (1 - 0.2) / 1.8)


def test_half_coverage_costs_coverage_and_time() -> None:
    score = score_attempt(trace(reach=29.9 / 60), PLAN, TERMS)
    # Plan vertices every 0.25 mm are covered up to 30.75 mm (within 1 mm of 29.9 mm).
    coverage = 30.75 / 60
    assert score.term("coverage").raw == pytest.approx(coverage)
    assert points(score)["coverage"] == pytest.approx(20 * (coverage - 0.5) / 0.45)
    # Never complete: the pace is extrapolated, 6 s × 0.95 / coverage.
    t_done = 6.0 * 0.95 / coverage
    assert score.term("time").raw == pytest.approx(t_done)
    assert points(score)["time"] == pytest.approx(10 * (15.0 - t_done) / 7.5)
    expected = 100 - (20 - points(score)["coverage"]) - (10 - points(score)["time"])
    assert score.total == pytest.approx(expected)
    assert score.total == pytest.approx(
        100 - 20 * (0.95 - coverage) / 0.45 - 10 * (t_done - 7.5) / 7.5
    )


def test_too_slow_costs_time() -> None:
    score = score_attempt(trace(slowness=2.0), PLAN, TERMS)
    # 95 % coverage at 56 mm (57 mm − the 1 mm tolerance) of 60 mm swept in 12 s: 11.2 s.
    assert score.term("time").raw == pytest.approx(11.2, abs=0.011)
    assert score.total == pytest.approx(100 - 10 * (score.term("time").raw - 7.5) / 7.5)
    assert score.total == pytest.approx(100 - 10 * 3.7 / 7.5, abs=0.02)


def test_jerky_motion_costs_smoothness_only() -> None:
    score = score_attempt(trace(wobble=0.5e-3), PLAN, TERMS)
    raw = score.term("smoothness").raw
    assert 2.0 < raw < 10.0
    assert points(score)["smoothness"] == pytest.approx(15 * (10.0 - raw) / 8.0)
    assert score.total == pytest.approx(100 - 15 * (raw - 2.0) / 8.0)


defects = st.fixed_dictionaries(
    {
        "offset": st.floats(0.0, 3e-3),
        "spike": st.sampled_from([0.0, 12.0, 18.0, 25.0]),
        "angle_deg": st.floats(0.0, 3.0),
        "reach": st.floats(0.3, 1.0),
        "slowness": st.floats(1.0, 3.0),
    }
)


@settings(derandomize=True, max_examples=40, deadline=None)
@given(base=defects, worse=defects)
def test_a_worse_trace_never_scores_higher(base: dict, worse: dict) -> None:
    harder = {
        "offset": max(base["offset"], worse["offset"]),
        "spike": max(base["spike"], worse["spike"]),
        "angle_deg": max(base["angle_deg"], worse["angle_deg"]),
        "reach": min(base["reach"], worse["reach"]),
        "slowness": max(base["slowness"], worse["slowness"]),
    }
    better = score_attempt(trace(**base), PLAN, TERMS)
    worst = score_attempt(trace(**harder), PLAN, TERMS)
    assert worst.total <= better.total + 1e-9
    assert 0.0 <= worst.total <= 100.0


def test_terms_are_open_to_new_measures() -> None:
    @register_term("test_constant")
    def _constant(window: AttemptTrace, whole: AttemptTrace, plan: ExercisePlan) -> float:
        return 0.5

    try:
        terms = [*TERMS[:-1], Term("test_constant", 10, 1.0, 0.0, "share")]
        score = score_attempt(trace(), PLAN, terms)
        assert score.term("test_constant").points == pytest.approx(5.0)
        with pytest.raises(ScoringError, match="already registered"):
            register_term("test_constant")(_constant)
    finally:
        del TERM_MEASURES["test_constant"]
    with pytest.raises(ScoringError, match="no such measure"):
        score_attempt(trace(), PLAN, [Term("nope", 1, 0.0, 1.0)])


def test_bad_terms_and_traces_are_rejected() -> None:
    with pytest.raises(ScoringError, match="weight must be ≥ 0"):
        Term("path_mean", -1, 0.0, 1.0)
    with pytest.raises(ScoringError, match="must differ"):
        Term("path_mean", 1, 1.0, 1.0)
    good = trace()
    with pytest.raises(ScoringError, match=r"tip_position: expected shape \(N, 3\)"):
        AttemptTrace(
            t=good.t,
            tip_position=good.tip_position[:, :2],
            tip_wxyz=good.tip_wxyz,
            force=good.force,
        )
    with pytest.raises(ScoringError, match="force: 3 samples, but t has"):
        AttemptTrace(
            t=good.t, tip_position=good.tip_position, tip_wxyz=good.tip_wxyz, force=good.force[:3]
        )
    bad_t = good.t.copy()
    bad_t[5] = bad_t[4]
    with pytest.raises(ScoringError, match="strictly increasing"):
        AttemptTrace(
            t=bad_t, tip_position=good.tip_position, tip_wxyz=good.tip_wxyz, force=good.force
        )
    bad_p = good.tip_position.copy()
    bad_p[3, 2] = np.nan
    with pytest.raises(ScoringError, match=r"tip_position\[3\]: not finite"):
        AttemptTrace(t=good.t, tip_position=bad_p, tip_wxyz=good.tip_wxyz, force=good.force)
    with pytest.raises(ScoringError, match="missing column"):
        AttemptTrace.from_columns(["t", "tip_x"], np.zeros((3, 2)))


def test_adapter_reads_the_recorder_columns() -> None:
    session = Session.load("stratus_line", seed=0)
    session.run(0.5)
    attempt = AttemptTrace.from_recorder(session.recorder)
    assert len(attempt) == len(session.recorder)
    assert set(attempt.fixture_errors) == {"lateral_line", "beam_axis", "skin"}
    np.testing.assert_array_equal(attempt.tip_position[:, 1], session.recorder.column("tip_y"))
    np.testing.assert_array_equal(attempt.tip_wxyz[:, 0], session.recorder.column("qw"))


def test_plans_of_the_shipped_exercises() -> None:
    plan = exercise_plan(load_exercise("stratus_line"))
    assert plan.plan.kind == "line"
    assert plan.plan.length == pytest.approx(0.06, abs=1e-6)
    assert plan.planned_time == pytest.approx(5.6, abs=0.05)
    kinds = {name: exercise_plan(load_exercise(name)).plan.kind for name in list_exercises()}
    assert kinds["curve_follow"] == "curve" and kinds["curved_sweep"] == "cylinder"
    assert kinds["rcm_pivot"] == "rcm" and kinds["stratus_force"] == "line"


def _run(overrides: list[str]) -> Session:
    session = Session.load("stratus_line", overrides=overrides, seed=0)
    session.run()
    return session


def test_real_closed_loop_guided_beats_unguided() -> None:
    plan = exercise_plan(load_exercise("stratus_line"))
    guided = score_session(_run([]), plan)
    off = [f"fixtures.{n}.enabled=false" for n in ("lateral_line", "beam_axis", "skin")]
    unguided = score_session(_run(off), plan)
    # A live session's image terms are pending (app/training/images.py): 20 points not yet in.
    assert guided.pending and unguided.pending
    assert guided.total >= 75.0
    assert guided.term("path_mean").raw < 0.3e-3
    assert guided.term("coverage").raw == pytest.approx(1.0)
    assert unguided.term("path_mean").raw > 5 * guided.term("path_mean").raw
    assert unguided.term("path_mean").points < guided.term("path_mean").points
    assert unguided.term("path_max").points < guided.term("path_max").points
    assert unguided.total < guided.total - 30
    # Only the lateral line off: the pushes still take the tip off the plan.
    line_off = score_session(_run(["fixtures.lateral_line.enabled=false"]), plan)
    assert line_off.term("path_mean").points < guided.term("path_mean").points
    assert line_off.total < guided.total
