"""Tests of the maintain-a-direction fixture (app/fixtures/direction.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from app.errors import FixtureParameterError, UnknownNameError
from app.fixtures import DirectionFixture, polygon_normals
from app.fixtures.reference import apply_step, solve_task_step

SEEDS = st.integers(min_value=0, max_value=2**31 - 1)
AXES = {"x": 0, "y": 1, "z": 2}


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _align(R: np.ndarray, col: int, target: np.ndarray) -> np.ndarray:
    """R rotated (shortest arc) so that its column ``col`` is ``target``."""
    a = R[:, col]
    axis = np.cross(a, target)
    s, c = np.linalg.norm(axis), float(a @ target)
    if s < 1e-12:
        return R if c > 0 else Rotation.from_rotvec(np.pi * _perp_unit(a)).as_matrix() @ R
    return Rotation.from_rotvec(axis / s * math.atan2(s, c)).as_matrix() @ R


def _perp_unit(a: np.ndarray) -> np.ndarray:
    v = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    return v / np.linalg.norm(v)


def _tilted(rng: np.random.Generator, d: np.ndarray, angle: float) -> np.ndarray:
    v = rng.normal(size=3)
    v -= d * (d @ v)
    v /= np.linalg.norm(v)
    return Rotation.from_rotvec(v * angle).apply(d)


def _random_case(seed: int) -> tuple[DirectionFixture, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    axis = "xyz"[int(rng.integers(0, 3))]
    n = int(rng.integers(3, 13))
    eps = float(rng.uniform(0.01, 0.3))
    d = _unit(rng) * rng.uniform(0.5, 2.0)
    fx = DirectionFixture("dir", "probe_tip", direction=d, eps=eps, n=n, axis=axis)
    d = d / np.linalg.norm(d)
    R = _align(
        Rotation.random(random_state=rng).as_matrix(),
        AXES[axis],
        _tilted(rng, d, eps * rng.uniform(0, 1)),
    )
    p = rng.uniform(-0.5, 0.5, size=3)
    dx_d = np.concatenate((rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.1, 0.1, 3)))
    return fx, p, R, dx_d


def _bound(fx: DirectionFixture, dalpha: np.ndarray) -> float:
    """Tolerance plus the second-order excess of a finite rotation: ‖Δα‖²/2 on the sine."""
    eps, n = float(fx.params()["eps"]), int(fx.params()["n"])  # type: ignore[arg-type, call-overload]
    s = math.sin(eps) / math.cos(math.pi / n) + 0.5 * float(dalpha @ dalpha)
    return math.asin(min(1.0, s)) + 1e-9


@settings(max_examples=80, derandomize=True, deadline=None)
@given(SEEDS)
def test_step_keeps_angle_within_tolerance(seed: int) -> None:
    fx, p, R, dx_d = _random_case(seed)
    assert fx.error(p, R) <= fx.params()["eps"] + 1e-12  # type: ignore[operator]
    H, h = fx.rows(p, R)
    assert H.shape == (fx.params()["n"] + 1, 6)  # type: ignore[operator]
    np.testing.assert_array_equal(H[:, :3], 0.0)
    norms = np.linalg.norm(H[:, 3:], axis=1)
    np.testing.assert_allclose(norms[:-1], 1.0)
    assert np.all((np.abs(norms[-1] - 1.0) < 1e-12) | (norms[-1] == 0.0))
    dx, flag = solve_task_step(H, h, dx_d)
    assert dx is not None, flag
    p2, R2 = apply_step(p, R, dx)
    assert fx.error(p2, R2) <= _bound(fx, dx[3:])
    np.testing.assert_allclose(dx[:3], dx_d[:3], atol=1e-12)  # translation is free


@settings(max_examples=50, derandomize=True, deadline=None)
@given(SEEDS)
def test_rotation_about_the_direction_is_free(seed: int) -> None:
    fx, p, R, _ = _random_case(seed)
    d = np.asarray(fx.params()["direction"])
    R = _align(R, AXES[str(fx.params()["axis"])], d)
    assert fx.error(p, R) < 1e-9
    dx_d = np.concatenate((np.zeros(3), d * 0.1))
    dx, _ = solve_task_step(*fx.rows(p, R), dx_d)
    assert dx is not None
    np.testing.assert_allclose(dx, dx_d, atol=1e-12)


@settings(max_examples=50, derandomize=True, deadline=None)
@given(SEEDS, st.floats(min_value=0.2, max_value=0.6))
def test_violated_start_is_recovered(seed: int, angle: float) -> None:
    fx, p, R, _ = _random_case(seed)
    rng = np.random.default_rng(seed)
    d = np.asarray(fx.params()["direction"])
    col = AXES[str(fx.params()["axis"])]
    R = _align(R, col, _tilted(rng, d, angle))
    assert fx.error(p, R) == pytest.approx(angle)
    dx, _ = solve_task_step(*fx.rows(p, R), np.zeros(6))
    assert dx is not None
    p2, R2 = apply_step(p, R, dx)
    assert fx.error(p2, R2) <= _bound(fx, dx[3:])
    for _ in range(4):  # re-linearising: converges to the tolerance
        dx, _ = solve_task_step(*fx.rows(p2, R2), np.zeros(6))
        assert dx is not None
        p2, R2 = apply_step(p2, R2, dx)
    assert fx.error(p2, R2) <= fx.tolerance + 1e-9


@settings(max_examples=20, derandomize=True, deadline=None)
@given(SEEDS, st.floats(min_value=0.6, max_value=1.0))
def test_far_start_is_recovered_with_clipped_recovery_steps(seed: int, angle: float) -> None:
    """Far from the target the linearisation overshoots; the controller clips h (as here)."""
    fx, p, R, _ = _random_case(seed)
    rng = np.random.default_rng(seed)
    d = np.asarray(fx.params()["direction"])
    R = _align(R, AXES[str(fx.params()["axis"])], _tilted(rng, d, angle))
    err = fx.error(p, R)
    for _ in range(60):
        H, h = fx.rows(p, R)
        dx, _ = solve_task_step(H, np.minimum(h, 0.05), np.zeros(6))
        assert dx is not None
        p, R = apply_step(p, R, dx)
        new_err = fx.error(p, R)
        assert new_err <= max(err, fx.tolerance) + 1e-9  # monotone until inside
        err = new_err
    assert err <= fx.tolerance + 1e-9


def test_flipped_axis_is_caught_by_the_hemisphere_row() -> None:
    fx = DirectionFixture("dir", "probe_tip", direction=[0, 0, 1], eps=0.05)
    R = Rotation.from_rotvec([math.pi - 0.01, 0, 0]).as_matrix()  # z axis almost −z
    assert fx.error(np.zeros(3), R) == pytest.approx(math.pi - 0.01)
    H, h = fx.rows(np.zeros(3), R)
    assert np.all(H[:-1] @ np.zeros(6) >= h[:-1])  # the polygon alone would accept it
    assert h[-1] > 1.0  # the hemisphere row does not: it asks for a large rotation
    assert np.all(np.isfinite(H)) and np.all(np.isfinite(h))


def test_rows_match_the_design_formula() -> None:
    rng = np.random.default_rng(3)
    fx = DirectionFixture("dir", "probe_tip", direction=[1, 2, 3], eps=0.1, n=6, axis="y")
    d = np.array([1, 2, 3]) / math.sqrt(14)
    R = _align(Rotation.random(random_state=rng).as_matrix(), 1, _tilted(rng, d, 0.3))
    ell = R[:, 1]
    U = polygon_normals(d, 6)
    rot = np.cross(U, ell)
    scale = np.linalg.norm(rot, axis=1)
    H, h = fx.rows(np.zeros(3), R)
    np.testing.assert_allclose(H[:-1, 3:], rot / scale[:, None], atol=1e-14)
    np.testing.assert_allclose(h[:-1], (U @ ell - math.sin(0.1)) / scale, atol=1e-14)
    c = np.cross(ell, d)
    np.testing.assert_allclose(H[-1, 3:], c / np.linalg.norm(c), atol=1e-14)
    assert h[-1] == pytest.approx(-(ell @ d) / np.linalg.norm(c))


def test_tolerance_formula() -> None:
    fx = DirectionFixture("dir", "probe_tip", direction=[0, 0, 1], eps=0.05, n=8)
    assert fx.tolerance == pytest.approx(math.asin(math.sin(0.05) / math.cos(math.pi / 8)))


@pytest.mark.parametrize(
    ("kwargs", "param"),
    [
        ({"eps": 0.0}, "eps"),
        ({"eps": math.pi / 2}, "eps"),
        ({"eps": 0.6, "n": 3}, "eps"),  # sin(0.6) > cos(π/3): the polygon vertex is past 90°
        ({"direction": [0, 0, 0]}, "direction"),
        ({"n": 1}, "n"),
    ],
)
def test_constructor_rejects_bad_values(kwargs: dict[str, object], param: str) -> None:
    args: dict[str, object] = {"direction": [0, 0, 1], "eps": 0.05}
    args.update(kwargs)
    with pytest.raises(FixtureParameterError, match=f"DirectionFixture 'dir': {param} "):
        DirectionFixture("dir", "probe_tip", **args)  # type: ignore[arg-type]


def test_unknown_axis_name() -> None:
    with pytest.raises(UnknownNameError, match="'w'.*'x', 'y', 'z'"):
        DirectionFixture("dir", "probe_tip", direction=[0, 0, 1], eps=0.05, axis="w")
