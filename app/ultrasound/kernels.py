"""Pulse and beam kernels of a linear probe, sampled on the image grid.

The transmitted RF pulse is p(t) = g(t) cos(2π f0 t), g a Gaussian whose full width at half
maximum is `cycles` periods. In depth (two-way, z = c t / 2) the echo line of a reflectivity r(z)
is RF(z) = (r ⊛ p)(z) with p(z) = g(z) cos(2 k z), k = 2π / λ. Its analytic signal obeys the exact
identity r ⊛ (g e^{i2kz}) = e^{i2kz} · ((r e^{−i2kz}) ⊛ g): the envelope |hilbert(RF)| equals
the magnitude of the demodulated reflectivity convolved with the real envelope g (while g's
spectrum, shifted by f0, has no negative frequencies: 5 σ away for 2 cycles). So the B-mode path
convolves complex (IQ) scatterers with g and takes |·|, on a grid that needs to resolve only the
envelope, not the carrier (RF at 5 MHz would need ~4× finer depth sampling than the display).
`rf_line_envelope` and `baseband_line_envelope` are both paths on one line, for the tests.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import hilbert

_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


def pulse_sigma(*, frequency: float, sound_speed: float, cycles: float) -> float:
    """Standard deviation in depth [m] of the two-way pulse envelope g.

    Args:
        frequency: Centre frequency f0 in [Hz].
        sound_speed: Speed of sound c in [m/s].
        cycles: Pulse length, full width at half maximum of the envelope, in periods.
    """
    sigma_t = cycles / frequency / _FWHM_PER_SIGMA  # [s]
    return sound_speed * sigma_t / 2.0


def beam_sigma(*, frequency: float, sound_speed: float, f_number: float) -> float:
    """Standard deviation [m] of the lateral beam profile: FWHM = λ · F#.

    With dynamic receive focusing at a constant F# the lateral resolution does not depend on
    depth, so one kernel serves the whole image.
    """
    return sound_speed / frequency * f_number / _FWHM_PER_SIGMA


def gaussian_taps(*, sigma: float, spacing: float) -> np.ndarray:
    """Gaussian of standard deviation sigma [m] sampled every spacing [m] out to ±3σ.

    Normalised to unit energy (Σ w² = 1), so white scatterers of unit power stay of unit power.
    """
    half = max(1, math.ceil(3.0 * sigma / spacing))
    u = np.arange(-half, half + 1) * spacing
    w = np.exp(-0.5 * (u / sigma) ** 2)
    return (w / np.sqrt(np.sum(w**2))).astype(np.float32)


def rf_line_envelope(
    reflectivity: np.ndarray, *, dz: float, frequency: float, sound_speed: float, cycles: float
) -> np.ndarray:
    """Envelope of one RF line: convolve reflectivity with the RF pulse, then |hilbert|.

    Args:
        reflectivity: Real reflectivity sampled every dz [m] in depth (fine enough for the RF).
    """
    sigma = pulse_sigma(frequency=frequency, sound_speed=sound_speed, cycles=cycles)
    k = 2.0 * math.pi * frequency / sound_speed
    z = np.arange(-math.ceil(4 * sigma / dz), math.ceil(4 * sigma / dz) + 1) * dz
    pulse = np.exp(-0.5 * (z / sigma) ** 2) * np.cos(2.0 * k * z)
    rf = np.convolve(reflectivity, pulse, mode="same")
    return np.asarray(np.abs(hilbert(rf)))


def baseband_line_envelope(
    reflectivity: np.ndarray, *, dz: float, frequency: float, sound_speed: float, cycles: float
) -> np.ndarray:
    """The same envelope by the IQ path: demodulate, convolve with the real envelope g, |·|."""
    sigma = pulse_sigma(frequency=frequency, sound_speed=sound_speed, cycles=cycles)
    k = 2.0 * math.pi * frequency / sound_speed
    z = np.arange(-math.ceil(4 * sigma / dz), math.ceil(4 * sigma / dz) + 1) * dz
    g = np.exp(-0.5 * (z / sigma) ** 2)
    depth = np.arange(reflectivity.size) * dz
    iq = reflectivity * np.exp(-2j * k * depth)
    return np.asarray(np.abs(np.convolve(iq, g, mode="same")))
