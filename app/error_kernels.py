"""Compiled errors of the common fixtures: every enabled fixture's error and violation in one call.

The controller reports each fixture's error on the measured tip every cycle. As a Python method
per fixture that is about a microsecond each (a `tolist`, a few float operations, the loop and
two dict entries); the line, plane and direction fixtures on the controller's frame are instead
described once by a kind and six numbers (`Fixture.error_kernel`) and computed here, in the
same IEEE operations, in the same order, as their `error` methods (no fast-math; numba's sqrt
and atan2 are the C library's, as Python's are), so the numbers are bit for bit the same
(tests/test_error_kernels.py). Any other fixture keeps its Python `error`, which the caller
writes in before the call (kind `PYTHON`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Kinds of compiled error (`Fixture.error_kernel`); parameters ``(6,)`` each.
PYTHON = 0  # the caller computed it: errors[i] is already written
LINE = 1  # point P0 [m], unit direction d: ‖(I − ddᵀ)(p − P0)‖ [m]
PLANE_ABOVE = 2  # point P0 [m], unit normal n: max(0, −nᵀ(p − P0)) [m]
PLANE_WITHIN = 3  # point P0 [m], unit normal n: |nᵀ(p − P0)| [m]
DIRECTION = 4  # unit direction ℓ^d, then the frame axis's column (0, 1, 2): angle [rad]


@njit(cache=True, error_model="numpy")
def fixture_errors(
    kinds: np.ndarray,
    params: np.ndarray,
    p: np.ndarray,
    R_flat: np.ndarray,
    tolerances: np.ndarray,
    alarms: np.ndarray,
    errors: np.ndarray,
    violations: np.ndarray,
) -> bool:  # pragma: no cover - compiled
    """Each fixture's error (of the compiled kinds), its violation, and whether any is outside.

    Args:
        kinds: int64 ``(k,)`` one kind per fixture (module constants).
        params: ``(k, 6)`` their parameters (see the kinds).
        p: ``(3,)`` the frame's position [m] on the measured configuration.
        R_flat: ``(9,)`` its rotation matrix, row-major.
        tolerances: ``(k,)`` each fixture's tolerance [m or rad].
        alarms: ``(k,)`` each one's alarm threshold beyond it (`app.alarms`) [m or rad].
        errors: ``(k,)`` in: the `PYTHON` kinds' errors; out: every error [m or rad].
        violations: ``(k,)`` out: ``error − tolerance`` where positive, else 0.

    Returns:
        Whether any fixture is outside its tolerance by more than its alarm threshold.
    """
    px, py, pz = p[0], p[1], p[2]
    outside = False
    for i in range(kinds.shape[0]):
        kind = kinds[i]
        a = params[i]
        if kind == LINE:
            wx, wy, wz = px - a[0], py - a[1], pz - a[2]
            along = a[3] * wx + a[4] * wy + a[5] * wz
            square = wx * wx + wy * wy + wz * wz - along * along
            errors[i] = math.sqrt(square if not square < 0.0 else 0.0)
        elif kind in (PLANE_ABOVE, PLANE_WITHIN):
            s = a[3] * (px - a[0]) + a[4] * (py - a[1]) + a[5] * (pz - a[2])
            if kind == PLANE_WITHIN:
                errors[i] = abs(s)
            else:
                errors[i] = -s if -s > 0.0 else 0.0  # Python's max(0.0, −s)
        elif kind == DIRECTION:
            col = int(a[3])
            lx, ly, lz = R_flat[col], R_flat[3 + col], R_flat[6 + col]
            dx, dy, dz = a[0], a[1], a[2]
            cx, cy, cz = ly * dz - lz * dy, lz * dx - lx * dz, lx * dy - ly * dx
            errors[i] = math.atan2(
                math.sqrt(cx * cx + cy * cy + cz * cz), lx * dx + ly * dy + lz * dz
            )
        err, tolerance = errors[i], tolerances[i]
        violations[i] = err - tolerance if err > tolerance else 0.0
        if err - tolerance > alarms[i]:
            outside = True
    return outside


def warm_up() -> None:
    """Compile (or load from numba's cache) the signature the control step uses."""
    kinds = np.array([PYTHON, LINE, PLANE_ABOVE, PLANE_WITHIN, DIRECTION], dtype=np.int64)
    params = np.zeros((5, 6))
    params[:, 3] = 1.0
    zeros = np.zeros(5)
    fixture_errors(
        kinds, params, np.zeros(3), np.eye(3).reshape(9), zeros, zeros, zeros.copy(), zeros.copy()
    )


warm_up()
