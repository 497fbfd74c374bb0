"""The control step's compiled kernels (app.step_kernels) give the numpy and MuJoCo numbers.

Each kernel replaced a chain of numpy/MuJoCo calls; each test rebuilds that chain and compares,
over random inputs (hypothesis, derandomised: the same examples every run).
"""

import math

import mujoco
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from app import step_kernels

KERNELS = settings(max_examples=200, derandomize=True, deadline=None)

unit = st.floats(-1.0, 1.0, allow_nan=False)
quaternions = st.tuples(unit, unit, unit, unit).filter(lambda q: sum(x * x for x in q) > 1e-3)


def _wxyz(q: tuple[float, float, float, float]) -> np.ndarray:
    quat = np.asarray(q, dtype=float)
    return quat / np.linalg.norm(quat)


def _matrix(q: tuple[float, float, float, float]) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, _wxyz(q))
    return R


def _spring_reference(
    p: np.ndarray,
    R: np.ndarray,
    target: np.ndarray,
    wxyz: np.ndarray,
    k: float,
    lin: float,
    ang: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The spring step as the controller computed it with MuJoCo's calls before the kernel."""
    dp = (target - p) * k
    tip, rel, rotvec = np.zeros(4), np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(tip, R)
    mujoco.mju_negQuat(rel, tip)
    mujoco.mju_mulQuat(rel, wxyz, rel)
    if rel[0] < 0.0:
        rel *= -1.0
    mujoco.mju_quat2Vel(rotvec, rel, 1.0 / k)
    for vector, limit in ((dp, lin), (rotvec, ang)):
        norm = float(np.linalg.norm(vector))
        if norm > limit:
            vector *= limit / norm
    return np.concatenate((dp, rotvec)), tip


@KERNELS
@given(quaternions)
def test_mat2quat_is_mujocos(q: tuple[float, float, float, float]) -> None:
    R = _matrix(q)
    expected, got = np.zeros(4), np.zeros(4)
    mujoco.mju_mat2Quat(expected, R)
    step_kernels.spring_step(
        np.zeros(3), R, np.zeros(3), _wxyz(q), 0.04, 1.0, 1.0, np.zeros(6), got
    )
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)


def test_mat2quat_every_branch() -> None:
    """Half-turns about x, y and z take the three branches a random rotation rarely meets."""
    for rotvec in ([0.0, 0.0, 0.3], [math.pi, 0, 0], [0, math.pi, 0], [0, 0, math.pi]):
        R = Rotation.from_rotvec(rotvec).as_matrix().reshape(9)
        expected, got = np.zeros(4), np.zeros(4)
        mujoco.mju_mat2Quat(expected, R)
        step_kernels.spring_step(
            np.zeros(3), R, np.zeros(3), expected.copy(), 0.04, 1.0, 1.0, np.zeros(6), got
        )
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)


@KERNELS
@given(
    quaternions,
    quaternions,
    st.tuples(unit, unit, unit),
    st.floats(1e-3, 1.0),
    st.floats(1e-5, 1e-2),
    st.floats(1e-4, 0.1),
)
def test_spring_step_is_the_mujoco_chain(
    tip: tuple[float, float, float, float],
    target: tuple[float, float, float, float],
    offset: tuple[float, float, float],
    k: float,
    linear_step: float,
    angular_step: float,
) -> None:
    p = np.array([0.4, -0.1, 0.2])
    target_p = p + 0.01 * np.asarray(offset)
    R, wxyz = _matrix(tip), _wxyz(target)
    dx, tip_wxyz = np.zeros(6), np.zeros(4)
    step_kernels.spring_step(p, R, target_p, wxyz, k, linear_step, angular_step, dx, tip_wxyz)
    expected_dx, expected_tip = _spring_reference(
        p, R, target_p, wxyz, k, linear_step, angular_step
    )
    np.testing.assert_allclose(dx, expected_dx, rtol=0, atol=1e-15)
    np.testing.assert_allclose(tip_wxyz, expected_tip, rtol=0, atol=1e-15)
    # The clip holds: neither half is longer than its step.
    assert np.linalg.norm(dx[:3]) <= linear_step * (1 + 1e-12)
    assert np.linalg.norm(dx[3:]) <= angular_step * (1 + 1e-12)


def test_spring_step_at_the_target_is_zero() -> None:
    R = _matrix((0.9, 0.1, -0.2, 0.3))
    wxyz, dx, tip = np.zeros(4), np.ones(6), np.zeros(4)
    mujoco.mju_mat2Quat(wxyz, R)
    p = np.array([0.1, 0.2, 0.3])
    step_kernels.spring_step(p, R, p.copy(), wxyz, 0.04, 1e-3, 1e-2, dx, tip)
    # The quaternion's round trip through the matrix leaves ~1e-18 rad, as MuJoCo's calls do.
    np.testing.assert_allclose(dx, np.zeros(6), rtol=0, atol=1e-16)


