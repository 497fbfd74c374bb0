"""The MJCF arm has the real UR5 kinematics: flange pose equals UR's DH forward kinematics."""

import mujoco
import numpy as np
import pytest

from app.model import FLANGE_SITE, load_model, site_id
from app.ur5_kinematics import UR5_JOINT_NAMES, T_base_flange


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return load_model()


def test_flange_matches_dh_at_random_configurations(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    sid = site_id(model, FLANGE_SITE)
    rng = np.random.default_rng(7)
    for _ in range(200):
        q = rng.uniform(-2 * np.pi, 2 * np.pi, 6)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        T = T_base_flange(q)
        position_error = np.linalg.norm(data.site_xpos[sid] - T[:3, 3])
        R_rel = data.site_xmat[sid].reshape(3, 3).T @ T[:3, :3]
        angle_error = np.arccos(np.clip((np.trace(R_rel) - 1) / 2, -1, 1))
        assert position_error <= 1e-3
        assert np.degrees(angle_error) <= 0.1
        # Much tighter than the requirement: the chain is exact, not approximate.
        assert position_error < 1e-9


def test_joint_names_order_ranges_and_masses(model: mujoco.MjModel) -> None:
    assert tuple(model.joint(i).name for i in range(model.njnt)) == UR5_JOINT_NAMES
    np.testing.assert_allclose(model.jnt_range[0], [-2 * np.pi, 2 * np.pi], atol=1e-6)
    masses = [
        model.body(n).mass[0]
        for n in (
            "shoulder_link",
            "upper_arm_link",
            "forearm_link",
            "wrist_1_link",
            "wrist_2_link",
            "wrist_3_link",
        )
    ]
    np.testing.assert_allclose(masses, [3.7, 8.393, 2.33, 1.219, 1.219, 0.1879])
    # UR5 torque limits: 150 N m on the base joints, 28 N m on the wrist.
    np.testing.assert_allclose(model.actuator_forcerange[:, 1], [150, 150, 150, 28, 28, 28])


def test_positive_directions_match_ur_controller(model: mujoco.MjModel) -> None:
    """A small positive shoulder-pan turn rotates the flange counter-clockwise about base z."""
    data = mujoco.MjData(model)
    sid = site_id(model, FLANGE_SITE)
    q = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    p0 = data.site_xpos[sid].copy()
    data.qpos[0] += 0.01
    mujoco.mj_kinematics(model, data)
    moved = data.site_xpos[sid] - p0
    assert p0[0] * moved[1] - p0[1] * moved[0] > 0
    # UR's well-known home pose: flange at (-0.487, -0.109, 0.432) m, pointing down.
    np.testing.assert_allclose(p0, [-0.48690, -0.10915, 0.43182], atol=1e-4)


def test_probe_frames(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    data.qpos[:] = [0.3, -1.2, 1.5, -1.9, -1.4, 0.4]
    mujoco.mj_kinematics(model, data)
    tip = site_id(model, "probe_tip")
    shaft = site_id(model, "probe_shaft")
    flange = site_id(model, FLANGE_SITE)
    z_tip = data.site_xmat[tip].reshape(3, 3)[:, 2]
    np.testing.assert_allclose(data.site_xpos[tip] - data.site_xpos[shaft], 0.1 * z_tip, atol=1e-12)
    np.testing.assert_allclose(
        data.site_xpos[tip] - data.site_xpos[flange], 0.12 * z_tip, atol=1e-12
    )
    footprint = model.geom("probe_footprint")
    np.testing.assert_allclose(2 * footprint.size[:2], [0.040, 0.010])
