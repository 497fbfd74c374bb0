"""The compiled fixture errors (app.error_kernels) are the fixtures' own `error`, to the bit.

The controller reports `StepResult.errors` and `violations` through one compiled call for the
line, plane and direction fixtures on its frame, and through `Fixture.error` for the others; a
wrong kind, a parameter in the wrong slot or a reordered sum would change the numbers here.
"""

import math

import mujoco
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from app.controller import Controller
from app.error_kernels import PYTHON, fixture_errors
from app.fixtures import (
    CurveFixture,
    DirectionFixture,
    Fixture,
    LineFixture,
    PlaneFixture,
    PointFixture,
)
from app.model import load_model

EXAMPLES = settings(max_examples=300, derandomize=True, deadline=None)
SEEDS = st.integers(min_value=0, max_value=2**31 - 1)
Q_WORK = np.array([0.0679, -1.4962, 2.0572, -2.1318, -1.5708, 0.0679])


def _random_fixtures(rng: np.random.Generator) -> list[Fixture]:
    def unit() -> list[float]:
        v = rng.normal(size=3)
        return (v / np.linalg.norm(v)).tolist()

    point = (rng.normal(size=3) * 0.3).tolist()
    return [
        LineFixture("line", "probe_tip", point=point, direction=unit(), eps=1e-4, n=8),
        PlaneFixture("above", "probe_tip", point=point, normal=unit()),
        PlaneFixture("within", "probe_tip", point=point, normal=unit(), mode="within", eps=2e-3),
        DirectionFixture("beam", "probe_tip", axis="z", direction=unit(), eps=0.003, n=8),
        DirectionFixture("array", "probe_tip", axis="x", direction=unit(), eps=0.01, n=6),
        DirectionFixture("elevation", "probe_tip", axis="y", direction=unit(), eps=0.01, n=5),
        PointFixture("point", "probe_tip", point=point, eps=1e-3),  # Python: no kernel
    ]


@EXAMPLES
@given(SEEDS)
def test_compiled_errors_are_the_fixtures_errors(seed: int) -> None:
    rng = np.random.default_rng(seed)
    fixtures = _random_fixtures(rng)
    p = rng.normal(size=3) * rng.choice([1e-6, 1e-3, 1.0])
    R = Rotation.random(random_state=seed).as_matrix()
    if seed % 7 == 0:  # exactly on the fixtures: errors of 0, and a zero cross product
        p = np.asarray(fixtures[0].params()["point"], dtype=float)
        R = np.eye(3)
    kinds, params = np.zeros(len(fixtures), dtype=np.int64), np.zeros((len(fixtures), 6))
    errors = np.full(len(fixtures), np.nan)
    for i, fixture in enumerate(fixtures):
        compiled = fixture.error_kernel()
        if compiled is None:
            errors[i] = fixture.error(p, R)
        else:
            kinds[i], params[i] = compiled
    assert kinds.tolist() == [1, 2, 3, 4, 4, 4, PYTHON]
    tolerances = np.array([f.tolerance for f in fixtures])
    alarms = rng.uniform(0.0, 1e-3, size=len(fixtures))
    violations = np.full(len(fixtures), np.nan)
    outside = fixture_errors(kinds, params, p, R.reshape(9), tolerances, alarms, errors, violations)
    expected = [f.error(p, R) for f in fixtures]
    assert errors.tolist() == expected  # to the bit
    assert violations.tolist() == [
        e - t if e > t else 0.0 for e, t in zip(expected, tolerances.tolist(), strict=True)
    ]
    assert outside == any(e - t > a for e, t, a in zip(expected, tolerances, alarms, strict=True))


def test_the_angle_and_the_distances_are_right() -> None:
    """Known values, so that the reference methods themselves are pinned too."""
    R = Rotation.from_rotvec([0.0, 0.1, 0.0]).as_matrix()  # z axis tilted by 0.1 rad
    fixtures = [
        LineFixture("line", "probe_tip", point=[0, 0, 0], direction=[0, 1, 0], eps=1e-4),
        PlaneFixture("above", "probe_tip", point=[0, 0, 0.1], normal=[0, 0, 1]),
        PlaneFixture(
            "within", "probe_tip", point=[0, 0, 0.1], normal=[0, 0, 1], mode="within", eps=1e-3
        ),
        DirectionFixture("beam", "probe_tip", axis="z", direction=[0, 0, 1], eps=0.003),
    ]
    p = np.array([0.003, 5.0, 0.096])  # 3 mm off the line sideways, 4 mm below the plane
    kinds = np.array([f.error_kernel()[0] for f in fixtures], dtype=np.int64)
    params = np.array([f.error_kernel()[1] for f in fixtures])
    errors, violations = np.zeros(4), np.zeros(4)
    tolerances = np.array([f.tolerance for f in fixtures])
    fixture_errors(kinds, params, p, R.reshape(9), tolerances, np.zeros(4), errors, violations)
    np.testing.assert_allclose(errors, [math.hypot(0.003, 0.096), 0.004, 0.004, 0.1], rtol=1e-12)


def test_the_controller_reports_every_fixtures_own_error() -> None:
    """Through the controller's stack: compiled ones, a Python one (a point, a curve) and one
    on another frame (which stays Python whatever its type), in fixture order."""
    model = load_model()
    rng = np.random.default_rng(3)
    fixtures = _random_fixtures(rng)
    fixtures.append(
        CurveFixture(
            "curve",
            "probe_tip",
            points=[[-0.45, -0.2, 0.1], [-0.45, -0.1, 0.12], [-0.45, 0.0, 0.11], [-0.4, 0.1, 0.1]],
            eps=1e-3,
            degree=3,
        )
    )
    fixtures.append(
        LineFixture("shaft", "probe_shaft", point=[-0.4, 0, 0.3], direction=[0, 0, 1], eps=1e-3)
    )
    controller = Controller(model, fixtures=fixtures)
    data = mujoco.MjData(model)
    for k in range(5):
        q = Q_WORK + rng.normal(size=6) * 0.05 * k
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        tip = data.site("probe_tip")
        target_wxyz = np.zeros(4)
        mujoco.mju_mat2Quat(target_wxyz, tip.xmat)
        result = controller.step(q, tip.xpos.copy(), target_wxyz)
        expected = {}
        for fixture in fixtures:
            site = data.site(fixture.frame)
            expected[fixture.name] = fixture.error(site.xpos, site.xmat.reshape(3, 3))
        assert dict(result.errors) == expected
        assert list(result.errors) == [f.name for f in fixtures]
        assert dict(result.violations) == {
            f.name: max(expected[f.name] - f.tolerance, 0.0) for f in fixtures
        }
    fixtures[0].enabled = False  # a new layout: the rest keep their own numbers
    result = controller.step(q, tip.xpos.copy(), target_wxyz)
    assert "line" not in result.errors
    assert dict(result.errors) == {n: e for n, e in expected.items() if n != "line"}
