"""The reconstruction's short cuts against the pymust calls they replace (issue 11 item 7).

`app.stratus_sa.reconstruct` takes three short cuts to reconstruct a 60 mm sweep in seconds:
simus over each pose's echo window only (a coarser frequency step, unwrapped), a direct DAS with
pymust dasmtx's delays, and a process pool. Each is checked here against the plain pymust result
(real simus and dasmtx runs of the L11-5v, no mocks), so a wrong window, delay or scale fails.
"""

from __future__ import annotations

import importlib
import math

import numpy as np
import pymust
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.stratus_sa import (
    Sweep,
    WorldGrid,
    acquire,
    echo_window,
    image_quality,
    linear_probe,
    phantom_scatterers,
    reconstruct,
    select_by_travel,
    transmit_distance,
)
from app.stratus_sa.reconstruct import das, windowed_simus
from app.ultrasound import Phantom

# The package exports the function `reconstruct`, which hides the module of the same name.
reconstruct_module = importlib.import_module("app.stratus_sa.reconstruct")

WIRE = np.array([-0.45, -0.11, 0.080])
R_SWEEP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
Q_SWEEP = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])
# Scatterers in the probe frame [m]: near the axis, off to the side, and beyond the aperture's
# cone (the diverging wave reaches that one through the edge element).
X = np.array([0.001, 0.003, -0.010, 0.025])
Z = np.array([0.020, 0.022, 0.021, 0.019])


def _full_simus(probe, y: np.ndarray | None) -> np.ndarray:
    options = pymust.utils.Options()
    options.WaitBar = False
    options.ParPool = False
    options.dBThresh = reconstruct_module.SPECTRUM_THRESHOLD_DB
    points = (X, Z) if y is None else (X, y, Z)
    delays, param = probe.delays_tx.copy(), probe.param_copy()
    rf, _ = pymust.simus(*points, np.ones(X.size), delays, param, options)
    return np.asarray(rf, dtype=float)


def _window(probe, y: np.ndarray) -> tuple[float, float]:
    _, tp = pymust.getpulse(probe.param_copy(), 2)
    return echo_window(probe, np.column_stack([X, y, Z]), float(tp[-1]))


@pytest.mark.parametrize("elevation", [None, np.array([0.0, 5e-4, 1e-3, 0.0])])
def test_windowed_simus_is_the_full_record(elevation):
    """The echo window holds every echo, and unwrapping the coarser record gives simus's samples.

    pymust's 2-D model: equal to 1e-4 of the peak (float32 spectra). 3-D: pymust re-evaluates
    its elevation-lens beam (MGBM) every 1/20 of the frequency samples, so the step-2 sampling
    re-evaluates it half as often: within 5 % of the peak (3.5 % measured).
    """
    probe = linear_probe("L11-5v", n_active=32)
    y = np.zeros(X.size) if elevation is None else elevation
    t_first, t_last = _window(probe, y)
    full = _full_simus(probe, elevation)
    rf, first = windowed_simus(probe, X, elevation, Z, np.ones(X.size), t_first, t_last)
    fs = float(probe.param.fs)
    assert first == math.floor(t_first * fs) and first + rf.shape[0] >= math.ceil(t_last * fs)
    assert rf.shape[0] < 0.6 * full.shape[0]  # fewer samples than the record (774 of 1514)
    peak = np.abs(full).max()
    outside = np.concatenate([full[:first], full[first + rf.shape[0] :]])
    inside = full[first : first + rf.shape[0]]
    error = np.abs(inside - rf[: inside.shape[0]]).max() / peak
    print(
        f"\n{'2-D' if elevation is None else '3-D'}: window {rf.shape[0]} of {full.shape[0]}"
        f" samples, error {error:.2e}, outside {np.abs(outside).max() / peak:.2e} of the peak"
    )
    if elevation is None:
        assert error < 1e-4
        assert np.abs(outside).max() < 1e-4 * peak
    else:
        assert error < 0.05
        assert np.abs(outside).max() < 0.01 * peak


