"""Channel data at the actual poses (pymust simus) and the synthetic-aperture DAS on a world grid.

1. `acquire`: for each selected pose, the world scatterers are moved into that pose's probe frame
   (x lateral, y elevation, z axial), and `pymust.simus(x, y, z, RC, delays, param)` simulates the
   RF of the active elements for the diverging-wave transmit. Passing y makes simus apply the
   element height and the elevation lens (Fresnel approximation in elevation), so a scatterer off
   the image plane echoes less, and out-of-plane motion decorrelates. Each record is demodulated
   (`pymust.rf2iq`, with the window's start time as `t0`).
2. `beamform`: the image lives on a fixed world grid (`WorldGrid`, usually in the sweep's plane).
   For each pose the grid's world points are mapped into the *tracked* probe frame and delayed and
   summed (`das`: pymust dasmtx's delays, linear interpolation and phase rotation, applied
   directly; the 1-D array cannot tell elevation, so each pixel is beamformed as its projection
   onto the tracked image plane). The complex IQ images of all poses are summed: coherent
   compounding into one synthetic aperture.

Where the time goes, and what is reused (`make bench`, stratus_reconstruction_s):
- **simus only over the echoes' time window.** simus samples the spectrum finely enough for a
  record from t = 0 to the farthest scatterer (≈ 1000 frequencies at 20–36 mm), and its cost is
  per frequency (a dozen numpy calls on small arrays each). The echoes of the scatterers of one
  pose arrive within a few µs (`echo_window`, from the geometry and simus's own two-way pulse
  length), so the spectrum is sampled with simus's `FrequencyStep` option for a period just
  longer than that window (≈ 10× fewer frequencies), and the periodic record it gives is unwrapped
  onto absolute time. The result equals the full simus record within the window to 1e-4 of its
  peak (tests/test_stratus_sa.py); outside the window there is no echo.
- **The IQ of every actual pose is simulated once** and reused for every error model and seed
  (the error is in the tracking, not in the echoes); the probe, its transmit delays and element
  positions are shared by all poses.
- **No DAS matrix per pose.** A pymust DAS matrix depends on where the grid sits in the tracked
  probe frame, so it changes with every tracked pose; building a sparse matrix to use it once cost
  ≈ 70 ms per pose (it takes the transmit path as a minimum over 4 × 32 interpolated element
  points). `das` applies the same delays directly: the transmit path of the diverging wave in
  closed form (the straight path from the virtual source inside the aperture's cone, the nearest
  edge element outside it), the receive path per element, linear interpolation, exp(jωτ). It
  matches `pymust.dasmtx`'s image to 1e-3 of the peak (tested). The element directivity is not a
  cost: dasmtx with fnumber = 0 (the whole active aperture) computes none.
- Error-free tracked poses are the actual poses: their image is beamformed once, not twice.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field

import numpy as np
import pymust

from ._threads import single_blas_thread
from .poses import PoseErrorModel, Sweep, select_by_travel, tracked_poses
from .probe import LinearProbe
from .scatterers import Scatterers

#: Time margin [s] on both sides of the geometric echo window: the pulse's and the demodulation
#: filter's tails (≈ 10 periods at 7.6 MHz).
ECHO_MARGIN_S = 1.5e-6
MAX_FREQUENCY_STEP = 2.0
#: Frequencies kept where the pulse-echo spectrum is above this [dB] (pfield's own default; simus
#: keeps −100 dB): ≈ 15 % fewer frequencies, and the echoes move by 0.3 % of their peak.
SPECTRUM_THRESHOLD_DB = -60.0
#: Poses from which `acquire(workers=None)` simulates on a process pool.
POOL_MIN_POSES = 100


class _DropFrequencyStepWarning(logging.Filter):
    """simus warns (through a malformed logging call) whenever FrequencyStep > 1: here that is
    the point, and the window it samples is checked against the full record in the tests."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.msg != "MUST:FrequencyStep"


logging.getLogger().addFilter(_DropFrequencyStepWarning())


