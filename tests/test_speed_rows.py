"""The controller's stacked rows (app.row_stack) are the fixtures' own rows, whatever changes.

The fast paths (affine rows computed in one product, kernels bound once to their slice) must
give the numbers of `Fixture.rows` times the frame's Jacobian, after the velocity damper and the
bounded return, exactly as the per-fixture build did.
"""

import mujoco
import numpy as np
import pytest

from app.fixtures import (
    DirectionFixture,
    Fixture,
    LineFixture,
    PlaneFixture,
    PointFixture,
    RcmFixture,
)
from app.model import load_model, site_id
from app.row_stack import HARD, SOFT, RowStack

Q_WORK = np.array([0.0679, -1.4962, 2.0572, -2.1318, -1.5708, 0.0679])
FRAMES = ("probe_tip", "probe_shaft")


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return load_model()


class _Arm:
    """Poses and Jacobians of the scene's sites at one q."""

    def __init__(self, model: mujoco.MjModel, q: np.ndarray) -> None:
        self.model, self.data = model, mujoco.MjData(model)
        self.data.qpos[:] = q
        mujoco.mj_kinematics(model, self.data)
        mujoco.mj_comPos(model, self.data)

    def pose(self, frame: str) -> tuple[np.ndarray, np.ndarray]:
        sid = site_id(self.model, frame)
        return self.data.site_xpos[sid], self.data.site_xmat[sid].reshape(3, 3)

    def jacobian(self, frame: str) -> np.ndarray:
        J = np.zeros((6, self.model.nv))
        mujoco.mj_jacSite(self.model, self.data, J[:3], J[3:], site_id(self.model, frame))
        return J


def _reference(
    fixtures: list[Fixture], arm: _Arm, approach: float, recovery: float
) -> tuple[np.ndarray, np.ndarray, list[bool]]:
    """The former per-fixture build: rows() @ J, damper, bounded return, concatenated."""
    blocks_A, blocks_h, safety = [], [], []
    for fixture in fixtures:
        if not fixture.enabled:
            continue
        p, R = arm.pose(fixture.frame)
        H, h = fixture.rows(p, R)
        blocks_A.append(H @ arm.jacobian(fixture.frame))
        h = np.maximum(h, approach * h)
        worst = max(h.tolist())
        blocks_h.append(h - (worst - recovery) if worst > recovery else h)
        safety += [fixture.priority == "safety"] * len(h)
    return np.concatenate(blocks_A), np.concatenate(blocks_h), safety


def _fixtures(p_tip: np.ndarray) -> list[Fixture]:
    return [
        LineFixture(
            "line", "probe_tip", point=p_tip + [0.001, 0, 0], direction=[0, 1, 0], eps=2e-4
        ),
        DirectionFixture("beam", "probe_tip", direction=[0.05, 0, -1], eps=0.003, n=8),
        PlaneFixture("skin", "probe_tip", point=p_tip - [0, 0, 0.002], normal=[0, 0, 1]),
        PointFixture("shaft_point", "probe_shaft", point=[-0.45, -0.1, 0.2], eps=0.01),
        PlaneFixture(
            "slab",
            "probe_shaft",
            point=[-0.45, -0.1, 0.2],
            normal=[1, 0, 0],
            mode="within",
            eps=1e-3,
        ),
        RcmFixture("pivot", "probe_tip", point=p_tip + [0, 0, 0.05], eps=0.002, n=6),
    ]


def _fill(stack: RowStack, fixtures: list[Fixture], arm: _Arm, approach: float, recovery: float):
    stack.sync(fixtures, arm.pose)
    stack.fill(arm.pose, arm.jacobian, approach=approach, recovery=recovery)


