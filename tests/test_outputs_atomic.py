"""Crash-safe outputs (`Session.write_outputs`) and the bounded trace recorder, for real.

The crash test kills a real `scanguide run --out DIR` subprocess with SIGKILL while it writes and
checks that DIR always holds one complete pair: the old one or the new one, never a mix.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.recording import MAX_TRACE_ROWS, Recorder, remove_stale_siblings
from app.session import Session

SCANGUIDE = [sys.executable, "-m", "app.cli"]


def _pair(out_dir: Path) -> int:
    """Steps of the pair in out_dir, after checking that trace and summary belong together."""
    assert sorted(p.name for p in out_dir.iterdir()) == ["summary.json", "trace.csv"]
    summary = json.loads((out_dir / "summary.json").read_text())
    text = (out_dir / "trace.csv").read_text()
    assert text.endswith("\n")
    header, *rows = text.splitlines()
    width = len(header.split(","))
    assert all(len(row.split(",")) == width for row in rows)
    assert summary["steps"] == len(rows)  # a mixed pair would disagree: every run differs
    return int(summary["steps"])


def _steps(out_dir: Path) -> int | None:
    try:
        return int(json.loads((out_dir / "summary.json").read_text())["steps"])
    except FileNotFoundError:
        return None


def _siblings(out_dir: Path) -> list[Path]:
    return sorted(out_dir.parent.glob(f".{out_dir.name}.*"))


def test_kill_9_while_writing_leaves_the_old_or_the_new_pair(tmp_path: Path) -> None:
    out_dir = tmp_path / "run"
    assert main(["run", "free", "--seconds", "0.1", "--out", str(out_dir)]) == 0
    allowed = {_pair(out_dir)}
    assert allowed == {50}
    killed_mid_write = killed_after_swap = 0
    # Kill right when this writer's temporary sibling appears, a little and a lot later into the
    # write, and right after the swap.
    for i, delay in enumerate((0.0, 0.01, 0.1, None)):
        seconds = 10.0 + 0.1 * i  # a distinct step count per run (1 kHz): 10000 + 100 i
        new = round(seconds * 1000)
        proc = subprocess.Popen(
            [*SCANGUIDE, "run", "free", "--seconds", f"{seconds}", "--set", "control_rate=1000"]
            + ["--out", str(out_dir)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        mine = f".run.tmp-{proc.pid}-*"  # this writer's sibling (killed ones leave theirs)
        deadline = time.monotonic() + 120
        while not list(tmp_path.glob(mine)) and proc.poll() is None:
            assert time.monotonic() < deadline
            time.sleep(0.0005)
        if delay is None:  # wait for the swap
            while _steps(out_dir) != new and proc.poll() is None:
                assert time.monotonic() < deadline
                time.sleep(0.0005)
        else:
            time.sleep(delay)
        alive = proc.poll() is None
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        steps = _pair(out_dir)
        assert steps in allowed | {new}, (steps, allowed, new)
        if alive and steps != new:
            assert list(tmp_path.glob(mine))  # killed mid-write: the new pair lies set aside
            killed_mid_write += 1
        if alive and steps == new:
            killed_after_swap += 1
        allowed.add(new)
    assert killed_after_swap >= 1
    assert killed_mid_write >= 2  # the kills did land while the new pair was being written
    # The next run cleans up what the killed ones left (each run removes the siblings of dead
    # writers before it writes, so the last one killed mid-write may have left one), and
    # writes its own pair.
    assert main(["run", "free", "--seconds", "0.3", "--out", str(out_dir)]) == 0
    assert _pair(out_dir) == 150
    assert _siblings(out_dir) == []


def test_write_outputs_replaces_the_pair_and_leaves_nothing_beside_it(tmp_path: Path) -> None:
    out_dir = tmp_path / "nested" / "out"
    session = Session.load("free", seed=2)
    session.run(0.1)
    trace, summary = session.write_outputs(out_dir)
    assert (trace, summary) == (out_dir / "trace.csv", out_dir / "summary.json")
    assert _pair(out_dir) == 50
    session.run(0.1)
    session.write_outputs(out_dir, interrupted=True)
    assert _pair(out_dir) == 100
    assert json.loads(summary.read_text())["interrupted"] is True
    assert sorted(p.name for p in out_dir.parent.iterdir()) == ["out"]
    (out_dir / "notes.txt").write_text("mine")
    with pytest.raises(OSError, match="notes.txt"):
        session.write_outputs(out_dir)
    assert (out_dir / "notes.txt").read_text() == "mine"


def test_stale_siblings_of_dead_writers_are_removed_live_ones_kept(tmp_path: Path) -> None:
    out_dir = tmp_path / "out"
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True
    )
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".out.tmp-{dead_pid}-0badc0de"
    stale_old = tmp_path / f".out.old-{dead_pid}-0badc0de"
    live = tmp_path / f".out.tmp-{os.getpid()}-feedface"
    other = tmp_path / f".outer.tmp-{dead_pid}-0badc0de"  # another directory's sibling
    for path in (stale, stale_old, live, other):
        path.mkdir()
        (path / "trace.csv").write_text("t\n0.0")
    assert sorted(remove_stale_siblings(out_dir)) == sorted([stale, stale_old])
    assert live.is_dir() and other.is_dir() and not stale.exists() and not stale_old.exists()


# ----- the recorder: bounded, compact ----------------------------------------------------------


def test_recorder_memory_per_row_is_8_bytes_per_column() -> None:
    recorder = Recorder(["a", "b", "c"])
    width = len(recorder.columns)
    assert width == 24 and recorder.bytes_per_row == 8 * width
    rows = 50_000
    row = tuple(float(i) for i in range(width))
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    for _ in range(rows):
        recorder.append(row)
    used = tracemalloc.get_traced_memory()[0] - base
    data = recorder.array()
    peak_extra = tracemalloc.get_traced_memory()[0] - base - used
    tracemalloc.stop()
    # Blocks of float64 (plus at most one partly filled block): no per-row Python objects.
    assert used < 1.25 * rows * recorder.bytes_per_row, used / rows
    # array() consolidates the blocks into one: afterwards it holds one fresh block more.
    assert peak_extra < 1.25 * 8192 * recorder.bytes_per_row
    assert data.shape == (rows, width) and np.all(data[-1] == row)


def test_recorder_reserve_gives_one_block_and_array_is_a_view() -> None:
    recorder = Recorder([])
    recorder.reserve(20_000)
    for i in range(20_000):
        recorder.append(tuple([float(i)] * len(recorder.columns)))
    a = recorder.array()
    assert not a.flags.writeable
    assert np.shares_memory(a, recorder.array())
    np.testing.assert_array_equal(recorder.column("t"), np.arange(20_000.0))


def test_recorder_keeps_the_latest_rows_up_to_its_limit() -> None:
    assert MAX_TRACE_ROWS == 3_600_000  # MAX_DURATION_S at 1 kHz
    recorder = Recorder([], max_rows=10)
    for i in range(25):
        recorder.append(tuple([float(i)] * len(recorder.columns)))
    assert len(recorder) == 10 and recorder.dropped == 15
    np.testing.assert_array_equal(recorder.column("t"), np.arange(15.0, 25.0))
    for i in range(25, 40_000):
        recorder.append(tuple([float(i)] * len(recorder.columns)))
    np.testing.assert_array_equal(recorder.column("t"), np.arange(39_990.0, 40_000.0))
    with pytest.raises(ValueError, match="MAX_TRACE_ROWS"):
        Recorder([], max_rows=MAX_TRACE_ROWS + 1)
    with pytest.raises(ValueError, match="max_rows"):
        Recorder([], max_rows=0)


def test_recorder_views_join_to_its_array_and_stay_valid_as_it_records_on() -> None:
    for n in (0, 5, 8192, 8193, 19_999, 20_000, 31_000):
        recorder = Recorder([], max_rows=20_000)  # a ring over blocks of 8192 rows
        width = len(recorder.columns)
        for i in range(n):
            recorder.append(tuple([float(i)] * width))
        views = recorder.views()
        joined = np.concatenate(views)
        assert all(not view.flags.writeable for view in views)
        np.testing.assert_array_equal(joined[:, 0], np.arange(max(n - 20_000, 0), n, dtype=float))
        for _ in range(9000):  # blocks finish and drop: the views' rows stay as they were
            recorder.append(tuple([-1.0] * width))
        np.testing.assert_array_equal(np.concatenate(views), joined)
        np.testing.assert_array_equal(recorder.array(), np.concatenate(recorder.views()))


def test_session_summary_reports_dropped_rows() -> None:
    session = Session(Session.load("free").exercise, max_trace_rows=20)
    session.run(0.1)
    summary = session.summary()
    assert summary["steps"] == 20 and summary["trace_rows_dropped"] == 30
