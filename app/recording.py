"""Per-step trace of a run, the summary metrics computed from it, and crash-safe output writing.

`write_run_outputs` puts `trace.csv` and `summary.json` into their directory as one unit: both
files are written and fsynced in a temporary sibling directory, which is then swapped into place
by rename, so that a crash at any moment leaves the complete old pair or the complete new pair.
"""

from __future__ import annotations

import csv
import ctypes
import errno
import glob
import json
import os
import secrets
import shutil
import sys
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .errors import OutputError

STATUS_CODES = {"optimal": 0, "relaxed": 1, "fallback": 2, "failed": 3}


#: Most rows a Recorder keeps: one hour (MAX_DURATION_S) at the 1 kHz top control rate. Beyond
#: it the oldest rows are dropped (and counted in `dropped`), so memory stays bounded. A row is
#: 8 bytes per column (24 columns for stratus_line: 192 B/row, 0.69 GB for the full limit).
MAX_TRACE_ROWS = 3_600_000

#: Rows per storage block when no size hint was given.
_BLOCK_ROWS = 8192


class Recorder:
    """Collects one row per control step: cheap appends in the loop, arrays at the end.

    Row layout: t [s], q1..q6 [rad], tip_x, tip_y, tip_z [m, world], qw, qx, qy, qz (probe tip
    orientation), contact force [N], per fixture its error and violation [m or rad], solver status
    code, daqp solve time [s], whole control-step time [s].

    Rows live in preallocated float64 blocks (8 bytes per value, no per-row Python objects). At
    most ``max_rows`` (default and ceiling: :data:`MAX_TRACE_ROWS`) of the latest rows are kept;
    a long-running server passes a smaller ``max_rows`` and keeps a ring of the latest rows.
    :meth:`reserve` lets a caller that knows the run's length put it in one block, which
    :meth:`array` then returns without a copy.

    Args:
        fixture_names: Names of the fixtures, in row order.
        max_rows: Rows kept (the latest), 1..MAX_TRACE_ROWS; None for MAX_TRACE_ROWS.
    """

    def __init__(self, fixture_names: list[str], *, max_rows: int | None = None) -> None:
        self.fixture_names = list(fixture_names)
        limit = MAX_TRACE_ROWS if max_rows is None else int(max_rows)
        if not 1 <= limit <= MAX_TRACE_ROWS:
            raise ValueError(
                f"max_rows must be in 1..{MAX_TRACE_ROWS} (MAX_TRACE_ROWS), got {max_rows!r}"
            )
        self.max_rows = limit
        self._width = len(self.columns)
        self._blocks: deque[np.ndarray] = deque()  # finished blocks, oldest first; never written
        self._stored = 0  # rows in self._blocks
        self._block = self._new_block(min(_BLOCK_ROWS, limit))
        self._fill = 0
        self._appended = 0
        self._array: np.ndarray | None = None

    def _new_block(self, rows: int) -> np.ndarray:
        # np.empty: the OS backs the pages only when rows are written into them.
        return np.empty((rows, self._width))

    @property
    def columns(self) -> list[str]:
        names = ["t", "q1", "q2", "q3", "q4", "q5", "q6", "tip_x", "tip_y", "tip_z"]
        names += ["qw", "qx", "qy", "qz", "force_n"]
        for fixture in self.fixture_names:
            names += [f"{fixture}_error", f"{fixture}_violation"]
        return [*names, "status", "solve_time_s", "step_time_s"]

    def __len__(self) -> int:
        return min(self._stored + self._fill, self.max_rows)

    @property
    def dropped(self) -> int:
        """Rows appended but no longer kept (beyond ``max_rows``)."""
        return self._appended - len(self)

    @property
    def bytes_per_row(self) -> int:
        """Memory of one stored row in [bytes]."""
        return 8 * self._width

    def reserve(self, rows: int) -> None:
        """Hint that about ``rows`` more rows will come: store them in one block."""
        rows = min(int(rows), self.max_rows)
        if rows <= len(self._block) - self._fill:
            return
        self._finish_block()
        self._block = self._new_block(rows)

    def _finish_block(self) -> None:
        if self._fill:
            self._blocks.append(self._block[: self._fill])
            self._stored += self._fill
        self._fill = 0
        # Drop the oldest blocks that lie wholly outside the latest max_rows rows.
        while self._blocks and self._stored - len(self._blocks[0]) >= self.max_rows:
            self._stored -= len(self._blocks.popleft())

    def append(self, row: Sequence[float] | np.ndarray) -> None:
        """Store one row (copied: the caller may reuse its buffer), the columns in order."""
        if self._fill == len(self._block):
            self._finish_block()
            self._block = self._new_block(min(_BLOCK_ROWS, self.max_rows))
        self._block[self._fill] = row
        self._fill += 1
        self._appended += 1
        self._array = None

    def array(self) -> np.ndarray:
        """The kept rows as a read-only (N, columns) array, oldest first."""
        if self._array is not None:
            return self._array
        if not self._blocks:
            data = self._block[: self._fill]  # the common case: one block, no copy
        else:
            self._finish_block()
            parts = list(self._blocks)
            data = parts[0] if len(parts) == 1 else np.concatenate(parts)
            data = data[-self.max_rows :]
            self._blocks = deque([data])  # consolidated: the next call is free
            self._stored = len(data)
            self._block = self._new_block(min(_BLOCK_ROWS, self.max_rows))
        data = data[max(len(data) - self.max_rows, 0) :].view()
        data.flags.writeable = False
        self._array = data
        return data

    def views(self) -> list[np.ndarray]:
        """The kept rows as read-only views of the blocks, oldest first, copying nothing.

        For another thread to join (``np.concatenate(views)`` is :meth:`array`): the recorder
        never writes a stored row again, so the views stay valid while it records on. Taking
        them costs microseconds; :meth:`array` joins the blocks here (milliseconds for 30k rows).
        """
        parts = [*self._blocks, self._block[: self._fill]]
        excess = sum(len(part) for part in parts) - self.max_rows
        views = []
        for part in parts:
            if excess >= len(part):
                excess -= len(part)
                continue
            view = part[max(excess, 0) :].view()
            excess = 0
            view.flags.writeable = False
            views.append(view)
        return views

    def column(self, name: str) -> np.ndarray:
        return self.array()[:, self.columns.index(name)].copy()

    def write_csv(self, path: Path, *, fsync: bool = False) -> None:
        """Write the kept rows as CSV (status by name); ``fsync`` flushes them to the disk."""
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
            if fsync:
                handle.flush()
                os.fsync(handle.fileno())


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
    if recorder.dropped:
        summary["trace_rows_dropped"] = recorder.dropped  # beyond max_rows: the oldest rows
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


