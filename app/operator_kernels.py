"""The scripted hand's block of poses as one compiled kernel (numba), one call per block.

`Session` asks its operator for the handle poses of a block of control cycles at once
(`Operator.poses`). As numpy calls over the block (a search of the segments, masks per segment
and per push, the tremor's sines as a (N, 3, K) array) that cost some 200 µs per block of 200,
mostly call overhead. `perturbed_poses` makes the whole block in one call of plain loops.

Bit equality: each pose is, to the bit, the one `WaypointOperator.handle_pose` /
`StaticOperator.handle_pose` gives at that time. The kernel does the same IEEE operations in
the same order as the scalar path (`_nominal`, `Tremor.at`, `Push.weight`, `_displacement`,
MuJoCo's `mju_quatIntegrate` and `mju_mulQuat` for a turning segment). No fastmath: numba's
`math.sin` and `math.cos` are the C library's, as Python's `math` module's are
(tests/test_operator_kernels.py checks every operator type against `handle_pose`). MuJoCo's
quaternion product is summed in an order of its own version's choosing: `TURNS_AS_MUJOCO` is
checked at import, and where it fails a turning script's poses are made in Python instead.

The kernel is compiled by numba on first use and cached beside this file (`cache=True`);
`warm_up` (run at import) compiles or loads it with the one signature the operators call it
with (float64 C-contiguous arrays, float scalars), so a control loop never waits for it.

Conventions: positions [m], world frame; quaternions wxyz; rotation vectors [rad]; times [s];
angular frequencies [rad/s]; phases [rad].
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

#: MuJoCo's mjMINVAL: below it a norm counts as zero (mju_normalize3).
_MINVAL = 1e-15


@njit(cache=True)
def _segment(starts: np.ndarray, t: float) -> int:  # pragma: no cover - compiled
    """``bisect.bisect_right(starts, t) - 1``: the last segment starting at or before t [s]."""
    low, high = 0, len(starts)
    while low < high:
        middle = (low + high) // 2
        if t < starts[middle]:
            high = middle
        else:
            low = middle + 1
    return low - 1


@njit(cache=True)
def _mul_quat(
    a0: float, a1: float, a2: float, a3: float, b0: float, b1: float, b2: float, b3: float
) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """mju_mulQuat: the Hamilton product a ⊗ b of two wxyz quaternions.

    The MuJoCo used here (4.0) sums each component's four products in pairs,
    ``(p + q) + (r + s)`` (tests/test_operator_kernels.py checks it against mju_mulQuat).
    """
    return (
        (a0 * b0 - a1 * b1) + (-a2 * b2 - a3 * b3),
        (a0 * b1 + a1 * b0) + (a2 * b3 - a3 * b2),
        (a0 * b2 - a1 * b3) + (a2 * b0 + a3 * b1),
        (a0 * b3 + a1 * b2) + (-a2 * b1 + a3 * b0),
    )


@njit(cache=True)
def _turn(
    q0: np.ndarray, rotvec: np.ndarray, s: float, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``quat_mul(q0, quat_from_rotvec(s * rotvec))`` into out (4,), as MuJoCo computes it.

    quat_from_rotvec is ``mju_quatIntegrate((1, 0, 0, 0), v, 1)``: v normalised
    (mju_normalize3), ``mju_axisAngle2Quat`` of its angle, then ``mju_mulQuat`` of the
    identity (kept, for the signs of zeros) with it; then ``mju_mulQuat(q0, ·)``.
    """
    v0, v1, v2 = s * rotvec[0], s * rotvec[1], s * rotvec[2]
    norm = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if norm < _MINVAL:
        v0, v1, v2 = 1.0, 0.0, 0.0
    else:
        inverse = 1.0 / norm
        v0, v1, v2 = v0 * inverse, v1 * inverse, v2 * inverse
    angle = 1.0 * norm
    if angle == 0.0:
        b0, b1, b2, b3 = 1.0, 0.0, 0.0, 0.0
    else:
        sin_half = math.sin(angle * 0.5)
        b0, b1, b2, b3 = math.cos(angle * 0.5), v0 * sin_half, v1 * sin_half, v2 * sin_half
    # mju_mulQuat((1, 0, 0, 0), b), then mju_mulQuat(q0, ·)
    c0, c1, c2, c3 = _mul_quat(1.0, 0.0, 0.0, 0.0, b0, b1, b2, b3)
    out[0], out[1], out[2], out[3] = _mul_quat(q0[0], q0[1], q0[2], q0[3], c0, c1, c2, c3)


