"""The runs the golden-trace test of the control loop replays (tests/test_speed_loop.py).

Each case drives `Session.step` through one path of the loop: the four exercises with their
scripted operators, a command latency with encoder noise (the predictor and the realism
pipeline), a freehand hand, a static hand with a push, and the handle driven by velocity and
then by pose. `run_case` returns every number the loop produces that does not depend on the
wall clock, so that a trace recorded before a change can be compared with one after it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from app.operators import Push, StaticOperator, freehand_operator
from app.session import Session

#: Trace columns that are wall-clock times (they differ from run to run).
WALL_COLUMNS = ("solve_time_s", "step_time_s")
#: Summary entries that are wall-clock times.
WALL_SUMMARY_KEYS = ("solve_time_us", "step_time_us", "wall_time_s", "realtime_factor")


def _exercise(name: str, seconds: float, overrides: tuple[str, ...] = ()) -> Callable[[], Session]:
    def run() -> Session:
        session = Session.load(name, overrides=list(overrides))
        session.run(seconds)
        return session

    return run


def _freehand() -> Session:
    session = Session.load("stratus_line")
    session.operator = freehand_operator(
        session.exercise.operator,
        start_position=session.handle.position,
        start_wxyz=session.start_wxyz,
        seed=3,
    )
    session.run(1.0)
    return session


def _static() -> Session:
    session = Session.load("rcm_pivot")
    session.operator = StaticOperator(
        position=session.handle.position,
        wxyz=session.start_wxyz,
        duration=1.0,
        tremor_amplitude=1e-4,
        pushes=[Push(start=0.1, duration=0.4, offset=np.array([0.0, 0.004, -0.002]))],
        seed=5,
    )
    session.run(0.7)
    return session


def _velocity_then_pose() -> Session:
    session = Session.load("stratus_line")
    session.run(0.3)
    session.set_velocity(np.array([0.0, 0.01, -0.002]), np.array([0.0, 0.0, 0.05]))
    session.run(0.3)
    position = session.handle.position + np.array([0.002, 0.0, 0.0])
    session.set_handle(position, session.handle.wxyz)
    session.run(0.3)
    return session


CASES: dict[str, Callable[[], Session]] = {
    "stratus_line": _exercise("stratus_line", 2.0),
    "stratus_force": _exercise("stratus_force", 3.0),
    "curve_follow": _exercise("curve_follow", 1.5),
    "rcm_pivot": _exercise("rcm_pivot", 1.5),
    "latency_noise": _exercise(
        "stratus_line", 1.0, ("realism.latency=0.02", "realism.encoder_noise=1e-5")
    ),
    "freehand": _freehand,
    "static_push": _static,
    "velocity_then_pose": _velocity_then_pose,
}


def _flatten(prefix: str, value: Any, out: dict[str, float]) -> None:
    if isinstance(value, dict):
        for key, item in value.items():
            _flatten(f"{prefix}.{key}", item, out)
    elif isinstance(value, int | float) and not isinstance(value, bool):
        out[prefix] = float(value)


def run_case(name: str) -> dict[str, np.ndarray]:
    """Every wall-clock-free number of a case's run, as named arrays."""
    session = CASES[name]()
    recorder = session.recorder
    keep = [i for i, column in enumerate(recorder.columns) if column not in WALL_COLUMNS]
    summary = session.summary()
    for key in WALL_SUMMARY_KEYS:
        summary.pop(key)
    numbers: dict[str, float] = {}
    _flatten("summary", summary, numbers)
    state = session.state_view()
    return {
        "trace": np.array(recorder.array()[:, keep]),
        "summary_keys": np.array(sorted(numbers)),
        "summary_values": np.array([numbers[key] for key in sorted(numbers)]),
        "state": np.concatenate(
            [
                [state.time, state.contact_force],
                state.q,
                state.tip_position,
                state.tip_wxyz,
                state.handle_position,
                state.handle_wxyz,
            ]
        ),
    }
