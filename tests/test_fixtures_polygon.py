"""Tests of the shared polygon math (app/fixtures/polygon.py) and the reference QP step."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.fixtures.polygon import (
    orthonormal_basis,
    polygon_normals,
    polygon_rows,
    polyhedron_radius,
    skew,
    sphere_normals,
    tangent_line_rows,
)
from app.fixtures.reference import apply_step, solve_task_step

SEEDS = st.integers(min_value=0, max_value=2**31 - 1)


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


@settings(max_examples=60, derandomize=True, deadline=None)
@given(SEEDS, st.integers(min_value=3, max_value=16))
def test_polygon_normals_are_unit_orthogonal_and_right_handed(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    d = _unit(rng)
    U = polygon_normals(d, n)
    assert U.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(U, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(U @ d, 0.0, atol=1e-12)
    np.testing.assert_allclose(U.sum(axis=0), 0.0, atol=1e-12)  # normals sum to zero
    v1, v2 = orthonormal_basis(d)
    R = np.column_stack((v1, v2, d))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    alpha = 2 * np.pi * np.arange(1, n + 1) / n
    np.testing.assert_allclose(U, (R @ np.vstack((np.cos(alpha), np.sin(alpha), 0 * alpha))).T)


@settings(max_examples=40, derandomize=True, deadline=None)
@given(SEEDS, st.integers(min_value=3, max_value=12))
def test_tangent_line_rows_match_polygon_rows(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    d = _unit(rng)
    w = rng.normal(size=3) * 0.01
    eps = 1e-3
    H, h = tangent_line_rows(tuple(d), tuple(w), eps, n)
    delta = w - d * (d @ w)
    H_ref, h_ref = polygon_rows(polygon_normals(d, n), delta, eps)
    np.testing.assert_allclose(H, H_ref, atol=1e-14)
    np.testing.assert_allclose(h, h_ref, atol=1e-14)
    np.testing.assert_allclose(h_ref, -eps - H_ref[:, :3] @ delta, atol=1e-15)


def test_skew_is_cross_product() -> None:
    a, b = np.array([0.3, -1.2, 2.0]), np.array([1.0, 0.5, -0.7])
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b))


@pytest.mark.parametrize(("n", "m"), [(3, 3), (4, 3), (8, 4), (8, 5), (12, 7)])
def test_sphere_polyhedron_is_bounded_and_radius_is_its_farthest_vertex(n: int, m: int) -> None:
    U = sphere_normals(n, m)
    assert U.shape == (n * (m - 2) + 2, 3)
    np.testing.assert_allclose(np.linalg.norm(U, axis=1), 1.0)
    assert {tuple(U[0]), tuple(U[-1])} == {(0.0, 0.0, -1.0), (0.0, 0.0, 1.0)}
    r = polyhedron_radius(U)
    assert r >= 1.0
    # Sound: support of the polyhedron in dense random directions never exceeds r.
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(4000, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    # The polyhedron point along d is at 1 / max_k(u_k·d).
    radial = 1.0 / np.max(dirs @ U.T, axis=1)
    assert np.all(radial <= r + 1e-12)
    assert radial.max() > 0.97 * r  # and tight for dense sampling


def test_sphere_radius_of_coarsest_sampling() -> None:
    # Equatorial triangle (circumradius 1/cos(π/3) = 2) and the two poles: vertices (2, 0, ±1).
    assert polyhedron_radius(sphere_normals(3, 3)) == pytest.approx(math.sqrt(5.0))


def test_reference_step_solves_and_applies() -> None:
    H = np.array([[1.0, 0, 0, 0, 0, 0]])
    dx, flag = solve_task_step(H, np.array([0.01]), np.zeros(6))
    assert flag > 0 and dx is not None
    np.testing.assert_allclose(dx, [0.01, 0, 0, 0, 0, 0], atol=1e-12)
    p, R = apply_step(np.zeros(3), np.eye(3), np.array([0, 0, 0, 0, 0, np.pi / 2]))
    np.testing.assert_allclose(R @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-12)
    _, flag = solve_task_step(np.vstack((H, -H)), np.array([0.01, 0.0]), np.zeros(6))
    assert flag < 0  # x >= 0.01 and -x >= 0 is infeasible
