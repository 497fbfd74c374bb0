"""Training stations: each attempt in a process of its own (real spawned processes, real
simulations, real viser views, one real SQLite file), several trainees at once."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from app.training.errors import UnknownAttemptError
from app.training.store import TrainingStore
from server.stations import (
    AttemptConflictError,
    StationError,
    StationPool,
    wait_until_live,
)


@pytest.fixture()
def store(tmp_path: Path) -> Iterator[TrainingStore]:
    with TrainingStore(tmp_path / "records.db") as store:
        yield store


def _alive(pid: int | None) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, TypeError):
        return False
    return stat[stat.rfind(")") + 2] not in "ZX"


def _wait_gone(pid: int | None, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while _alive(pid):
        assert time.monotonic() < deadline, f"station process {pid} still runs"
        time.sleep(0.1)


def test_two_trainees_train_at_once_each_in_their_own_process(store: TrainingStore) -> None:
    ana, ben, cy = (store.add_trainee(n).id for n in ("Ana", "Ben", "Cy"))
    pool = StationPool(store, max_stations=2)
    try:
        a, a_url = pool.start(ana, "stratus_line", guided=True)
        b, b_url = pool.start(ben, "stratus_line", guided=False)
        assert a != b and a_url != b_url and a_url is not None and b_url is not None
        pids = pool.pids()
        assert len(set(pids.values())) == 2 and all(_alive(p) for p in pids.values())
        for url in (a_url, b_url):  # each trainee's own 3-D view serves
            assert httpx.get(url, timeout=10).status_code == 200
        # One attempt per trainee; no more stations than the limit.
        with pytest.raises(AttemptConflictError, match=f"trainee {ana} has attempt {a}"):
            pool.start(ana, "free", guided=True)
        with pytest.raises(StationError, match="all 2 training stations are in use"):
            pool.start(cy, "free", guided=True)
        info_a = wait_until_live(pool, a, timeout=20)
        info_b = wait_until_live(pool, b, timeout=20)
        assert info_a.guided and not info_b.guided and info_a.pid != info_b.pid
        assert 0 <= float(info_a.running_score or -1) <= 100 and info_a.time > 0
        # Both record, each its own samples, at once.
        assert len(store.samples(a)) > 50 and len(store.samples(b)) > 50
        # A read-only view of B's attempt, from B's own station.
        watch = pool.watch_url(b)
        assert watch not in (a_url, b_url) and httpx.get(watch, timeout=10).status_code == 200
        assert pool.watch_url(b) == watch  # made once
        finished = pool.finish(a)
        assert finished.outcome == "finished" and finished.score is not None
        assert 0 <= finished.score["total"] <= 100
        _wait_gone(pids[a])
        assert [i.attempt_id for i in pool.live()] == [b]
        with pytest.raises(AttemptConflictError, match="already finished"):
            pool.finish(a)
        with pytest.raises(AttemptConflictError, match="already finished"):
            pool.watch_url(a)
        with pytest.raises(UnknownAttemptError, match="999"):
            pool.finish(999)
        c, _ = pool.start(cy, "free", guided=True)  # a station is free again
    finally:
        pool.close()
    assert store.attempt(b).outcome == "aborted" and store.attempt(c).outcome == "aborted"
    for pid in pids.values():
        _wait_gone(pid)


def test_a_plan_step_runs_with_its_overrides_and_is_recorded(store: TrainingStore) -> None:
    ana = store.add_trainee("Ana").id
    pool = StationPool(store, control_rate=250)  # `scanguide serve --station-rate 250`
    overrides = ("fixtures.lateral_line.eps=0.001", "fixtures.beam_axis.eps=0.01")
    try:
        attempt_id, _ = pool.start(
            ana,
            "stratus_line",
            guided=True,
            overrides=overrides,
            plan_step=("stratus", "wider_line"),
        )
        wait_until_live(pool, attempt_id, timeout=20)
        attempt = pool.finish(attempt_id)
    finally:
        pool.close()
    assert attempt.parameters["plan"] == "stratus" and attempt.parameters["step"] == "wider_line"
    assert attempt.parameters["overrides"] == ["control_rate=250", *overrides]
    assert attempt.parameters["control_rate"] == 250
    line = next(f for f in attempt.parameters["fixtures"] if f["name"] == "lateral_line")
    assert line["eps"] == pytest.approx(0.001)


def test_a_station_that_cannot_start_says_why_and_leaves_nothing(store: TrainingStore) -> None:
    pool = StationPool(store)
    try:
        with pytest.raises(StationError, match="unknown trainee id 42"):
            pool.start(42, "stratus_line", guided=True)
        assert pool.live() == [] and pool.pids() == {}
        assert store.attempts() == []
    finally:
        pool.close()
