"""Skin-surface fixtures (app/fixtures/surface.py): the slab about a commanded indentation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from app.errors import FixtureParameterError
from app.fixtures import (
    DirectionFixture,
    SurfaceFixture,
    SurfaceNormalFixture,
    make_fixture,
    polygon_normals,
)
from app.fixtures.base import changes
from app.fixtures.polygon import skew
from app.fixtures.reference import apply_step, solve_task_step

SEEDS = st.integers(min_value=0, max_value=2**31 - 1)


def _cylinder(depth: float = 0.001) -> SurfaceFixture:
    return SurfaceFixture(
        "skin",
        "probe_tip",
        shape="cylinder",
        point=[-0.45, 0.22, -0.1],
        direction=[1, 0, 0],
        radius=0.2,
        eps=2e-5,
        depth=depth,
    )


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=SEEDS)
def test_plane_slab_step_lands_at_the_commanded_depth(seed: int) -> None:
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    depth = float(rng.uniform(-0.002, 0.004))
    fx = SurfaceFixture(
        "skin", "probe_tip", point=[0, 0, 0.1], direction=normal, eps=2e-5, depth=depth
    )
    p = np.array([0, 0, 0.1]) + rng.uniform(-0.05, 0.05, 3)
    R = Rotation.random(random_state=rng).as_matrix()
    dx_d = np.concatenate((rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.1, 0.1, 3)))
    H, h = fx.rows(p, R)
    dx, flag = solve_task_step(H, h, dx_d)
    assert dx is not None, flag
    p1, R1 = apply_step(p, R, dx)
    assert fx.error(p1, R1) <= fx.tolerance + 1e-9  # linear in Δp for a plane: exact
    # Tangential motion is left to the operator.
    tangential = dx_d[:3] - normal * (normal @ dx_d[:3])
    np.testing.assert_allclose(dx[:3] - normal * (normal @ dx[:3]), tangential, atol=1e-7)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=SEEDS)
def test_cylinder_slab_step_within_tolerance_plus_curvature(seed: int) -> None:
    rng = np.random.default_rng(seed)
    fx = _cylinder(depth=float(rng.uniform(0.0, 0.004)))
    angle = rng.uniform(-0.4, 0.4)
    radius = 0.2 - fx.depth + rng.uniform(-1e-5, 1e-5)
    p = np.array(
        [
            -0.45 + rng.uniform(-0.05, 0.05),
            0.22 + radius * np.sin(angle),
            -0.1 + radius * np.cos(angle),
        ]
    )
    R = Rotation.random(random_state=rng).as_matrix()
    dx_d = np.concatenate((rng.uniform(-2e-4, 2e-4, 3), np.zeros(3)))  # one cycle's motion
    H, h = fx.rows(p, R)
    dx, _ = solve_task_step(H, h, dx_d)
    assert dx is not None
    p1, R1 = apply_step(p, R, dx)
    # The tangent plane misses the cylinder by s²/(2ρ) for a tangential step s, with ρ the
    # distance from the axis (here at least 0.19 m).
    sag = float(dx[:3] @ dx[:3]) / (2 * 0.19)
    assert fx.error(p1, R1) <= fx.tolerance + sag + 1e-12


def test_cylinder_distance_and_normal() -> None:
    fx = _cylinder()
    p = np.array([-0.40, 0.22, 0.105])
    s, n = fx.surface.distance_and_normal(p)
    assert s == pytest.approx(0.005)
    np.testing.assert_allclose(n, [0, 0, 1], atol=1e-12)
    assert fx.indentation(np.array([-0.45, 0.22, 0.099])) == pytest.approx(0.001)


def _normal_fixture(n: int = 8) -> SurfaceNormalFixture:
    return SurfaceNormalFixture(
        "normal",
        "probe_tip",
        shape="cylinder",
        point=[-0.45, 0.22, -0.1],
        direction=[1, 0, 0],
        radius=0.2,
        eps=0.005,
        n=n,
    )


def test_normal_fixture_follows_the_skin() -> None:
    fx = _normal_fixture()
    angle = 0.3
    p = np.array([-0.45, 0.22 + 0.2 * np.sin(angle), -0.1 + 0.2 * np.cos(angle)])
    inward = -np.array([0, np.sin(angle), np.cos(angle)])
    x = np.array([0, np.cos(angle), -np.sin(angle)])
    R = np.column_stack((x, np.cross(inward, x), inward))
    assert fx.error(p, R) == pytest.approx(0.0, abs=1e-9)
    R_start = np.diag([1.0, -1.0, -1.0])  # the probe as it started, pointing straight down
    assert fx.error(p, R_start) == pytest.approx(angle, abs=1e-9)
    H, h = fx.rows(p, R_start)
    dx, _ = solve_task_step(H, h, np.zeros(6))
    assert dx is not None
    assert fx.error(*apply_step(p, R_start, dx)) <= fx.tolerance + 0.5 * float(dx[3:] @ dx[3:])


@pytest.mark.parametrize(
    "spec, name",
    [
        ({"shape": "cylinder"}, "radius"),
        ({"shape": "sphere"}, "shape"),
        ({"eps": 0.0}, "eps"),
        ({"depth": float("nan")}, "depth"),
        ({"direction": [0, 0, 0]}, "direction"),
    ],
)
def test_validation_names_the_parameter(spec: dict, name: str) -> None:
    base = {
        "type": "surface",
        "name": "s",
        "frame": "probe_tip",
        "point": [0, 0, 0.1],
        "direction": [0, 0, 1],
        "eps": 2e-5,
    }
    with pytest.raises(FixtureParameterError, match=name):
        make_fixture({**base, **spec})


def test_set_depth_changes_only_the_depth() -> None:
    fx = _cylinder(depth=0.001)
    before = fx.params()
    fx.set_depth(0.002)
    assert fx.params() == {**before, "depth": 0.002}
    with pytest.raises(FixtureParameterError, match="depth"):
        fx.set_depth(float("inf"))
    assert fx.depth == 0.002


@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=SEEDS, n=st.integers(min_value=3, max_value=64))
def test_following_the_skin_gives_a_fresh_direction_fixtures_rows(seed: int, n: int) -> None:
    """Re-aimed in place (no validation, no rebuild, no change counted), the rows and the error
    are those of a direction fixture built on the local inward normal (to rounding: that one's
    direction is normalised once more)."""
    rng = np.random.default_rng(seed)
    fx = _normal_fixture(n)
    revision, counted = fx._inner.revision, changes()
    angle = float(rng.uniform(-1.0, 1.0))
    p = np.array([rng.uniform(-0.5, -0.4), 0.22 + 0.2 * np.sin(angle), -0.1 + 0.2 * np.cos(angle)])
    R = Rotation.random(random_state=seed).as_matrix()
    H, h = fx.rows(p, R)
    error = fx.error(p, R)
    assert (fx._inner.revision, changes()) == (revision, counted)
    _, normal = fx.surface.distance_and_normal(p)
    fresh = DirectionFixture("normal", "probe_tip", direction=-normal, eps=0.005, n=n)
    H_fresh, h_fresh = fresh.rows(p, R)
    np.testing.assert_allclose(H, H_fresh, rtol=0.0, atol=1e-14)
    np.testing.assert_allclose(h, h_fresh, rtol=0.0, atol=1e-14)
    assert error == pytest.approx(fresh.error(p, R), abs=1e-15)
    np.testing.assert_allclose(
        fx._inner.params()["direction"], fresh.params()["direction"], rtol=0.0, atol=4e-16
    )


def test_direction_maps_are_the_per_row_blocks() -> None:
    """The rows' maps, built at once, are the design's per-row blocks [[u]×; u], then U,
    −[ℓ^d]× and ℓ^d (the form `row_kernels.direction_rows` reads)."""
    for n in (3, 8, 64):
        fx = DirectionFixture("d", "probe_tip", direction=[0.3, -0.5, 0.8], eps=0.05, n=n)
        d = fx.params()["direction"]
        U = polygon_normals(np.asarray(d), n)
        blocks = [np.vstack((skew(u), u)) for u in U]
        expected = np.vstack((*blocks, U, -skew(np.asarray(d)), np.asarray(d)[None, :]))
        assert fx._linear.tobytes() == expected.tobytes()


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=SEEDS)
def test_surface_geometry_matches_numpy(seed: int) -> None:
    """The float arithmetic of `SkinSurface.distance_and_normal` is numpy's formula to
    rounding, for a plane and a cylinder."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    point = rng.uniform(-0.5, 0.5, size=3)
    p = rng.uniform(-0.5, 0.5, size=3)
    cylinder = make_fixture(
        {
            "type": "surface",
            "name": "c",
            "frame": "probe_tip",
            "shape": "cylinder",
            "point": point.tolist(),
            "direction": axis.tolist(),
            "radius": 0.2,
            "eps": 1e-4,
        }
    ).surface
    w = p - point
    radial = w - axis * (axis @ w)
    s, normal = cylinder.distance_and_normal(p)
    assert s == pytest.approx(np.linalg.norm(radial) - 0.2, abs=1e-15)
    np.testing.assert_allclose(normal, radial / np.linalg.norm(radial), atol=1e-14)
    plane = make_fixture(
        {
            "type": "surface",
            "name": "p",
            "frame": "probe_tip",
            "point": point.tolist(),
            "direction": axis.tolist(),
            "eps": 1e-4,
        }
    ).surface
    s, normal = plane.distance_and_normal(p)
    assert s == pytest.approx(float(axis @ w), abs=1e-15)
    np.testing.assert_allclose(normal, axis, atol=1e-15)
