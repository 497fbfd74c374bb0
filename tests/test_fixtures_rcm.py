"""Tests of the remote-centre-of-motion fixture (app/fixtures/rcm.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from app.errors import FixtureParameterError, UnknownNameError
from app.fixtures import RcmFixture, polygon_normals
from app.fixtures.polygon import skew
from app.fixtures.reference import apply_step, solve_task_step

SEEDS = st.integers(min_value=0, max_value=2**31 - 1)
AXES = {"x": 0, "y": 1, "z": 2}


def _random_case(
    seed: int, *, offset_scale: float = 1.0
) -> tuple[RcmFixture, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    axis = "xyz"[int(rng.integers(0, 3))]
    eps = float(rng.uniform(1e-4, 5e-3))
    P = rng.uniform(-0.5, 0.5, size=3)
    fx = RcmFixture("rcm", "probe_shaft", point=P, eps=eps, n=int(rng.integers(3, 13)), axis=axis)
    R = Rotation.random(random_state=rng).as_matrix()
    a = R[:, AXES[axis]]
    perp = rng.normal(size=3)
    perp -= a * (a @ perp)
    perp /= np.linalg.norm(perp)
    p = P + a * rng.uniform(-0.2, 0.2) + perp * eps * offset_scale * rng.uniform(0, 1)
    dx_d = np.concatenate((rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.1, 0.1, 3)))
    return fx, p, R, dx_d


def _allowance(fx: RcmFixture, p: np.ndarray, R: np.ndarray, dx: np.ndarray) -> float:
    """Second-order excess of the true distance over the linearised bound.

    The body point at p_c moves exactly by Δp + (expm([Δα]×) − I) r, which differs from the
    linear Δp + Δα × r by at most ½‖Δα‖²‖r‖; the axis tilts by ‖Δα‖, so the along-axis motion
    aᵀΔp leaks in at most ‖Δα‖·|aᵀΔp|.
    """
    a = R[:, AXES[str(fx.params()["axis"])]]
    r = np.linalg.norm(fx.axis_point(p, R) - p)
    theta = float(np.linalg.norm(dx[3:]))
    return 0.5 * theta**2 * r + theta * abs(float(a @ dx[:3])) + 1e-9


@settings(max_examples=80, derandomize=True, deadline=None)
@given(SEEDS)
def test_step_keeps_axis_near_the_centre(seed: int) -> None:
    fx, p, R, dx_d = _random_case(seed)
    assert fx.violation(p, R) == 0.0
    H, h = fx.rows(p, R)
    np.testing.assert_allclose(np.linalg.norm(H[:, :3], axis=1), 1.0)
    dx, flag = solve_task_step(H, h, dx_d)
    assert dx is not None, flag
    p2, R2 = apply_step(p, R, dx)
    assert fx.error(p2, R2) <= fx.tolerance + _allowance(fx, p, R, dx)


@settings(max_examples=80, derandomize=True, deadline=None)
@given(SEEDS)
def test_small_steps_meet_the_tolerance_to_second_order(seed: int) -> None:
    fx, p, R, dx_d = _random_case(seed)
    dx, _ = solve_task_step(*fx.rows(p, R), dx_d * 1e-3)
    assert dx is not None
    p2, R2 = apply_step(p, R, dx)
    assert fx.error(p2, R2) <= fx.tolerance + 1e-8


@settings(max_examples=50, derandomize=True, deadline=None)
@given(SEEDS)
def test_rotation_about_the_centre_and_motion_along_the_axis_are_free(seed: int) -> None:
    fx, p, R, dx_d = _random_case(seed, offset_scale=0.0)  # axis through P
    P = np.asarray(fx.params()["point"])
    a = R[:, AXES[str(fx.params()["axis"])]]
    dalpha = dx_d[3:]
    dx_free = np.concatenate((np.cross(dalpha, p - P) + 0.01 * a, dalpha))
    dx, _ = solve_task_step(*fx.rows(p, R), dx_free)
    assert dx is not None
    np.testing.assert_allclose(dx, dx_free, atol=1e-12)


@settings(max_examples=50, derandomize=True, deadline=None)
@given(SEEDS)
def test_violated_start_is_recovered(seed: int) -> None:
    fx, p, R, _ = _random_case(seed, offset_scale=0.0)
    rng = np.random.default_rng(seed)
    a = R[:, AXES[str(fx.params()["axis"])]]
    perp = np.cross(a, rng.normal(size=3))
    p = p + perp / np.linalg.norm(perp) * 0.01
    assert fx.violation(p, R) > 0
    dx, _ = solve_task_step(*fx.rows(p, R), np.zeros(6))
    assert dx is not None
    p2, R2 = apply_step(p, R, dx)
    assert fx.error(p2, R2) <= fx.tolerance + _allowance(fx, p, R, dx)
    for _ in range(3):
        dx, _ = solve_task_step(*fx.rows(p2, R2), np.zeros(6))
        assert dx is not None
        p2, R2 = apply_step(p2, R2, dx)
    assert fx.error(p2, R2) <= fx.tolerance + 1e-9


@settings(max_examples=40, derandomize=True, deadline=None)
@given(SEEDS)
def test_rows_match_the_jacobian_formula(seed: int) -> None:
    fx, p, R, _ = _random_case(seed, offset_scale=3.0)
    params = fx.params()
    P, eps, n = np.asarray(params["point"]), float(params["eps"]), int(params["n"])  # type: ignore[arg-type, call-overload]
    a = R[:, AXES[str(params["axis"])]]
    p_c = p + a * (a @ (P - p))
    r = p_c - p
    U = polygon_normals(a, n)
    J_c = np.hstack((np.eye(3), -skew(r)))
    H_ref = -U @ J_c
    h_ref = -eps + U @ (p_c - P)
    H, h = fx.rows(p, R)
    np.testing.assert_allclose(H, H_ref, atol=1e-14)
    np.testing.assert_allclose(h, h_ref, atol=1e-14)
    # J_c is the Jacobian of the body point at p_c: finite-difference check.
    dx = np.random.default_rng(seed).normal(size=6) * 1e-6
    p2, R2 = apply_step(p, R, dx)
    moved = p2 + R2 @ (R.T @ r)
    np.testing.assert_allclose(moved - p_c, J_c @ dx, atol=1e-11)


def test_error_is_distance_to_axis() -> None:
    fx = RcmFixture("rcm", "probe_shaft", point=[0.0, 0.003, 0.5], eps=1e-3)
    assert fx.error(np.zeros(3), np.eye(3)) == pytest.approx(0.003)
    assert fx.tolerance == pytest.approx(1e-3 / math.cos(math.pi / 8))


def test_bad_values() -> None:
    with pytest.raises(FixtureParameterError, match="RcmFixture 'rcm': eps "):
        RcmFixture("rcm", "probe_shaft", point=[0, 0, 0], eps=float("nan"))
    with pytest.raises(UnknownNameError, match="axis"):
        RcmFixture("rcm", "probe_shaft", point=[0, 0, 0], eps=1e-3, axis="Z")