def _objective_reference(
    M: np.ndarray, J: np.ndarray, dx: np.ndarray, damping: float
) -> tuple[np.ndarray, np.ndarray]:
    """H = (MJ)ᵀ(MJ) + λI and f = −(MJ)ᵀ M Δx_d, in numpy."""
    Y = M @ J
    return Y.T @ Y + damping * np.eye(J.shape[1]), -Y.T @ (M @ dx)


@KERNELS
@given(
    quaternions,
    quaternions,
    st.lists(st.floats(0.0, 10.0), min_size=6, max_size=6),
    st.integers(0, 2**32 - 1),
    st.floats(0.0, 1e-2),
    st.floats(0.0, 0.2),
)
def test_tracking_objective_is_the_weighted_normal_equations(
    tip: tuple[float, float, float, float],
    target: tuple[float, float, float, float],
    weights: list[float],
    seed: int,
    damping: float,
    threshold: float,
) -> None:
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(6, 6)) * rng.uniform(0.01, 1.0, size=6)  # some near-singular columns
    p = np.array([0.4, -0.1, 0.2])
    target_p = p + rng.normal(size=3) * 1e-2
    R, wxyz = _matrix(tip), _wxyz(target)
    dx, tip_wxyz = np.zeros(6), np.zeros(4)
    H, f, JtJ = np.zeros((6, 6)), np.zeros(6), np.zeros((6, 6))
    far = step_kernels.tracking_objective(
        p,
        R,
        target_p,
        wxyz,
        0.04,
        2e-4,
        2e-3,
        np.asarray(weights),
        J,
        damping,
        threshold,
        dx,
        tip_wxyz,
        H,
        f,
        JtJ,
    )
    # The spring step is `spring_step`'s, and M = W·blockdiag(Rᵀ, Rᵀ).
    expected_dx, expected_tip = _spring_reference(p, R, target_p, wxyz, 0.04, 2e-4, 2e-3)
    np.testing.assert_allclose(dx, expected_dx, rtol=0, atol=1e-15)
    np.testing.assert_allclose(tip_wxyz, expected_tip, rtol=0, atol=1e-15)
    Rt = R.reshape(3, 3).T
    M = np.diag(weights) @ np.block([[Rt, np.zeros((3, 3))], [np.zeros((3, 3)), Rt]])
    expected_H, _ = _objective_reference(M, J, expected_dx, damping)
    # Sums of products that may cancel, in Y = MJ as in YᵀY (BLAS sums in an order that varies
    # with the arrays' alignment): each element is held to the rounding bound of its terms,
    # 1e-14 · (|M||J|)ᵀ(|M||J|), the standard forward bound of the products with room to spare.
    Y, Y_abs = M @ J, np.abs(M) @ np.abs(J)
    H_bound = 1e-14 * (Y_abs.T @ Y_abs) + 1e-14 * damping
    assert np.all(np.abs(H - expected_H) <= H_bound), (H - expected_H, H_bound)
    # f is a sum of products that may cancel to rounding noise, of the kernel's own Δx (held
    # to the reference's above to 1e-15, which near zero is all of it); BLAS sums in an order
    # that varies with the arrays' alignment. So f is compared with the reference on the
    # kernel's Δx, each element to the rounding bound of its terms, as H above.
    r = M @ dx
    bound = 1e-14 * (Y_abs.T @ (np.abs(M) @ np.abs(dx)))
    assert np.all(np.abs(f - (-Y.T @ r)) <= bound), (f, -Y.T @ r, bound)
    if threshold <= 0.0:
        assert far
        return
    assert np.all(np.abs(JtJ - J.T @ J) <= 1e-14 * (np.abs(J).T @ np.abs(J)))
    sigma_min = np.linalg.svd(J, compute_uv=False)[-1]
    if abs(sigma_min - threshold) > 1e-9:  # off the boundary the answer is exact
        assert far == (sigma_min > threshold)


def _far(J: np.ndarray) -> bool:
    """tracking_objective's singularity test of J with σ₀ = 0.04, at a tip on its target."""
    R, wxyz = np.eye(3).reshape(9), np.array([1.0, 0.0, 0.0, 0.0])
    out = np.zeros(6), np.zeros(4), np.zeros((6, 6)), np.zeros(6), np.zeros((6, 6))
    p = np.zeros(3)
    return step_kernels.tracking_objective(
        p, R, p, wxyz, 0.04, 1.0, 1.0, np.ones(6), J, 0.0, 0.04, *out
    )


def test_singularity_test_of_the_objective() -> None:
    J = np.eye(6)
    J[:, 4] = 0.0  # a lost axis: σ_min = 0
    assert not _far(J)
    J[:, 4] = [0, 0, 0, 0, 0.05, 0]  # σ_min = 0.05 > 0.04
    assert _far(J)
    J[:, 4] = np.nan  # a NaN never passes for positive definite
    assert not _far(J)


def _box_reference(
    limits: np.ndarray,
    q: np.ndarray,
    gain: float,
    step: float,
    previous: np.ndarray | None,
    change: float,
) -> np.ndarray:
    """The joint box as the controller computed it with numpy before the kernel."""
    box = (limits - q) * gain
    box[0] = np.clip(box[0], 0.0, step)
    box[1] = np.clip(box[1], -step, 0.0)
    if previous is not None:
        upper, lower = box[0].copy(), box[1].copy()
        box[0] = np.maximum(np.minimum(previous + change, upper), lower)
        box[1] = np.maximum(np.minimum(previous - change, upper), lower)
    return box


