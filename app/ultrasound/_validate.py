"""Parameter and pose checks shared by the ultrasound modules; every message names the value."""

from __future__ import annotations

import math

import numpy as np

from ..errors import InvalidPoseError, ScanguideError


class UltrasoundParameterError(ScanguideError, ValueError):
    """An ultrasound parameter is invalid (non-finite, ≤ 0, wrong shape, …)."""


def finite(name: str, value: float) -> float:
    """Return value as a float, or raise if it is not a finite real number."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise UltrasoundParameterError(f"{name} must be a finite number, got {value!r}") from None
    if not math.isfinite(number):
        raise UltrasoundParameterError(f"{name} must be a finite number, got {value!r}")
    return number


def positive(name: str, value: float, unit: str = "") -> float:
    """Return value as a float, or raise if it is not finite and > 0."""
    number = finite(name, value)
    if number <= 0:
        raise UltrasoundParameterError(f"{name} must be > 0{unit}, got {value!r}")
    return number


def non_negative(name: str, value: float, unit: str = "") -> float:
    """Return value as a float, or raise if it is not finite and ≥ 0."""
    number = finite(name, value)
    if number < 0:
        raise UltrasoundParameterError(f"{name} must be ≥ 0{unit}, got {value!r}")
    return number


def vector3(name: str, value: object) -> np.ndarray:
    """Return value as a finite float (3,) array, or raise naming it."""
    array = np.asarray(value, dtype=float)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise UltrasoundParameterError(f"{name} must be 3 finite numbers in [m], got {value!r}")
    return array


def pose(p_world_probe: object, R_world_probe: object) -> tuple[np.ndarray, np.ndarray]:
    """Check a probe pose: position (3,) in [m] and a proper rotation matrix (3, 3)."""
    try:
        p = np.asarray(p_world_probe, dtype=float)
        R = np.asarray(R_world_probe, dtype=float)
    except (TypeError, ValueError):
        raise InvalidPoseError(
            f"probe pose must be numeric, got p={p_world_probe!r}, R={R_world_probe!r}"
        ) from None
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise InvalidPoseError(f"p_world_probe must be 3 finite numbers in [m], got {p!r}")
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InvalidPoseError(f"R_world_probe must be a finite 3×3 matrix, got {R!r}")
    # MuJoCo's site_xmat is orthonormal to ~1e-9; 1e-4 tolerates float32 round trips.
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise InvalidPoseError(f"R_world_probe must be a rotation matrix, got {R!r}")
    return p, R
