"""The controller's stacked rows (app.row_stack) are the fixtures' own rows, whatever changes.

The fast paths (affine rows computed in one product, kernels bound once to their slice, the
compiled kernels of app.row_kernels) must give the numbers of `Fixture.rows` times the frame's
Jacobian, after the velocity damper and the bounded return, exactly as the per-fixture build
did; and the compiled kernels the numbers of the numpy formulas they replace.
"""

import bisect
import math

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba.core.registry import CPUDispatcher
from scipy.spatial.transform import Rotation

import app.row_kernels
from app.exercise import list_exercises
from app.fixtures import (
    CurveFixture,
    DirectionFixture,
    Fixture,
    LineFixture,
    PlaneFixture,
    PointFixture,
    RcmFixture,
)
from app.fixtures.base import changes
from app.fixtures.polygon import polygon_normals
from app.model import load_model, site_id
from app.row_kernels import closest_sample, fill_stack, sample_blocks
from app.row_stack import HARD, SOFT, RowStack
from app.session import Session

SEEDS = st.integers(min_value=0, max_value=2**31 - 1)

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


def _curve_points(p: np.ndarray, seed: int = 0) -> np.ndarray:
    """A wavy path of 12 points about 0.1 m long through (near) p."""
    t = np.linspace(-0.5, 0.5, 12)
    wave = 0.01 * np.sin(7 * t + np.random.default_rng(seed).uniform(0, 3))
    return p + np.column_stack((wave, 0.1 * t, 0.002 * t**2))


def _fixtures(p_tip: np.ndarray) -> list[Fixture]:
    p_shaft = np.array([-0.45, -0.1, 0.2])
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
        CurveFixture("curve", "probe_tip", points=_curve_points(p_tip + 3e-4), eps=2e-4),
        CurveFixture(
            "shaft_curve",
            "probe_shaft",
            points=_curve_points(p_shaft, seed=1),
            eps=1e-3,
            n=6,
            curvature_fraction=0.03,
            lookahead=0.01,
        ),
        DirectionFixture("shaft_beam", "probe_shaft", direction=[0, 0.1, -1], eps=0.02, n=5),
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


def test_changes_counts_every_change_a_layout_depends_on(model: mujoco.MjModel) -> None:
    """`RowStack.sync` skips its per-fixture check while `changes()` stays put: every toggle,
    frame move, rebuild and adoption must move it, and a stack synced between a `prepared`
    copy and its adoption must still see the adoption."""
    line = LineFixture("line", "probe_tip", point=[0, 0, 0], direction=[0, 1, 0], eps=1e-3)
    steps = [
        lambda: setattr(line, "enabled", False),
        lambda: setattr(line, "enabled", True),
        lambda: setattr(line, "frame", "probe_shaft"),
        lambda: line.set_params(eps=2e-3),
        lambda: line.adopt(line.prepared(n=6)),
    ]
    for step in steps:
        before = changes()
        step()
        assert changes() > before
    arm = _Arm(model, Q_WORK)
    stack = RowStack(model.nv, "probe_tip")
    fixtures: list[Fixture] = [line]
    line.frame = "probe_tip"
    _fill(stack, fixtures, arm, 0.5, 1e-4)
    prepared = line.prepared(n=12)
    _fill(stack, fixtures, arm, 0.5, 1e-4)  # synced while only the copy is new
    assert stack.m == 6
    line.adopt(prepared)
    _fill(stack, fixtures, arm, 0.5, 1e-4)
    assert stack.m == 12
    A, h, _ = _reference(fixtures, arm, 0.5, 1e-4)
    np.testing.assert_allclose(stack.A, A, rtol=0, atol=1e-15)
    fixtures[0] = LineFixture("line", "probe_tip", point=[0, 0, 0], direction=[1, 0, 0], eps=1e-3)
    _fill(stack, fixtures, arm, 0.5, 1e-4)  # a list item replaced: a new layout
    assert stack.slots[0].fixture is fixtures[0]


def _rotation(rng: np.random.Generator) -> np.ndarray:
    return np.ascontiguousarray(Rotation.random(random_state=rng).as_matrix())


