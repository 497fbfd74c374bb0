"""Tests of the stay-at-a-point fixture (app/fixtures/point.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from app.errors import FixtureParameterError
from app.fixtures import PointFixture
from app.fixtures.reference import apply_step, solve_task_step

SEEDS = st.integers(min_value=0, max_value=2**31 - 1)
EXACT = 1e-9  # translation-only fixture: the rows are exact, only solver round-off remains


def _ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v) * radius * rng.uniform(0, 1) ** (1 / 3)


def _random_case(seed: int) -> tuple[PointFixture, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    eps = float(rng.uniform(1e-4, 5e-3))
    point = rng.uniform(-0.5, 0.5, size=3)
    fx = PointFixture(
        "pt",
        "probe_tip",
        point=point,
        eps=eps,
        n=int(rng.integers(3, 10)),
        m=int(rng.integers(3, 8)),
    )
    p = point + _ball(rng, eps)
    R = Rotation.random(random_state=rng).as_matrix()
    dx_d = np.concatenate((rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.1, 0.1, 3)))
    return fx, p, R, dx_d


@settings(max_examples=80, derandomize=True, deadline=None)
@given(SEEDS)
def test_step_keeps_error_within_tolerance(seed: int) -> None:
    fx, p, R, dx_d = _random_case(seed)
    H, h = fx.rows(p, R)
    np.testing.assert_allclose(np.linalg.norm(H[:, :3], axis=1), 1.0)
    np.testing.assert_array_equal(H[:, 3:], 0.0)
    dx, flag = solve_task_step(H, h, dx_d)
    assert dx is not None, flag
    p2, R2 = apply_step(p, R, dx)
    assert fx.error(p2, R2) <= fx.tolerance + EXACT
    np.testing.assert_allclose(dx[3:], dx_d[3:], atol=1e-12)  # rotation is free


@settings(max_examples=50, derandomize=True, deadline=None)
@given(SEEDS)
def test_violated_start_is_brought_back_in_one_step(seed: int) -> None:
    fx, p, R, dx_d = _random_case(seed)
    p = p + np.random.default_rng(seed).uniform(-0.1, 0.1, size=3)
    dx, _ = solve_task_step(*fx.rows(p, R), dx_d)
    assert dx is not None
    p2, R2 = apply_step(p, R, dx)
    assert fx.error(p2, R2) <= fx.tolerance + EXACT


def test_tolerance_is_the_polyhedron_vertex_radius() -> None:
    eps = 2e-3
    fx = PointFixture("pt", "probe_tip", point=[0, 0, 0], eps=eps, n=3, m=3)
    assert fx.tolerance == pytest.approx(eps * math.sqrt(5.0))
    # Reached: push far towards the vertex (−2 u_ring0 + e_z)·ε of the prism |z| ≤ ε over the
    # equilateral triangle of inradius ε (its normal cone holds the pushing direction).
    H, h = fx.rows(np.zeros(3), np.eye(3))
    ring = -H[1:-1, :3]
    vertex = -2 * eps * ring[0] + np.array([0, 0, eps])
    dx, _ = solve_task_step(H, h, np.concatenate((vertex * 100, np.zeros(3))))
    assert dx is not None
    assert fx.error(dx[:3], np.eye(3)) == pytest.approx(fx.tolerance, rel=1e-9)
    default = PointFixture("pt", "probe_tip", point=[0, 0, 0], eps=eps)
    assert eps < default.tolerance < 1.3 * eps


@pytest.mark.parametrize(
    ("kwargs", "param"),
    [
        ({"n": 2}, "n"),
        ({"m": 2}, "m"),
        ({"m": 4.0}, "m"),
        ({"eps": 0}, "eps"),
        ({"point": [1]}, "point"),
    ],
)
def test_constructor_rejects_bad_values(kwargs: dict[str, object], param: str) -> None:
    args: dict[str, object] = {"point": [0, 0, 0], "eps": 1e-3}
    args.update(kwargs)
    with pytest.raises(FixtureParameterError, match=f"PointFixture 'pt': {param} "):
        PointFixture("pt", "probe_tip", **args)  # type: ignore[arg-type]
