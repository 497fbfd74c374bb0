"""Force-regulated scanning: an admittance law on the skin normal, with a hard force cap.

The probe slides over the skin where the operator takes it; along the skin normal the operator
has no say. A `SurfaceFixture` holds the tip at a commanded indentation, and this law moves that
indentation with the measured contact force F (MuJoCo contact forces on the footprint):

    d(depth)/dt = K_f · (F_target − F)          (admittance, K_f in m/s per N)

clipped to ±`max_rate`. Near the cap (F > cap − `cap_margin`) the probe retracts at `max_rate`
whatever else is asked, so the cap of 25 N is never reached. With the gel's ≈5 N/mm the loop's
time constant is 1/(k·K_f) ≈ 0.05 s at K_f = 4 mm/s per N.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import ExerciseError
from .fixtures import SurfaceFixture


@dataclass
class ForceParams:
    """Force-law settings (N, m/s per N, m/s).

    Attributes:
        target: Contact force to hold [N] (comfortable 2–15 N).
        gain: Admittance K_f [m/s per N] (hand-guiding: 0.002–0.01).
        max_rate: Fastest indentation change [m/s].
        warn: Force above which the state carries a warning [N].
        cap: Hard cap [N]; the law retracts before it.
        cap_margin: Retract when F > cap − cap_margin [N].
        max_depth: Deepest commanded indentation [m].
    """

    target: float = 5.0
    gain: float = 0.004
    max_rate: float = 0.005
    warn: float = 20.0
    cap: float = 25.0
    cap_margin: float = 3.0
    max_depth: float = 0.008

    def validate(self, source: str = "force") -> None:
        for key in ("target", "gain", "max_rate", "warn", "cap", "cap_margin", "max_depth"):
            value = getattr(self, key)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not math.isfinite(value)
                or value <= 0
            ):
                raise ExerciseError(f"{source}.{key}: must be a finite number > 0, got {value!r}")
        if not self.target < self.cap - self.cap_margin:
            raise ExerciseError(
                f"{source}.target: must be below cap − cap_margin = "
                f"{self.cap - self.cap_margin} N, "
                f"got {self.target}"
            )


class ForceRegulator:
    """Moves a SurfaceFixture's commanded indentation to hold the target contact force."""

    def __init__(self, surface: SurfaceFixture, params: ForceParams) -> None:
        params.validate()
        self.surface = surface
        self.params = params
        self.warning = False

    def update(self, force: float, dt: float) -> None:
        """One control period: measured contact force [N], period [s]."""
        prm = self.params
        if force > prm.cap - prm.cap_margin:
            rate = -prm.max_rate
        else:
            rate = max(-prm.max_rate, min(prm.max_rate, prm.gain * (prm.target - force)))
        depth = min(self.surface.depth + rate * dt, prm.max_depth)
        self.surface.set_depth(depth)
        self.warning = force > prm.warn