@dataclass(frozen=True)
class WorldGrid:
    """A planar pixel grid in the world: point (i, j) = origin + v[i] · axis_v + u[j] · axis_u.

    Attributes:
        origin: Grid origin [m], world frame.
        axis_u: Unit lateral axis (world), the image's columns.
        axis_v: Unit axial (depth) axis (world), the image's rows.
        u: Lateral coordinates [m], ascending.
        v: Axial coordinates [m], ascending.
    """

    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    u: np.ndarray
    v: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.v.size), int(self.u.size))

    @property
    def points(self) -> np.ndarray:
        """World points [m], (rows · cols, 3), row-major."""
        vv, uu = np.meshgrid(self.v, self.u, indexing="ij")
        return (
            np.asarray(self.origin, float)
            + vv.reshape(-1, 1) * np.asarray(self.axis_v, float)
            + uu.reshape(-1, 1) * np.asarray(self.axis_u, float)
        )

    @classmethod
    def around(
        cls,
        centre_world: np.ndarray,
        R_world_probe: np.ndarray,
        *,
        half_width: float,
        half_depth: float,
        spacing: float,
        spacing_axial: float | None = None,
    ) -> WorldGrid:
        """A grid centred on a world point, in the plane of a probe orientation (its x and z).

        Args:
            centre_world: Grid centre [m] (e.g. the wire's crossing of the sweep plane).
            R_world_probe: Orientation whose lateral (x) and axial (z) axes span the grid.
            half_width, half_depth: Half extents [m] along the lateral and axial axes.
            spacing: Lateral pixel spacing [m]; spacing_axial: axial spacing [m] (default same).
        """
        R = np.asarray(R_world_probe, float)
        dz = spacing if spacing_axial is None else spacing_axial
        nu = int(round(half_width / spacing))
        nv = int(round(half_depth / dz))
        return cls(
            origin=np.asarray(centre_world, float),
            axis_u=R[:, 0].copy(),
            axis_v=R[:, 2].copy(),
            u=np.arange(-nu, nu + 1) * spacing,
            v=np.arange(-nv, nv + 1) * dz,
        )


@dataclass
class Acquisition:
    """IQ channel data at each selected actual pose, each over its echoes' time window.

    Attributes:
        probe: The probe.
        sweep: The selected actual poses (subsample of the recording).
        velocity: Tip velocity [m/s] at those poses, from the full recording (time sync).
        iq: Per pose, demodulated channel data (samples, elements), complex128, starting at
            sample `start[i]` of a record whose sample 0 is the transmit (t = 0).
        start: Per pose, the first sample's index (time start / fs).
        simulate_s: Wall time [s] per pose of simus + rf2iq.
    """

    probe: LinearProbe
    sweep: Sweep
    velocity: np.ndarray
    iq: list[np.ndarray]
    start: np.ndarray
    simulate_s: list[float] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.iq)


def echo_window(probe: LinearProbe, p_probe: np.ndarray, pulse_s: float) -> tuple[float, float]:
    """First and last arrival [s] of the echoes of scatterers at `p_probe` (probe frame, (n, 3)).

    The transmit wave reaches a scatterer first along its fastest element (delay + path) and last
    along its slowest; the echo returns along the nearest and the farthest element; the two-way
    pulse lasts `pulse_s`. Elevation lengthens the paths (3-D distances for the last arrival).
    """
    xe = probe.element_x
    delay = probe.delays_tx.reshape(-1)
    x, y, z = (p_probe[:, i, None] for i in range(3))
    d_plane = np.hypot(x - xe, z)  # (n, elements)
    d_3d = np.sqrt(d_plane**2 + y**2)
    c = float(probe.param.c)
    tx = delay + d_plane / c
    first = np.min(tx, axis=1) + np.min(d_plane, axis=1) / c
    last = np.max(delay + d_3d / c, axis=1) + np.max(d_3d, axis=1) / c
    return float(first.min()) - ECHO_MARGIN_S, float(last.max()) + pulse_s + ECHO_MARGIN_S


