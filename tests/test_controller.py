"""The control cycle: peer cross-check with mink, limits, infeasibility, bad input."""

import mink
import mujoco
import numpy as np
import pytest

from app.controller import Controller, ControllerParams
from app.errors import InvalidPoseError
from app.fixtures import LineFixture, PlaneFixture
from app.model import TIP_SITE, load_model, site_id
from app.ur5_kinematics import UR5_JOINT_NAMES

Q_WORK = np.array([0.0679, -1.4962, 2.0572, -2.1318, -1.5708, 0.0679])


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return load_model()


def _tip_pose(model: mujoco.MjModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    sid = site_id(model, TIP_SITE)
    wxyz = np.zeros(4)
    mujoco.mju_mat2Quat(wxyz, data.site_xmat[sid])
    return data.site_xpos[sid].copy(), wxyz


def _perturbed_target(
    rng: np.random.Generator, p: np.ndarray, wxyz: np.ndarray, dp: float, da: float
) -> tuple[np.ndarray, np.ndarray]:
    delta = np.zeros(4)
    axis = rng.normal(size=3)
    mujoco.mju_axisAngle2Quat(delta, axis / np.linalg.norm(axis), rng.uniform(0, da))
    target_wxyz = np.zeros(4)
    mujoco.mju_mulQuat(target_wxyz, delta, wxyz)
    return p + rng.uniform(-dp, dp, 3), target_wxyz


@pytest.mark.parametrize("speed_limit", [np.pi, 0.1])
def test_no_fixtures_equals_mink_solve_ik(model: mujoco.MjModel, speed_limit: float) -> None:
    """Same pose task (this cycle's goal, gain 1) and limits: Δq equals mink's v·dt to 1e-6.

    The second case (joint speed limit 0.1 rad/s, for both) makes the velocity limits active.
    """
    params = ControllerParams(
        gain=20.0, max_linear_speed=1e3, max_angular_speed=1e3, joint_speed_limit=speed_limit
    )
    controller = Controller(model, params=params)
    configuration = mink.Configuration(model)
    limits = [
        mink.ConfigurationLimit(model, gain=params.position_limit_gain),
        mink.VelocityLimit(model, {name: params.joint_speed_limit for name in UR5_JOINT_NAMES}),
    ]
    rng = np.random.default_rng(3)
    saturated = 0
    for _ in range(40):
        q = Q_WORK + rng.uniform(-0.3, 0.3, 6)
        p, wxyz = _tip_pose(model, q)
        target_p, target_wxyz = _perturbed_target(rng, p, wxyz, 0.005, 0.05)
        result = controller.step(q, target_p, target_wxyz)
        goal_p, goal_wxyz = controller.goal_pose(target_p, target_wxyz)
        task = mink.FrameTask(TIP_SITE, "site", position_cost=1.0, orientation_cost=1.0, gain=1.0)
        task.set_target(mink.SE3.from_rotation_and_translation(mink.SO3(goal_wxyz), goal_p))
        configuration.update(q)
        v = mink.solve_ik(
            configuration, [task], params.dt, "daqp", damping=params.damping, limits=limits
        )
        np.testing.assert_allclose(result.dq, v * params.dt, atol=1e-6, rtol=0)
        assert result.status == "optimal"
        saturated += int(np.any(np.abs(result.dq) >= params.joint_speed_limit * params.dt - 1e-9))
    if speed_limit < 1.0:
        assert saturated > 10  # The cross-check really covered active velocity limits.


def test_goal_is_a_bounded_spring_step(model: mujoco.MjModel) -> None:
    params = ControllerParams(gain=20.0, max_linear_speed=0.05, max_angular_speed=0.5)
    controller = Controller(model, params=params)
    p, wxyz = _tip_pose(model, Q_WORK)
    controller.step(Q_WORK, p, wxyz)
    # Small offset: K·Δt of it. Large offset: clipped to v·Δt. Pure translation: no rotation.
    goal_p, goal_wxyz = controller.goal_pose(p + [0.001, 0, 0], wxyz)
    np.testing.assert_allclose(goal_p - p, [0.001 * 20 * 0.002, 0, 0], atol=1e-12)
    np.testing.assert_allclose(goal_wxyz, wxyz, atol=1e-12)
    goal_p, _ = controller.goal_pose(p + [0.0, 0.3, 0.0], wxyz)
    assert np.linalg.norm(goal_p - p) == pytest.approx(0.05 * 0.002)


def test_speed_clipping_bounds_the_commanded_tip_motion(model: mujoco.MjModel) -> None:
    params = ControllerParams(gain=50.0, max_linear_speed=0.02, max_angular_speed=0.2)
    controller = Controller(model, params=params)
    p, wxyz = _tip_pose(model, Q_WORK)
    result = controller.step(Q_WORK, p + np.array([0.0, 0.3, 0.0]), wxyz)
    J = controller.frame_jacobian(TIP_SITE)
    dx = J @ result.dq
    assert np.linalg.norm(dx[:3]) == pytest.approx(0.02 * params.dt, rel=1e-3)
    assert np.linalg.norm(dx[3:]) < 1e-3 * params.dt


def test_joint_limits_hold_when_pushed_against_them(model: mujoco.MjModel) -> None:
    controller = Controller(model, params=ControllerParams(gain=500.0))
    q = Q_WORK.copy()
    q[2] = model.jnt_range[2, 1] - 1e-4  # elbow at its +180° limit
    p, wxyz = _tip_pose(model, q)
    for dp in np.random.default_rng(1).uniform(-0.2, 0.2, (30, 3)):
        result = controller.step(q, p + dp, wxyz)
        q_next = q + result.dq
        assert np.all(q_next <= model.jnt_range[:, 1] + 1e-12)
        assert np.all(q_next >= model.jnt_range[:, 0] - 1e-12)
        assert np.all(np.abs(result.dq) <= controller.params.joint_speed_limit * 0.002 + 1e-12)


def test_near_wrist_singularity_joint_speeds_stay_bounded(model: mujoco.MjModel) -> None:
    controller = Controller(model, params=ControllerParams(gain=100.0, max_linear_speed=0.5))
    q = Q_WORK.copy()
    q[4] = 1e-4  # wrist_2 ≈ 0: the UR5 wrist singularity
    p, wxyz = _tip_pose(model, q)
    rng = np.random.default_rng(2)
    for _ in range(50):
        target_p, target_wxyz = _perturbed_target(rng, p, wxyz, 0.05, 0.5)
        result = controller.step(q, target_p, target_wxyz)
        assert np.all(np.isfinite(result.dq))
        assert np.max(np.abs(result.dq)) <= np.pi * 0.002 + 1e-12
        q = q + result.dq


def test_contradictory_fixtures_are_reported_not_raised(model: mujoco.MjModel) -> None:
    p, wxyz = _tip_pose(model, Q_WORK)
    # Two parallel lines 20 mm apart: no pose satisfies both.
    a = LineFixture("line_a", TIP_SITE, point=p, direction=[0, 1, 0], eps=0.0002)
    b = LineFixture("line_b", TIP_SITE, point=p + [0.02, 0, 0], direction=[0, 1, 0], eps=0.0002)
    controller = Controller(model, fixtures=[a, b])
    q = Q_WORK.copy()
    for _ in range(300):
        result = controller.step(q, p, wxyz)
        assert np.all(np.isfinite(result.dq))
        assert np.all(q + result.dq <= model.jnt_range[:, 1])
        assert np.all(np.abs(result.dq) <= np.pi * 0.002 + 1e-12)
        q = q + result.dq
    assert result.status == "relaxed"
    # Reported: line_b is 20 mm away; line_a is held within a few recovery steps of its bound.
    assert result.violations["line_b"] > 0.019
    assert result.violations["line_a"] < 0.001
    tip, _ = _tip_pose(model, q)
    assert abs(tip[0] - p[0]) < 0.0012  # no drift


def test_start_off_the_line_returns_at_bounded_speed(model: mujoco.MjModel) -> None:
    p, wxyz = _tip_pose(model, Q_WORK)
    line = LineFixture("line", TIP_SITE, point=p + [0.05, 0, 0], direction=[0, 1, 0], eps=0.0002)
    params = ControllerParams(recovery_speed=0.05)
    controller = Controller(model, params=params, fixtures=[line])
    q = Q_WORK.copy()
    previous = np.inf
    for k in range(1000):  # noqa: B007 (k is read after the loop)
        result = controller.step(q, p, wxyz)  # The hand stays where the probe started.
        q = q + result.dq
        violation = result.violations["line"]
        assert violation <= previous + 1e-9
        if violation > 0.001:
            # Closing speed bounded by the recovery speed (plus linearisation error).
            assert previous == np.inf or previous - violation <= 0.05 * params.dt * 1.02
        previous = violation
        if violation == 0.0:
            break
    assert violation == 0.0
    assert 0.95 <= k * params.dt <= 1.2  # 50 mm at 50 mm/s


def test_nan_target_is_rejected_and_nothing_changes(model: mujoco.MjModel) -> None:
    controller = Controller(model)
    p, wxyz = _tip_pose(model, Q_WORK)
    good = controller.step(Q_WORK, p + [0, 0.01, 0], wxyz)
    with pytest.raises(InvalidPoseError, match="position"):
        controller.step(Q_WORK, np.array([np.nan, 0, 0]), wxyz)
    with pytest.raises(InvalidPoseError, match="wxyz"):
        controller.step(Q_WORK, p, np.zeros(4))
    with pytest.raises(InvalidPoseError, match="q must be"):
        controller.step(np.full(6, np.inf), p, wxyz)
    again = controller.step(Q_WORK, p + [0, 0.01, 0], wxyz)
    np.testing.assert_array_equal(good.dq, again.dq)


def test_plane_rows_hold_against_a_push(model: mujoco.MjModel) -> None:
    p, wxyz = _tip_pose(model, Q_WORK)
    plane = PlaneFixture("floor", TIP_SITE, point=p - [0, 0, 0.001], normal=[0, 0, 1])
    controller = Controller(model, params=ControllerParams(gain=100.0), fixtures=[plane])
    q = Q_WORK.copy()
    for _ in range(400):
        result = controller.step(q, p - [0, 0, 0.05], wxyz)
        q = q + result.dq
    tip, _ = _tip_pose(model, q)
    assert tip[2] >= p[2] - 0.001 - 1e-6
    assert "floor" in result.active
