"""UR5 (CB3) forward kinematics from Universal Robots' published standard DH table.

Used to check the MJCF scene against the real robot, and by anyone replaying a recorded
joint trajectory on a real UR5: the joint zeros and positive directions are the UR controller's.
"""

from __future__ import annotations

import numpy as np

# Standard DH: (d [m], a [m], alpha [rad]) for joints 1..6, theta = q_i.
UR5_DH: tuple[tuple[float, float, float], ...] = (
    (0.089159, 0.0, np.pi / 2),
    (0.0, -0.425, 0.0),
    (0.0, -0.39225, 0.0),
    (0.10915, 0.0, np.pi / 2),
    (0.09465, 0.0, -np.pi / 2),
    (0.0823, 0.0, 0.0),
)

UR5_JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Homogeneous transform of one standard-DH link: Rz(θ)·Tz(d)·Tx(a)·Rx(α)."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def T_base_flange(q: np.ndarray) -> np.ndarray:
    """Pose of the tool flange (UR's tool0, DH frame 6) in UR's `base` frame.

    Args:
        q: Joint positions in [rad], shape (6,), UR controller convention.

    Returns:
        4x4 homogeneous transform, translation in [m].
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        raise ValueError(f"q must be 6 finite joint angles in rad, got {q!r}")
    T = np.eye(4)
    for qi, (d, a, alpha) in zip(q, UR5_DH, strict=True):
        T = T @ dh_transform(float(qi), d, a, alpha)
    return T