def write_summary(summary: dict[str, Any], path: Path, *, fsync: bool = False) -> None:
    """Write the summary as JSON; ``fsync`` flushes it to the disk."""
    with path.open("w", encoding="utf-8") as handle:
        handle.write(json.dumps(summary, indent=2, sort_keys=False) + "\n")
        if fsync:
            handle.flush()
            os.fsync(handle.fileno())


#: Names of the files a run writes into its output directory.
OUTPUT_FILES = ("trace.csv", "summary.json")

_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100


def _renameat2_exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths with Linux ``renameat2(RENAME_EXCHANGE)``; False if unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):  # glibc < 2.28, musl without it
        return False
    renameat2.argtypes = [
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_uint,
    ]
    renameat2.restype = ctypes.c_int
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):  # kernel or file system without it
        return False
    raise OSError(err, f"cannot swap {b} into place: {os.strerror(err)}", str(b))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _sibling(out_dir: Path, kind: str) -> Path:
    return out_dir.with_name(f".{out_dir.name}.{kind}-{os.getpid()}-{secrets.token_hex(4)}")


def remove_stale_siblings(out_dir: Path) -> list[Path]:
    """Remove ``.DIR.tmp-<pid>-*`` / ``.DIR.old-<pid>-*`` siblings left by crashed writers.

    Only siblings whose writer process is gone are removed (a live writer's are left alone).
    Returns the removed paths.
    """
    removed = []
    for kind in ("tmp", "old"):
        for path in out_dir.parent.glob(f".{glob.escape(out_dir.name)}.{kind}-*-*"):
            pid_text = path.name[len(f".{out_dir.name}.{kind}-") :].split("-", 1)[0]
            if not pid_text.isdigit() or _pid_alive(int(pid_text)):
                continue
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def check_output_dir(out_dir: Path) -> Path:
    """The absolute output directory, if it can take a run's results (check it before a run).

    Raises:
        OutputError: It exists and is not a directory, or holds files other than a run's two.
    """
    out_dir = Path(os.path.abspath(out_dir))
    if out_dir.is_symlink():
        out_dir = out_dir.resolve()
    if out_dir.exists():
        if not out_dir.is_dir():
            raise OutputError(f"--out {out_dir}: exists and is not a directory")
        others = sorted(p.name for p in out_dir.iterdir() if p.name not in OUTPUT_FILES)
        if others:
            raise OutputError(
                f"--out {out_dir}: holds other files than {' and '.join(OUTPUT_FILES)} "
                f"({', '.join(others[:3])}{', …' if len(others) > 3 else ''}); the directory is "
                "replaced as a whole, so give an empty or a previous output directory"
            )
    return out_dir


