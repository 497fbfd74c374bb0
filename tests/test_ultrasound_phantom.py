"""Tests of the phantoms and the tissue speckle (app/ultrasound/phantom.py, shapes, speckle)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.ultrasound import (
    FLAT_LAYOUT,
    SCENE_LAYOUT,
    BoxRegion,
    Layout,
    Phantom,
    SpeckleField,
    Sphere,
    Structure,
    UltrasoundParameterError,
)


def _props(phantom: Phantom, *points: tuple[float, float, float]) -> tuple[np.ndarray, ...]:
    xyz = np.asarray(points, dtype=np.float32).T
    return phantom.properties(xyz[0], xyz[1], xyz[2])


def test_layout_maps_at_known_points() -> None:
    phantom = Phantom(seed=0)
    echo, atten, coherent = _props(
        phantom,
        (-0.45, -0.13, 0.085),  # cyst_shallow centre
        (-0.45, -0.17, 0.090),  # plain gel
        (-0.45, -0.11, 0.080),  # wire axis
        (-0.45, -0.17, 0.060),  # vessel lumen
        (-0.45, -0.17, 0.060 - 0.0028),  # vessel wall (r = 2.5 mm + 0.6 mm wall)
        (-0.45, -0.11, 0.101),  # air above the skin
        (-0.45, -0.11, 0.040),  # stand below the gel
        (-0.45, 0.22, 0.090),  # curved phantom, under its top
        (-0.45, 0.22, 0.080),  # curved_cyst centre
    )
    np.testing.assert_allclose(echo, [0, 1, 0, 0, 3, 0, 0, 1, 0])
    np.testing.assert_allclose(coherent, [0, 0, FLAT_LAYOUT["wire"].echogenicity, 0, 0, 0, 0, 0, 0])
    assert atten[1] == pytest.approx(0.5) and atten[2] > 10 and atten[0] < 0.5
    assert atten[5] == atten[6] == 0  # no echoes, no attenuation outside the gel


def test_layout_lookup_by_name() -> None:
    cyst = FLAT_LAYOUT["cyst_shallow"].shape
    assert isinstance(cyst, Sphere) and cyst.center == (-0.45, -0.13, 0.085)
    assert SCENE_LAYOUT["curved_cyst"].echogenicity == 0
    with pytest.raises(KeyError, match="no structure 'tumour'"):
        FLAT_LAYOUT["tumour"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sample_plane_windows_match_full_evaluation(seed: int) -> None:
    """Evaluating each shape only on its window must give the maps of a full evaluation."""
    rng = np.random.default_rng(seed)
    phantom = Phantom(seed=seed)
    R = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix() @ np.array(
        [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]
    )
    origin = np.array([-0.45 + rng.uniform(-0.004, 0.004), rng.uniform(-0.14, -0.08), 0.1])
    u = np.linspace(-0.02, 0.02, 120, dtype=np.float32)
    v = np.linspace(0.0, 0.06, 150, dtype=np.float32)
    xyz, maps = phantom.sample_plane(origin=origin, axis_u=R[:, 0], axis_v=R[:, 2], u=u, v=v)
    full = phantom.properties(*xyz)
    for windowed, reference in zip(maps, full, strict=True):
        np.testing.assert_array_equal(windowed, reference)
    assert (maps[0] == 0).mean() > 0.01  # the plane does meet some inclusion


def test_speckle_is_a_seeded_function_of_position() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.52, -0.21, 0.05], [-0.38, -0.01, 0.1], size=(2000, 3)).astype(np.float32)
    a = SpeckleField(seed=3)(*pts.T)
    b = SpeckleField(seed=3)(*pts[::-1].T)[::-1]  # other order, other call: same values
    c = SpeckleField(seed=4)(*pts.T)
    np.testing.assert_array_equal(a, b)
    assert abs(np.corrcoef(np.abs(a), np.abs(c))[0, 1]) < 0.1


def test_speckle_is_stationary_circular_gaussian_and_continuous() -> None:
    field = SpeckleField(seed=1, cell=1.5e-4)
    rng = np.random.default_rng(1)
    base = rng.uniform(-0.2, 0.2, size=(20000, 3)).astype(np.float32)
    base = np.floor(base / field.cell) * field.cell  # lattice vertices
    for frac in (0.0, 0.25, 0.5):  # vertices, quarter cells, cell centres: same power
        a = field(*(base + np.float32(frac * field.cell)).T)
        assert np.mean(np.abs(a) ** 2) == pytest.approx(1.0, abs=0.05)
        assert abs(np.mean(a)) < 0.03
        assert np.mean(a.real**2) == pytest.approx(np.mean(a.imag**2), rel=0.1)
    a = field(*base.T + 0.3 * field.cell)
    b = field(*base.T + 0.3 * field.cell + 1e-6)  # 1 µm away: nearly the same amplitude
    assert np.abs(a - b).max() < 0.1


@pytest.mark.parametrize(
    ("build", "name"),
    [
        (lambda: Sphere(center=(0.0, 0.0, 0.0), radius=0.0), "radius"),
        (lambda: Sphere(center=(0.0, np.nan, 0.0), radius=0.01), "center"),
        (lambda: BoxRegion(lo=(0.0, 0.0, 0.0), hi=(1.0, 1.0, 0.0)), "hi"),
        (lambda: Layout(regions=()), "regions"),
        (lambda: SpeckleField(seed=-1), "seed"),
        (lambda: SpeckleField(cell=0.0), "cell"),
        (
            lambda: Structure(
                name="blob",
                shape=Sphere(center=(0.0, 0.0, 0.0), radius=0.01),
                echogenicity=-1.0,
                attenuation=0.5,
            ),
            "blob.echogenicity",
        ),
        (
            lambda: Layout(
                regions=FLAT_LAYOUT.regions,
                structures=(FLAT_LAYOUT["wire"], FLAT_LAYOUT["wire"]),
            ),
            "names",
        ),
    ],
)
def test_invalid_shapes_and_layouts_name_the_parameter(
    build: Callable[[], object], name: str
) -> None:
    with pytest.raises(UltrasoundParameterError, match=name):
        build()
