"""STRATUS sweep quality: errors against the ideal line and the untracked coherence."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.errors import ExerciseError
from app.session import Session
from app.stratus import StratusMeter, meter_from_spec, untracked_coherence

R_IDEAL = np.column_stack(([0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]))  # x lateral, z beam
LINE_POINT = np.array([-0.45, -0.11, 0.102])
LINE_DIRECTION = np.array([0.0, 1.0, 0.0])


def _sweep(axial_sigma: float, elevational_sigma: float, rotation_sigma: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    meter = StratusMeter(point=LINE_POINT, direction=LINE_DIRECTION, R_world_ideal=R_IDEAL)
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
    assert result["untracked_coherence"] == 1.0
    assert result["axial_m"]["max_abs"] < 1e-15 and result["rotation_rad"]["max"] < 1e-7


WAVELENGTH = 1540.0 / 5e6  # [m] at 5 MHz: 308 µm


def _mean_phasor(axial: np.ndarray, wavelength: float = WAVELENGTH) -> float:
    """|(1/N) Σ exp(j 4π δ_i/λ)|: the coherent sum of N unit echoes, two-way phase, over N.

    This is an amplitude: 1 for a perfect sweep, and the ratio of the summed echo's amplitude to
    the ideal one's otherwise (its square would be the power ratio).
    """
    return float(np.abs(np.mean(np.exp(1j * 4.0 * np.pi * axial / wavelength))))


def _standard_error(sigma: float, n: int, wavelength: float = WAVELENGTH) -> float:
    """Standard deviation of the Monte Carlo estimate of |E[exp(jφ)]|, φ ~ N(0, σ_φ²).

    Near a non-zero mean the magnitude fluctuates with the real part, Var cos φ =
    ½(1 + e^{−2σ_φ²}) − e^{−σ_φ²}, over n draws.
    """
    s2 = (4.0 * math.pi * sigma / wavelength) ** 2
    return math.sqrt((0.5 * (1.0 + math.exp(-2.0 * s2)) - math.exp(-s2)) / n)


#: Axial error σ [m] and the coherence amplitude expected: exp(−σ_φ²/2), σ_φ = 4πσ/λ.
SIGMAS = [5e-6, 10e-6, 20e-6, 30e-6, 40e-6, 60e-6]


@pytest.mark.parametrize("sigma", SIGMAS)
def test_coherence_formula_matches_an_independent_monte_carlo(sigma: float) -> None:
    """untracked_coherence() is the amplitude of the coherent sum of echoes with Gaussian axial
    errors.

    Independent of the formula: 400 000 seeded draws δ_i ~ N(0, σ²), their unit phasors
    exp(j 4π δ_i/λ) summed coherently; |mean phasor| against untracked_coherence(σ) within 5
    standard errors of the estimate (0.0002 at 5 µm … 0.0056 at 60 µm). Measured
    |MC − formula| ≤ 0.0003 over the σ here (coherence 0.979 … 0.050). The power reading
    exp(−σ_φ²) (off by 0.020 … 0.25) and the one-way phase 2πδ/λ (off by 0.015 … 0.45) both
    fail it at every σ.
    """
    n = 400_000
    axial = np.random.default_rng(int(sigma * 1e9)).normal(0.0, sigma, n)
    monte_carlo = _mean_phasor(axial)
    tolerance = 5.0 * _standard_error(sigma, n)
    assert untracked_coherence(sigma) == pytest.approx(monte_carlo, abs=tolerance)


def test_coherence_formula_is_the_gaussian_case() -> None:
    """The formula assumes Gaussian axial errors: for uniform errors of the same σ the coherent
    sum is sinc-shaped and departs at large σ (the Monte Carlo sees the difference, so it is not a
    restatement of the formula). At σ = 60 µm: Gaussian 0.050; uniform 0.211 by Monte Carlo,
    0.210 exact (|sin x / x|, x = 4πa/λ)."""
    sigma, n = 60e-6, 400_000
    half_width = sigma * math.sqrt(3.0)  # uniform on [−a, a] has σ = a/√3
    uniform = np.random.default_rng(7).uniform(-half_width, half_width, n)
    x = 4.0 * math.pi * half_width / WAVELENGTH
    assert _mean_phasor(uniform) == pytest.approx(abs(math.sin(x) / x), abs=0.005)
    assert abs(_mean_phasor(uniform) - untracked_coherence(sigma)) > 0.02


@pytest.mark.parametrize("sigma", [5e-6, 20e-6, 40e-6])
def test_meter_coherence_matches_the_coherent_sum_of_its_own_poses(sigma: float) -> None:
    """The meter's reported coherence, against the Monte Carlo sum of the very poses it saw.

    20 000 poses along the line, each with a seeded Gaussian axial error (and nothing else);
    the phasors of those axial errors summed coherently give the amplitude that the meter's
    exp(−σ_φ²/2) of its running std must match, within 4 standard errors (≤ 0.019).
    Measured |meter − MC| = 0.00000 / 0.00006 / 0.0015 at 5 / 20 / 40 µm.
    λ/15 ≈ 20 µm at 5 MHz costs about 3 dB (0.71 in amplitude), as in the design notes.
    """
    rng = np.random.default_rng(11)
    meter = StratusMeter(point=LINE_POINT, direction=LINE_DIRECTION, R_world_ideal=R_IDEAL)
    n = 20000
    axial = rng.normal(0.0, sigma, n)
    for i in range(n):
        p = LINE_POINT + [0.0, -0.03 + 0.06 * i / n, 0.0] + R_IDEAL[:, 2] * axial[i]
        meter.update(i * 0.002, p, R_IDEAL)
    result = meter.result()
    assert result["axial_m"]["std"] == pytest.approx(sigma, rel=0.02)
    monte_carlo = _mean_phasor(axial)
    assert result["untracked_coherence"] == pytest.approx(
        monte_carlo, abs=4.0 * _standard_error(sigma, n)
    )
    if sigma == 20e-6:
        assert 0.68 < monte_carlo < 0.75 and 0.68 < result["untracked_coherence"] < 0.75


def test_elevational_error_and_rotation_are_reported_not_counted_as_phase() -> None:
    result = _sweep(0.0, 50e-6, 0.002)
    assert result["untracked_coherence"] == 1.0
    assert result["elevational_m"]["std"] == pytest.approx(50e-6, rel=0.03)
    # Rotation angle of an isotropic Gaussian rotation vector: mean σ·sqrt(8/π).
    assert result["rotation_rad"]["mean"] == pytest.approx(0.002 * math.sqrt(8 / math.pi), rel=0.05)


def test_coherence_uses_the_probe_frequency() -> None:
    assert untracked_coherence(20e-6, frequency=7.6e6) < untracked_coherence(20e-6, frequency=5e6)


def test_stratus_line_summary_has_the_sweep_quality() -> None:
    session = Session.load("stratus_line", overrides=["duration=2.0"])
    session.run()
    stratus = session.summary()["stratus"]
    assert stratus["poses"] == 750  # 2 s at 500 Hz, less the first 0.5 s
    line = session.summary()["fixtures"]["lateral_line"]
    # The line fixture bounds the off-line error, and so the axial part of it.
    assert stratus["axial_m"]["max_abs"] <= line["error"]["max"] + 1e-12
    assert 0.0 <= stratus["untracked_coherence"] <= 1.0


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


@pytest.mark.parametrize(
    "p, R",
    [(np.zeros(2), np.eye(3)), (np.zeros(4), np.eye(3)), (np.zeros(3), np.eye(2))],
    ids=["p (2,)", "p (4,)", "R (2, 2)"],
)
def test_a_misshapen_pose_is_refused_and_nothing_is_stored(p: np.ndarray, R: np.ndarray) -> None:
    meter = StratusMeter(point=LINE_POINT, direction=LINE_DIRECTION, R_world_ideal=R_IDEAL)
    meter.update(0.0, np.asarray(LINE_POINT, dtype=float), R_IDEAL)
    before = meter.result()
    with pytest.raises(ValueError, match=r"shapes"):
        meter.update(0.1, p, R)
    assert meter.result() == before  # still the one pose