@settings(max_examples=40, derandomize=True, deadline=None)
@given(SEEDS)
def test_stack_equals_each_fixtures_rows_at_random_poses(model: mujoco.MjModel, seed: int) -> None:
    """Random configurations, damper fractions and recovery steps; head rows on top."""
    rng = np.random.default_rng(seed)
    arm = _Arm(model, Q_WORK)
    fixtures = _fixtures(arm.pose("probe_tip")[0].copy())
    stack = RowStack(model.nv, "probe_tip", head=6)
    approach = float(rng.choice([1.0, rng.uniform(0.05, 1.0)]))
    recovery = float(10.0 ** rng.uniform(-6, -2))
    for _ in range(3):
        arm = _Arm(model, Q_WORK + rng.normal(scale=0.05, size=6))
        stack.sync(fixtures, arm.pose)
        stack.head[...] = rng.normal(size=(6, 6))
        stack.fill(arm.pose, arm.jacobian, approach=approach, recovery=recovery)
        A, h, _ = _reference(fixtures, arm, approach, recovery)
        np.testing.assert_allclose(stack.A, A, rtol=0, atol=1e-15)
        np.testing.assert_allclose(stack.h, h, rtol=0, atol=1e-15)
        np.testing.assert_allclose(
            stack.head_product, stack.head @ arm.jacobian("probe_tip"), rtol=0, atol=1e-14
        )


def test_damper_and_bounded_return_are_exercised(model: mujoco.MjModel) -> None:
    """At Q_WORK the line is violated (relaxed to one recovery step), the skin has room (damped)."""
    arm = _Arm(model, Q_WORK)
    fixtures = _fixtures(arm.pose("probe_tip")[0].copy())
    stack = RowStack(model.nv, "probe_tip")
    for _ in range(2):
        _fill(stack, fixtures, arm, 0.5, 1e-4)
        rows = {name: slice(start, stop) for name, start, stop, _ in stack.owners}
        line_H, line_h = fixtures[0].rows(*arm.pose("probe_tip"))
        assert max(line_h) > 1e-4  # violated by more than a step: relaxed
        assert max(stack.h[rows["line"]]) == pytest.approx(1e-4, abs=1e-18)
        damped = np.maximum(line_h, 0.5 * line_h)  # the damper first, then the return
        np.testing.assert_allclose(
            stack.h[rows["line"]], damped - (max(damped) - 1e-4), rtol=0, atol=1e-15
        )
        skin_h = fixtures[2].rows(*arm.pose("probe_tip"))[1]
        assert skin_h[0] < 0  # room to spare: half of it
        assert stack.h[rows["skin"]][0] == pytest.approx(0.5 * skin_h[0], abs=1e-16)


