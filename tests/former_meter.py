"""`StratusMeter.update` as it was before its poses were stored in blocks: the reference that
the loop tests hold the block path to."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from app.stratus import StratusMeter


def former_stratus_update(
    meter: StratusMeter, into: Any, t: float, p: np.ndarray, R: np.ndarray
) -> None:
    """Update `into`'s `last`, `axial`, `elevational` and `rotation` (`_Running` statistics)
    with the tip at p [m], R at time t [s], measured as `meter` measures. `into` is the meter
    itself or a copy that keeps its own statistics."""
    along, axial_raw, elevation_raw = (meter._axes @ (p - meter.point)).tolist()
    axial = axial_raw - along * meter._line_in_axial
    elevational = elevation_raw - along * meter._line_in_elevation
    rotation = math.acos(min(1.0, max(-1.0, (float((meter.R_ideal * R).sum()) - 1.0) / 2.0)))
    into.last = (axial, elevational, rotation)
    if t < meter.start:
        return
    into.axial.add(axial)
    into.elevational.add(elevational)
    into.rotation.add(rotation)