def _simus_options(frequency_step: float) -> pymust.utils.Options:
    options = pymust.utils.Options()
    options.WaitBar = False
    options.ParPool = False
    options.FrequencyStep = float(frequency_step)
    options.dBThresh = SPECTRUM_THRESHOLD_DB
    return options


def simulate_rf(
    probe: LinearProbe, scatterers: Scatterers, p_world_probe: np.ndarray, R_world_probe: np.ndarray
) -> tuple[np.ndarray, int]:
    """RF channel data at one pose over its echoes' window (pymust simus, 3-D with elevation).

    Args:
        probe: The probe (active elements, diverging-wave transmit).
        scatterers: World scatterers.
        p_world_probe: Tip position [m]; R_world_probe: orientation (columns x, y, z of the probe).

    Returns:
        (rf [samples, elements], index of its first sample at fs; sample 0 is t = 0).
    """
    R = np.asarray(R_world_probe, float)
    p_probe = (np.asarray(scatterers.p_world, float) - np.asarray(p_world_probe, float)) @ R
    front = p_probe[:, 2] > probe.pitch  # only tissue in front of the array face echoes
    p_probe = p_probe[front]
    rc = np.ascontiguousarray(scatterers.rc[front])
    if not rc.size:
        return np.zeros((1, probe.n_active)), 0
    if np.all(np.abs(p_probe[:, 1]) < 1e-9):
        # pymust drops to its 2-D model (no elevation lens, another amplitude scale) when every
        # |y| < 1 nm; a silent scatterer 1 µm off-plane keeps the 3-D model, as for other poses.
        p_probe = np.vstack([p_probe, [p_probe[0, 0], 1e-6, p_probe[0, 2]]])
        rc = np.append(rc, 0.0)
    x, y, z = (np.ascontiguousarray(p_probe[:, i]) for i in range(3))
    t_first, t_last = echo_window(probe, p_probe, probe.pulse_duration)
    return windowed_simus(probe, x, y, z, rc, t_first, t_last)