@pytest.mark.parametrize("approach, recovery", [(0.5, 1e-4), (1.0, 1e-6)])
def test_stack_equals_each_fixtures_rows(
    model: mujoco.MjModel, approach: float, recovery: float
) -> None:
    arm = _Arm(model, Q_WORK)
    fixtures = _fixtures(arm.pose("probe_tip")[0].copy())
    stack = RowStack(model.nv, "probe_tip")
    for _ in range(2):  # the first cycle uses the rebuild's rows, the second the kernels
        _fill(stack, fixtures, arm, approach, recovery)
        A, h, safety = _reference(fixtures, arm, approach, recovery)
        np.testing.assert_allclose(stack.A, A, rtol=0, atol=1e-15)
        np.testing.assert_allclose(stack.h, h, rtol=0, atol=1e-15)
        assert stack.safety.tolist() == safety
        assert stack.sense[model.nv :].tolist() == [HARD if s else SOFT for s in safety]
        assert np.all(stack.upper[model.nv :] >= 1e30)


def test_stack_follows_changes(model: mujoco.MjModel) -> None:
    """A new pose, a changed parameter (row count), a toggled or added fixture: rebuilt."""
    rng = np.random.default_rng(4)
    arm = _Arm(model, Q_WORK)
    fixtures = _fixtures(arm.pose("probe_tip")[0].copy())
    stack = RowStack(model.nv, "probe_tip")
    changes = [
        lambda: None,
        lambda: fixtures[1].set_params(n=5),
        lambda: fixtures[0].set_params(eps=1e-3, n=12),
        lambda: setattr(fixtures[2], "enabled", False),
        lambda: fixtures[2].set_params(priority="guidance"),
        lambda: setattr(fixtures[2], "enabled", True),
        lambda: fixtures[3].adopt(fixtures[3].prepared(eps=0.02)),
        lambda: fixtures.append(
            DirectionFixture("shaft_dir", "probe_shaft", direction=[0, 0, -1], eps=0.01)
        ),
    ]
    for change in changes:
        change()
        arm = _Arm(model, Q_WORK + rng.normal(scale=0.02, size=6))
        for _ in range(2):
            _fill(stack, fixtures, arm, 0.5, 1e-4)
            A, h, safety = _reference(fixtures, arm, 0.5, 1e-4)
            np.testing.assert_allclose(stack.A, A, rtol=0, atol=1e-15)
            np.testing.assert_allclose(stack.h, h, rtol=0, atol=1e-15)
            assert stack.safety.tolist() == safety


@pytest.mark.parametrize("cls", [LineFixture, PlaneFixture, PointFixture])
def test_affine_rows_are_the_rows(model: mujoco.MjModel, cls: type[Fixture]) -> None:
    arm = _Arm(model, Q_WORK)
    fixture = next(f for f in _fixtures(arm.pose("probe_tip")[0].copy()) if type(f) is cls)
    affine = fixture.affine_rows()
    assert affine is not None
    H_c, c = affine
    rng = np.random.default_rng(5)
    for _ in range(20):
        p = rng.normal(scale=0.3, size=3)
        H, h = fixture.rows(p, np.eye(3))
        np.testing.assert_array_equal(H_c, H)
        np.testing.assert_allclose(c - H_c[:, :3] @ p, h, rtol=0, atol=1e-16)


def test_bound_direction_kernel_is_the_rows() -> None:
    fixture = DirectionFixture("beam", "probe_tip", direction=[0.1, 0.2, -1], eps=0.01, n=7)
    H_out, h_out = np.full((8, 6), np.nan), np.full(8, np.nan)
    fill = fixture.bind_rows(H_out, h_out)
    rng = np.random.default_rng(6)
    for _ in range(20):
        R = np.zeros(9)
        quat = rng.normal(size=4)
        mujoco.mju_quat2Mat(R, quat / np.linalg.norm(quat))
        R = R.reshape(3, 3)
        fill(np.zeros(3), R)
        H, h = fixture.rows(np.zeros(3), R)
        np.testing.assert_array_equal(H_out, H)
        np.testing.assert_array_equal(h_out, h)
    with pytest.raises(ValueError, match="rows do not fit"):
        fixture.bind_rows(np.zeros((3, 6)), np.zeros(3))


def test_revision_changes_on_rebuild_only() -> None:
    line = LineFixture("line", "probe_tip", point=[0, 0, 0], direction=[0, 1, 0], eps=1e-3)
    first = line.revision
    line.set_params(eps=2e-3)
    second = line.revision
    assert second != first
    line.adopt(line.prepared(n=6))
    assert line.revision not in (first, second)
    other = line.prepared(n=7)
    assert other.revision != line.revision