def test_frequency_step_keeps_the_wire_image(monkeypatch):
    """The image of a 17-pose sweep with step 2 against step 1: widths within 0.5 %, peak 5 %."""
    probe = linear_probe("L11-5v", n_active=32)
    rows = 200
    y = np.linspace(WIRE[1] - 2.4e-3, WIRE[1] + 2.4e-3, rows)
    p = np.column_stack([np.full(rows, WIRE[0]), y, np.full(rows, 0.1)])
    sweep = Sweep(np.linspace(0.0, 1.0, rows), p, np.tile(Q_SWEEP, (rows, 1)))
    sweep = sweep.take(select_by_travel(sweep, probe.pitch))
    scatterers = phantom_scatterers(
        Phantom(seed=0), box_lo=WIRE - [2e-3, 15e-3, 10e-3], box_hi=WIRE + [2e-3, 15e-3, 10e-3]
    )
    grid = WorldGrid.around(WIRE, R_SWEEP, half_width=1.5e-3, half_depth=0.5e-3, spacing=25e-6)
    measured = {}
    for step in (1.0, 2.0):
        monkeypatch.setattr(reconstruct_module, "MAX_FREQUENCY_STEP", step)
        measured[step] = image_quality(reconstruct(acquire(probe, scatterers, sweep), grid))
    for image in ("single", "synthetic"):
        a, b = measured[1.0][image], measured[2.0][image]
        for key in ("fwhm_lateral_mm", "fwhm_axial_mm"):
            assert abs(b[key] / a[key] - 1) < 0.005, (image, key, a[key], b[key])
        assert abs(b["peak_at_wire"] / a["peak_at_wire"] - 1) < 0.05


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    x=st.floats(-0.04, 0.04),
    z=st.floats(0.002, 0.05),
    plane=st.booleans(),
)
def test_transmit_path_is_the_minimum_over_the_aperture(x, z, plane):
    """The closed form is the minimum of delay·c + distance over the elements' segment (what
    pymust dasmtx samples at 4 × 32 points): ≤ every sampled element, ≥ a 20 001-point minimum
    less 1 nm."""
    probe = linear_probe("L11-5v", n_active=32, virtual_source_depth=math.inf if plane else None)
    zv = probe.virtual_source_depth
    xe = np.linspace(probe.element_x[0], probe.element_x[-1], 20001)
    delay_c = np.zeros_like(xe) if math.isinf(zv) else np.hypot(xe, zv) - zv
    sampled = delay_c + np.hypot(x - xe, z)
    path = float(transmit_distance(probe, np.array([x]), np.array([z]))[0])
    assert path <= sampled.min() + 1e-12
    assert path >= sampled.min() - 1e-9


def test_das_is_pymust_dasmtx():
    """The direct DAS against pymust's DAS matrix on the same IQ: within 1 % of the peak.

    The difference is pymust's: it takes the transmit path as a minimum over 4 × 32 sampled
    element points (73 µm apart), which overestimates the continuous minimum by up to ≈ 0.2 µm,
    a phase error of ≈ 0.006 rad at 7.6 MHz (0.15–0.4 % measured).
    """
    probe = linear_probe("L11-5v", n_active=32)
    scatterers = phantom_scatterers(
        Phantom(seed=0), box_lo=WIRE - [2e-3, 15e-3, 10e-3], box_hi=WIRE + [2e-3, 15e-3, 10e-3]
    )
    # Over the wire and 20 mm to its side (the wire outside the transmit cone).
    p = np.array([[WIRE[0], WIRE[1], 0.1], [WIRE[0], WIRE[1] - 0.02, 0.1]])
    acq = acquire(probe, scatterers, Sweep(np.arange(2.0), p, np.tile(Q_SWEEP, (2, 1))))
    grid = WorldGrid.around(WIRE, R_SWEEP, half_width=1e-3, half_depth=0.5e-3, spacing=25e-6)
    for i in range(2):
        local = (grid.points - p[i]) @ R_SWEEP
        x, z = local[:, 0].copy(), local[:, 2].copy()
        param = probe.param_copy()
        param.t0 = acq.start[i] / float(param.fs)
        matrix = pymust.dasmtx(acq.iq[i], x, z, probe.delays_tx.copy(), param)
        expected = matrix @ acq.iq[i].reshape(-1, order="F")
        got = das(probe, acq.iq[i], int(acq.start[i]), x, z)
        peak = np.abs(expected).max()
        assert peak > 0
        assert np.abs(got - expected).max() < 0.01 * peak


def test_process_pool_gives_the_same_channel_data():
    """Poses simulated on two processes are the poses simulated here, sample for sample."""
    probe = linear_probe("L11-5v", n_active=32)
    scatterers = phantom_scatterers(
        Phantom(seed=0), box_lo=WIRE - [2e-3, 15e-3, 10e-3], box_hi=WIRE + [2e-3, 15e-3, 10e-3]
    )
    y = WIRE[1] + np.array([-3e-3, -1e-3, 0.0, 2e-3])
    p = np.column_stack([np.full(4, WIRE[0]), y, np.full(4, 0.1)])
    sweep = Sweep(np.arange(4.0), p, np.tile(Q_SWEEP, (4, 1)))
    fractions: list[float] = []
    serial = acquire(probe, scatterers, sweep)
    pooled = acquire(probe, scatterers, sweep, workers=2, progress=fractions.append)
    assert np.array_equal(serial.start, pooled.start)
    assert all(np.array_equal(a, b) for a, b in zip(serial.iq, pooled.iq, strict=True))
    assert fractions == [0.25, 0.5, 0.75, 1.0]
    with pytest.raises(ValueError, match="workers must be ≥ 1, got 0"):
        acquire(probe, scatterers, sweep, workers=0)
