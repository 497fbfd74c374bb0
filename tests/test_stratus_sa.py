"""Validation of the pymust synthetic tracked aperture (app.stratus_sa), issue 11 items 1–4.

Every test runs real pymust simulations (simus RF, rf2iq, dasmtx) of the Verasonics L11-5v with a
32-element active aperture (D = 9.6 mm) on the scene's flat phantom: the nylon wire at 20 mm
depth under the STRATUS sweep (x = −0.45 m, along world y), probe pointing down, array along +y.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from app.stratus_sa import (
    PoseErrorModel,
    Sweep,
    WorldGrid,
    acquire,
    beamform,
    cyst_cnr_db,
    echo_frequency,
    image_quality,
    linear_probe,
    phantom_scatterers,
    phase_model,
    reconstruct,
    select_by_travel,
    tracked_poses,
    write_images,
)
from app.ultrasound import Phantom

WIRE = np.array([-0.45, -0.11, 0.080])  # the wire's crossing of the sweep plane [m]
SKIN_Z = 0.100
# Probe x (array) along world +y, y (elevation) along world +x, z (beam) down.
R_SWEEP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
Q_SWEEP = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])  # wxyz of R_SWEEP
# Long-axis view of the wire: array along world +x, elevation along world −y.
R_LONG = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
Q_LONG = np.array([0.0, 1.0, 0.0, 0.0])


def _sweep(length: float, rows: int = 400, duration: float = 2.0) -> Sweep:
    """A recorded straight sweep centred over the wire, like a trace at 200 Hz."""
    y = np.linspace(WIRE[1] - length / 2, WIRE[1] + length / 2, rows)
    p = np.column_stack([np.full(rows, WIRE[0]), y, np.full(rows, SKIN_Z)])
    return Sweep(np.linspace(0.0, duration, rows), p, np.tile(Q_SWEEP, (rows, 1)))


@pytest.fixture(scope="module")
def wire_sweep():
    """Wire-only channel data at 33 poses every pitch over a sweep as long as the aperture."""
    probe = linear_probe("L11-5v", n_active=32)
    sweep = _sweep(probe.aperture)
    selected = sweep.take(select_by_travel(sweep, probe.pitch))
    # The wire, sampled every 0.1 mm (< λ/2) over ±2 mm of elevation (the beam is ≈ 1 mm wide).
    scatterers = phantom_scatterers(
        Phantom(seed=0),
        box_lo=WIRE + [-2e-3, -15e-3, -10e-3],
        box_hi=WIRE + [2e-3, 15e-3, 10e-3],
        wire_spacing=1e-4,
    )
    t0 = time.perf_counter()
    acq = acquire(probe, scatterers, selected)
    return probe, acq, time.perf_counter() - t0


def test_probe_is_pymust_l11_5v():
    probe = linear_probe("L11-5v", n_active=32)
    d = probe.describe()
    assert (d["elements_total"], d["elements_active"]) == (128, 32)
    assert d["fc_hz"] == 7.6e6 and d["pitch_m"] == 3e-4 and d["bandwidth_percent"] == 77
    assert d["elevation_height_m"] == 5e-3 and d["elevation_focus_m"] == 18e-3
    assert math.isclose(d["aperture_m"], 9.6e-3)
    json.dumps(d)


def test_synthetic_aperture_narrows_the_wire(wire_sweep, tmp_path):
    """Error-free tracking: the sweep's aperture D + L halves the lateral width.

    Expected from the aperture widths: single pose D = 32 · 0.3 mm = 9.6 mm, synthetic D + L =
    19.2 mm (L = 9.6 mm of sweep), so FWHM_synthetic / FWHM_single ≈ D / (D + L) = 0.50. The
    coverage of the synthetic aperture is a trapezoid (poses overlap in the middle), not flat,
    which widens the main lobe, while the diverging wave's virtual source moving with the probe
    narrows it; measured 0.55. Required ≤ 0.6 and within 20 % of D / (D + L).
    """
    probe, acq, acquire_s = wire_sweep
    n = len(acq)
    assert n == 33
    grid = WorldGrid.around(WIRE, R_SWEEP, half_width=2e-3, half_depth=0.6e-3, spacing=25e-6)
    t0 = time.perf_counter()
    recon = reconstruct(acq, grid)
    beamform_s = time.perf_counter() - t0
    quality = image_quality(recon)
    json.dumps(quality)
    single, synthetic = quality["single"], quality["synthetic"]
    expected = probe.aperture / (probe.aperture + probe.aperture)
    ratio = synthetic["fwhm_lateral_mm"] / single["fwhm_lateral_mm"]
    print(
        f"\nFWHM lateral single {single['fwhm_lateral_mm']:.3f} mm, synthetic "
        f"{synthetic['fwhm_lateral_mm']:.3f} mm, ratio {ratio:.3f} (expected {expected:.2f}); "
        f"axial {single['fwhm_axial_mm']:.3f} / {synthetic['fwhm_axial_mm']:.3f} mm; side lobes "
        f"{single['sidelobe_db']:.1f} / {synthetic['sidelobe_db']:.1f} dB; {n} poses, "
        f"simulate {acquire_s / n * 1e3:.0f} ms/pose, beamform {beamform_s / n * 1e3:.0f} ms/pose "
        f"({grid.shape[0]}×{grid.shape[1]} px)"
    )
    assert ratio <= 0.6
    assert abs(ratio - expected) <= 0.2 * expected
    # The wire sits where the tracked poses put it, and the axial width is the pulse's, unchanged.
    assert abs(synthetic["peak_u_mm"]) <= 0.025 and abs(synthetic["peak_v_mm"]) <= 0.025
    assert abs(synthetic["fwhm_axial_mm"] / single["fwhm_axial_mm"] - 1.0) < 0.2
    assert synthetic["peak_ratio"] == 1.0 and quality["poses"] == n
    paths = write_images(recon, tmp_path)
    assert [p.name for p in paths] == ["single.png", "synthetic.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)


def test_peak_ratio_follows_the_monostatic_phase_model(wire_sweep):
    """iid unknown axial error σ: rms peak ratio ≈ √(e^(−σ_φ²) + (1 − e^(−σ_φ²)) / N).

    σ_φ = 4π σ / λ with λ = c / f_echo: f_echo is the echo's own centre frequency, measured from
    the phase slope at the wire (≈ 6.9 MHz for the L11-5v: its pulse-echo spectrum peaks below
    the nominal 7.6 MHz). With N = 33 poses the incoherent floor (1 − e^(−σ_φ²)) / N matters from
    σ ≈ 30 µm on (at 40 µm it is 0.17 against a coherent 0.08), so the model includes it. The
    ratio is measured at the error-free peak, rms over 12 seeds; required within 20 %.
    """
    probe, acq, _ = wire_sweep
    n = len(acq)
    grid = WorldGrid.around(WIRE, R_SWEEP, half_width=0.3e-3, half_depth=0.15e-3, spacing=25e-6)
    p_true, R_true = np.asarray(acq.sweep.p_world_probe), acq.sweep.R_world_probe
    reference = np.abs(beamform(acq, grid, p_true, R_true))
    pixel = np.unravel_index(int(np.argmax(reference)), reference.shape)
    f_echo = echo_frequency(acq, grid, n // 2, pixel)
    assert 6.0e6 < f_echo < 7.6e6
    wavelength = float(probe.param.c) / f_echo
    lines = [f"\nf_echo {f_echo / 1e6:.2f} MHz, λ {wavelength * 1e6:.0f} µm, N = {n}"]
    for sigma in (10e-6, 20e-6, 40e-6):
        ratios = []
        for seed in range(12):
            recon = reconstruct(acq, grid, PoseErrorModel(axial_sigma_m=sigma, seed=seed))
            ratios.append(abs(recon.synthetic[pixel]) / reference[pixel])
        rms = math.sqrt(float(np.mean(np.square(ratios))))
        model = phase_model(sigma, wavelength, n)
        at_fc = phase_model(sigma, probe.wavelength, n)
        lines.append(
            f"σ {sigma * 1e6:.0f} µm: measured {rms:.3f}, model {model['with_floor']:.3f} "
            f"(coherent {model['coherent']:.3f}; at fc {at_fc['with_floor']:.3f})"
        )
        assert abs(rms - model["with_floor"]) <= 0.2 * model["with_floor"], lines[-1]
    print("\n".join(lines))


def _long_axis_peak(offset: float, probe, phantom: Phantom) -> float:
    """Wire peak of a single long-axis image with the probe `offset` [m] in elevation."""
    p = np.array([[WIRE[0], WIRE[1] + offset, SKIN_Z]])
    sweep = Sweep(np.zeros(1), p, Q_LONG[None, :])
    scatterers = phantom_scatterers(
        phantom,
        box_lo=WIRE + [-6e-3, -5e-3, -5e-3],
        box_hi=WIRE + [6e-3, 5e-3, 5e-3],
        wire_spacing=1e-4,
    )
    acq = acquire(probe, scatterers, sweep)
    centre = np.array([WIRE[0], WIRE[1] + offset, WIRE[2]])  # under the probe, the wire's depth
    grid = WorldGrid.around(centre, R_LONG, half_width=3e-3, half_depth=0.5e-3, spacing=50e-6)
    return float(np.abs(beamform(acq, grid, p, sweep.R_world_probe)).max())


def test_elevational_offset_removes_the_wire():
    """Beyond the elevation beam the wire leaves the image.

    The wire runs along world x, which is the elevation axis of the sweep's probe: a sweep-plane
    view crosses it wherever the probe is. So the probe is turned to the long-axis view (array
    along the wire) and moved in elevation. The L11-5v's 5 mm lens focused at 18 mm makes an
    elevation beam about λ z / h ≈ 0.9 mm wide at 20 mm: 3 mm off-plane is more than three beam
    widths out, and the wire's peak must drop by more than 20 dB (within the beam, 0.25 mm off,
    by less than 6 dB).
    """
    probe = linear_probe("L11-5v", n_active=32)
    phantom = Phantom(seed=0)
    in_plane = _long_axis_peak(0.0, probe, phantom)
    near = _long_axis_peak(0.25e-3, probe, phantom)
    off = _long_axis_peak(3e-3, probe, phantom)
    drop_near = 20 * math.log10(in_plane / near)
    drop_off = 20 * math.log10(in_plane / off)
    print(f"\nelevation offset 0.25 mm: −{drop_near:.1f} dB; 3 mm: −{drop_off:.1f} dB")
    assert drop_near < 6.0
    assert drop_off > 20.0


def _speckle_image(seed: int, error_seed: int) -> np.ndarray:
    probe = linear_probe("L11-5v", n_active=32)
    sweep = _sweep(1.2e-3, rows=40)
    selected = sweep.take(select_by_travel(sweep, probe.pitch))
    scatterers = phantom_scatterers(
        Phantom(seed=seed),
        box_lo=WIRE + [-1.5e-3, -4e-3, -2e-3],
        box_hi=WIRE + [1.5e-3, 4e-3, 2e-3],
        n_speckle=200,
        seed=seed,
    )
    acq = acquire(probe, scatterers, selected)
    grid = WorldGrid.around(WIRE, R_SWEEP, half_width=1e-3, half_depth=1e-3, spacing=50e-6)
    errors = PoseErrorModel(
        pose_sigma_m=(5e-6, 5e-6, 5e-6),
        calibration_m=(1e-4, 0.0, 5e-5),
        calibration_rad=(0.0, 1e-3, 0.0),
        time_offset_s=2e-3,
        tracking_sigma_m=10e-6,
        seed=error_seed,
    )
    return reconstruct(acq, grid, errors).synthetic


def test_same_seed_same_image():
    a = _speckle_image(3, 7)
    b = _speckle_image(3, 7)
    assert a.shape == (41, 41) and np.abs(a).max() > 0
    assert np.array_equal(a, b)
    assert not np.allclose(_speckle_image(3, 8), a)


def test_poses_every_pitch_of_travel_from_a_trace():
    """A trace (recording columns) with a pause: poses every Δs of path, the first included."""
    t = np.linspace(0.0, 3.0, 601)
    # 0–1 s at rest (approach done), 1–3 s a 6 mm sweep along +y with a pause in the middle.
    s = np.clip(t - 1.0, 0.0, 2.0) * 3e-3
    s = np.where((t > 1.8) & (t < 2.2), 0.8 * 3e-3, np.where(t >= 2.2, s - 0.4 * 3e-3, s))
    columns = ["t", *[f"q{i}" for i in range(1, 7)], "tip_x", "tip_y", "tip_z"]
    columns += ["qw", "qx", "qy", "qz", "force_n"]
    trace = np.zeros((t.size, len(columns)))
    trace[:, 0] = t
    trace[:, 7:10] = np.column_stack([np.full(t.size, WIRE[0]), WIRE[1] + s, np.full(t.size, 0.1)])
    trace[:, 10:14] = Q_SWEEP
    sweep = Sweep.from_trace(trace, columns, start=1.0)
    assert np.allclose(sweep.R_world_probe[0], R_SWEEP)
    index = select_by_travel(sweep, 3e-4)
    travel = np.diff(sweep.p_world_probe[index, 1])
    assert index[0] == 0 and index.size == 17  # 4.8 mm of travel / 0.3 mm + 1
    assert np.all(travel >= 3e-4 - 1e-12) and np.all(travel < 3e-4 + 3e-5)  # ≤ one row late


def test_error_model_components():
    """Each error acts as specified, in its frame, and is seeded."""
    rows = 50
    t = np.linspace(0.0, 1.0, rows)
    p = np.column_stack([np.full(rows, WIRE[0]), WIRE[1] + 0.01 * t, np.full(rows, SKIN_Z)])
    q_joints = np.tile([0.3, -1.3, 1.6, -1.9, -1.57, 0.2], (rows, 1))
    sweep = Sweep(t, p, np.tile(Q_SWEEP, (rows, 1)), q_joints)
    # Calibration: a constant probe-frame offset (probe x = world +y, z = world −z).
    pc, Rc = tracked_poses(sweep, PoseErrorModel(calibration_m=(1e-4, 0.0, 2e-4)))
    assert np.allclose(pc - p, [0.0, 1e-4, -2e-4]) and np.allclose(Rc, R_SWEEP)
    _, Rr = tracked_poses(sweep, PoseErrorModel(calibration_rad=(0.0, 1e-3, 0.0)))
    assert np.allclose([math.acos((np.trace(R_SWEEP.T @ R) - 1) / 2) for R in Rr], 1e-3)
    # Time sync: 10 mm/s × 5 ms = 50 µm along the velocity.
    ps, _ = tracked_poses(sweep, PoseErrorModel(time_offset_s=5e-3))
    assert np.allclose(ps - p, [0.0, 5e-5, 0.0])
    # Unknown axial error: along the beam only, σ as asked.
    pa, _ = tracked_poses(sweep, PoseErrorModel(axial_sigma_m=2e-5, seed=4))
    assert np.allclose((pa - p)[:, :2], 0.0) and 1e-5 < np.std(pa[:, 2] - p[:, 2]) < 3e-5
    # Encoder noise through the UR5's kinematics: 1e-4 rad on 6 joints, ≈ 0.1 mm at the tip.
    pe, Re = tracked_poses(sweep, PoseErrorModel(encoder_sigma_rad=1e-4, seed=4))
    shift = np.linalg.norm(pe - p, axis=1)
    assert 1e-5 < np.median(shift) < 3e-4
    pe2, _ = tracked_poses(sweep, PoseErrorModel(encoder_sigma_rad=1e-4, seed=4))
    assert np.array_equal(pe, pe2)
    with pytest.raises(ValueError, match="joint angles"):
        tracked_poses(Sweep(t, p, sweep.q_world_probe), PoseErrorModel(encoder_sigma_rad=1e-4))


def test_known_deviation_costs_nothing(wire_sweep):
    """A sweep that wanders off the ideal line (tracked exactly) is as sharp as the straight one.

    150 µm of axial and 300 µm of elevational wander (sinusoids over the sweep): the beamformer
    knows them, so the synthetic aperture keeps its peak and its lateral width (within 10 %).
    This is what the old formula (app/stratus.py) got wrong.
    """
    probe, straight, _ = wire_sweep
    sweep = _sweep(probe.aperture)
    phase = np.linspace(0.0, 2.0 * math.pi, len(sweep))
    p = np.array(sweep.p_world_probe)
    p[:, 2] += 150e-6 * np.sin(phase)  # axial (probe z is world −z)
    p[:, 0] += 300e-6 * np.sin(2.0 * phase)  # elevational
    wander = Sweep(sweep.t, p, sweep.q_world_probe)
    scatterers = phantom_scatterers(
        Phantom(seed=0),
        box_lo=WIRE + [-2e-3, -15e-3, -10e-3],
        box_hi=WIRE + [2e-3, 15e-3, 10e-3],
        wire_spacing=1e-4,
    )
    index = select_by_travel(sweep, probe.pitch)  # the same recorded rows as the straight sweep
    acq = acquire(probe, scatterers, wander.take(index))
    grid = WorldGrid.around(WIRE, R_SWEEP, half_width=1e-3, half_depth=0.3e-3, spacing=25e-6)
    ideal = image_quality(reconstruct(straight, grid))["synthetic"]
    guided = image_quality(reconstruct(acq, grid))["synthetic"]
    print(
        f"\nwandering sweep: peak {guided['peak'] / ideal['peak']:.3f} of the straight one, FWHM "
        f"{guided['fwhm_lateral_mm']:.3f} vs {ideal['fwhm_lateral_mm']:.3f} mm"
    )
    assert abs(guided["peak"] / ideal["peak"] - 1.0) < 0.1
    assert abs(guided["fwhm_lateral_mm"] / ideal["fwhm_lateral_mm"] - 1.0) < 0.1


def test_cyst_cnr_measure():
    """The CNR measure on a synthetic envelope: Rayleigh speckle around an empty cyst.

    μ/σ of a Rayleigh envelope is 1.91, so an anechoic cyst in developed speckle has a CNR of
    20 log10(1.91) = 5.6 dB.
    """
    grid = WorldGrid.around(WIRE, R_SWEEP, half_width=6e-3, half_depth=6e-3, spacing=5e-5)
    rng = np.random.default_rng(0)
    image = rng.normal(size=grid.shape) + 1j * rng.normal(size=grid.shape)
    rho = np.hypot(*np.meshgrid(grid.v, grid.u, indexing="ij"))
    image[rho <= 3e-3] = 0.0
    cnr = cyst_cnr_db(image, grid, WIRE, 3e-3)
    assert cnr is not None and abs(cnr - 5.6) < 0.3
    assert cyst_cnr_db(image, grid, WIRE + [0.01, 0.0, 0.0], 3e-3) is None  # off the plane
