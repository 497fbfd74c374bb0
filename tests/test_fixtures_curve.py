"""Tests of the follow-a-curve fixture (app/fixtures/curve.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import make_interp_spline
from scipy.optimize import minimize_scalar
from scipy.spatial.transform import Rotation

from app.errors import FixtureParameterError
from app.fixtures import CurveFixture, line_rows
from app.fixtures.reference import apply_step, solve_task_step

SEEDS = st.integers(min_value=0, max_value=2**31 - 1)


def _points(seed: int = 0, count: int = 12) -> np.ndarray:
    """A wavy planar-ish scan path about 0.35 m long (the paper's plate drawing)."""
    t = np.linspace(0.0, 1.0, count)
    rng = np.random.default_rng(seed)
    pts = np.column_stack((0.3 * t, 0.04 * np.sin(5 * t + rng.uniform(0, 3)), 0.01 * t**2))
    return pts + np.array([0.4, -0.1, 0.05])


CURVE = CurveFixture("scan", "probe_tip", points=_points(), eps=1e-3)
_BRUTE_U = np.linspace(0.0, CURVE.length, 200_001)
_BRUTE_X = CURVE.spline(_BRUTE_U)


def _brute_closest(p: np.ndarray) -> tuple[float, float]:
    """Dense sampling (1.7 µm) then bounded scalar refinement: (u, distance)."""
    j = int(np.argmin(np.linalg.norm(_BRUTE_X - p, axis=1)))
    lo, hi = _BRUTE_U[max(j - 1, 0)], _BRUTE_U[min(j + 1, len(_BRUTE_U) - 1)]
    res = minimize_scalar(
        lambda u: float(np.linalg.norm(CURVE.spline(u) - p)),
        bounds=(lo, hi),
        method="bounded",
        options={"xatol": 1e-12},
    )
    best = min((float(np.linalg.norm(_BRUTE_X[j] - p)), _BRUTE_U[j]), (float(res.fun), res.x))
    return float(best[1]), best[0]


def _curvature_max(fx: CurveFixture) -> float:
    u = np.linspace(0.0, fx.length, 5000)
    d1, d2 = fx.spline(u, 1), fx.spline(u, 2)
    return float(np.max(np.linalg.norm(np.cross(d1, d2), axis=1) / np.linalg.norm(d1, axis=1) ** 3))


@settings(max_examples=100, derandomize=True, deadline=None)
@given(SEEDS)
def test_closest_point_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = CURVE.spline(rng.uniform(-0.05, 1.05) * CURVE.length) + rng.normal(size=3) * 0.01
    u, c, t = CURVE.closest(p)
    _, d_brute = _brute_closest(p)
    d = CURVE.distance(p)
    assert d == pytest.approx(float(np.linalg.norm(p - c)))
    assert abs(d - d_brute) <= 1e-7
    np.testing.assert_allclose(c, CURVE.spline(u), atol=1e-12)
    assert np.linalg.norm(t) == pytest.approx(1.0)
    if 0.0 < u < CURVE.length:
        assert abs(t @ (p - c)) <= 1e-9  # interior: p − c is normal to the curve
    # Tangent equals the normalised finite-difference derivative of the spline.
    d1 = CURVE.spline(u, 1)
    np.testing.assert_allclose(t, d1 / np.linalg.norm(d1), atol=1e-12)
    h = 1e-6
    lo, hi = max(u - h, 0.0), min(u + h, CURVE.length)
    fd = (CURVE.spline(hi) - CURVE.spline(lo)) / (hi - lo)
    central = lo == u - h and hi == u + h
    np.testing.assert_allclose(t, fd / np.linalg.norm(fd), atol=1e-8 if central else 1e-4)


def test_ends_are_clamped() -> None:
    _, c0, t0 = CURVE.closest(CURVE.spline(0.0))
    u, c, t = CURVE.closest(CURVE.spline(0.0) - 0.05 * t0 + np.array([0, 0, 0.002]))
    assert u == 0.0
    np.testing.assert_allclose(c, CURVE.spline(0.0), atol=1e-12)
    np.testing.assert_allclose(t, t0, atol=1e-12)
    _, _, t1 = CURVE.closest(CURVE.spline(CURVE.length))
    u, c, t = CURVE.closest(CURVE.spline(CURVE.length) + 0.05 * t1)
    assert u == pytest.approx(CURVE.length, abs=1e-15)
    np.testing.assert_allclose(c, CURVE.spline(CURVE.length), atol=1e-12)
    np.testing.assert_allclose(t, t1, atol=1e-12)
    d1 = CURVE.spline(CURVE.length, 1)
    np.testing.assert_allclose(t1, d1 / np.linalg.norm(d1), atol=1e-12)


def test_spline_contract() -> None:
    pts = _points()
    u = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
    ref = make_interp_spline(u, pts, k=5)
    grid = np.linspace(0, u[-1], 777)
    np.testing.assert_allclose(CURVE.spline(grid), ref(grid), atol=1e-15)
    assert CURVE.length == pytest.approx(u[-1])


@settings(max_examples=30, derandomize=True, deadline=None)
@given(SEEDS)
def test_offset_curve_follows_curve_plus_offset(seed: int) -> None:
    rng = np.random.default_rng(seed)
    offset = np.array([0.0, 0.0, 0.1]) + rng.normal(size=3) * 0.01
    shaft = CurveFixture("scan_shaft", "probe_shaft", points=_points(), eps=1e-3, offset=offset)
    np.testing.assert_allclose(shaft.params()["offset"], offset)  # type: ignore[arg-type]
    np.testing.assert_allclose(shaft.params()["points"], _points())  # type: ignore[arg-type]
    p = CURVE.spline(rng.uniform(0, 1) * CURVE.length) + rng.normal(size=3) * 0.005
    u0, c0, t0 = CURVE.closest(p)
    u1, c1, t1 = shaft.closest(p + offset)
    assert u1 == pytest.approx(u0, abs=1e-9)
    np.testing.assert_allclose(c1, c0 + offset, atol=1e-10)
    np.testing.assert_allclose(t1, t0, atol=1e-9)
    assert shaft.distance(p + offset) == pytest.approx(CURVE.distance(p), abs=1e-10)


@settings(max_examples=30, derandomize=True, deadline=None)
@given(SEEDS)
def test_rows_are_the_line_constraint_on_the_closest_tangent(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = CURVE.spline(rng.uniform(-0.05, 1.05) * CURVE.length) + rng.normal(size=3) * 0.01
    _, c, t = CURVE.closest(p)
    H, h = CURVE.rows(p, np.eye(3))
    H_ref, h_ref = line_rows(p, c, t, 1e-3, 8)
    np.testing.assert_allclose(H, H_ref, atol=1e-13)
    np.testing.assert_allclose(h, h_ref, atol=1e-13)


@settings(max_examples=80, derandomize=True, deadline=None)
@given(SEEDS)
def test_step_keeps_distance_within_tolerance_plus_curvature_term(seed: int) -> None:
    rng = np.random.default_rng(seed)
    eps = float(rng.uniform(2e-4, 3e-3))
    n = int(rng.integers(3, 13))
    fx = CurveFixture(
        "scan", "probe_tip", points=_points(), eps=eps, n=n, degree=int(rng.integers(3, 6))
    )
    kappa = _curvature_max(fx)
    u0 = rng.uniform(0.15, 0.85) * fx.length
    c, t = fx.spline(u0), fx.spline(u0, 1)
    t /= np.linalg.norm(t)
    normal = np.cross(t, rng.normal(size=3))
    p = c + normal / np.linalg.norm(normal) * eps * rng.uniform(0, 0.9)
    assert fx.violation(p, np.eye(3)) == 0.0
    R = Rotation.random(random_state=rng).as_matrix()
    dx_d = np.concatenate((rng.uniform(-0.03, 0.03, 3), rng.uniform(-0.1, 0.1, 3)))
    H, h = fx.rows(p, R)
    np.testing.assert_allclose(np.linalg.norm(H[:, :3], axis=1), 1.0)
    dx, _ = solve_task_step(H, h, dx_d)
    assert dx is not None
    p2, R2 = apply_step(p, R, dx)
    _, _, t_c = fx.closest(p)
    s = abs(float(t_c @ dx[:3]))
    # Distance to the tangent line ≤ tolerance; the curve leaves that line by ≤ κ s²/2.
    assert fx.error(p2, R2) <= fx.tolerance + 0.5 * kappa * s**2 + 1e-9
    np.testing.assert_allclose(t_c @ dx[:3], t_c @ dx_d[:3], atol=1e-12)  # along: free
    # A small step meets the plain tolerance.
    dx, _ = solve_task_step(H, h, dx_d * 1e-3)
    assert dx is not None
    assert fx.error(p + dx[:3], R) <= fx.tolerance + 1e-9


@pytest.mark.parametrize(
    ("kwargs", "param"),
    [
        ({"points": [[0, 0, 0], [1, 0, 0]]}, "points"),  # N < degree + 1
        ({"points": [[0, 0], [1, 0], [2, 0], [3, 0], [4, 0], [5, 0]]}, "points"),
        ({"points": [0, 1, 2]}, "points"),
        ({"points": _points()[[0, 1, 1, 2, 3, 4, 5]]}, "points"),  # zero-length chord
        ({"points": np.where(_points() > 0.6, np.nan, _points())}, "points"),
        ({"degree": 0}, "degree"),
        ({"degree": 6}, "degree"),
        ({"degree": 3.0}, "degree"),
        ({"eps": -1.0}, "eps"),
        ({"n": 2}, "n"),
        ({"offset": [0, 0]}, "offset"),
    ],
)
def test_constructor_rejects_bad_values(kwargs: dict[str, object], param: str) -> None:
    args: dict[str, object] = {"points": _points(), "eps": 1e-3}
    args.update(kwargs)
    with pytest.raises(FixtureParameterError, match=f"CurveFixture 'scan': {param} "):
        CurveFixture("scan", "probe_tip", **args)  # type: ignore[arg-type]


@pytest.mark.parametrize("degree", [1, 2, 3, 4, 5])
def test_all_degrees_interpolate_the_points(degree: int) -> None:
    pts = _points(count=8)
    fx = CurveFixture("scan", "probe_tip", points=pts, eps=1e-3, degree=degree)
    for q in pts:
        assert fx.distance(q) <= 1e-12
    p = pts[3] + np.array([0.0, 0.0, 0.004])
    assert fx.distance(p) <= 0.004 + 1e-12
    assert math.isfinite(fx.tolerance)
