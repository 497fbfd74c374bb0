"""STRATUS sweep quality: errors against the ideal line and the expected coherence."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.errors import ExerciseError
from app.session import Session
from app.stratus import StratusMeter, coherence, meter_from_spec

R_IDEAL = np.column_stack(([0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]))  # x lateral, z beam
LINE_POINT = np.array([-0.45, -0.11, 0.102])


def _sweep(axial_sigma: float, elevational_sigma: float, rotation_sigma: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    meter = StratusMeter(point=LINE_POINT, direction=[0, 1, 0], R_world_ideal=R_IDEAL)
    for i in range(20000):
        lateral = -0.03 + 0.06 * i / 20000
        p = LINE_POINT + [0.0, lateral, 0.0]
        p = (
            p
            + R_IDEAL[:, 2] * rng.normal(0, axial_sigma)
            + R_IDEAL[:, 1] * rng.normal(0, elevational_sigma)
        )
        R = Rotation.from_rotvec(rng.normal(0, rotation_sigma, 3)).as_matrix() @ R_IDEAL
        meter.update(i * 0.002, p, R)
    return meter.result()


def test_perfect_sweep_has_coherence_one() -> None:
    result = _sweep(0.0, 0.0, 0.0)
    assert result["coherence"] == 1.0
    assert result["axial_m"]["max_abs"] < 1e-15 and result["rotation_rad"]["max"] < 1e-7


@pytest.mark.parametrize("sigma", [5e-6, 20e-6, 40e-6])
def test_coherence_falls_as_the_formula_predicts(sigma: float) -> None:
    result = _sweep(sigma, 0.0, 0.0)
    wavelength = 1540.0 / 5e6
    expected = math.exp(-0.5 * (4 * math.pi * sigma / wavelength) ** 2)
    assert result["axial_m"]["std"] == pytest.approx(sigma, rel=0.02)
    assert result["coherence"] == pytest.approx(expected, rel=0.03)
    # λ/15 ≈ 20 µm at 5 MHz costs about 3 dB (0.71 in amplitude), as in the design notes.
    if sigma == 20e-6:
        assert 0.68 < result["coherence"] < 0.75


def test_elevational_error_and_rotation_are_reported_not_counted_as_phase() -> None:
    result = _sweep(0.0, 50e-6, 0.002)
    assert result["coherence"] == 1.0
    assert result["elevational_m"]["std"] == pytest.approx(50e-6, rel=0.03)
    # Rotation angle of an isotropic Gaussian rotation vector: mean σ·sqrt(8/π).
    assert result["rotation_rad"]["mean"] == pytest.approx(0.002 * math.sqrt(8 / math.pi), rel=0.05)


def test_coherence_uses_the_probe_frequency() -> None:
    assert coherence(20e-6, frequency=7.6e6) < coherence(20e-6, frequency=5e6)


def test_stratus_line_summary_has_the_sweep_quality() -> None:
    session = Session.load("stratus_line", overrides=["duration=2.0"])
    session.run()
    stratus = session.summary()["stratus"]
    assert stratus["poses"] == 750  # 2 s at 500 Hz, less the first 0.5 s
    line = session.summary()["fixtures"]["lateral_line"]
    # The line fixture bounds the off-line error, and so the axial part of it.
    assert stratus["axial_m"]["max_abs"] <= line["error"]["max"] + 1e-12
    assert 0.0 <= stratus["coherence"] <= 1.0


@pytest.mark.parametrize(
    "spec, key",
    [
        ({"direction": [0, 1, 0]}, "point"),
        ({"point": [0, 0, 0], "direction": [0, 0, 0]}, "direction"),
        ({"point": [0, 0, 0], "direction": [0, 1, 0], "frequency": -5}, "frequency"),
        ({"point": [0, 0, 0], "direction": [0, 1, 0], "colour": 1}, "colour"),
    ],
)
def test_bad_stratus_table(spec: dict, key: str) -> None:
    with pytest.raises(ExerciseError, match=key):
        meter_from_spec(spec, R_IDEAL, "x.toml")
