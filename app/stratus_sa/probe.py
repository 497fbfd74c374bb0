"""The linear probe of the synthetic-aperture simulation: a named pymust probe and its aperture.

Default: the Verasonics L11-5v from `pymust.getparam` (Garcia's MUST, after Verasonics'
computeTrans): 128 elements at 0.300 mm pitch (0.270 mm wide, 0.030 mm kerf), centre frequency
7.6 MHz, 77 % fractional −6 dB bandwidth, elevation height 5 mm with a lens focused at 18 mm.
λ = c / fc = 0.203 mm at c = 1540 m/s.

Each pose fires one diverging wave from an *active sub-aperture* of `n_active` neighbouring
elements (default 32: 9.6 mm) and receives on the same elements. The wave's virtual source sits
`virtual_source_depth` behind the array centre (default half the aperture: a ±45° wave), so the
wire is insonified from every pose of the sweep, not only from those whose footprint covers it
(a 0° plane wave, `virtual_source_depth=inf`, lights only |lateral offset| < aperture / 2).
Elements outside the sub-aperture neither transmit nor receive, so they are left out of the
simulation: a pymust probe with `n_active` elements of the real pitch, width, height, lens and
spectrum. The sub-aperture is what makes
STRATUS pay off at the wire's 20 mm depth: with it the physical aperture (F# = 20 / 9.6 ≈ 2.1),
not the element directivity, sets the lateral resolution, and the sweep widens that aperture.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass, field

import numpy as np
import pymust

SOUND_SPEED = 1540.0  # [m/s], soft tissue and the gel phantom


@dataclass
class LinearProbe:
    """A pymust linear probe and its plane-wave transmit.

    Attributes:
        name: pymust probe name (`pymust.getparam`).
        n_active: Active elements per pose (centred on the probe tip).
        param: pymust parameters (fc [Hz], pitch [m], width [m], height [m], focus [m],
            bandwidth [%], fs [Hz], c [m/s], attenuation [dB/cm/MHz]) for the active elements.
        delays_tx: Transmit delays [s], (1, n_active): a diverging wave (zeros: a plane wave).
        virtual_source_depth: Depth [m] of the virtual source behind the array (inf: plane).
    """

    name: str
    n_active: int
    param: pymust.utils.Param
    delays_tx: np.ndarray = field(repr=False)

    @property
    def fc(self) -> float:
        """Centre frequency [Hz]."""
        return float(self.param.fc)

    @property
    def pitch(self) -> float:
        """Element pitch [m]."""
        return float(self.param.pitch)

    @property
    def wavelength(self) -> float:
        """λ = c / fc [m]."""
        return float(self.param.c) / self.fc

    @functools.cached_property
    def pulse_duration(self) -> float:
        """Length [s] of the two-way (pulse-echo) pulse, `pymust.getpulse(param, 2)`: the same for
        every pose, so it is computed once."""
        _, t = pymust.getpulse(self.param_copy(), 2)
        return float(t[-1])

    @property
    def element_x(self) -> np.ndarray:
        """Lateral positions [m] of the active elements' centres (probe frame, z = 0)."""
        return (np.arange(self.n_active) - (self.n_active - 1) / 2) * self.pitch

    @property
    def aperture(self) -> float:
        """Active aperture n_active · pitch [m]."""
        return self.n_active * self.pitch

    def param_copy(self) -> pymust.utils.Param:
        """A private copy of `param` (pymust functions add fields to the one they are given)."""
        return copy.deepcopy(self.param)

    def describe(self) -> dict[str, float | int | str]:
        """The probe's parameters, JSON-able, SI units."""
        p = self.param
        return {
            "name": self.name,
            "elements_total": int(self.n_total),
            "elements_active": self.n_active,
            "fc_hz": float(p.fc),
            "pitch_m": float(p.pitch),
            "element_width_m": float(p.width),
            "kerf_m": float(p.kerf),
            "bandwidth_percent": float(p.bandwidth),
            "elevation_height_m": float(p.height),
            "elevation_focus_m": float(p.focus),
            "fs_hz": float(p.fs),
            "sound_speed_m_s": float(p.c),
            "attenuation_db_cm_mhz": float(p.attenuation),
            "wavelength_m": self.wavelength,
            "aperture_m": self.aperture,
            "virtual_source_depth_m": self.virtual_source_depth,
        }

    n_total: int = 0
    virtual_source_depth: float = float("inf")


def linear_probe(
    name: str = "L11-5v",
    *,
    n_active: int = 32,
    sampling_factor: float = 4.0,
    attenuation_db_cm_mhz: float = 0.0,
    sound_speed: float = SOUND_SPEED,
    virtual_source_depth: float | None = None,
) -> LinearProbe:
    """A named pymust linear probe with an active sub-aperture.

    Args:
        name: A linear probe known to `pymust.getparam` with elevation data (L11-5v, L12-3v).
        n_active: Active elements per pose, 1..the probe's element count.
        sampling_factor: RF sampling rate fs = sampling_factor · fc (pymust needs ≥ 4).
        attenuation_db_cm_mhz: Tissue attenuation in simus [dB/cm/MHz]. Default 0: with it the
            echo's centre frequency falls with depth (≈ −1.4 MHz at 20 mm for 0.5 dB/cm/MHz), so
            the phase model's λ would no longer be c / fc.
        sound_speed: c [m/s].
        virtual_source_depth: Virtual source of the diverging transmit [m] behind the array;
            None: half the active aperture (±45°); inf: a 0° plane wave.
    """
    param = pymust.getparam(name)
    if not np.isinf(param.radius):
        raise ValueError(f"{name} is not a linear array (radius {param.radius} m)")
    if not all(k in param for k in ("height", "focus", "width", "bandwidth")):
        raise ValueError(f"{name}: pymust gives no elevation height/focus or bandwidth")
    n_total = int(param.Nelements)
    if not 1 <= n_active <= n_total:
        raise ValueError(f"n_active must be in 1..{n_total}, got {n_active}")
    if sampling_factor < 4.0:
        raise ValueError(f"sampling_factor must be ≥ 4 (pymust), got {sampling_factor}")
    param.Nelements = int(n_active)
    param.fs = sampling_factor * param.fc
    param.c = float(sound_speed)
    param.attenuation = float(attenuation_db_cm_mhz)
    param.fnumber = 0.0  # full active aperture on receive: the sweep, not a mask, sets it
    zv = n_active * param.pitch / 2 if virtual_source_depth is None else virtual_source_depth
    if not zv > 0:
        raise ValueError(f"virtual_source_depth must be > 0 m, got {zv}")
    xe = (np.arange(n_active) - (n_active - 1) / 2) * param.pitch
    # Arrival times of a spherical wave from (0, −zv) at the elements: its Huygens envelope.
    delays = np.zeros(n_active) if np.isinf(zv) else (np.hypot(xe, zv) - zv) / param.c
    return LinearProbe(
        name=name,
        n_active=int(n_active),
        param=param,
        delays_tx=delays.reshape(1, -1),
        n_total=n_total,
        virtual_source_depth=float(zv),
    )