def _numpy_fill(
    L: np.ndarray,
    J: np.ndarray,
    main_rows: np.ndarray,
    p: np.ndarray,
    c: np.ndarray,
    affine: np.ndarray,
    h: np.ndarray,
    bounds: np.ndarray,
    approach: float,
    recovery: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The former numpy fill (`RowStack.fill` before app.row_kernels), on copies."""
    head = len(L) - len(h)
    P = np.full((len(L), J.shape[1]), np.nan)
    h = h.copy()
    h[affine] = c[affine] - L[head + affine, :3] @ p
    P[main_rows] = L[main_rows] @ J
    if approach != 1.0:
        h = np.maximum(h, approach * h)
    values = h.tolist()
    for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
        worst = max(values[start:stop], default=0.0)
        if worst > recovery:
            h[start:stop] -= worst - recovery
    return P, h


@settings(max_examples=60, derandomize=True, deadline=None)
@given(SEEDS)
def test_fill_kernel_is_the_numpy_fill(seed: int) -> None:
    """Random slots (empty ones too), affine subsets, violated and slack rows."""
    rng = np.random.default_rng(seed)
    sizes = rng.integers(0, 6, size=int(rng.integers(1, 6)))
    bounds = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
    m, head, nv = int(bounds[-1]), int(rng.integers(0, 7)), int(rng.integers(1, 8))
    L = rng.normal(size=(head + m, 6))
    J = rng.normal(size=(6, nv))
    p, c = rng.normal(size=3), rng.normal(scale=1e-3, size=m)
    h = rng.normal(scale=1e-3, size=m)
    affine = np.flatnonzero(rng.random(m) < 0.5).astype(np.int64)
    main_rows = np.flatnonzero(rng.random(head + m) < 0.7).astype(np.int64)
    approach = float(rng.choice([1.0, 0.5, rng.uniform(0.01, 1.0)]))
    recovery = float(rng.choice([1e-4, 1e-3, rng.uniform(0, 2e-3)]))
    P_ref, h_ref = _numpy_fill(L, J, main_rows, p, c, affine, h, bounds, approach, recovery)
    P = np.full((head + m, nv), np.nan)
    fill_stack(L, J, P, main_rows, p, c, affine, h, bounds, approach, recovery)
    np.testing.assert_allclose(P, P_ref, rtol=0, atol=1e-14)
    np.testing.assert_allclose(h, h_ref, rtol=0, atol=1e-15)


def _direction_formula(
    fixture: DirectionFixture, R: np.ndarray, d: np.ndarray, eps: float, n: int, col: int
) -> tuple[np.ndarray, np.ndarray]:
    """The class docstring's rows, from scratch."""
    ell = R[:, col]
    H, h = np.zeros((n + 1, 6)), np.zeros(n + 1)
    for i, u in enumerate(polygon_normals(d, n)):
        row = np.cross(u, ell)
        norm = float(np.linalg.norm(row))
        scale = norm if norm > 1e-9 else 1.0
        H[i, 3:], h[i] = row / scale, (u @ ell - math.sin(eps)) / scale
    row = np.cross(ell, d)
    norm = float(np.linalg.norm(row))
    scale = norm if norm > 1e-9 else 1.0
    H[n, 3:], h[n] = row / scale, -(d @ ell) / scale
    return H, h


def _former_direction_rows(fixture: DirectionFixture, R: np.ndarray) -> tuple[np.ndarray, ...]:
    """The former numpy kernel of `DirectionFixture.bind_rows` (same formulas, same order)."""
    n, values = fixture._n, (fixture._linear @ R)[:, fixture._col]
    block = values[: 4 * n].reshape(n, 4).copy()
    block[:, 3] -= fixture._sin_eps
    norms = np.sqrt(1.0 - np.minimum(values[4 * n : 5 * n] ** 2, 1.0))
    norms[norms <= 1e-9] = 1.0
    block /= norms[:, None]
    cx, cy, cz, along = values[5 * n :].tolist()
    cn = math.sqrt(cx * cx + cy * cy + cz * cz)
    scale = cn if cn > 1e-9 else 1.0
    H = np.zeros((n + 1, 6))
    H[:n, 3:], H[n, 3:] = block[:, :3], (cx / scale, cy / scale, cz / scale)
    return H, np.append(block[:, 3], -along / scale)


@settings(max_examples=60, derandomize=True, deadline=None)
@given(SEEDS)
def test_direction_kernel_is_the_formula(seed: int) -> None:
    """The former numpy kernel to 1e-15; the docstring's formula (‖u × ℓ‖ from a cross
    product, not from 1 − (u·ℓ)²) to rounding amplified near ℓ ∥ u_i."""
    rng = np.random.default_rng(seed)
    n, col = int(rng.integers(3, 17)), int(rng.integers(3))
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    eps = float(rng.uniform(1e-3, 0.3))
    fixture = DirectionFixture("beam", "probe_tip", direction=d, eps=eps, n=n, axis="xyz"[col])
    H_out, h_out = np.full((n + 1, 6), np.nan), np.full(n + 1, np.nan)
    fill = fixture.bind_rows(H_out, h_out)
    for R in (_rotation(rng), np.eye(3)):
        fill(np.zeros(3), R)
        H, h = _former_direction_rows(fixture, R)  # rows scaled by 1/‖u × ℓ‖ (up to ~20)
        np.testing.assert_allclose(H_out, H, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(h_out, h, rtol=1e-14, atol=1e-15)
        H, h = _direction_formula(fixture, R, fixture._d, eps, n, col)
        np.testing.assert_allclose(H_out, H, rtol=0, atol=1e-7)  # sqrt(1 − x²) near x = 1
        np.testing.assert_allclose(h_out, h, rtol=0, atol=1e-7)


def test_direction_kernel_degenerate_rows() -> None:
    """ℓ = ℓ^d (hemisphere row unscaled) and ℓ along a polygon normal u_i (row unscaled)."""
    d = np.array([0.0, 0.0, -1.0])
    fixture = DirectionFixture("beam", "probe_tip", direction=d, eps=0.01, n=4)
    H_out, h_out = np.zeros((5, 6)), np.zeros(5)
    fill = fixture.bind_rows(H_out, h_out)
    u0 = polygon_normals(d, 4)[0]
    for ell in (d, u0):
        R = np.ascontiguousarray(Rotation.align_vectors([ell], [[0, 0, 1]])[0].as_matrix())
        R[:, 2] = ell  # exactly
        fill(np.zeros(3), R)
        H, h = _former_direction_rows(fixture, R)
        np.testing.assert_array_equal(H_out, H)
        np.testing.assert_array_equal(h_out, h)
        H, h = _direction_formula(fixture, R, d, 0.01, 4, 2)
        np.testing.assert_allclose(H_out, H, rtol=0, atol=1e-15)
        np.testing.assert_allclose(h_out, h, rtol=0, atol=1e-15)


def _former_search(fixture: CurveFixture, p: np.ndarray) -> tuple[float, list, list]:
    """`CurveFixture._search` before app.row_kernels (numpy and Python floats)."""
    samples, samples_sq, _, grid_array, breaks_array, E, length = fixture._kernel_args[:7]
    grid, breaks = grid_array.tolist(), breaks_array.tolist()
    exps = np.arange(E.shape[2], dtype=float)

    def evaluate(s: float) -> list:
        i = min(max(bisect.bisect_right(breaks, s) - 1, 0), len(breaks) - 2)
        return ((s - breaks[i]) ** exps @ E[i]).tolist()

    j = int(np.argmin(samples_sq - 2.0 * (samples @ p)))
    last = len(grid) - 1
    a, b, s = grid[max(j - 1, 0)], grid[min(j + 1, last)], grid[j]
    px, py, pz = p.tolist()
    tol = 1e-13 * (1.0 + length)
    for _ in range(40):
        x, d1, d2 = evaluate(s)
        ex, ey, ez = x[0] - px, x[1] - py, x[2] - pz
        g1 = ex * d1[0] + ey * d1[1] + ez * d1[2]
        g2 = d1[0] * d1[0] + d1[1] * d1[1] + d1[2] * d1[2]
        g2 += ex * d2[0] + ey * d2[1] + ez * d2[2]
        if g1 > 0.0:
            b = s
        else:
            a = s
        s_new = s - g1 / g2 if g2 > 0.0 else math.nan
        if not a <= s_new <= b:
            s_new = 0.5 * (a + b)
        if abs(s_new - s) <= tol:
            break
        s = s_new
    norm = math.sqrt(d1[0] * d1[0] + d1[1] * d1[1] + d1[2] * d1[2])
    return s, x, [d1[0] / norm, d1[1] / norm, d1[2] / norm]


_CURVES = [
    CurveFixture("tip", "probe_tip", points=_curve_points(np.zeros(3)), eps=2e-4),
    CurveFixture(
        "cubic", "probe_tip", points=_curve_points(np.zeros(3), 2), eps=1e-3, n=5, degree=3
    ),
    CurveFixture(
        "capped",
        "probe_tip",
        points=_curve_points(np.zeros(3), 3),
        eps=1e-3,
        curvature_fraction=0.03,
        lookahead=0.005,
    ),
]


@settings(max_examples=80, derandomize=True, deadline=None)
@given(SEEDS)
def test_curve_search_and_rows_are_the_former_ones(seed: int) -> None:
    """The compiled closest point is the former search's; its rows are `rows()` (numpy)."""
    rng = np.random.default_rng(seed)
    fixture = _CURVES[seed % len(_CURVES)]
    p = fixture.spline(rng.uniform(-0.1, 1.1) * fixture.length) + rng.normal(size=3) * 0.005
    s_ref, x_ref, t_ref = _former_search(fixture, p)
    H_out, h_out = np.full((fixture._n, 6), np.nan), np.full(fixture._n, np.nan)
    fixture.bind_rows(H_out, h_out)(p, np.eye(3))
    u, x, t = fixture.closest(p)  # the kernel's answer, kept for error()
    assert u == pytest.approx(s_ref, abs=1e-12)
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-14)
    np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-12)
    fresh = fixture.prepared()  # no kept answer: searches again
    assert fresh.error(p, np.eye(3)) == pytest.approx(fixture.error(p, np.eye(3)), abs=1e-16)
    H, h = fresh.rows(p, np.eye(3))
    np.testing.assert_allclose(H_out, H, rtol=0, atol=1e-15)
    np.testing.assert_allclose(h_out, h, rtol=0, atol=1e-15)


