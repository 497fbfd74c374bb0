"""The training records store: schema and migrations, checks, attempts, samples, the writer."""

from __future__ import annotations

import math
import os
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.errors import ScanguideError, UnknownNameError
from app.session import Session
from app.training import (
    AttemptEndedError,
    DatabaseFileError,
    Event,
    RecordValueError,
    SampleRow,
    SampleWriter,
    SampleWriterError,
    SchemaVersionError,
    TraineeNameError,
    TrainingStore,
    UnknownAttemptError,
    UnknownTraineeError,
    default_db_path,
    exercise_parameters,
)
from app.training import store as store_module
from app.training.migrations import LATEST_VERSION, MIGRATIONS, Migration, apply_migrations


def _row(t: float, **changes: Any) -> SampleRow:
    row = SampleRow(
        t=t,
        q=np.arange(6) * 0.1 + t,
        tip_position=(0.1, 0.2, t),
        tip_wxyz=(1.0, 0.0, 0.0, 0.0),
        handle_position=(0.3, 0.4, 0.5),
        handle_wxyz=(0.0, 1.0, 0.0, 0.0),
        force_n=2.5,
        fixture_errors={"line": 1e-4 * t},
        status="optimal",
    )
    return row._replace(**changes)


@pytest.fixture
def store(tmp_path: Path):
    with TrainingStore(tmp_path / "records.db") as opened:
        yield opened


def _attempt(store: TrainingStore, name: str = "Ana") -> int:
    trainee = store.add_trainee(name)
    return store.start_attempt(
        trainee.id, "stratus_line", guided=True, parameters={"gain": 20.0}, seed=0
    ).id


# ----- file, pragmas, migrations ------------------------------------------------------------


