"""Scripted hands for the operator tests: exercises' operators, a freehand one, static ones.

Shared by tests/test_loop_blocks.py and tests/test_operator_kernels.py, which compare each
operator's block of poses with its per-time `handle_pose`.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from app.operators import Operator, Push, StaticOperator, freehand_operator
from app.session import Session


def operator_cases(exercises: Iterable[str]) -> dict[str, Operator]:
    """The named exercises' operators, a seeded freehand hand, and two static hands (with and
    without tremor) with a push, by name."""
    operators: dict[str, Operator] = {}
    for name in exercises:
        operator = Session.load(name).operator
        assert operator is not None
        operators[name] = operator
    session = Session.load("stratus_line")
    operators["freehand"] = freehand_operator(
        session.exercise.operator,
        start_position=session.handle.position,
        start_wxyz=session.start_wxyz,
        seed=3,
    )
    push = Push(start=0.1, duration=0.4, offset=np.array([0.0, 0.004, -0.002]))
    for tremor in (0.0, 1e-4):
        operators[f"static_{tremor}"] = StaticOperator(
            position=session.handle.position,
            wxyz=session.start_wxyz,
            duration=1.0,
            tremor_amplitude=tremor,
            pushes=[push],
            seed=5,
        )
    return operators
