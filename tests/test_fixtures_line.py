"""Tests of the line fixture (app/fixtures/line.py), including the review's sign typo."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from app.errors import FixtureParameterError
from app.fixtures import LineFixture, line_rows, polygon_normals
from app.fixtures.reference import apply_step, solve_task_step

SEEDS = st.integers(min_value=0, max_value=2**31 - 1)
EXACT = 1e-9  # translation-only fixture: the rows are exact, only solver round-off remains


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _perp(rng: np.random.Generator, d: np.ndarray, radius: float) -> np.ndarray:
    v = rng.normal(size=3)
    v -= d * (d @ v)
    return v / np.linalg.norm(v) * radius


def _random_case(seed: int) -> tuple[LineFixture, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 13))
    eps = float(rng.uniform(1e-4, 5e-3))
    point = rng.uniform(-0.5, 0.5, size=3)
    d = _unit(rng) * rng.uniform(0.2, 3.0)  # non-unit direction: normalised
    fx = LineFixture("line", "probe_tip", point=point, direction=d, eps=eps, n=n)
    d = d / np.linalg.norm(d)
    p = point + d * rng.uniform(-0.3, 0.3) + _perp(rng, d, eps * rng.uniform(0, 1))
    R = Rotation.random(random_state=rng).as_matrix()
    dx_d = np.concatenate((rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.1, 0.1, 3)))
    return fx, p, R, dx_d


@settings(max_examples=80, derandomize=True, deadline=None)
@given(SEEDS)
def test_step_keeps_error_within_tolerance(seed: int) -> None:
    fx, p, R, dx_d = _random_case(seed)
    assert fx.violation(p, R) == 0.0
    H, h = fx.rows(p, R)
    np.testing.assert_allclose(np.linalg.norm(H[:, :3], axis=1), 1.0)
    np.testing.assert_array_equal(H[:, 3:], 0.0)
    dx, flag = solve_task_step(H, h, dx_d)
    assert dx is not None, flag
    p2, R2 = apply_step(p, R, dx)
    assert fx.error(p2, R2) <= fx.tolerance + EXACT
    assert fx.violation(p2, R2) <= EXACT
    # Unconstrained parts are kept: the rotation and the motion along the line.
    d = np.asarray(fx.params()["direction"])
    np.testing.assert_allclose(dx[3:], dx_d[3:], atol=1e-12)
    assert d @ dx[:3] == pytest.approx(d @ dx_d[:3], abs=1e-12)


@settings(max_examples=50, derandomize=True, deadline=None)
@given(SEEDS)
def test_violated_start_is_brought_back_in_one_step(seed: int) -> None:
    fx, p, R, dx_d = _random_case(seed)
    rng = np.random.default_rng(seed + 1)
    d = np.asarray(fx.params()["direction"])
    p = p + _perp(rng, d, rng.uniform(0.01, 0.1))
    assert fx.violation(p, R) > 0
    dx, _ = solve_task_step(*fx.rows(p, R), dx_d)
    assert dx is not None
    p2, R2 = apply_step(p, R, dx)
    assert fx.error(p2, R2) <= fx.tolerance + EXACT


def test_motion_along_line_is_not_blocked() -> None:
    fx = LineFixture("l", "probe_tip", point=[0.1, 0, 0.2], direction=[0, 1, 0], eps=1e-3)
    p, R = np.array([0.1, 0.05, 0.2]), np.eye(3)
    dx_d = np.array([0, 0.03, 0, 0.05, -0.02, 0.1])
    dx, _ = solve_task_step(*fx.rows(p, R), dx_d)
    assert dx is not None
    np.testing.assert_allclose(dx, dx_d, atol=1e-12)


@pytest.mark.parametrize("n", [3, 4, 8])
def test_tolerance_is_reached_at_a_polygon_vertex(n: int) -> None:
    eps = 1e-3
    fx = LineFixture("l", "probe_tip", point=[0, 0, 0], direction=[0, 0, 1], eps=eps, n=n)
    U = polygon_normals(np.array([0.0, 0.0, 1.0]), n)
    vertex_dir = (U[0] + U[1]) / np.linalg.norm(U[0] + U[1])
    dx_d = np.concatenate((vertex_dir, np.zeros(3)))  # 1 m towards a vertex
    dx, _ = solve_task_step(*fx.rows(np.zeros(3), np.eye(3)), dx_d)
    assert dx is not None
    assert fx.error(dx[:3], np.eye(3)) == pytest.approx(eps / math.cos(math.pi / n), rel=1e-9)
    assert fx.tolerance == pytest.approx(eps / math.cos(math.pi / n))


@settings(max_examples=30, derandomize=True, deadline=None)
@given(SEEDS)
def test_line_rows_matches_fixture_and_design_formula(seed: int) -> None:
    fx, p, R, _ = _random_case(seed)
    params = fx.params()
    point, d = np.asarray(params["point"]), np.asarray(params["direction"])
    eps, n = float(params["eps"]), int(params["n"])  # type: ignore[arg-type, call-overload]
    H, h = line_rows(p, point, d, eps, n)
    H_fx, h_fx = fx.rows(p, R)
    np.testing.assert_allclose(H, H_fx, atol=1e-14)
    np.testing.assert_allclose(h, h_fx, atol=1e-14)
    delta = (np.eye(3) - np.outer(d, d)) @ (p - point)
    np.testing.assert_allclose(h, -eps - H[:, :3] @ delta, atol=1e-14)


@settings(max_examples=50, derandomize=True, deadline=None)
@given(SEEDS)
def test_review_typo_rhs_is_infeasible_for_every_eps(seed: int) -> None:
    """The review's ``h = ε − Hδ`` (with ``H = −U``) encodes ``U(δ + Δx) ≤ −ε``.

    Adding the rows gives ``0 ≤ −nε`` (the normals sum to zero): infeasible for every ε > 0,
    so the property of :func:`test_step_keeps_error_within_tolerance` fails with that sign,
    even when starting exactly on the line. The correct ``h = −ε − Hδ`` is feasible.
    """
    fx, p, R, dx_d = _random_case(seed)
    params = fx.params()
    point, d = np.asarray(params["point"]), np.asarray(params["direction"])
    eps, n = float(params["eps"]), int(params["n"])  # type: ignore[arg-type, call-overload]
    p = point + d * 0.1  # on the line: δ = 0
    H, _ = line_rows(p, point, d, eps, n)
    delta = (np.eye(3) - np.outer(d, d)) @ (p - point)
    h_typo = eps - H[:, :3] @ delta
    # Certificate of infeasibility: Σ rows of H = 0 but Σ h > 0.
    np.testing.assert_allclose(H.sum(axis=0), 0.0, atol=1e-12)
    assert h_typo.sum() == pytest.approx(n * eps) and h_typo.sum() > 0
    dx, flag = solve_task_step(H, h_typo, dx_d)
    assert dx is None and flag < 0
    dx, flag = solve_task_step(H, -eps - H[:, :3] @ delta, dx_d)
    assert dx is not None and flag > 0


@pytest.mark.parametrize(
    ("kwargs", "param"),
    [
        ({"eps": 0.0}, "eps"),
        ({"eps": -0.001}, "eps"),
        ({"eps": float("nan")}, "eps"),
        ({"eps": float("inf")}, "eps"),
        ({"eps": "1e-3"}, "eps"),
        ({"eps": True}, "eps"),
        ({"n": 2}, "n"),
        ({"n": 8.0}, "n"),
        ({"n": 7.5}, "n"),
        ({"direction": [0, 0, 0]}, "direction"),
        ({"direction": [0, float("nan"), 1]}, "direction"),
        ({"direction": [1, 0]}, "direction"),
        ({"point": [0, 0, float("inf")]}, "point"),
        ({"point": "origin"}, "point"),
    ],
)
def test_constructor_rejects_bad_values(kwargs: dict[str, object], param: str) -> None:
    args: dict[str, object] = {"point": [0, 0, 0], "direction": [1, 0, 0], "eps": 1e-3, "n": 8}
    args.update(kwargs)
    with pytest.raises(FixtureParameterError, match=f"LineFixture 'lateral_line': {param} "):
        LineFixture("lateral_line", "probe_tip", **args)  # type: ignore[arg-type]


def test_error_message_format() -> None:
    with pytest.raises(FixtureParameterError) as info:
        LineFixture("lateral_line", "probe_tip", point=[0, 0, 0], direction=[1, 0, 0], eps=-0.001)
    assert str(info.value) == (
        "LineFixture 'lateral_line': eps must be a finite number > 0, got -0.001"
    )


def test_direction_is_normalised() -> None:
    fx = LineFixture("l", "probe_tip", point=[0, 0, 0], direction=[0, 3.0, 4.0], eps=1e-3)
    assert fx.params()["direction"] == pytest.approx([0, 0.6, 0.8])