def test_default_path_is_the_user_data_dir(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    assert default_db_path() == tmp_path / "scanguide" / "scanguide.db"
    monkeypatch.setenv("XDG_DATA_HOME", "relative/dir")  # the XDG spec: ignored
    assert default_db_path() == Path.home() / ".local/share/scanguide/scanguide.db"
    monkeypatch.delenv("XDG_DATA_HOME")
    assert default_db_path() == Path.home() / ".local/share/scanguide/scanguide.db"


def test_wal_foreign_keys_and_normal_sync(store: TrainingStore, tmp_path: Path):
    assert store.journal_mode == "wal"
    conn = store._conn
    assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    assert conn.execute("PRAGMA synchronous").fetchone()[0] == 1  # NORMAL
    # WAL is a property of the file: a plain connection sees it too.
    plain = sqlite3.connect(tmp_path / "records.db")
    assert plain.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    plain.close()


def test_creates_the_folder(tmp_path: Path):
    with TrainingStore(tmp_path / "a" / "b" / "x.db") as store:
        assert store.schema_version == LATEST_VERSION


def test_migrations_are_applied_once(tmp_path: Path):
    path = tmp_path / "records.db"
    with TrainingStore(path) as store:
        assert store.applied_migrations == [m.version for m in MIGRATIONS]
        attempt_id = _attempt(store)
        store.finish_attempt(attempt_id, score={"total": 0.8})
    with TrainingStore(path) as store:
        assert store.applied_migrations == []
        assert store.schema_version == LATEST_VERSION
        rows = store._conn.execute("SELECT version FROM schema_version").fetchall()
        assert rows == [(m.version,) for m in MIGRATIONS]
        assert [t.name for t in store.trainees()] == ["Ana"]
        assert store.attempt(attempt_id).score == {"total": 0.8}


def test_a_new_migration_runs_once_and_a_failing_one_rolls_back(tmp_path: Path):
    conn = sqlite3.connect(tmp_path / "m.db", isolation_level=None)
    assert apply_migrations(conn) == [m.version for m in MIGRATIONS]
    notes = LATEST_VERSION + 1
    extra = (*MIGRATIONS, Migration(notes, "notes", ("CREATE TABLE notes (x TEXT)",)))
    assert apply_migrations(conn, extra) == [notes]
    assert apply_migrations(conn, extra) == []
    broken = (
        *extra,
        Migration(notes + 1, "broken", ("CREATE TABLE half (x)", "CREATE TABLE notes (y)")),
    )
    with pytest.raises(sqlite3.OperationalError):
        apply_migrations(conn, broken)
    assert conn.execute("SELECT MAX(version) FROM schema_version").fetchone()[0] == notes
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert "half" not in tables  # the whole migration rolled back
    conn.close()


def test_random_bytes_are_refused_and_left_untouched(tmp_path: Path):
    path = tmp_path / "records.db"
    data = np.random.default_rng(0).bytes(50_000)
    path.write_bytes(data)
    with pytest.raises(DatabaseFileError, match="records.db.*not an SQLite database") as info:
        TrainingStore(path)
    assert isinstance(info.value, ScanguideError)
    assert path.read_bytes() == data
    assert sorted(p.name for p in tmp_path.iterdir()) == ["records.db"]


@pytest.mark.parametrize("large", [False, True])
def test_a_damaged_database_is_refused_and_left_untouched(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, large: bool
):
    path = tmp_path / "records.db"
    with TrainingStore(path) as store:
        attempt_id = _attempt(store)
        with SampleWriter(store, attempt_id) as writer:
            for i in range(3000):
                writer.put(_row(i * 0.01))
        store._conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        if large:  # a file above the always-check size is checked after an unclean shutdown
            monkeypatch.setattr(store_module, "QUICK_CHECK_MAX_BYTES", 0)
            store._mine.clear()  # left running, as by a killed process
    data = bytearray(path.read_bytes())
    page = 4096
    data[3 * page : 6 * page] = np.random.default_rng(1).bytes(3 * page)  # inside the tables
    path.write_bytes(bytes(data))
    with pytest.raises(DatabaseFileError, match="records.db.*(damaged|not an SQLite)"):
        TrainingStore(path)
    assert path.read_bytes() == bytes(data)


def test_another_programs_database_is_refused(tmp_path: Path):
    path = tmp_path / "other.db"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE photos (id INTEGER)")
    conn.commit()
    conn.close()
    before = path.read_bytes()
    with pytest.raises(DatabaseFileError, match=r"other.db.*not a scanguide.*\['photos'\]"):
        TrainingStore(path)
    assert path.read_bytes() == before


def test_a_newer_schema_is_refused(tmp_path: Path):
    path = tmp_path / "records.db"
    TrainingStore(path).close()
    conn = sqlite3.connect(path)
    conn.execute("INSERT INTO schema_version VALUES (99, 'future', 0)")
    conn.commit()
    conn.close()
    with pytest.raises(SchemaVersionError, match="records.db.*version 99"):
        TrainingStore(path)


def test_a_large_clean_file_opens_without_the_full_check(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    path = tmp_path / "records.db"
    with TrainingStore(path) as store:
        store.finish_attempt(_attempt(store))
    monkeypatch.setattr(store_module, "QUICK_CHECK_MAX_BYTES", 0)
    with TrainingStore(path) as store:
        assert store.attempts()[0].outcome == "finished"


def test_a_directory_is_refused(tmp_path: Path):
    with pytest.raises(DatabaseFileError, match="is a directory"):
        TrainingStore(tmp_path)


# ----- trainees -----------------------------------------------------------------------------


def test_trainees(store: TrainingStore):
    ana = store.add_trainee("  Ana  ")
    assert ana.name == "Ana" and ana.created == pytest.approx(time.time(), abs=5)
    bo = store.add_trainee("B" * 100)
    assert store.trainees() == [ana, bo]
    assert store.trainee(ana.id) == ana
    assert store.trainee_by_name("ana") == ana


@pytest.mark.parametrize("name", ["", "   ", "x" * 101, "a\nb", None, 3])
def test_bad_trainee_names(store: TrainingStore, name: object):
    with pytest.raises(TraineeNameError, match="trainee name"):
        store.add_trainee(name)  # type: ignore[arg-type]
    assert store.trainees() == []


def test_taken_names_ignore_case(store: TrainingStore):
    store.add_trainee("Ana")
    with pytest.raises(TraineeNameError, match="'ANA' is taken"):
        store.add_trainee("ANA")
    assert len(store.trainees()) == 1


def test_unknown_trainee_names_the_id(store: TrainingStore):
    with pytest.raises(UnknownTraineeError, match="unknown trainee id 42") as info:
        store.trainee(42)
    assert isinstance(info.value, UnknownNameError)
    with pytest.raises(UnknownTraineeError, match="'Zed'"):
        store.trainee_by_name("Zed")
    with pytest.raises(UnknownTraineeError, match="42"):
        store.attempts(42)


# ----- attempts -----------------------------------------------------------------------------


def test_an_attempt_for_a_missing_trainee_is_refused_by_the_foreign_key(store: TrainingStore):
    with pytest.raises(UnknownTraineeError, match="unknown trainee id 7"):
        store.start_attempt(7, "stratus_line", guided=False, parameters={}, seed=0)
    assert store.attempts() == []
    with pytest.raises(sqlite3.IntegrityError, match="FOREIGN KEY"):  # the database's own check
        store._conn.execute(
            "INSERT INTO attempts (trainee_id, exercise, guided, parameters, seed, started) "
            "VALUES (7, 'x', 0, '{}', 0, 0)"
        )


def test_attempt_lifecycle(store: TrainingStore):
    ana = store.add_trainee("Ana")
    bo = store.add_trainee("Bo")
    session = Session.load("stratus_line", overrides=["controller.gain=10"], seed=4)
    params = exercise_parameters(session.exercise, ["controller.gain=10"])
    assert params["controller"]["gain"] == 10 and params["overrides"] == ["controller.gain=10"]
    assert params["scene"] == "ur5_probe.xml" and len(params["q0"]) == 6
    a = store.start_attempt(ana.id, "stratus_line", guided=True, parameters=params, seed=4)
    b = store.start_attempt(bo.id, "free", guided=False, parameters={}, seed=0)
    assert a.outcome == "running" and a.ended is None and a.parameters == params
    assert store.attempt(a.id) == a
    assert [x.id for x in store.attempts(ana.id)] == [a.id]
    assert [x.id for x in store.attempts()] == [a.id, b.id]
    done = store.finish_attempt(a.id, score={"total": 0.9, "parts": [1, 2]})
    assert done.outcome == "finished" and done.ended is not None and done.ended >= a.started
    assert done.score == {"total": 0.9, "parts": [1, 2]}
    assert store.abort_attempt(b.id).outcome == "aborted"


def test_finishing_twice_names_the_attempt_and_changes_nothing(store: TrainingStore):
    attempt_id = _attempt(store)
    first = store.finish_attempt(attempt_id, score={"total": 1})
    with pytest.raises(AttemptEndedError, match=f"attempt {attempt_id} has already ended"):
        store.finish_attempt(attempt_id, score={"total": 0})
    with pytest.raises(AttemptEndedError):
        store.abort_attempt(attempt_id)
    assert store.attempt(attempt_id) == first
    with pytest.raises(UnknownAttemptError, match="unknown attempt id 99"):
        store.finish_attempt(99)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"exercise": ""}, "exercise"),
        ({"guided": "yes"}, "guided"),
        ({"parameters": {"eps": math.nan}}, "parameters"),
        ({"parameters": {"x": object()}}, "parameters"),
        ({"parameters": [1, 2]}, "parameters"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_bad_attempt_values(store: TrainingStore, changes: dict, match: str):
    trainee = store.add_trainee("Ana")
    values: dict = {"exercise": "free", "guided": True, "parameters": {}, "seed": 0}
    values.update(changes)
    with pytest.raises(RecordValueError, match=match):
        store.start_attempt(trainee.id, **values)
    assert store.attempts() == []


def test_bad_score_changes_nothing(store: TrainingStore):
    attempt_id = _attempt(store)
    with pytest.raises(RecordValueError, match="score"):
        store.finish_attempt(attempt_id, score={"total": math.inf})
    assert store.attempt(attempt_id).outcome == "running"


def test_attempts_left_running_by_a_dead_process_are_interrupted_on_open(tmp_path: Path):
    path = tmp_path / "records.db"
    store = TrainingStore(path)
    attempt_id = _attempt(store)
    empty_id = store.start_attempt(1, "free", guided=False, parameters={}, seed=0).id
    with SampleWriter(store, attempt_id) as writer:
        for i in range(150):
            writer.put(_row(i * 0.01))
    # As if a process that has exited had started them:
    store._conn.execute("UPDATE attempts SET owner = 'no-such-host:1:1'")
    store._mine.clear()
    store._conn.close()
    store_module._LIVE_ATTEMPTS.clear()
    with TrainingStore(path) as reopened:
        attempt = reopened.attempt(attempt_id)
        assert attempt.outcome == "interrupted"
        assert attempt.ended == pytest.approx(attempt.started + 1.49)
        empty = reopened.attempt(empty_id)
        assert empty.outcome == "interrupted" and empty.ended == empty.started


def test_attempts_of_live_processes_are_left_running(tmp_path: Path):
    path = tmp_path / "records.db"
    with TrainingStore(path) as first:
        attempt_id = _attempt(first)
        with TrainingStore(path) as second:  # same process, the first still has it open
            assert second.attempt(attempt_id).outcome == "running"
        sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        try:
            stat = Path(f"/proc/{sleeper.pid}/stat").read_text()
            start = stat[stat.rfind(")") + 2 :].split()[19]
            host = os.uname().nodename
            other = first.start_attempt(1, "free", guided=False, parameters={}, seed=0).id
            first._conn.execute(
                "UPDATE attempts SET owner = ? WHERE id = ?",
                (f"{host}:{sleeper.pid}:{start}", other),
            )
            with TrainingStore(path) as third:
                assert third.attempt(other).outcome == "running"
        finally:
            sleeper.kill()
            sleeper.wait()
        with TrainingStore(path) as fourth:
            assert fourth.attempt(other).outcome == "interrupted"
            assert fourth.attempt(attempt_id).outcome == "running"
    # Closing the store that started it interrupts it.
    with TrainingStore(path) as fifth:
        assert fifth.attempt(attempt_id).outcome == "interrupted"


# ----- samples, events, the writer ----------------------------------------------------------


def test_samples_round_trip(store: TrainingStore):
    attempt_id = _attempt(store)
    rows = [_row(i * 0.01) for i in range(250)]
    rows[7] = rows[7]._replace(fixture_errors={"line": 0.5, "plane": 0.25}, status="relaxed")
    with SampleWriter(store, attempt_id) as writer:
        for row in rows:
            writer.put(row)
    assert writer.written == 250 and writer.rejected == writer.failed == writer.dropped == 0
    samples = store.samples(attempt_id)
    assert len(samples) == 250
    assert np.array_equal(samples.seq, np.arange(250))
    assert np.array_equal(samples.t, [r.t for r in rows])
    assert np.array_equal(samples.q, np.array([r.q for r in rows]))
    assert np.array_equal(samples.tip_position[3], rows[3].tip_position)
    assert np.array_equal(samples.tip_wxyz[0], [1, 0, 0, 0])
    assert np.array_equal(samples.handle_position[0], [0.3, 0.4, 0.5])
    assert np.array_equal(samples.handle_wxyz[0], [0, 1, 0, 0])
    assert np.all(samples.force_n == 2.5)
    assert samples.status[7] == "relaxed" and samples.status[0] == "optimal"
    assert samples.fixture_errors["line"][7] == 0.5
    assert samples.fixture_errors["line"][9] == pytest.approx(9e-6)
    plane = samples.fixture_errors["plane"]
    assert plane[7] == 0.25 and np.isnan(plane[0])
    assert not samples.q.flags.writeable
    # A second writer on the same attempt goes on numbering.
    with SampleWriter(store, attempt_id) as writer:
        writer.put(_row(2.5))
    assert store.samples(attempt_id).seq[-1] == 250


def test_no_samples_is_empty_arrays(store: TrainingStore):
    samples = store.samples(_attempt(store))
    assert len(samples) == 0 and samples.q.shape == (0, 6) and samples.fixture_errors == {}
    with pytest.raises(UnknownAttemptError, match="unknown attempt id 5"):
        store.samples(5)


def test_samples_from_a_real_session(store: TrainingStore):
    session = Session.load("stratus_line", seed=2)
    attempt_id = _attempt(store)
    with SampleWriter(store, attempt_id) as writer:
        for step in range(100):
            session.step()
            if step % 5 == 4:
                writer.put(SampleRow.from_state(session.state_view()))
    samples = store.samples(attempt_id)
    state = session.state_view()
    assert len(samples) == 20
    assert samples.t[-1] == state.time
    assert np.array_equal(samples.q[-1], state.q)
    assert np.array_equal(samples.tip_wxyz[-1], state.tip_wxyz)
    assert set(samples.fixture_errors) == {f.name for f in session.fixtures}


def test_malformed_rows_are_dropped_counted_and_reported(store: TrainingStore):
    attempt_id = _attempt(store)
    writer = SampleWriter(store, attempt_id)
    writer.put(_row(0.0))
    writer.put(_row(0.01, q=(1.0, 2.0)))
    writer.put(_row(0.02, force_n=math.nan))
    writer.put(_row(0.03))
    with pytest.raises(SampleWriterError, match=r"attempt \d+: 2 rows not written.*q"):
        writer.close()
    assert writer.rejected == 2
    assert np.array_equal(store.samples(attempt_id).t, [0.0, 0.03])


def test_rows_the_database_refuses_are_counted_and_reported(store: TrainingStore):
    attempt_id = _attempt(store)
    writer = SampleWriter(store, attempt_id)
    writer.put(_row(0.0))
    deadline = time.monotonic() + 5.0
    while writer.written < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    store._conn.execute("DELETE FROM attempts WHERE id = ?", (attempt_id,))  # samples cascade
    writer.put(_row(0.01))
    with pytest.raises(SampleWriterError, match="1 rows not written.*1 refused.*FOREIGN KEY"):
        writer.close()
    assert writer.written == 1 and writer.failed == 1


def test_the_writer_commits_within_a_quarter_second(store: TrainingStore, tmp_path: Path):
    attempt_id = _attempt(store)
    reader = sqlite3.connect(tmp_path / "records.db")
    with SampleWriter(store, attempt_id) as writer:
        writer.put(_row(0.0))
        time.sleep(0.3)
        assert reader.execute("SELECT COUNT(*) FROM samples").fetchone()[0] == 1
    reader.close()


def test_writer_settings_are_checked(store: TrainingStore):
    with pytest.raises(UnknownAttemptError, match="unknown attempt id 3"):
        SampleWriter(store, 3)
    attempt_id = _attempt(store)
    with pytest.raises(ValueError, match="flush_interval"):
        SampleWriter(store, attempt_id, flush_interval=0.5)


def test_a_full_queue_drops_the_oldest_rows(store: TrainingStore):
    attempt_id = _attempt(store)
    writer = SampleWriter(store, attempt_id, flush_interval=0.25, max_pending=10)
    for i in range(100):  # far faster than one flush
        writer.put(_row(i * 0.01))
    with pytest.raises(SampleWriterError, match="dropped"):
        writer.close()
    assert writer.dropped + writer.written == 100
    assert store.samples(attempt_id).t[-1] == pytest.approx(0.99)


def test_events(store: TrainingStore):
    attempt_id = _attempt(store)
    assert store.add_events(
        attempt_id,
        [(0.5, "pause", {}), Event(t=1.0, kind="fixture_toggled", detail={"lateral_line": False})],
    )
    with SampleWriter(store, attempt_id) as writer:
        writer.put_event(1.5, "parameter_changed", {"gain": 10.0})
        with pytest.raises(RecordValueError, match="unknown event kind 'explode'"):
            writer.put_event(2.0, "explode")
    events = store.events(attempt_id)
    assert [(e.t, e.kind) for e in events] == [
        (0.5, "pause"),
        (1.0, "fixture_toggled"),
        (1.5, "parameter_changed"),
    ]
    assert events[1].detail == {"lateral_line": False}
    with pytest.raises(RecordValueError, match="unknown event kind"):
        store.add_events(attempt_id, [(3.0, "pause", {}), (3.1, "bogus", {})])
    assert len(store.events(attempt_id)) == 3  # all or nothing
    with pytest.raises(UnknownAttemptError, match="unknown attempt id 77"):
        store.add_events(77, [(0.0, "note", {"text": "x"})])


def test_writer_throughput_and_put_cost(store: TrainingStore):
    """put() must be cheap for the control loop; the thread must keep far ahead of 100 Hz."""
    attempt_id = _attempt(store)
    row = _row(0.0)
    n = 20_000
    with SampleWriter(store, attempt_id) as writer:
        start = time.perf_counter()
        for i in range(n):
            writer.put(row._replace(t=i * 0.01))
        put_s = time.perf_counter() - start
    total_s = time.perf_counter() - start
    print(f"\nput {put_s / n * 1e6:.2f} µs/row; {n / total_s:,.0f} rows/s written")
    assert writer.written == n
    assert put_s / n < 50e-6
    assert n / total_s > 2_000  # 20 × the 100 Hz need, even on a loaded machine