def write_outputs_atomically(
    out_dir: Path, recorder: Recorder, summary: dict[str, Any]
) -> tuple[Path, Path]:
    """Write ``out_dir/trace.csv`` and ``out_dir/summary.json`` as one unit.

    Steps: (1) remove stale siblings of crashed earlier runs; (2) write both files into a new
    sibling ``.DIR.tmp-<pid>-<random>`` (same parent, so same file system) and fsync them and it;
    (3) if DIR does not exist, rename the sibling to DIR; otherwise swap the two with
    ``renameat2(RENAME_EXCHANGE)`` (Linux, atomic), or, where that is unavailable, rename DIR
    aside to ``.DIR.old-<pid>-<random>`` and the sibling to DIR; (4) fsync the parent and remove
    the old pair.

    What a crash (kill -9, power loss after the fsyncs) can leave: before step 3, DIR holds the
    complete old pair (plus a stale ``.DIR.tmp-*`` that the next run removes); after it, DIR holds
    the complete new pair (plus the old pair in a stale sibling until the next run). Only with the
    fallback, a crash between its two renames leaves no DIR at all, with the old pair complete in
    ``.DIR.old-*`` and the new pair complete in ``.DIR.tmp-*``. DIR never holds a mixed or a
    partial pair.

    DIR must be a directory that holds nothing but these two files (a previous run's output), so
    that swapping it never discards anything else.

    Raises:
        OutputError: DIR is not a directory, or holds other files.
        OSError: The file system refused (permissions, space).
    """
    out_dir = check_output_dir(out_dir)
    parent = out_dir.parent
    parent.mkdir(parents=True, exist_ok=True)
    remove_stale_siblings(out_dir)
    tmp = _sibling(out_dir, "tmp")
    os.mkdir(tmp)
    try:
        recorder.write_csv(tmp / OUTPUT_FILES[0], fsync=True)
        write_summary(summary, tmp / OUTPUT_FILES[1], fsync=True)
        _fsync_dir(tmp)
        try:
            os.rename(tmp, out_dir)  # DIR absent (or an empty directory): one atomic step
            old = None
        except OSError as exc:
            if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                raise
            if _renameat2_exchange(tmp, out_dir):
                old = tmp  # the sibling now holds the old pair
            else:
                old = _sibling(out_dir, "old")
                os.rename(out_dir, old)
                try:
                    os.rename(tmp, out_dir)
                except BaseException:
                    os.rename(old, out_dir)  # put the old pair back
                    raise
        _fsync_dir(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # still ours: DIR is untouched or complete
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return out_dir / OUTPUT_FILES[0], out_dir / OUTPUT_FILES[1]
