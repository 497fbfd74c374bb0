"""STRATUS sweep quality: pose errors against the ideal lateral line, and the untracked coherence.

`untracked_coherence` is what the coherence of the synthetic aperture *would* be if the beamformer
did not know the sweep's axial deviation from the ideal line. STRATUS beamforms with the tracked
pose, which compensates a known deviation, so this is not the image's quality (issue 11 measured
3e-5 on a sweep whose tracked reconstruction is as sharp as the ideal one): it is how much
tracking the sweep needs. The image actually reconstructed, and its quality, is `app.stratus_sa`.

Synthetic tracked aperture ultrasound (Zhang et al., J. Med. Imaging 2016) sums the echoes of
every pose of a lateral sweep; a pose error δ along the line of sight (the beam, axial) shifts the
two-way phase by φ = 4πδ/λ, λ = c/f. With random errors of standard deviation σ_φ across poses
the coherent sum falls to about exp(−σ_φ²/2) of the ideal. Elevational errors and rotations are
reported beside it (they blur the aperture in other ways).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from .errors import ExerciseError


@dataclass(slots=True)
class _Running:
    """Welford running mean and variance, plus the largest magnitude."""

    n: int = 0
    mean: float = 0.0
    m2: float = 0.0
    peak: float = 0.0

    def add(self, x: float) -> None:
        self.n += 1
        delta = x - self.mean
        self.mean += delta / self.n
        self.m2 += delta * (x - self.mean)
        self.peak = max(self.peak, abs(x))

    @property
    def std(self) -> float:
        return math.sqrt(self.m2 / self.n) if self.n else 0.0


def untracked_coherence(
    axial_std: float, *, frequency: float = 5e6, sound_speed: float = 1540.0
) -> float:
    """Coherence exp(−σ_φ²/2), σ_φ = 4π σ_axial / λ, of echoes with an *unknown* axial error of
    standard deviation σ_axial [m] (the monostatic phase model; see the module docstring)."""
    wavelength = sound_speed / frequency
    sigma_phi = 4.0 * math.pi * axial_std / wavelength
    return math.exp(-0.5 * sigma_phi * sigma_phi)


#: Poses a meter keeps before folding them into its statistics (also folded at every read).
_SAMPLES = 512


@njit(cache=True)
def _store(
    times: np.ndarray,
    positions: np.ndarray,
    rotations: np.ndarray,
    i: int,
    t: float,
    p: np.ndarray,
    R: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Pose i of the pending ones: times[i] = t [s], positions[i] = p [m], rotations[i] = R
    (one call for what were three numpy assignments)."""
    times[i] = t
    for a in range(3):
        positions[i, a] = p[a]
        for b in range(3):
            rotations[i, a, b] = R[a, b]


