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

from .errors import ExerciseError
from .rotations import rotation_angle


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


class StratusMeter:
    """Accumulates sweep-quality statistics pose by pose (cheap enough for every control step).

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
        self.R_ideal = np.asarray(R_world_ideal, dtype=float)
        axial_axis = self.R_ideal[:, 2]
        elevation_axis = self.R_ideal[:, 1]
        # One product gives the offset along the line, the beam and the elevation axis; the
        # part along the line is then taken out of the other two (the line need not be ⟂).
        self._axes = np.vstack((self.direction, axial_axis, elevation_axis))
        self._line_in_axial = float(self.direction @ axial_axis)
        self._line_in_elevation = float(self.direction @ elevation_axis)
        # Buffers of `update`, made once: the offset from the line's point [m], its projection
        # on the three axes [m], and the elementwise product of R_ideal and R (`rotation_angle`).
        self._offset = np.zeros(3)
        self._projection = np.zeros(3)
        self._products = np.zeros((3, 3))
        self.frequency = frequency
        self.sound_speed = sound_speed
        self.start = start
        self.axial = _Running()
        self.elevational = _Running()
        self.rotation = _Running()
        self.last: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def update(self, t: float, p_world_probe: np.ndarray, R_world_probe: np.ndarray) -> None:
        """Add the pose at time t [s] (position [m], rotation matrix)."""
        np.subtract(p_world_probe, self.point, out=self._offset)
        np.matmul(self._axes, self._offset, out=self._projection)
        along, axial_raw, elevation_raw = self._projection.tolist()
        axial = axial_raw - along * self._line_in_axial
        elevational = elevation_raw - along * self._line_in_elevation
        rotation = rotation_angle(self.R_ideal, R_world_probe, products=self._products)
        self.last = (axial, elevational, rotation)
        if t < self.start:
            return
        self.axial.add(axial)
        self.elevational.add(elevational)
        self.rotation.add(rotation)

    def result(self) -> dict[str, Any]:
        """Statistics so far: errors in m and rad, the wavelength and the untracked coherence."""
        wavelength = self.sound_speed / self.frequency
        return {
            "poses": self.axial.n,
            "wavelength_m": wavelength,
            "axial_m": {"mean": self.axial.mean, "std": self.axial.std, "max_abs": self.axial.peak},
            "elevational_m": {
                "mean": self.elevational.mean,
                "std": self.elevational.std,
                "max_abs": self.elevational.peak,
            },
            "rotation_rad": {"mean": self.rotation.mean, "max": self.rotation.peak},
            "phase_std_rad": 4.0 * math.pi * self.axial.std / wavelength,
            "untracked_coherence": untracked_coherence(
                self.axial.std, frequency=self.frequency, sound_speed=self.sound_speed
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
