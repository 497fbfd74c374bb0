"""The session's trace row of one control cycle, written in one compiled call.

`app.recording.Recorder`'s row is t, q, the tip's position and wxyz, the contact force, each
fixture's error and violation, the status code and two times. Written as numpy slice
assignments and a Python loop over the fixtures it cost about 3 µs a cycle, for 24 numbers;
here it is one call. The values are copied as they are (no arithmetic), so the row is the same
bit for bit (tests/test_speed_loop.py compares whole traces).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def write_trace_row(
    row: np.ndarray,
    t: float,
    q: np.ndarray,
    p: np.ndarray,
    wxyz: np.ndarray,
    force: float,
    errors: np.ndarray,
    violations: np.ndarray,
    columns: np.ndarray,
    status: float,
    solve_time: float,
    step_time: float,
) -> None:  # pragma: no cover - compiled
    """Write one cycle into ``row`` (the `Recorder` columns, in order).

    Args:
        row: ``(8 + nq + 2·fixtures + 3,)`` the row, overwritten.
        t: Time [s].
        q: ``(nq,)`` joint positions [rad].
        p: ``(3,)`` tip position [m]; wxyz: ``(4,)`` tip orientation.
        force: Contact force [N].
        errors, violations: ``(k,)`` the enabled fixtures' [m or rad], in the controller's
            order (`Controller.trace_view`).
        columns: int64 ``(k,)`` each one's fixture column (its index among the recorder's
            fixtures), or −1 for a fixture the recorder does not have. A recorded fixture not
            listed (disabled) gets 0 and 0.
        status: The status code (`app.recording.STATUS_CODES`).
        solve_time, step_time: [s].
    """
    nq = q.shape[0]
    row[0] = t
    for i in range(nq):
        row[1 + i] = q[i]
    for i in range(3):
        row[1 + nq + i] = p[i]
    for i in range(4):
        row[4 + nq + i] = wxyz[i]
    j = 8 + nq
    row[j] = force
    fixtures = (row.shape[0] - j - 4) // 2
    for k in range(2 * fixtures):
        row[j + 1 + k] = 0.0
    for s in range(errors.shape[0]):
        column = columns[s]
        if column >= 0:
            row[j + 1 + 2 * column] = errors[s]
            row[j + 2 + 2 * column] = violations[s]
    end = j + 1 + 2 * fixtures
    row[end] = status
    row[end + 1] = solve_time
    row[end + 2] = step_time


def warm_up() -> None:
    """Compile (or load from numba's cache) the signature the session uses."""
    some, none = np.zeros(2), np.zeros(0)
    for values, columns in ((some, np.array([0, -1])), (none, np.zeros(0, dtype=np.int64))):
        write_trace_row(
            np.zeros(8 + 6 + 4 + 3),
            0.0,
            np.zeros(6),
            np.zeros(3),
            np.zeros(4),
            0.0,
            values,
            values,
            columns,
            0.0,
            0.0,
            0.0,
        )


warm_up()
