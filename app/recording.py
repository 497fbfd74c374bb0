"""Per-step trace of a run, and the summary metrics computed from it."""

from __future__ import annotations

import csv
import json
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

STATUS_CODES = {"optimal": 0, "relaxed": 1, "fallback": 2, "failed": 3}


class Recorder:
    """Collects one row per control step: cheap appends in the loop, arrays at the end.

    Row layout: t [s], q1..q6 [rad], tip_x, tip_y, tip_z [m, world], qw, qx, qy, qz (probe tip
    orientation), contact force [N], per fixture its error and violation [m or rad], solver status
    code, daqp solve time [s], whole control-step time [s].
    """

    def __init__(self, fixture_names: list[str], *, max_rows: int | None = None) -> None:
        self.fixture_names = list(fixture_names)
        # A long-running server keeps only the latest rows (a ring buffer); runs keep all.
        self.rows: deque[tuple[float, ...]] | list[tuple[float, ...]] = (
            deque(maxlen=max_rows) if max_rows else []
        )

    @property
    def columns(self) -> list[str]:
        names = ["t", "q1", "q2", "q3", "q4", "q5", "q6", "tip_x", "tip_y", "tip_z"]
        names += ["qw", "qx", "qy", "qz", "force_n"]
        for fixture in self.fixture_names:
            names += [f"{fixture}_error", f"{fixture}_violation"]
        return [*names, "status", "solve_time_s", "step_time_s"]

    def append(self, row: tuple[float, ...]) -> None:
        self.rows.append(row)

    def array(self) -> np.ndarray:
        """All rows as an (N, columns) array."""
        if not self.rows:
            return np.zeros((0, len(self.columns)))
        return np.asarray(self.rows, dtype=float)

    def column(self, name: str) -> np.ndarray:
        return self.array()[:, self.columns.index(name)]

    def write_csv(self, path: Path) -> None:
        data = self.array()
        status_index = self.columns.index("status")
        with path.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(self.columns)
            names = {code: name for name, code in STATUS_CODES.items()}
            for row in data:
                values: list[Any] = [f"{v:.9g}" for v in row]
                values[status_index] = names[int(row[status_index])]
                writer.writerow(values)


def _stats(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"mean": 0.0, "std": 0.0, "max": 0.0}
    return {"mean": float(values.mean()), "std": float(values.std()), "max": float(values.max())}


def summarize(
    recorder: Recorder,
    *,
    exercise: str,
    tolerances: dict[str, float],
    R_world_reference: np.ndarray,
    wall_time: float,
) -> dict[str, Any]:
    """Summary of a run: per-fixture error statistics, orientation error, timing, real time.

    Args:
        recorder: The run's trace.
        exercise: Exercise name.
        tolerances: Each fixture's guaranteed bound (m or rad).
        R_world_reference: The planned probe orientation (the start pose) for orientation error.
        wall_time: Wall-clock time of the stepping loop in [s].
    """
    data = recorder.array()
    cols = recorder.columns
    summary: dict[str, Any] = {"exercise": exercise, "steps": int(len(data))}
    if len(data) == 0:
        return summary
    sim_time = float(data[-1, 0] - data[0, 0]) + (
        float(data[1, 0] - data[0, 0]) if len(data) > 1 else 0.0
    )
    fixtures: dict[str, Any] = {}
    for name in recorder.fixture_names:
        err = data[:, cols.index(f"{name}_error")]
        vio = data[:, cols.index(f"{name}_violation")]
        fixtures[name] = {
            "error": _stats(err),
            "tolerance": tolerances[name],
            "violation_max": float(vio.max()),
            "violated_fraction": float(np.mean(vio > 0)),
        }
    summary["fixtures"] = fixtures
    quats = data[:, cols.index("qw") : cols.index("qz") + 1]
    summary["orientation_error_rad"] = _stats(_angles_to(quats, R_world_reference))
    summary["force_n"] = _stats(data[:, cols.index("force_n")])
    solve = data[:, cols.index("solve_time_s")] * 1e6
    step = data[:, cols.index("step_time_s")] * 1e6
    summary["solve_time_us"] = {f"p{p}": float(np.percentile(solve, p)) for p in (50, 90, 99)}
    summary["step_time_us"] = {f"p{p}": float(np.percentile(step, p)) for p in (50, 90, 99)}
    status = data[:, cols.index("status")].astype(int)
    summary["status_counts"] = {
        name: int(np.sum(status == code))
        for name, code in STATUS_CODES.items()
        if np.any(status == code)
    }
    summary["sim_time_s"] = sim_time
    summary["wall_time_s"] = wall_time
    summary["realtime_factor"] = sim_time / wall_time if wall_time > 0 else float("inf")
    return summary


def _angles_to(quats_wxyz: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """Rotation angle [rad] between each wxyz orientation and a reference rotation matrix."""
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_quat(quats_wxyz, scalar_first=True)
    rel = Rotation.from_matrix(R_ref).inv() * rot
    return np.asarray(rel.magnitude())


def write_summary(summary: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(summary, indent=2, sort_keys=False) + "\n", encoding="utf-8")