@njit(cache=True)
def _push_weight(t: float, start: float, duration: float, ramp: float) -> float:  # pragma: no cover
    """`Push.weight`: the fraction of a push's offset applied at t [s], in [0, 1]."""
    u = (t - start) / duration
    if u <= 0.0 or u >= 1.0:
        return 0.0
    if u < ramp:
        return 0.5 * (1.0 - math.cos(math.pi * u / ramp))
    if u > 1.0 - ramp:
        return 0.5 * (1.0 - math.cos(math.pi * (1.0 - u) / ramp))
    return 1.0


@njit(cache=True)
def perturbed_poses(
    times: np.ndarray,
    start_position: np.ndarray,
    start_wxyz: np.ndarray,
    starts: np.ndarray,
    lengths: np.ndarray,
    p0: np.ndarray,
    p1: np.ndarray,
    q0: np.ndarray,
    q1: np.ndarray,
    rotvecs: np.ndarray,
    rotates: np.ndarray,
    tremor_on: bool,
    tremor_amplitudes: np.ndarray,
    tremor_omega: np.ndarray,
    tremor_phases: np.ndarray,
    push_starts: np.ndarray,
    push_durations: np.ndarray,
    push_offsets: np.ndarray,
    ramp: float,
    positions: np.ndarray,
    wxyz: np.ndarray,
) -> bool:  # pragma: no cover - compiled
    """Handle poses at the times (N,) [s] into positions (N, 3) [m] and wxyz (N, 4).

    The nominal path: before the first segment (or with none) the start pose (3,) [m] and
    (4,) wxyz; segment i starts at ``starts[i]`` [s] and lasts ``lengths[i]`` [s] from
    ``p0[i]``/``q0[i]`` to ``p1[i]``/``q1[i]`` (S, 3) [m] / (S, 4), turning by ``rotvecs[i]``
    (S, 3) [rad] in the q0 frame where ``rotates[i]`` (S,) bool. On top of it the tremor, if
    ``tremor_on``: per axis ``tremor_amplitudes[a]`` (3,) [m] times Σ_k sin(ω t + φ) with
    ``tremor_omega`` (3, K) [rad/s] and ``tremor_phases`` (3, K) [rad]; then each push j in
    order, ``push_offsets[j]`` (P, 3) [m] weighted as `Push.weight` (start, duration [s],
    ramp fraction).

    Returns:
        False (with the outputs unfinished) if a time is not finite and ≥ 0; True otherwise.
    """
    n_axes, n_components = tremor_omega.shape
    for k in range(len(times)):
        t = times[k]
        if not (t >= 0.0 and t < math.inf):
            return False
        # The nominal pose, as `WaypointOperator._nominal`.
        i = _segment(starts, t)
        if i < 0:
            x, y, z = start_position[0], start_position[1], start_position[2]
            for c in range(4):
                wxyz[k, c] = start_wxyz[c]
        else:
            elapsed = t - starts[i]
            if elapsed >= lengths[i]:
                x, y, z = p1[i, 0], p1[i, 1], p1[i, 2]
                for c in range(4):
                    wxyz[k, c] = q1[i, c]
            else:
                s = elapsed / lengths[i]
                r = 1.0 - s  # (1 − s)·p0 + s·p1, per coordinate
                x = r * p0[i, 0] + s * p1[i, 0]
                y = r * p0[i, 1] + s * p1[i, 1]
                z = r * p0[i, 2] + s * p1[i, 2]
                if rotates[i]:
                    _turn(q0[i], rotvecs[i], s, wxyz[k])
                else:
                    for c in range(4):
                        wxyz[k, c] = q0[i, c]
        # The displacement, as `_Perturbed._displacement` (tremor as `Tremor.at`).
        dx, dy, dz = 0.0, 0.0, 0.0
        if tremor_on:
            for a in range(n_axes):
                total = 0.0
                for j in range(n_components):
                    total += math.sin(tremor_omega[a, j] * t + tremor_phases[a, j])
                if a == 0:
                    dx = tremor_amplitudes[a] * total
                elif a == 1:
                    dy = tremor_amplitudes[a] * total
                else:
                    dz = tremor_amplitudes[a] * total
        for j in range(len(push_starts)):
            weight = _push_weight(t, push_starts[j], push_durations[j], ramp)
            if weight != 0.0:
                dx = dx + weight * push_offsets[j, 0]
                dy = dy + weight * push_offsets[j, 1]
                dz = dz + weight * push_offsets[j, 2]
        positions[k, 0] = x + dx
        positions[k, 1] = y + dy
        positions[k, 2] = z + dz
    return True