@KERNELS
@given(
    st.lists(st.floats(-7.0, 7.0), min_size=6, max_size=6),
    st.lists(st.floats(-0.01, 0.01), min_size=6, max_size=6),
    st.floats(0.1, 1.0),
    st.floats(1e-4, 1e-2),
    st.one_of(st.none(), st.floats(0.0, 1e-3)),
)
def test_joint_box_is_the_clipped_limits(
    q: list[float], previous: list[float], gain: float, step: float, change: float | None
) -> None:
    limits = np.stack((np.full(6, 2 * math.pi), np.full(6, -2 * math.pi)))
    limits[:, 2] = (math.pi, -math.pi)  # the elbow's tighter range: q may be outside it
    q_array, previous_array = np.asarray(q), np.asarray(previous)
    box = np.zeros((2, 30))[:, :6]  # a strided view, as the row stack's box is
    step_kernels.joint_box(
        limits,
        q_array,
        gain,
        step,
        previous_array,
        math.inf if change is None else change,
        box,
    )
    expected = _box_reference(
        limits, q_array, gain, step, None if change is None else previous_array, change or 0.0
    )
    np.testing.assert_array_equal(box, expected)
    assert np.all(box[1] <= box[0])  # never an empty box
    assert np.all(box[1] <= 0.0) or change is not None  # Δq = 0 feasible without the window


def test_warm_up_compiles_every_kernel() -> None:
    step_kernels.warm_up()
    for kernel in (
        step_kernels.spring_step,
        step_kernels.tracking_objective,
        step_kernels.joint_box,
        step_kernels.row_report,
    ):
        assert kernel.signatures, kernel


@KERNELS
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_row_report_is_the_per_fixture_loop(seed: int, with_multipliers: bool) -> None:
    rng = np.random.default_rng(seed)
    nv, bounds = 6, [0, 3, 3, 7, 12]  # four fixtures, one of them with no rows
    m = bounds[-1]
    A, dq = rng.normal(size=(m, nv)), rng.normal(size=nv) * 1e-3
    h = A @ dq + rng.choice([0.0, 1e-6, -1e-6], size=m)  # met exactly, short, or to spare
    lam = np.zeros(nv + m)
    lam[nv:] = rng.choice([0.0, -0.0, 0.3], size=m)
    starts, stops = np.array(bounds[:-1]), np.array(bounds[1:])
    short, worst = np.zeros(m), np.zeros(4)
    active = np.zeros(4, dtype=np.bool_)
    step_kernels.row_report(
        A, h, dq, lam, nv if with_multipliers else -1, starts, stops, short, worst, active
    )
    np.testing.assert_allclose(short, h - A @ dq, rtol=0, atol=1e-16)  # summation order
    for s, (start, stop) in enumerate(zip(starts, stops, strict=True)):
        assert worst[s] == max(0.0, max(short[start:stop], default=0.0))
        assert active[s] == (with_multipliers and bool(np.any(lam[nv + start : nv + stop] != 0)))


def test_the_loop_compiles_none_of_them() -> None:
    """Every shipped exercise, and one with integer parameters, runs on the kernels compiled
    before its loop: a compilation mid-run would stall the 500 Hz loop for a second or more."""
    from numba.core.registry import CPUDispatcher

    import app.error_kernels
    import app.row_kernels
    import app.trace_row
    from app.exercise import list_exercises
    from app.fixtures import LineFixture
    from app.session import Session

    kernels = [
        k
        for module in (step_kernels, app.row_kernels, app.error_kernels, app.trace_row)
        for k in vars(module).values()
        if isinstance(k, CPUDispatcher)
    ]
    sessions = [Session.load(name) for name in list_exercises()]  # each warms the kernels up
    # Integer parameters (as TOML and --set give them) reach the kernels as floats.
    integers = ["damping=1", "position_limit_gain=1", "approach_fraction=1", "gain=20"]
    overrides = [f"controller.{value}" for value in integers]
    sessions.append(Session.load("stratus_line", overrides=overrides))
    before = [len(k.signatures) for k in kernels]
    for session in sessions:
        for _ in range(20):
            session.step()
    # What the live server can do mid-run: add an affine fixture on another frame (its
    # constants are read-only arrays), toggle one off and on.
    live = sessions[0]
    live.controller.add_fixture(
        LineFixture("flange_line", "flange", point=[-0.4, 0.0, 0.3], direction=[0, 0, 1], eps=1e-3)
    )
    for toggle in (False, True):
        live.fixtures[0].enabled = toggle
        for _ in range(5):
            live.step()
    assert [len(k.signatures) for k in kernels] == before
    names = {k.__name__ for k in kernels}
    assert {"tracking_objective", "joint_box", "row_report", "fixture_errors"} <= names
    assert "write_trace_row" in names