@njit(cache=True)
def _fold(
    times: np.ndarray,
    projections: np.ndarray,
    rotations: np.ndarray,
    R_ideal: np.ndarray,
    line_in_axial: float,
    line_in_elevation: float,
    start: float,
    state: np.ndarray,
    last: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Fold poses into the running statistics, in place, pose by pose (`_Running.add`'s order).

    times (N,) [s]; projections (N, 3) [m]: each pose's offset on the line, the beam and the
    elevation axis; rotations (N, 3, 3); state (3, 4): per statistic (axial, elevational,
    rotation) n, mean, m2, peak; last (3,): the latest pose's three errors. The trace is numpy's
    sum of the 3×3 elementwise product (eight partial sums, then the ninth term), so the angles
    are `rotation_angle`'s to the bit.
    """
    for k in range(times.shape[0]):
        along = projections[k, 0]
        values = (
            projections[k, 1] - along * line_in_axial,
            projections[k, 2] - along * line_in_elevation,
            0.0,
        )
        R = rotations[k]
        p0 = R_ideal[0, 0] * R[0, 0]
        p1 = R_ideal[0, 1] * R[0, 1]
        p2 = R_ideal[0, 2] * R[0, 2]
        p3 = R_ideal[1, 0] * R[1, 0]
        p4 = R_ideal[1, 1] * R[1, 1]
        p5 = R_ideal[1, 2] * R[1, 2]
        p6 = R_ideal[2, 0] * R[2, 0]
        p7 = R_ideal[2, 1] * R[2, 1]
        p8 = R_ideal[2, 2] * R[2, 2]
        trace = ((p0 + p1) + (p2 + p3)) + ((p4 + p5) + (p6 + p7))
        trace += p8
        cos = (trace - 1.0) / 2.0
        rotation = math.acos(min(1.0, max(-1.0, cos)))
        values = (values[0], values[1], rotation)
        for i in range(3):
            last[i] = values[i]
        if times[k] < start:
            continue
        for i in range(3):
            x = values[i]
            n = state[i, 0] + 1.0
            state[i, 0] = n
            delta = x - state[i, 1]
            state[i, 1] += delta / n
            state[i, 2] += delta * (x - state[i, 1])
            state[i, 3] = max(state[i, 3], abs(x))


class StratusMeter:
    """Accumulates sweep-quality statistics pose by pose (cheap enough for every control step).

    `update` only stores the pose (a copy of t, p and R); the statistics are folded in lazily,
    a block of poses at a time (`_fold`, compiled), when the store is full or anything is read
    (`result`, `last`, `axial`, `elevational`, `rotation`), so every read is current.

    Args:
        point: A point of the ideal lateral line [m], world frame.
        direction: The line's direction (the array axis), normalised.
        R_world_ideal: The ideal probe orientation (columns: lateral, elevation, axial).
        frequency: Probe centre frequency [Hz] (default 5 MHz).
        sound_speed: Speed of sound [m/s] (default 1540).
        start: Poses before this time [s] are not counted (approach, first contact).
    """

    def __init__(
        self,
        *,
        point: np.ndarray,
        direction: np.ndarray,
        R_world_ideal: np.ndarray,
        frequency: float = 5e6,
        sound_speed: float = 1540.0,
        start: float = 0.0,
    ) -> None:
        self.point = np.asarray(point, dtype=float)
        d = np.asarray(direction, dtype=float)
        self.direction = d / np.linalg.norm(d)
        self.R_ideal = np.ascontiguousarray(R_world_ideal, dtype=float)
        axial_axis = self.R_ideal[:, 2]
        elevation_axis = self.R_ideal[:, 1]
        # One product gives the offset along the line, the beam and the elevation axis; the
        # part along the line is then taken out of the other two (the line need not be ⟂).
        self._axes = np.vstack((self.direction, axial_axis, elevation_axis))
        self._line_in_axial = float(self.direction @ axial_axis)
        self._line_in_elevation = float(self.direction @ elevation_axis)
        self.frequency = frequency
        self.sound_speed = sound_speed
        self.start = start
        self._axial = _Running()
        self._elevational = _Running()
        self._rotation = _Running()
        self._last: tuple[float, float, float] = (0.0, 0.0, 0.0)
        # The poses not folded in yet: times [s], tip positions [m], rotations.
        self._times = np.empty(_SAMPLES)
        self._positions = np.empty((_SAMPLES, 3))
        self._rotations = np.empty((_SAMPLES, 3, 3))
        self._pending = 0
        self._state = np.zeros((3, 4))
        self._last_array = np.zeros(3)
        # Compiled (or loaded from numba's cache) now, not in a control cycle.
        _store(self._times, self._positions, self._rotations, 0, 0.0, np.zeros(3), np.eye(3))
        _fold(
            self._times[:0],
            self._positions[:0],
            self._rotations[:0],
            self.R_ideal,
            0.0,
            0.0,
            0.0,
            self._state,
            self._last_array,
        )

    def update(self, t: float, p_world_probe: np.ndarray, R_world_probe: np.ndarray) -> None:
        """Add the pose at time t [s] (position [m], rotation matrix)."""
        i = self._pending
        p = np.asarray(p_world_probe, dtype=float)
        R = np.asarray(R_world_probe, dtype=float)
        if p.shape != (3,) or R.shape != (3, 3):  # the kernel copies 3 and 9 numbers blindly
            raise ValueError(
                f"StratusMeter.update: a pose is a position (3,) and a rotation (3, 3), "
                f"got shapes {p.shape} and {R.shape}"
            )
        _store(self._times, self._positions, self._rotations, i, float(t), p, R)
        self._pending = i + 1
        if i + 1 == _SAMPLES:
            self._fold_pending()

    def _fold_pending(self) -> None:
        """Fold the stored poses into the statistics (nothing when none are pending)."""
        n = self._pending
        if n == 0:
            return
        self._pending = 0
        offsets = self._positions[:n] - self.point
        # A stack of (3, 3) @ (3, 1) products: the same BLAS call, hence the same bits, as
        # `_axes @ offset` pose by pose (one (N, 3) @ (3, 3) product rounds differently).
        projections = np.matmul(self._axes[None], offsets[:, :, None])[:, :, 0]
        runnings = (self._axial, self._elevational, self._rotation)
        state = self._state
        for i, running in enumerate(runnings):
            state[i] = (running.n, running.mean, running.m2, running.peak)
        _fold(
            self._times[:n],
            projections,
            self._rotations[:n],
            self.R_ideal,
            self._line_in_axial,
            self._line_in_elevation,
            float(self.start),
            state,
            self._last_array,
        )
        for running, (count, mean, m2, peak) in zip(runnings, state.tolist(), strict=True):
            running.n, running.mean, running.m2, running.peak = int(count), mean, m2, peak
        axial, elevational, rotation = self._last_array.tolist()
        self._last = (axial, elevational, rotation)

    @property
    def last(self) -> tuple[float, float, float]:
        """The latest pose's axial [m], elevational [m] and rotation [rad] errors."""
        self._fold_pending()
        return self._last

    @last.setter
    def last(self, value: tuple[float, float, float]) -> None:
        self._fold_pending()
        self._last = value

    @property
    def axial(self) -> _Running:
        """Running statistics of the axial error [m] (current: pending poses folded in)."""
        self._fold_pending()
        return self._axial

    @property
    def elevational(self) -> _Running:
        """Running statistics of the elevational error [m] (current)."""
        self._fold_pending()
        return self._elevational

    @property
    def rotation(self) -> _Running:
        """Running statistics of the rotation error [rad] (current)."""
        self._fold_pending()
        return self._rotation

    def result(self) -> dict[str, Any]:
        """Statistics so far: errors in m and rad, the wavelength and the untracked coherence."""
        self._fold_pending()
        axial, elevational, rotation = self._axial, self._elevational, self._rotation
        wavelength = self.sound_speed / self.frequency
        return {
            "poses": axial.n,
            "wavelength_m": wavelength,
            "axial_m": {"mean": axial.mean, "std": axial.std, "max_abs": axial.peak},
            "elevational_m": {
                "mean": elevational.mean,
                "std": elevational.std,
                "max_abs": elevational.peak,
            },
            "rotation_rad": {"mean": rotation.mean, "max": rotation.peak},
            "phase_std_rad": 4.0 * math.pi * axial.std / wavelength,
            "untracked_coherence": untracked_coherence(
                axial.std, frequency=self.frequency, sound_speed=self.sound_speed
            ),
        }


def meter_from_spec(spec: dict[str, Any], R_world_ideal: np.ndarray, source: str) -> StratusMeter:
    """A StratusMeter from an exercise's `[stratus]` table (point, direction, frequency, …)."""
    allowed = {"point", "direction", "frequency", "sound_speed", "start"}
    for key in spec:
        if key not in allowed:
            raise ExerciseError(
                f"{source}: stratus.{key}: unknown key; valid keys: {sorted(allowed)}"
            )
    vectors = {}
    for key in ("point", "direction"):
        value = spec.get(key)
        array = np.asarray(value, dtype=float) if isinstance(value, list) else None
        if array is None or array.shape != (3,) or not np.all(np.isfinite(array)):
            raise ExerciseError(
                f"{source}: stratus.{key}: expected 3 finite numbers, got {value!r}"
            )
        vectors[key] = array
    if np.linalg.norm(vectors["direction"]) < 1e-9:
        raise ExerciseError(f"{source}: stratus.direction: must not be zero")
    numbers: dict[str, float] = {}
    for key, default in (("frequency", 5e6), ("sound_speed", 1540.0), ("start", 0.0)):
        value = spec.get(key, default)
        ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        if not ok or value < 0 or (key != "start" and value == 0):
            raise ExerciseError(
                f"{source}: stratus.{key}: must be a finite number > 0, got {value!r}"
            )
        numbers[key] = float(value)
    return StratusMeter(
        point=vectors["point"],
        direction=vectors["direction"],
        R_world_ideal=R_world_ideal,
        frequency=numbers["frequency"],
        sound_speed=numbers["sound_speed"],
        start=numbers["start"],
    )
