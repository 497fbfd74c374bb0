"""The control step's arithmetic as a few compiled kernels (numba), one call each per cycle.

A control step's arithmetic is tiny (6 joints, a 6-D tip), so as numpy and MuJoCo calls it costs
about a microsecond of call overhead per call, not per flop: the spring step, the objective and
the joint box were some thirty calls. Each kernel here fuses one of those pieces into a single
call of plain loops. They are compiled by numba on first use and cached beside this file
(`cache=True`); no compiler is needed, and `warm_up` compiles them before a control loop starts,
so a 500 Hz loop never waits for a compilation. No fastmath: every result is the IEEE
arithmetic of the numpy and MuJoCo calls they replace (tests/test_step_kernels.py checks each
against those calls).

Conventions: rotation matrices are row-major 3×3 (`R_world_tip`), quaternions wxyz, positions
[m], angles [rad], joint increments [rad] per control period.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import qp_direct

#: MuJoCo's mjMINVAL: below it a norm counts as zero (mju_normalize3/4).
_MINVAL = 1e-15


@njit(cache=True)
def _mat2quat(R: np.ndarray, quat: np.ndarray) -> None:  # pragma: no cover - compiled
    """mju_mat2Quat: the unit wxyz quaternion of a row-major rotation matrix (9,)."""
    if R[0] + R[4] + R[8] > 0.0:
        quat[0] = 0.5 * math.sqrt(1.0 + R[0] + R[4] + R[8])
        quat[1] = 0.25 * (R[7] - R[5]) / quat[0]
        quat[2] = 0.25 * (R[2] - R[6]) / quat[0]
        quat[3] = 0.25 * (R[3] - R[1]) / quat[0]
    elif R[0] > R[4] and R[0] > R[8]:
        quat[1] = 0.5 * math.sqrt(1.0 + R[0] - R[4] - R[8])
        quat[0] = 0.25 * (R[7] - R[5]) / quat[1]
        quat[2] = 0.25 * (R[1] + R[3]) / quat[1]
        quat[3] = 0.25 * (R[2] + R[6]) / quat[1]
    elif R[4] > R[8]:
        quat[2] = 0.5 * math.sqrt(1.0 - R[0] + R[4] - R[8])
        quat[0] = 0.25 * (R[2] - R[6]) / quat[2]
        quat[1] = 0.25 * (R[1] + R[3]) / quat[2]
        quat[3] = 0.25 * (R[5] + R[7]) / quat[2]
    else:
        quat[3] = 0.5 * math.sqrt(1.0 - R[0] - R[4] + R[8])
        quat[0] = 0.25 * (R[3] - R[1]) / quat[3]
        quat[1] = 0.25 * (R[2] + R[6]) / quat[3]
        quat[2] = 0.25 * (R[5] + R[7]) / quat[3]
    norm = math.sqrt(quat[0] ** 2 + quat[1] ** 2 + quat[2] ** 2 + quat[3] ** 2)
    if norm < _MINVAL:
        quat[0], quat[1], quat[2], quat[3] = 1.0, 0.0, 0.0, 0.0
    elif abs(norm - 1.0) > _MINVAL:
        for i in range(4):
            quat[i] /= norm


@njit(cache=True)
def _clip_norm(vector: np.ndarray, start: int, limit: float) -> None:  # pragma: no cover
    """Scale vector[start:start+3] down to norm `limit` when it is longer."""
    x, y, z = vector[start], vector[start + 1], vector[start + 2]
    norm = math.sqrt(x * x + y * y + z * z)
    if norm > limit:
        scale = limit / norm
        for i in range(start, start + 3):
            vector[i] *= scale


@njit(cache=True)
def spring_step(
    p_world_tip: np.ndarray,
    R_world_tip: np.ndarray,
    p_world_target: np.ndarray,
    wxyz_world_target: np.ndarray,
    k: float,
    linear_step: float,
    angular_step: float,
    dx: np.ndarray,
    wxyz_world_tip: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """This cycle's desired tip motion Δx_d = (Δp [m], r [rad]), world frame, and the tip's wxyz.

    Δp = k·(p_target − p) and r = k·log(q_target ⊗ q_tip⁻¹) (the short way round), each
    clipped to its step (speed limit × Δt). Written into dx (6,) and wxyz_world_tip (4,);
    R_world_tip is the site's row-major (9,) matrix.
    """
    for i in range(3):
        dx[i] = (p_world_target[i] - p_world_tip[i]) * k
    _mat2quat(R_world_tip, wxyz_world_tip)
    # rel = q_target ⊗ conj(q_tip) (mju_negQuat then mju_mulQuat).
    a0, a1, a2, a3 = (
        wxyz_world_target[0],
        wxyz_world_target[1],
        wxyz_world_target[2],
        (wxyz_world_target[3]),
    )
    b0, b1, b2, b3 = wxyz_world_tip[0], -wxyz_world_tip[1], -wxyz_world_tip[2], (-wxyz_world_tip[3])
    r0 = a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3
    r1 = a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2
    r2 = a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1
    r3 = a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0
    if r0 < 0.0:  # the short way round
        r0, r1, r2, r3 = -r0, -r1, -r2, -r3
    # mju_quat2Vel(r, rel, 1/k): the rotation vector of rel, times k.
    sin_half = math.sqrt(r1 * r1 + r2 * r2 + r3 * r3)
    if sin_half < _MINVAL:
        axis0, axis1, axis2 = 1.0, 0.0, 0.0
    else:
        axis0, axis1, axis2 = r1 / sin_half, r2 / sin_half, r3 / sin_half
    angle = 2.0 * math.atan2(sin_half, r0)
    if angle > math.pi:
        angle -= 2.0 * math.pi
    angle /= 1.0 / k
    dx[3], dx[4], dx[5] = axis0 * angle, axis1 * angle, axis2 * angle
    _clip_norm(dx, 0, linear_step)
    _clip_norm(dx, 3, angular_step)


@njit(cache=True)
def tracking_objective(
    p_world_tip: np.ndarray,
    R_world_tip: np.ndarray,
    p_world_target: np.ndarray,
    wxyz_world_target: np.ndarray,
    k: float,
    linear_step: float,
    angular_step: float,
    weights: np.ndarray,
    J: np.ndarray,
    damping: float,
    threshold: float,
    dx: np.ndarray,
    wxyz_world_tip: np.ndarray,
    H: np.ndarray,
    f: np.ndarray,
    JtJ: np.ndarray,
) -> bool:  # pragma: no cover - compiled
    """The objective ½ΔqᵀHΔq + fᵀΔq of ‖W (J Δq − Δx_d)‖² + λ‖Δq‖², from the tip and the handle.

    Δx_d and the tip's wxyz are `spring_step`'s (into dx, wxyz_world_tip). The residual is
    weighted in the tip frame: with M = W·blockdiag(Rᵀ, Rᵀ) (weights (6,) W's diagonal, 3
    position weights [1/m], 3 orientation weights [1/rad]) and Y = MJ (J the tip's world-frame
    (6, nv) Jacobian), H = YᵀY + λI and f = −Yᵀ M Δx_d.

    Also JᵀJ into JtJ, and returns whether JᵀJ − σ₀²I (σ₀ = threshold) is positive definite,
    which proves the tip Jacobian's smallest singular value is above σ₀ (a Cholesky
    factorisation, cheaper than an eigenvalue solve). threshold ≤ 0 skips the test (True).
    """
    spring_step(
        p_world_tip,
        R_world_tip,
        p_world_target,
        wxyz_world_target,
        k,
        linear_step,
        angular_step,
        dx,
        wxyz_world_tip,
    )
    nv = J.shape[1]
    # M's rows are w_i times a column of R, in each 3-row block: M_ij = w_i R_ji.
    Y = np.empty((6, nv))
    residual = np.empty(6)
    for block in range(2):
        offset = 3 * block
        for i in range(3):
            w = weights[offset + i]
            total = 0.0
            for j in range(3):
                total += R_world_tip[3 * j + i] * w * dx[offset + j]
            residual[offset + i] = -total
            for a in range(nv):
                total = 0.0
                for j in range(3):
                    total += R_world_tip[3 * j + i] * w * J[offset + j, a]
                Y[offset + i, a] = total
    for a in range(nv):
        total = 0.0
        for i in range(6):
            total += Y[i, a] * residual[i]
        f[a] = total
        for b in range(a, nv):
            total = 0.0
            for i in range(6):
                total += Y[i, a] * Y[i, b]
            H[a, b] = total
            H[b, a] = total
        H[a, a] += damping
    if threshold <= 0.0:
        return True
    for a in range(nv):
        for b in range(a, nv):
            total = 0.0
            for i in range(6):
                total += J[i, a] * J[i, b]
            JtJ[a, b] = total
            JtJ[b, a] = total
    return _positive_definite(JtJ, threshold * threshold)


@njit(cache=True)
def _positive_definite(A: np.ndarray, shift: float) -> bool:  # pragma: no cover - compiled
    """Whether A − shift·I is positive definite (Cholesky; every pivot > 0)."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        pivot = A[j, j] - shift
        for k in range(j):
            pivot -= L[j, k] * L[j, k]
        if not pivot > 0.0:  # also catches NaN
            return False
        L[j, j] = math.sqrt(pivot)
        for i in range(j + 1, n):
            total = A[i, j]
            for k in range(j):
                total -= L[i, k] * L[j, k]
            L[i, j] = total / L[j, j]
    return True


