"""One attempt's samples as plain arrays, from a live Session's recorder or from stored samples
(what the scoring and the reports read)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..errors import ScanguideError
from .motion import MIN_SAMPLES

if TYPE_CHECKING:
    from ..recording import Recorder


class ScoringError(ScanguideError, ValueError):
    """An attempt cannot be scored (bad arrays, unknown term, bad rubric)."""


# ----- the attempt ---------------------------------------------------------------------------


@dataclass(frozen=True)
class AttemptTrace:
    """The samples of one attempt: plain arrays, from a live Session or from stored samples.

    Attributes:
        t: (N,) sample times in [s], strictly increasing.
        tip_position: (N, 3) probe-tip positions in [m], world frame.
        tip_wxyz: (N, 4) probe-tip orientations, quaternions wxyz.
        force: (N,) contact force in [N].
        fixture_errors: Per fixture name, (N,) error in [m] or [rad] (reported, not scored by
            the default terms: the plan is measured directly, fixtures on or off).
    """

    t: np.ndarray
    tip_position: np.ndarray
    tip_wxyz: np.ndarray
    force: np.ndarray
    fixture_errors: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        arrays = {
            "t": (self.t, 1),
            "tip_position": (self.tip_position, 3),
            "tip_wxyz": (self.tip_wxyz, 4),
            "force": (self.force, 1),
        }
        n = None
        for name, (value, width) in arrays.items():
            array = np.asarray(value, dtype=float)
            expected = (array.shape[0],) if width == 1 else (array.shape[0], width)
            if array.ndim == 0 or array.shape != expected:
                shape = "(N,)" if width == 1 else f"(N, {width})"
                raise ScoringError(f"{name}: expected shape {shape}, got {array.shape}")
            if n is not None and len(array) != n:
                raise ScoringError(f"{name}: {len(array)} samples, but t has {n}")
            n = len(array)
            if n == 0:
                raise ScoringError(f"{name}: no samples")
            bad = np.flatnonzero(~np.isfinite(array.reshape(len(array), -1)).all(axis=1))
            if bad.size:
                raise ScoringError(f"{name}[{bad[0]}]: not finite")
            object.__setattr__(self, name, array)
        if n is None or n < MIN_SAMPLES:
            raise ScoringError(
                f"t: {n or 0} samples; at least {MIN_SAMPLES} are needed to score (jerk)"
            )
        if np.any(np.diff(self.t) <= 0):
            i = int(np.flatnonzero(np.diff(self.t) <= 0)[0])
            raise ScoringError(f"t: must be strictly increasing; t[{i + 1}] ≤ t[{i}]")
        norms = np.linalg.norm(self.tip_wxyz, axis=1)
        if np.any(norms < 1e-9):
            raise ScoringError(f"tip_wxyz[{int(np.argmin(norms))}]: zero quaternion")
        errors = {}
        for name, value in self.fixture_errors.items():
            array = np.asarray(value, dtype=float)
            if array.shape != (n,):
                raise ScoringError(f"fixture_errors[{name!r}]: expected ({n},), got {array.shape}")
            errors[name] = array
        object.__setattr__(self, "fixture_errors", errors)

    def __len__(self) -> int:
        return len(self.t)

    def window(self, start: float) -> AttemptTrace:
        """The samples at or after ``t[0] + start`` [s] (all of them if none would be left)."""
        keep = self.t >= self.t[0] + start - 1e-12
        if keep.sum() < 2:
            return self
        return AttemptTrace(
            t=self.t[keep],
            tip_position=self.tip_position[keep],
            tip_wxyz=self.tip_wxyz[keep],
            force=self.force[keep],
            fixture_errors={k: v[keep] for k, v in self.fixture_errors.items()},
        )

    @classmethod
    def from_columns(cls, columns: Sequence[str], data: np.ndarray) -> AttemptTrace:
        """From trace columns (app.recording.Recorder's, or trace.csv's header) and rows."""
        data = np.asarray(data, dtype=float)
        index = {name: i for i, name in enumerate(columns)}
        needed = ["t", "tip_x", "tip_y", "tip_z", "qw", "qx", "qy", "qz", "force_n"]
        missing = [name for name in needed if name not in index]
        if missing:
            raise ScoringError(f"trace: missing column(s) {missing}; columns: {list(columns)}")
        if data.ndim != 2 or data.shape[1] != len(columns):
            raise ScoringError(f"trace: expected (N, {len(columns)}) rows, got {data.shape}")

        def cols(names: Sequence[str]) -> np.ndarray:
            return data[:, [index[n] for n in names]]

        errors = {
            name[: -len("_error")]: data[:, i]
            for name, i in index.items()
            if name.endswith("_error")
        }
        return cls(
            t=data[:, index["t"]],
            tip_position=cols(["tip_x", "tip_y", "tip_z"]),
            tip_wxyz=cols(["qw", "qx", "qy", "qz"]),
            force=data[:, index["force_n"]],
            fixture_errors=errors,
        )

    @classmethod
    def from_recorder(cls, recorder: Recorder) -> AttemptTrace:
        """From a live Session's trace (``session.recorder``)."""
        return cls.from_columns(recorder.columns, recorder.array())
