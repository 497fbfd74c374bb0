"""Realism settings, off by default: joint-encoder noise and a command latency.

The paper's tracking error came partly from tracker-to-robot delay; with these a training session
can show their effect on accuracy.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class Realism:
    """Corrupts what the controller measures and delays what it commands.

    Args:
        encoder_noise: Standard deviation of white noise on each measured joint angle [rad].
        latency: Delay between the controller's command and the servos [s] (whole cycles).
        dt: Control period [s].
        seed: Noise seed.
    """

    def __init__(self, *, encoder_noise: float, latency: float, dt: float, seed: int) -> None:
        if not (np.isfinite(encoder_noise) and encoder_noise >= 0):
            raise ValueError(
                f"encoder_noise must be a finite number ≥ 0 rad, got {encoder_noise!r}"
            )
        if not (np.isfinite(latency) and latency >= 0):
            raise ValueError(f"latency must be a finite number ≥ 0 s, got {latency!r}")
        self.encoder_noise = float(encoder_noise)
        self.latency_cycles = int(round(latency / dt))
        self._rng = np.random.default_rng(seed + 7919)  # independent of the operator's stream
        self._pending: deque[np.ndarray] = deque()

    @property
    def enabled(self) -> bool:
        return self.encoder_noise > 0 or self.latency_cycles > 0

    def measure(self, q: np.ndarray) -> np.ndarray:
        """Joint angles as the encoders report them [rad]."""
        if self.encoder_noise == 0.0:
            return q
        return q + self._rng.normal(0.0, self.encoder_noise, q.shape)

    def delay(self, dq: np.ndarray) -> np.ndarray:
        """The command that reaches the servos this cycle (zero until the pipeline fills)."""
        if self.latency_cycles == 0:
            return dq
        self._pending.append(dq)
        if len(self._pending) > self.latency_cycles:
            return self._pending.popleft()
        return np.zeros_like(dq)