@njit(cache=True)
def joint_box(
    limits: np.ndarray,
    q: np.ndarray,
    gain: float,
    step: float,
    dq_previous: np.ndarray,
    change: float,
    box: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Simple bounds on Δq [rad] into box (2, nv): row 0 upper, row 1 lower.

    Position limits as mink's (gain·(q_U − q), gain·(q_L − q)) clipped to the speed step,
    [0, step] and [−step, 0], so Δq = 0 stays feasible; limits is (2, nv): [q_U; q_L]. Then,
    when change is finite, the acceleration window [Δq_prev − change, Δq_prev + change] clipped
    into that box (where the two do not overlap, the position limit wins).
    """
    nv = q.shape[0]
    for i in range(nv):
        upper = (limits[0, i] - q[i]) * gain
        lower = (limits[1, i] - q[i]) * gain
        upper = max(min(upper, step), 0.0)
        lower = max(min(lower, 0.0), -step)
        if math.isfinite(change):
            upper, lower = (
                max(min(dq_previous[i] + change, upper), lower),
                max(min(dq_previous[i] - change, upper), lower),
            )
        box[0, i] = upper
        box[1, i] = lower


@njit(cache=True)
def row_report(
    A: np.ndarray,
    h: np.ndarray,
    dq: np.ndarray,
    multipliers: np.ndarray,
    offset: int,
    starts: np.ndarray,
    stops: np.ndarray,
    short: np.ndarray,
    worst: np.ndarray,
    active: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """What the solved step gave up, fixture by fixture.

    short (m,) = h − A Δq, each row's shortfall [m or rad] (≤ 0 when met). For each fixture s
    owning rows starts[s]:stops[s]: worst[s] = max(0, its largest shortfall), and active[s]
    whether any of its rows has a non-zero multiplier in daqp's multipliers[offset + row]
    (a row at its bound; offset < 0: no multipliers of these rows, none active).
    """
    m, nv = A.shape
    for i in range(m):
        total = 0.0
        for j in range(nv):
            total += A[i, j] * dq[j]
        short[i] = h[i] - total
    for s in range(starts.shape[0]):
        largest = 0.0
        at_bound = False
        for i in range(starts[s], stops[s]):
            if short[i] > largest:
                largest = short[i]
            if offset >= 0 and multipliers[offset + i] != 0.0:  # −0.0 is zero
                at_bound = True
        worst[s] = largest
        active[s] = at_bound


@njit(cache=True)
def solve_and_report(
    address: int,
    problem: np.ndarray,
    settings: np.ndarray,
    result: np.ndarray,
    H: np.ndarray,
    f: np.ndarray,
    A: np.ndarray,
    upper: np.ndarray,
    lower: np.ndarray,
    sense: np.ndarray,
    dq: np.ndarray,
    multipliers: np.ndarray,
    starts: np.ndarray,
    stops: np.ndarray,
    short: np.ndarray,
    worst: np.ndarray,
    active: np.ndarray,
) -> tuple[int, int, bool]:  # pragma: no cover - compiled
    """The step's QP by daqp's C solver (`app.qp_direct.quadprog`), then, when it succeeded
    with a finite Δq, the report (`row_report`) on that Δq and daqp's multipliers: one call.

    The QP is ½ΔqᵀHΔq + fᵀΔq over lower ≤ [Δq; A Δq] ≤ upper with daqp's senses; Δq (nv,) and
    the multipliers (nv + m,) are written into the caller's buffers.

    Returns:
        (daqp's exitflag, its iterations, whether the report was made): not made when daqp
        failed (exitflag ≤ 0) or Δq is not finite; the caller then takes its own path.
    """
    exitflag, iterations = qp_direct.quadprog(
        address, problem, settings, result, H, f, A, upper, lower, sense, dq, multipliers
    )
    if exitflag <= 0:
        return exitflag, iterations, False
    total = 0.0
    for i in range(dq.shape[0]):
        total += dq[i]
    if not math.isfinite(total):  # a sum is NaN or inf whenever an element is
        return exitflag, iterations, False
    nv = dq.shape[0]
    offset = nv if A.shape[0] > 0 else -1  # the rows' multipliers follow the box's
    h = lower[nv:]  # the rows' lower bounds
    row_report(A, h, dq, multipliers, offset, starts, stops, short, worst, active)
    return exitflag, iterations, True


# It has `qp_direct.quadprog` compiled into it: its cache must also follow qp_direct.py.
qp_direct.cache_follows_this_module(solve_and_report)


def warm_up() -> None:
    """Compile (or load from the cache) every kernel, so a control loop never waits for one."""
    R = np.eye(3).reshape(9)
    dx, wxyz = np.zeros(6), np.zeros(4)
    spring_step(np.zeros(3), R, np.zeros(3), np.array([1.0, 0, 0, 0]), 0.04, 2e-4, 2e-3, dx, wxyz)
    J = np.eye(6)
    H, f, JtJ = np.zeros((6, 6)), np.zeros(6), np.zeros((6, 6))
    ones, target = np.ones(6), np.array([1.0, 0, 0, 0])
    tracking_objective(
        np.zeros(3),
        R,
        np.zeros(3),
        target,
        0.04,
        2e-4,
        2e-3,
        ones,
        J,
        1e-8,
        0.04,
        dx,
        wxyz,
        H,
        f,
        JtJ,
    )
    limits = np.stack((np.ones(6), -np.ones(6)))
    # The box is the first columns of the row stack's bounds: a strided view, or the whole
    # (contiguous) array when there are no fixture rows.
    for box in (np.zeros((2, 24))[:, :6], np.zeros((2, 6))):
        joint_box(limits, np.zeros(6), 0.95, 0.006, np.zeros(6), math.inf, box)
    slots = np.array([0, 1]), np.array([1, 2])
    row_report(J, dx, dx, np.zeros(12), 6, *slots, dx, np.zeros(2), np.zeros(2, dtype=np.bool_))
    if qp_direct.AVAILABLE:  # a box and one row, as the stack lays them out
        problem, settings, result = qp_direct.make_buffers()
        bounds = np.zeros((2, 7))
        bounds[0] = 1.0
        bounds[1] = -1.0
        solve_and_report(
            qp_direct.QUADPROG_ADDRESS,
            problem,
            settings,
            result,
            np.eye(6),
            np.ones(6),
            np.ones((1, 6)),
            bounds[0],
            bounds[1],
            np.zeros(7, dtype=np.int32),
            np.zeros(6),
            np.zeros(7),
            np.zeros(1, dtype=np.int64),
            np.ones(1, dtype=np.int64),
            np.zeros(1),
            np.zeros(1),
            np.zeros(1, dtype=np.bool_),
        )