@settings(max_examples=100, derandomize=True, deadline=None)
@given(SEEDS)
def test_closest_sample_is_numpys_argmin(seed: int) -> None:
    """The blocked search gives np.argmin's index: near and far points, ties (repeated and
    mirrored samples), tables not a multiple of the block, and points that are not finite."""
    rng = np.random.default_rng(seed)
    count = int(rng.integers(1, 300))
    samples = np.cumsum(rng.normal(scale=1e-3, size=(count, 3)), axis=0) + rng.normal(size=3)
    if seed % 3 == 0:  # exact ties: repeated samples, and samples mirrored about p
        samples[rng.integers(count, size=count // 3)] = samples[0]
    samples = np.ascontiguousarray(samples)
    p = samples[int(rng.integers(count))] + rng.normal(scale=10.0 ** rng.uniform(-6, 1), size=3)
    if seed % 3 == 1:
        samples[-1] = 2 * p - samples[0]  # as far from p as samples[0]
    samples_sq = np.einsum("ij,ij->i", samples, samples)
    blocks = sample_blocks(samples)
    for q in (p, p * [1, 1, np.nan], p * [np.inf, 1, 1], p * 1e160, samples[-1].copy()):
        expected = int(np.argmin(samples_sq - 2.0 * (samples @ q)))
        assert closest_sample(q, samples, samples_sq, blocks) == expected


def test_curve_capped_radius_is_used() -> None:
    fixture = _CURVES[2]
    table = fixture._eps_table
    assert table is not None and table.min() < 1e-3  # the cap binds somewhere
    u = float(fixture._kernel_args[3][int(np.argmin(table))])
    p = fixture.spline(u) + [0, 0, 1e-4]
    H_out, h_out = np.zeros((8, 6)), np.zeros(8)
    fixture.bind_rows(H_out, h_out)(p, np.eye(3))
    H, h = fixture.prepared().rows(p, np.eye(3))
    np.testing.assert_allclose(h_out, h, rtol=0, atol=1e-15)
    line = fixture.prepared(curvature_fraction=0.0).rows(p, np.eye(3))[1]
    assert np.all(h_out > line)  # a narrower tube


@settings(max_examples=60, derandomize=True, deadline=None)
@given(SEEDS)
def test_rcm_kernel_is_the_rows(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, col = int(rng.integers(3, 13)), int(rng.integers(3))
    fixture = RcmFixture(
        "pivot", "probe_tip", point=rng.normal(size=3), eps=1e-3, n=n, axis="xyz"[col]
    )
    H_out, h_out = np.full((n, 6), np.nan), np.full(n, np.nan)
    fill = fixture.bind_rows(H_out, h_out)
    for _ in range(3):
        p, R = rng.normal(size=3), _rotation(rng)
        fill(p, R)
        H, h = fixture.rows(p, R)
        np.testing.assert_allclose(H_out, H, rtol=0, atol=1e-15)
        np.testing.assert_allclose(h_out, h, rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    "fixture", [_CURVES[0], RcmFixture("c", "probe_tip", point=[0, 0, 0], eps=1e-3)]
)
def test_bound_kernels_check_their_rows(fixture: Fixture) -> None:
    with pytest.raises(ValueError, match="rows do not fit"):
        fixture.bind_rows(np.zeros((3, 6)), np.zeros(3))


def test_empty_stack_fills_the_head(model: mujoco.MjModel) -> None:
    arm = _Arm(model, Q_WORK)
    stack = RowStack(model.nv, "probe_tip", head=6)
    stack.sync([], arm.pose)
    stack.head[...] = np.arange(36.0).reshape(6, 6)
    stack.fill(arm.pose, arm.jacobian, approach=0.5, recovery=1e-4)
    assert stack.m == 0 and stack.A.shape == (0, model.nv)
    np.testing.assert_allclose(
        stack.head_product, stack.head @ arm.jacobian("probe_tip"), rtol=0, atol=1e-13
    )


def test_the_loop_compiles_nothing() -> None:
    """Every shipped exercise runs on the kernels compiled at import (`warm_up`): a compilation
    mid-run would stall the 500 Hz loop for seconds."""
    kernels = [k for k in vars(app.row_kernels).values() if isinstance(k, CPUDispatcher)]
    before = [len(k.signatures) for k in kernels]
    for name in list_exercises():
        session = Session.load(name)
        for _ in range(20):
            session.step()
    assert [len(k.signatures) for k in kernels] == before