def windowed_simus(
    probe: LinearProbe,
    x: np.ndarray,
    y: np.ndarray | None,
    z: np.ndarray,
    rc: np.ndarray,
    t_first: float,
    t_last: float,
) -> tuple[np.ndarray, int]:
    """pymust simus's RF over [t_first, t_last] [s] only, from a coarser frequency sampling.

    simus samples the spectrum for a record from 0 to twice the farthest echo. A coarser step
    (simus's `FrequencyStep`, at most MAX_FREQUENCY_STEP) makes the record periodic with a
    shorter period; while the period covers the window, unwrapping it onto absolute time gives
    the same samples. Measured against the full record (tests/test_stratus_sa.py): 1e-5 of the
    peak in pymust's 2-D model (y None). In 3-D, pymust re-evaluates its elevation-lens beam
    (MGBM) every 1/20 of the frequency samples, so a coarser step samples that term more coarsely:
    ≤ 3.5 % of the peak at step 2, and the wire's widths move < 0.2 %.

    Args:
        probe: The probe.
        x, y, z: Scatterers in the probe frame [m] (y None: pymust's 2-D model).
        rc: Reflection coefficients.
        t_first, t_last: The echoes' window [s] (`echo_window`).

    Returns:
        (rf [samples, elements], index of its first sample at fs; sample 0 is t = 0).
    """
    param = probe.param_copy()
    fc, fs, c = float(param.fc), float(param.fs), float(param.c)
    ratio = int(round(fs / fc))
    # simus's own frequency step: a record to the farthest echo, twice over (its time aliasing).
    max_d = float(np.sqrt(np.max((x[:, None] - probe.element_x) ** 2 + z[:, None] ** 2)))
    max_d += probe.pulse_duration * c
    df_full = 1 / 2 / (2 * max_d / c + float(np.max(probe.delays_tx)))
    # K periods of fc in the record: the period K / fc must cover the echo window; fs = ratio·fc
    # makes the record exactly ratio·K samples (the 1e-12 keeps simus's ceil(fc / df) at K).
    periods = int(np.ceil((t_last - t_first) * fc)) + 1
    step = min(MAX_FREQUENCY_STEP, max(1.0, fc / periods * (1 + 1e-12) / df_full))
    scatterers = (x, z) if y is None else (x, y, z)
    with single_blas_thread():
        _, spectrum = pymust.simus(
            *scatterers, rc, probe.delays_tx.copy(), param, _simus_options(step)
        )
    n_freq = spectrum.shape[0]  # 2K + 1 frequencies from 0 to 2 fc
    n_record = int(np.ceil(fs / 2 / fc * (n_freq - 1)))
    if step == 1.0 or n_record != ratio * (n_freq - 1) // 2:
        # The window is as long as simus's own record (or fs / fc is not an integer): the
        # first half of the period is the record simus itself returns.
        rf = np.fft.irfft(np.conj(spectrum), n_record, axis=0)[: (n_record + 1) // 2]
        return np.asarray(rf, dtype=float), 0
    # pymust scales the spectrum by its frequency step (its integration step, df): undo the ratio.
    n_freq_full = 2 * int(np.ceil(fc / df_full)) + 1
    scale = (n_freq - 1) / (n_freq_full - 1)
    period = np.fft.irfft(np.conj(spectrum), n_record, axis=0) * scale
    first = max(0, int(np.floor(t_first * fs)))
    last = min(first + n_record, int(np.ceil(t_last * fs)) + 1)
    # The record is periodic in n_record samples: sample i of absolute time is period[i mod n].
    rf = period[np.arange(first, last) % n_record]
    return np.asarray(rf, dtype=float), first


def _acquire_pose(
    probe: LinearProbe, scatterers: Scatterers, p_world_probe: np.ndarray, R_world_probe: np.ndarray
) -> tuple[np.ndarray, int, float]:
    """(IQ over the echo window, its first sample, wall time [s]) at one pose."""
    t0 = time.perf_counter()
    rf, first = simulate_rf(probe, scatterers, p_world_probe, R_world_probe)
    param = probe.param_copy()
    param.t0 = first / float(param.fs)  # rf2iq demodulates with the samples' absolute times
    iq = pymust.rf2iq(rf, param)
    return iq, first, time.perf_counter() - t0


def acquire(
    probe: LinearProbe,
    scatterers: Scatterers,
    sweep: Sweep,
    *,
    velocity: np.ndarray | None = None,
    workers: int | None = 1,
    progress: Callable[[float], None] | None = None,
) -> Acquisition:
    """Simulate the RF at every pose of `sweep` and demodulate it to IQ.

    Args:
        probe: The probe.
        scatterers: Tissue-fixed world scatterers.
        sweep: The actual poses to simulate (already selected every Δs; see `select_by_travel`).
        velocity: Tip velocities [m/s] (n, 3) at those poses (default: from `sweep` itself).
        workers: Processes simulating poses in parallel (1: this process; None: every CPU from
            POOL_MIN_POSES poses on, else 1). The pool forks when this process has no other
            thread, and spawns otherwise (each spawned process imports pymust first, ≈ 2 s).
        progress: Called with the fraction of poses done (0..1) after each pose.
    """
    n = len(sweep)
    if workers is None:
        workers = (os.cpu_count() or 1) if n >= POOL_MIN_POSES else 1
    if workers < 1:
        raise ValueError(f"workers must be ≥ 1, got {workers}")
    R = sweep.R_world_probe
    results: list[tuple[np.ndarray, int, float] | None] = [None] * n
    if workers == 1 or n < 2:
        for i in range(n):
            results[i] = _acquire_pose(probe, scatterers, sweep.p_world_probe[i], R[i])
            if progress is not None:
                progress((i + 1) / n)
    else:
        # fork shares the imported pymust (a spawned process takes ≈ 2 s to import it), but
        # forking a process with other threads (a server) can copy a held lock: spawn then.
        one_thread = (
            threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods()
        )
        context = multiprocessing.get_context("fork" if one_thread else "spawn")
        with ProcessPoolExecutor(max_workers=min(workers, n), mp_context=context) as pool:
            futures = {
                pool.submit(_acquire_pose, probe, scatterers, sweep.p_world_probe[i], R[i]): i
                for i in range(n)
            }
            for done, future in enumerate(as_completed(futures)):
                results[futures[future]] = future.result()
                if progress is not None:
                    progress((done + 1) / n)
    iq = [r[0] for r in results if r is not None]
    start = np.array([r[1] for r in results if r is not None], dtype=int)
    seconds = [r[2] for r in results if r is not None]
    v = sweep.velocity if velocity is None else np.asarray(velocity, float)
    return Acquisition(probe=probe, sweep=sweep, velocity=v, iq=iq, start=start, simulate_s=seconds)


def transmit_distance(probe: LinearProbe, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Transmit path [m] (delay · c + distance) of the probe's wave to points (x, z) [m].

    pymust dasmtx takes it as the minimum over the transmitting elements (4 × interpolated) of
    delay · c + distance. For a diverging wave from a virtual source at depth zv behind the array,
    that minimum is the straight path from the source inside the cone through the aperture's edge
    elements, and the path through the nearer edge element outside it (a plane wave: zv = ∞).
    """
    edge = float(probe.element_x[-1])
    zv = probe.virtual_source_depth
    ax = np.abs(x)
    if np.isinf(zv):
        return np.where(ax <= edge, z, np.hypot(ax - edge, z))
    inside = ax * zv <= edge * (z + zv)
    via_edge = np.hypot(edge, zv) - zv + np.hypot(ax - edge, z)
    return np.where(inside, np.hypot(x, z + zv) - zv, via_edge)


def das(probe: LinearProbe, iq: np.ndarray, start: int, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Delay-and-sum of one pose's IQ at probe-frame points (x, z) [m]: complex values (points,).

    The delays, the linear interpolation between samples and the phase rotation exp(jωc τ) are
    pymust dasmtx's (fnumber = 0: the whole active aperture); samples outside the record add 0.
    Single precision: a path of 50 mm is then known to 4 nm, a phase error of 1e-4 rad.
    """
    c, fs, fc = float(probe.param.c), float(probe.param.fs), float(probe.param.fc)
    n, elements = iq.shape
    xf, zf = x.astype(np.float32), z.astype(np.float32)
    d_tx = transmit_distance(probe, x, z).astype(np.float32)
    dx = xf[:, None] - probe.element_x.astype(np.float32)
    path = np.sqrt(dx * dx + (zf * zf)[:, None]) + d_tx[:, None]  # (points, elements) [m]
    index = path * np.float32(fs / c) - np.float32(start)
    valid = (index >= 0) & (index <= n - 2)
    index[~valid] = 0
    i0 = index.astype(np.intp)
    w = (index - i0).astype(np.float32)
    i0 += np.arange(elements) * n  # column-major: element e's samples start at e·n
    iq_flat = iq.astype(np.complex64).ravel(order="F")
    value = iq_flat[i0] * (1 - w) + iq_flat[i0 + 1] * w
    phase = path * np.float32(2 * np.pi * fc / c)
    value *= np.cos(phase) + 1j * np.sin(phase)
    value[~valid] = 0
    return value.sum(axis=1, dtype=np.complex128)


def _beamform(
    acq: Acquisition,
    grid: WorldGrid,
    p_world_tracked: np.ndarray,
    R_world_tracked: np.ndarray,
    index: np.ndarray,
    keep: int,
    progress: Callable[[float], None] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """(coherent sum over `index`, pose `keep`'s own image), flat over the grid's points."""
    points = grid.points
    image = np.zeros(points.shape[0], dtype=complex)
    kept = np.zeros_like(image)
    for count, i in enumerate(index):
        local = (points - p_world_tracked[i]) @ R_world_tracked[i]  # grid in the tracked frame
        values = das(acq.probe, acq.iq[i], int(acq.start[i]), local[:, 0], local[:, 2])
        image += values
        if i == keep:
            kept = values
        if progress is not None:
            progress((count + 1) / len(index))
    return image, kept


def beamform(
    acq: Acquisition,
    grid: WorldGrid,
    p_world_tracked: np.ndarray,
    R_world_tracked: np.ndarray,
    *,
    poses: np.ndarray | None = None,
) -> np.ndarray:
    """Coherent DAS sum over poses: complex image (rows, cols) on `grid`.

    Args:
        acq: The channel data.
        grid: The world grid.
        p_world_tracked: Tracked positions [m] (n, 3); R_world_tracked: (n, 3, 3).
        poses: Indices of the poses to sum (default all).
    """
    index = np.arange(len(acq)) if poses is None else np.asarray(poses)
    image, _ = _beamform(acq, grid, p_world_tracked, R_world_tracked, index, -1, None)
    return image.reshape(grid.shape)


@dataclass
class Reconstruction:
    """Images of one sweep: complex IQ on the world grid.

    Attributes:
        grid: The world grid.
        single: One pose (the one nearest the sweep's middle), beamformed at its tracked pose.
        synthetic: All poses, tracked poses, coherent sum.
        reference: All poses at their actual poses (the error-free synthetic aperture).
        single_reference: The single pose at its actual pose.
        single_index: Index of the single pose.
        beamform_s: Wall time [s] of the tracked synthetic-aperture beamforming.
    """

    grid: WorldGrid
    single: np.ndarray
    synthetic: np.ndarray
    reference: np.ndarray
    single_reference: np.ndarray
    single_index: int
    beamform_s: float
    pose_count: int = 0


def reconstruct(
    acq: Acquisition,
    grid: WorldGrid,
    errors: PoseErrorModel | None = None,
    *,
    single_index: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> Reconstruction:
    """Single-pose, tracked synthetic-aperture and error-free images of an acquisition.

    Args:
        acq: The channel data at the actual poses.
        grid: World grid of the image.
        errors: Unknown pose errors of the tracking (None: none).
        single_index: Pose of the single-pose image (default: the middle one).
        progress: Called with the fraction of the tracked poses summed (0..1).
    """
    model = PoseErrorModel() if errors is None else errors
    n = len(acq)
    k = n // 2 if single_index is None else int(single_index)
    every = np.arange(n)
    p_true = np.asarray(acq.sweep.p_world_probe, float)
    R_true = acq.sweep.R_world_probe
    p_trk, R_trk = tracked_poses(acq.sweep, model, velocity=acq.velocity)
    t0 = time.perf_counter()
    synthetic, single = _beamform(acq, grid, p_trk, R_trk, every, k, progress)
    seconds = time.perf_counter() - t0
    if np.array_equal(p_trk, p_true) and np.array_equal(R_trk, R_true):
        reference, single_reference = synthetic, single  # no unknown error: the same image
    else:
        reference, single_reference = _beamform(acq, grid, p_true, R_true, every, k, None)
    shape = grid.shape
    return Reconstruction(
        grid,
        single.reshape(shape),
        synthetic.reshape(shape),
        reference.reshape(shape),
        single_reference.reshape(shape),
        k,
        seconds,
        n,
    )


def acquire_sweep(
    probe: LinearProbe,
    scatterers: Scatterers,
    recording: Sweep,
    *,
    spacing: float | None = None,
    workers: int | None = 1,
) -> Acquisition:
    """Select poses every `spacing` [m] of travel (default: one element pitch) and acquire them.

    The velocities for the time-sync error come from the full recording (finer in time than the
    selected poses).
    """
    index = select_by_travel(recording, probe.pitch if spacing is None else spacing)
    return acquire(
        probe,
        scatterers,
        recording.take(index),
        velocity=recording.velocity[index],
        workers=workers,
    )
