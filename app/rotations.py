"""Rotation helpers shared by the engine (wxyz quaternions, MuJoCo's functions underneath)."""

from __future__ import annotations

import math

import mujoco
import numpy as np


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of two wxyz quaternions."""
    out = np.empty(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse, for a unit quaternion) of a wxyz quaternion."""
    out = np.empty(4)
    mujoco.mju_negQuat(out, q)
    return out


def quat_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Unit wxyz quaternion of a rotation vector [rad]."""
    out = np.array([1.0, 0.0, 0.0, 0.0])
    mujoco.mju_quatIntegrate(out, np.asarray(rotvec, dtype=float), 1.0)
    return out


def rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation vector [rad] of a unit wxyz quaternion, angle in [0, π] (the short way)."""
    out = np.empty(3)
    mujoco.mju_quat2Vel(out, q if q[0] >= 0.0 else -q, 1.0)
    return out


def quat_to_mat(wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a wxyz quaternion."""
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(wxyz, dtype=float))
    return R.reshape(3, 3)


def rotate_world(wxyz: np.ndarray, rotvec_world: np.ndarray) -> np.ndarray:
    """The orientation wxyz turned by a world-frame rotation vector [rad]: exp(r) ⊗ q."""
    return quat_mul(quat_from_rotvec(rotvec_world), wxyz)


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle [rad] of the rotation between two rotation matrices, from trace(R_aᵀ R_b)."""
    cos = (float((R_a * R_b).sum()) - 1.0) / 2.0  # the trace as one elementwise product
    return math.acos(min(1.0, max(-1.0, cos)))