class Path(NamedTuple):
    """A nominal path as `perturbed_poses` takes it (float64 arrays, C order).

    Before the first segment (or with none) the path is at the start pose.
    """

    start_position: np.ndarray  #: (3,) m
    start_wxyz: np.ndarray  #: (4,)
    starts: np.ndarray  #: (S,) s, each segment's start time, ascending
    lengths: np.ndarray  #: (S,) s, each segment's travel time
    p0: np.ndarray  #: (S, 3) m
    p1: np.ndarray  #: (S, 3) m
    q0: np.ndarray  #: (S, 4) wxyz
    q1: np.ndarray  #: (S, 4) wxyz
    rotvecs: np.ndarray  #: (S, 3) rad, each segment's turn in its q0 frame
    rotates: np.ndarray  #: (S,) bool, whether the segment turns (rotvec ≠ 0)


class Perturbation(NamedTuple):
    """Tremor and pushes as `perturbed_poses` takes them (float64 arrays, C order)."""

    tremor_on: bool  #: False for exactly no tremor
    tremor_amplitudes: np.ndarray  #: (3,) m, each axis's component amplitude
    tremor_omega: np.ndarray  #: (3, K) rad/s
    tremor_phases: np.ndarray  #: (3, K) rad
    push_starts: np.ndarray  #: (P,) s
    push_durations: np.ndarray  #: (P,) s
    push_offsets: np.ndarray  #: (P, 3) m
    ramp: float  #: fraction of a push's duration spent ramping in (and out)


def poses(
    times: np.ndarray,
    path: Path,
    perturbation: Perturbation,
    positions: np.ndarray,
    wxyz: np.ndarray,
) -> bool:
    """`perturbed_poses` at the times (N,) [s] into positions (N, 3) [m] and wxyz (N, 4).

    Args:
        times: (N,) float64, C-contiguous.
        path: The nominal path.
        perturbation: Tremor and pushes.
        positions: (N, 3) float64 output, C order.
        wxyz: (N, 4) float64 output, C order.

    Returns:
        False if a time is not finite and ≥ 0 (the outputs are then unfinished).
    """
    return bool(perturbed_poses(times, *path, *perturbation, positions, wxyz))


def turn(q0: np.ndarray, rotvec: np.ndarray, s: float) -> np.ndarray:
    """``quat_mul(q0, quat_from_rotvec(s * rotvec))`` (4,) wxyz as the kernel computes it.

    Args:
        q0: (4,) float64 wxyz, the segment's start orientation.
        rotvec: (3,) float64 rotation vector [rad], the segment's whole turn in the q0 frame.
        s: Fraction of the segment travelled (0 ≤ s < 1).
    """
    out = np.empty(4)
    _turn(q0, rotvec, float(s), out)
    return out


def _turns_as_mujoco() -> bool:
    """Whether `turn` is MuJoCo's `quat_mul(q0, quat_from_rotvec(·))` to the bit here.

    Checked on seeded random turns (and axis-aligned ones, for the signs of zeros): a MuJoCo
    that sums a quaternion product in another order would make the kernel's turning poses
    differ from `handle_pose`'s in the last bit; the operators then make those in Python.
    """
    from app.rotations import quat_from_rotvec, quat_mul

    rng = np.random.default_rng(20261215)
    cases = [(rng.normal(size=4), rng.normal(size=3), rng.uniform()) for _ in range(64)]
    cases += [(np.array([0.6, 0.0, -0.8, 0.0]), np.array([0.0, -0.6, 0.0]), 0.3)]
    cases += [(np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.349066, 0.0, 0.0]), 0.7)]
    for q0, rotvec, s in cases:
        q0 = q0 / np.linalg.norm(q0)
        expected = quat_mul(q0, quat_from_rotvec(s * rotvec))
        if turn(q0, rotvec, s).tobytes() != expected.tobytes():
            return False
    return True


def warm_up() -> None:
    """Compile (or load from the cache) the kernel with the signature the operators use."""
    vector3, quaternion = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    one = np.zeros(1)
    perturbed_poses(
        np.zeros(2),
        vector3,
        quaternion,
        one,
        np.ones(1),
        np.zeros((1, 3)),
        np.ones((1, 3)),
        np.array([[1.0, 0.0, 0.0, 0.0]]),
        np.array([[1.0, 0.0, 0.0, 0.0]]),
        np.ones((1, 3)),
        np.ones(1, dtype=np.bool_),
        True,
        np.ones(3),
        np.ones((3, 3)),
        np.zeros((3, 3)),
        one,
        np.ones(1),
        np.ones((1, 3)),
        0.2,
        np.empty((2, 3)),
        np.empty((2, 4)),
    )


warm_up()
#: Whether the kernel's turning segments are MuJoCo's quaternions to the bit (`_turns_as_mujoco`).
TURNS_AS_MUJOCO = _turns_as_mujoco()
