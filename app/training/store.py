"""The training records store: trainees, their attempts, 100 Hz samples and events, on SQLite.

    store = TrainingStore(default_db_path())          # or TrainingStore("records.db")
    ana = store.add_trainee("Ana")
    attempt = store.start_attempt(ana.id, "stratus_line", guided=True, parameters={...}, seed=0)
    with SampleWriter(store, attempt.id) as writer:   # a background thread, 100 Hz rows
        writer.put(SampleRow.from_state(session.state_view(), t=...))
    store.finish_attempt(attempt.id, score={...})

One file, opened in WAL mode with ``synchronous=NORMAL``: readers never wait for the writer, a
commit costs no fsync (WAL is synced at checkpoints), a process killed at any moment loses
nothing it committed, and a power loss loses at most the last transactions, never the file's
consistency. Times: ``created``, ``started`` and ``ended`` are Unix times [s]; a sample's or an
event's ``t`` is seconds since its attempt started (on the simulation clock).
"""

from __future__ import annotations

import json
import math
import operator
import os
import socket
import sqlite3
import threading
import time
import unicodedata
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, cast, get_args

import numpy as np

from .errors import (
    AttemptEndedError,
    DatabaseFileError,
    RecordValueError,
    SchemaVersionError,
    TraineeNameError,
    TrainingStoreError,
    UnknownAttemptError,
    UnknownTraineeError,
)
from .migrations import LATEST_VERSION, apply_migrations, current_version

Outcome = Literal["running", "finished", "interrupted", "aborted"]
OUTCOMES: tuple[str, ...] = get_args(Outcome)

#: Event kinds; adding one is a code change, not a migration (the column is free text).
EVENT_KINDS: tuple[str, ...] = (
    "fixture_toggled",
    "parameter_changed",
    "pause",
    "resume",
    "reset",
    "handle_taken",
    "handle_released",
    "exercise_loaded",
    "note",
)

MAX_NAME_CHARS = 100
#: Largest JSON document (parameters, score, event detail) in [bytes].
MAX_JSON_BYTES = 1_000_000
#: Files up to this size are checked (`PRAGMA quick_check`, which reads every page: 0.17 s for
#: an hour of samples, 82 MB) on every open; larger ones only after an unclean shutdown (an
#: attempt left running), when damage is likeliest.
QUICK_CHECK_MAX_BYTES = 256 * 1024 * 1024
#: How long a connection waits for another writer's lock before failing, [s].
BUSY_TIMEOUT_S = 5.0

_SAMPLE_COLUMNS = (
    "seq, t, q1, q2, q3, q4, q5, q6, tip_x, tip_y, tip_z, tip_qw, tip_qx, tip_qy, tip_qz, "
    "handle_x, handle_y, handle_z, handle_qw, handle_qx, handle_qy, handle_qz, force_n, "
    "fixture_errors, status"
)
_ATTEMPT_COLUMNS = (
    "id, trainee_id, exercise, guided, parameters, seed, started, ended, outcome, score"
)

# Attempts started and not yet ended by a store of this process: (resolved path, id). A store
# opening the same file here must not mark them interrupted.
_LIVE_ATTEMPTS: set[tuple[str, int]] = set()
_LIVE_LOCK = threading.Lock()


def default_db_path() -> Path:
    """The per-user database: ``$XDG_DATA_HOME/scanguide/scanguide.db``.

    ``XDG_DATA_HOME`` defaults to ``~/.local/share`` (and, per the XDG spec, a relative value is
    ignored). A user's records live in one place whatever directory the server or the CLI is
    started from, and never inside a source checkout. ``--db PATH`` overrides it.
    """
    base = os.environ.get("XDG_DATA_HOME", "")
    root = Path(base) if base and Path(base).is_absolute() else Path.home() / ".local" / "share"
    return root / "scanguide" / "scanguide.db"


@dataclass(frozen=True)
class Trainee:
    """A person who makes attempts. ``created`` is a Unix time [s]."""

    id: int
    name: str
    created: float


@dataclass(frozen=True)
class Attempt:
    """One try at an exercise.

    Attributes:
        parameters: Every parameter of the run (resolved exercise settings and overrides).
        started: Unix time [s].
        ended: Unix time [s]; None while running. For an interrupted attempt: ``started`` plus
            its last sample's ``t``.
        score: JSON scores, or None (not scored).
    """

    id: int
    trainee_id: int
    exercise: str
    guided: bool
    parameters: dict[str, Any]
    seed: int
    started: float
    ended: float | None
    outcome: Outcome
    score: dict[str, Any] | None


@dataclass(frozen=True)
class Event:
    """Something that happened during an attempt, at ``t`` [s] since it started."""

    t: float
    kind: str
    detail: dict[str, Any]


ImageState = Literal["pending", "done", "failed"]
IMAGE_STATES: tuple[str, ...] = get_args(ImageState)


@dataclass(frozen=True)
class AttemptImage:
    """An attempt's synthetic-aperture images (STRATUS exercises; `app.training.images`).

    Attributes:
        state: "pending" (to be reconstructed), "done" or "failed".
        measures: The image measures (see `app.training.images.image_measures`).
        images: PNG bytes by name: "single" (one pose) and "synthetic" (done only).
        error: Why the reconstruction failed (failed only).
        updated: Unix time [s] of the last change.
    """

    attempt_id: int
    state: ImageState
    measures: dict[str, Any]
    images: dict[str, bytes]
    error: str | None
    updated: float


@dataclass(frozen=True)
class Samples:
    """An attempt's samples, oldest first, as read-only arrays (N rows).

    Attributes:
        seq: (N,) sample number within the attempt, 0, 1, …
        t: (N,) seconds since the attempt started.
        q: (N, 6) joint angles [rad].
        tip_position, tip_wxyz: (N, 3), (N, 4) probe tip pose in the world [m, wxyz].
        handle_position, handle_wxyz: (N, 3), (N, 4) the operator's handle [m, wxyz].
        force_n: (N,) probe contact force [N].
        status: (N,) solver status ("optimal", "relaxed", "fallback", "failed").
        fixture_errors: fixture name → (N,) error [m or rad], NaN where a sample lacks it.
    """

    seq: np.ndarray
    t: np.ndarray
    q: np.ndarray
    tip_position: np.ndarray
    tip_wxyz: np.ndarray
    handle_position: np.ndarray
    handle_wxyz: np.ndarray
    force_n: np.ndarray
    status: np.ndarray
    fixture_errors: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.t)


def connect(path: Path) -> sqlite3.Connection:
    """A connection with the store's settings (autocommit; WAL; foreign keys; NORMAL sync).

    ``synchronous`` and ``foreign_keys`` are per connection: every connection (the store's and
    each sample writer's) goes through here.
    """
    conn = sqlite3.connect(
        str(path), timeout=BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False
    )
    try:
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute("PRAGMA synchronous = NORMAL")
        mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
    except BaseException:
        conn.close()
        raise
    if str(mode).lower() != "wal":
        conn.close()
        raise DatabaseFileError(
            f"{path}: cannot use write-ahead logging (journal_mode is {mode!r}); put the "
            "database on a local file system"
        )
    return conn


def to_json(value: Any, what: str) -> str:
    """Serialise a JSON document (numpy arrays and scalars allowed; NaN and inf refused)."""
    try:
        text = json.dumps(value, default=_json_default, allow_nan=False, separators=(",", ":"))
    except (TypeError, ValueError) as exc:
        raise RecordValueError(f"{what}: not JSON-serialisable ({exc}): {value!r:.200}") from None
    if len(text) > MAX_JSON_BYTES:
        raise RecordValueError(
            f"{what}: {len(text)} bytes of JSON, more than MAX_JSON_BYTES = {MAX_JSON_BYTES}"
        )
    return text


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def _record_id(value: Any, what: str) -> int:
    if isinstance(value, bool):
        raise RecordValueError(f"{what} must be an integer id, got {value!r}")
    try:
        return operator.index(value)
    except TypeError:
        raise RecordValueError(f"{what} must be an integer id, got {value!r}") from None


def _check_name(name: Any, what: str) -> str:
    if not isinstance(name, str):
        raise TraineeNameError(f"{what} must be a string, got {name!r}")
    text = name.strip()
    if not 1 <= len(text) <= MAX_NAME_CHARS:
        raise TraineeNameError(
            f"{what} must have 1..{MAX_NAME_CHARS} characters (MAX_NAME_CHARS) after trimming "
            f"spaces, got {name!r:.120}"
        )
    if any(unicodedata.category(c).startswith("C") for c in text):
        raise TraineeNameError(f"{what} must not hold control characters, got {name!r}")
    return text


def _process_start(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (Linux), "" if unknown, None if dead."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return None
    except OSError:
        stat = ""
    if stat:
        fields = stat[stat.rfind(")") + 2 :].split()
        return None if fields[0] in ("Z", "X") else fields[19]
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass
    return ""


def _owner() -> str:
    pid = os.getpid()
    return f"{socket.gethostname()}:{pid}:{_process_start(pid) or ''}"


class TrainingStore:
    """The training records in one SQLite file; safe to share between threads.

    Opening checks the file read-only first (its schema, and ``PRAGMA quick_check`` for files
    up to QUICK_CHECK_MAX_BYTES or after an unclean shutdown), applies pending migrations
    (one transaction each), and marks every attempt left running by a process that is gone as
    ``interrupted`` (ended = started + its last sample's ``t``). Attempts of processes still
    alive (a server using the same file) are left alone.

    Args:
        path: The database file; created (and its folder) if missing.

    Raises:
        DatabaseFileError: The file is not an SQLite database, is damaged, holds another
            program's tables, cannot be opened, or (SchemaVersionError) is newer than this
            code. The file is left untouched.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._key = str(self.path.resolve())
        self._lock = threading.RLock()
        self._mine: set[int] = set()
        self._owner = _owner()
        self._closed = False
        self._check_existing()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._conn = connect(self.path)
        except (sqlite3.Error, OSError) as exc:
            if isinstance(exc, DatabaseFileError):
                raise
            raise DatabaseFileError(f"{self.path}: cannot open the database: {exc}") from None
        try:
            with self._errors():
                self.applied_migrations = apply_migrations(self._conn)
                self._interrupt_orphans()
        except BaseException:
            self._conn.close()
            raise

    # ----- opening ------------------------------------------------------------------------

    def _check_existing(self) -> None:
        """Probe an existing file read-only, so that a bad one is reported and never written."""
        if self.path.is_dir():
            raise DatabaseFileError(f"{self.path}: is a directory, not a database file")
        if not self.path.exists() or self.path.stat().st_size == 0:
            return
        uri = f"{self.path.resolve().as_uri()}?mode=ro"
        try:
            probe = sqlite3.connect(uri, uri=True, timeout=BUSY_TIMEOUT_S)
        except sqlite3.Error as exc:
            raise DatabaseFileError(f"{self.path}: cannot open: {exc}") from None
        try:
            try:
                tables = {
                    row[0]
                    for row in probe.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
                }
                if tables and "schema_version" not in tables:
                    raise DatabaseFileError(
                        f"{self.path}: an SQLite database, but not a scanguide training store "
                        f"(tables: {sorted(tables)}); left untouched"
                    )
                version = current_version(probe)
                unclean = (
                    "attempts" in tables
                    and probe.execute(
                        "SELECT 1 FROM attempts WHERE outcome = 'running' LIMIT 1"
                    ).fetchone()
                )
                problems = ["ok"]
                if unclean or self.path.stat().st_size <= QUICK_CHECK_MAX_BYTES:
                    problems = [row[0] for row in probe.execute("PRAGMA quick_check(5)")]
            except sqlite3.DatabaseError as exc:
                what = "not an SQLite database" if "not a database" in str(exc) else "damaged"
                raise DatabaseFileError(f"{self.path}: {what} ({exc}); left untouched") from None
        finally:
            probe.close()
        if problems != ["ok"]:
            raise DatabaseFileError(
                f"{self.path}: the database is damaged (PRAGMA quick_check: "
                f"{'; '.join(map(str, problems))}); left untouched"
            )
        if version > LATEST_VERSION:
            raise SchemaVersionError(
                f"{self.path}: schema version {version} is newer than this scanguide "
                f"(knows up to {LATEST_VERSION}); upgrade scanguide"
            )

    def _alive(self, attempt_id: int, owner: str) -> bool:
        host, _, rest = owner.partition(":")
        pid_text, _, start = rest.partition(":")
        if owner == self._owner:
            with _LIVE_LOCK:
                return (self._key, attempt_id) in _LIVE_ATTEMPTS
        if host != socket.gethostname() or not pid_text.isdigit():
            return False
        now = _process_start(int(pid_text))
        return now is not None and (not start or not now or now == start)

    def _interrupt_orphans(self) -> None:
        rows = self._conn.execute(
            "SELECT id, owner FROM attempts WHERE outcome = 'running'"
        ).fetchall()
        orphans = [(i,) for i, owner in rows if not self._alive(i, owner)]
        if orphans:
            self._interrupt(orphans)

    def _interrupt(self, ids: Sequence[tuple[int]]) -> None:
        self._conn.execute("BEGIN IMMEDIATE")
        try:
            self._conn.executemany(
                "UPDATE attempts SET outcome = 'interrupted', ended = started + COALESCE(("
                "SELECT t FROM samples WHERE attempt_id = attempts.id ORDER BY seq DESC LIMIT 1"
                "), 0) WHERE id = ? AND outcome = 'running'",
                ids,
            )
            self._conn.execute("COMMIT")
        except BaseException:
            self._conn.execute("ROLLBACK")
            raise

    @contextmanager
    def _errors(self) -> Iterator[None]:
        """Hold the lock; SQLite's own failures become errors naming the file."""
        with self._lock:
            try:
                yield
            except sqlite3.DatabaseError as exc:
                if isinstance(exc, sqlite3.IntegrityError):
                    raise
                if "not a database" in str(exc) or "malformed" in str(exc):
                    raise DatabaseFileError(f"{self.path}: damaged: {exc}") from None
                raise TrainingStoreError(f"{self.path}: {exc}") from None

    # ----- lifecycle ----------------------------------------------------------------------

    def close(self) -> None:
        """Mark this store's attempts still running as interrupted, and close the file."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            mine = sorted(self._mine)
            with _LIVE_LOCK:
                for attempt_id in mine:
                    _LIVE_ATTEMPTS.discard((self._key, attempt_id))
            self._mine.clear()
            try:
                if mine:
                    with self._errors():
                        self._interrupt([(i,) for i in mine])
            finally:
                self._conn.close()

    def __enter__(self) -> TrainingStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def schema_version(self) -> int:
        with self._errors():
            return current_version(self._conn)

    @property
    def journal_mode(self) -> str:
        with self._errors():
            return str(self._conn.execute("PRAGMA journal_mode").fetchone()[0])

    def integrity_check(self) -> list[str]:
        """``PRAGMA integrity_check``: ``["ok"]`` for a sound file (reads every page)."""
        with self._errors():
            return [str(row[0]) for row in self._conn.execute("PRAGMA integrity_check")]

    # ----- trainees -----------------------------------------------------------------------

    def add_trainee(self, name: str) -> Trainee:
        """Add a trainee (name trimmed, 1..100 characters, unique ignoring case).

        Raises:
            TraineeNameError: Bad or taken name; nothing is added.
        """
        text = _check_name(name, "trainee name")
        created = time.time()
        with self._errors():
            try:
                cursor = self._conn.execute(
                    "INSERT INTO trainees (name, created) VALUES (?, ?)", (text, created)
                )
            except sqlite3.IntegrityError:
                raise TraineeNameError(f"trainee name {text!r} is taken") from None
        return Trainee(id=int(cast(int, cursor.lastrowid)), name=text, created=created)

    def trainees(self) -> list[Trainee]:
        with self._errors():
            rows = self._conn.execute("SELECT id, name, created FROM trainees ORDER BY id")
            return [Trainee(*row) for row in rows]

    def trainee(self, trainee_id: int) -> Trainee:
        """The trainee with this id (raises UnknownTraineeError naming it)."""
        key = _record_id(trainee_id, "trainee id")
        return self._one_trainee("id", key, f"unknown trainee id {trainee_id!r}")

    def trainee_by_name(self, name: str) -> Trainee:
        """The trainee with this name, ignoring case (raises UnknownTraineeError naming it)."""
        text = _check_name(name, "trainee name")
        return self._one_trainee("name", text, f"unknown trainee {text!r}")

    def _one_trainee(self, column: str, value: object, missing: str) -> Trainee:
        assert column in ("id", "name")  # a column name, never user input
        with self._errors():
            row = self._conn.execute(
                f"SELECT id, name, created FROM trainees WHERE {column} = ?", (value,)
            ).fetchone()
        if row is None:
            raise UnknownTraineeError(missing)
        return Trainee(*row)

    # ----- attempts -----------------------------------------------------------------------

    def start_attempt(
        self,
        trainee_id: int,
        exercise: str,
        *,
        guided: bool,
        parameters: Mapping[str, Any],
        seed: int,
    ) -> Attempt:
        """Start recording an attempt (outcome "running", started now).

        Args:
            trainee_id: Who.
            exercise: The exercise's name.
            guided: Whether the virtual fixtures were on.
            parameters: Every parameter (see `exercise_parameters`); a JSON object.
            seed: The session's seed.

        Raises:
            UnknownTraineeError: No such trainee (refused by the foreign key).
            RecordValueError: A malformed value; nothing is recorded.
        """
        key = _record_id(trainee_id, "trainee id")
        if not isinstance(exercise, str) or not 1 <= len(exercise) <= MAX_NAME_CHARS:
            raise RecordValueError(
                f"exercise must be a name of 1..{MAX_NAME_CHARS} characters, got {exercise!r}"
            )
        if not isinstance(guided, bool | np.bool_):
            raise RecordValueError(f"guided must be True or False, got {guided!r}")
        if not isinstance(parameters, Mapping):
            raise RecordValueError(f"parameters must be a JSON object, got {parameters!r:.200}")
        params_json = to_json(dict(parameters), "parameters")
        seed_value = _record_id(seed, "seed")
        started = time.time()
        with self._errors():
            try:
                cursor = self._conn.execute(
                    "INSERT INTO attempts (trainee_id, exercise, guided, parameters, seed, "
                    "started, owner) VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (
                        key,
                        exercise,
                        int(bool(guided)),
                        params_json,
                        seed_value,
                        started,
                        self._owner,
                    ),
                )
            except sqlite3.IntegrityError:  # FOREIGN KEY constraint failed
                raise UnknownTraineeError(
                    f"unknown trainee id {trainee_id!r}: cannot start an attempt"
                ) from None
            attempt_id = int(cast(int, cursor.lastrowid))
            self._mine.add(attempt_id)
            with _LIVE_LOCK:
                _LIVE_ATTEMPTS.add((self._key, attempt_id))
        return Attempt(
            id=attempt_id,
            trainee_id=key,
            exercise=exercise,
            guided=bool(guided),
            parameters=json.loads(params_json),
            seed=seed_value,
            started=started,
            ended=None,
            outcome="running",
            score=None,
        )

    def finish_attempt(self, attempt_id: int, score: Mapping[str, Any] | None = None) -> Attempt:
        """End a running attempt as "finished" (now), with its score if given.

        Close its SampleWriter first, so that every sample is in.

        Raises:
            UnknownAttemptError: No such attempt.
            AttemptEndedError: It has ended already; nothing is changed.
            RecordValueError: The score is not a JSON object; nothing is changed.
        """
        return self._end(attempt_id, "finished", score)

    def abort_attempt(self, attempt_id: int) -> Attempt:
        """End a running attempt as "aborted" (the trainee gave up); errors as finish."""
        return self._end(attempt_id, "aborted", None)

    def interrupt_attempt(self, attempt_id: int) -> Attempt:
        """End a running attempt as "interrupted" (its server went away), ended at its last
        sample; an attempt that has ended already is left as it is."""
        key = _record_id(attempt_id, "attempt id")
        with self._errors():
            self._interrupt([(key,)])
            self._mine.discard(key)
            with _LIVE_LOCK:
                _LIVE_ATTEMPTS.discard((self._key, key))
            return self.attempt(key)

    def reap_orphans(self) -> None:
        """Mark running attempts whose recording process has died as interrupted."""
        with self._errors():
            self._interrupt_orphans()

    def _end(self, attempt_id: int, outcome: Outcome, score: Mapping[str, Any] | None) -> Attempt:
        key = _record_id(attempt_id, "attempt id")
        if score is not None and not isinstance(score, Mapping):
            raise RecordValueError(f"score must be a JSON object or None, got {score!r:.200}")
        score_json = None if score is None else to_json(dict(score), "score")
        with self._errors():
            cursor = self._conn.execute(
                "UPDATE attempts SET outcome = ?, ended = ?, score = ? "
                "WHERE id = ? AND outcome = 'running'",
                (outcome, time.time(), score_json, key),
            )
            if cursor.rowcount == 0:
                previous = self.attempt(key)  # UnknownAttemptError when there is none
                raise AttemptEndedError(
                    f"attempt {key} has already ended ({previous.outcome} at Unix time "
                    f"{previous.ended:.3f}); nothing changed"
                )
            self._mine.discard(key)
            with _LIVE_LOCK:
                _LIVE_ATTEMPTS.discard((self._key, key))
            return self.attempt(key)

    def attempt(self, attempt_id: int) -> Attempt:
        """The attempt with this id (raises UnknownAttemptError naming it)."""
        key = _record_id(attempt_id, "attempt id")
        with self._errors():
            row = self._conn.execute(
                f"SELECT {_ATTEMPT_COLUMNS} FROM attempts WHERE id = ?", (key,)
            ).fetchone()
        if row is None:
            raise UnknownAttemptError(f"unknown attempt id {attempt_id!r}")
        return _attempt(row)

    def attempts(self, trainee_id: int | None = None) -> list[Attempt]:
        """All attempts, or one trainee's (raises UnknownTraineeError for an unknown id)."""
        with self._errors():
            if trainee_id is None:
                rows = self._conn.execute(f"SELECT {_ATTEMPT_COLUMNS} FROM attempts ORDER BY id")
            else:
                key = self.trainee(trainee_id).id
                rows = self._conn.execute(
                    f"SELECT {_ATTEMPT_COLUMNS} FROM attempts WHERE trainee_id = ? ORDER BY id",
                    (key,),
                )
            return [_attempt(row) for row in rows]

    # ----- samples and events -------------------------------------------------------------

    def samples(self, attempt_id: int) -> Samples:
        """An attempt's samples as arrays, oldest first (raises UnknownAttemptError)."""
        key = self.attempt(attempt_id).id
        with self._errors():
            rows = self._conn.execute(
                f"SELECT {_SAMPLE_COLUMNS} FROM samples WHERE attempt_id = ? ORDER BY seq",
                (key,),
            ).fetchall()
        numbers = np.array([row[:23] for row in rows], dtype=float).reshape(len(rows), 23)
        errors = [json.loads(row[23]) for row in rows]
        names = sorted({name for item in errors for name in item})
        fixture_errors = {
            name: _readonly(np.array([_float(item.get(name)) for item in errors])) for name in names
        }
        return Samples(
            seq=_readonly(numbers[:, 0].astype(np.int64)),
            t=_readonly(numbers[:, 1]),
            q=_readonly(numbers[:, 2:8]),
            tip_position=_readonly(numbers[:, 8:11]),
            tip_wxyz=_readonly(numbers[:, 11:15]),
            handle_position=_readonly(numbers[:, 15:18]),
            handle_wxyz=_readonly(numbers[:, 18:22]),
            force_n=_readonly(numbers[:, 22]),
            status=_readonly(np.array([row[24] for row in rows], dtype=str)),
            fixture_errors=fixture_errors,
        )

    def add_events(
        self, attempt_id: int, events: Iterable[Event | tuple[float, str, Mapping[str, Any]]]
    ) -> int:
        """Record events of an attempt in one transaction; returns how many.

        Each is an `Event` or ``(t, kind, detail)``; kind one of EVENT_KINDS, detail a JSON
        object. (From the simulation thread, prefer `SampleWriter.put_event`: never blocks.)

        Raises:
            UnknownAttemptError: No such attempt. RecordValueError: A malformed event.
            Nothing is recorded on error.
        """
        key = _record_id(attempt_id, "attempt id")
        rows = [
            (key, *event_params(item.t, item.kind, item.detail))
            if isinstance(item, Event)
            else (key, *event_params(*item))
            for item in events
        ]
        with self._errors():
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                self._conn.executemany(
                    "INSERT INTO events (attempt_id, t, kind, detail) VALUES (?, ?, ?, ?)", rows
                )
                self._conn.execute("COMMIT")
            except sqlite3.IntegrityError:
                self._conn.execute("ROLLBACK")
                raise UnknownAttemptError(f"unknown attempt id {attempt_id!r}") from None
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
        return len(rows)

    def events(self, attempt_id: int) -> list[Event]:
        """An attempt's events in the order recorded (raises UnknownAttemptError)."""
        key = self.attempt(attempt_id).id
        with self._errors():
            rows = self._conn.execute(
                "SELECT t, kind, detail FROM events WHERE attempt_id = ? ORDER BY id", (key,)
            ).fetchall()
        return [Event(t=t, kind=kind, detail=json.loads(detail)) for t, kind, detail in rows]

    # ----- synthetic-aperture images (app.training.images) --------------------------------

    def set_attempt_image(
        self,
        attempt_id: int,
        state: ImageState,
        *,
        measures: Mapping[str, Any] | None = None,
        images: Mapping[str, bytes] | None = None,
        error: str | None = None,
    ) -> AttemptImage:
        """Record (or replace) an attempt's synthetic-aperture image record.

        Args:
            state: "pending" (to be reconstructed), "done" or "failed".
            measures: JSON object: the image measures (done) or what is known (pending).
            images: PNG bytes by name, "single" and "synthetic" (done).
            error: Why it failed (failed).

        Raises:
            UnknownAttemptError: No such attempt. RecordValueError: A bad state or measures.
        """
        key = _record_id(attempt_id, "attempt id")
        if state not in IMAGE_STATES:
            raise RecordValueError(
                f"image state must be one of {list(IMAGE_STATES)}, got {state!r}"
            )
        text = to_json(dict(measures or {}), "image measures")
        pictures = dict(images or {})
        with self._errors():
            try:
                self._conn.execute(
                    "INSERT OR REPLACE INTO attempt_images (attempt_id, state, measures, "
                    "single_png, synthetic_png, error, updated) VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (
                        key,
                        state,
                        text,
                        pictures.get("single"),
                        pictures.get("synthetic"),
                        None if error is None else str(error)[:2000],
                        time.time(),
                    ),
                )
            except sqlite3.IntegrityError:
                raise UnknownAttemptError(f"unknown attempt id {attempt_id!r}") from None
        image = self.attempt_image(key)
        assert image is not None
        return image

    def attempt_image(self, attempt_id: int) -> AttemptImage | None:
        """An attempt's image record (None: it has none, e.g. not a STRATUS exercise)."""
        key = _record_id(attempt_id, "attempt id")
        with self._errors():
            row = self._conn.execute(
                "SELECT attempt_id, state, measures, single_png, synthetic_png, error, updated "
                "FROM attempt_images WHERE attempt_id = ?",
                (key,),
            ).fetchone()
        if row is None:
            return None
        images = {
            name: bytes(png)
            for name, png in (("single", row[3]), ("synthetic", row[4]))
            if png is not None
        }
        return AttemptImage(
            attempt_id=row[0],
            state=row[1],
            measures=json.loads(row[2]),
            images=images,
            error=row[5],
            updated=row[6],
        )

    def pending_images(self) -> list[int]:
        """Ids of the attempts whose image is still to be reconstructed, oldest first."""
        with self._errors():
            rows = self._conn.execute(
                "SELECT attempt_id FROM attempt_images WHERE state = 'pending' ORDER BY attempt_id"
            ).fetchall()
        return [int(row[0]) for row in rows]

    def rescore_attempt(self, attempt_id: int, score: Mapping[str, Any]) -> Attempt:
        """Replace the score of a finished attempt (its image terms, once they are known).

        Raises:
            UnknownAttemptError: No such attempt. AttemptEndedError: It is not finished (still
                running, aborted or interrupted: nothing to rescore). RecordValueError: The score
                is not a JSON object. Nothing is changed on error.
        """
        key = _record_id(attempt_id, "attempt id")
        if not isinstance(score, Mapping):
            raise RecordValueError(f"score must be a JSON object, got {score!r:.200}")
        text = to_json(dict(score), "score")
        with self._errors():
            cursor = self._conn.execute(
                "UPDATE attempts SET score = ? WHERE id = ? AND outcome = 'finished'", (text, key)
            )
            if cursor.rowcount == 0:
                previous = self.attempt(key)
                raise AttemptEndedError(
                    f"attempt {key} is {previous.outcome}, not finished: its score is not changed"
                )
            return self.attempt(key)

    def image_reference(self, key: str) -> tuple[dict[str, Any], dict[str, bytes]] | None:
        """A cached reference reconstruction (the ideal sweep's) by key: (result, PNGs)."""
        with self._errors():
            row = self._conn.execute(
                "SELECT result, single_png, synthetic_png FROM image_references WHERE key = ?",
                (str(key),),
            ).fetchone()
        if row is None:
            return None
        return json.loads(row[0]), {"single": bytes(row[1]), "synthetic": bytes(row[2])}

    def put_image_reference(
        self, key: str, exercise: str, result: Mapping[str, Any], images: Mapping[str, bytes]
    ) -> None:
        """Cache a reference reconstruction under ``key`` (replacing one of the same key)."""
        text = to_json(dict(result), "reference result")
        with self._errors():
            self._conn.execute(
                "INSERT OR REPLACE INTO image_references (key, exercise, result, single_png, "
                "synthetic_png, created) VALUES (?, ?, ?, ?, ?, ?)",
                (
                    str(key),
                    str(exercise),
                    text,
                    bytes(images["single"]),
                    bytes(images["synthetic"]),
                    time.time(),
                ),
            )


def event_params(t: Any, kind: Any, detail: Any = None) -> tuple[float, str, str]:
    """Check one event; returns its (t, kind, detail JSON) columns."""
    if kind not in EVENT_KINDS:
        raise RecordValueError(f"unknown event kind {kind!r}; valid kinds: {list(EVENT_KINDS)}")
    try:
        time_s = float(t)
    except (TypeError, ValueError):
        time_s = math.nan
    if not math.isfinite(time_s):
        raise RecordValueError(f"event {kind}: t must be a finite number of seconds, got {t!r}")
    if detail is None:
        detail = {}
    if not isinstance(detail, Mapping):
        raise RecordValueError(f"event {kind}: detail must be a JSON object, got {detail!r:.200}")
    return time_s, kind, to_json(dict(detail), f"event {kind} detail")


def exercise_parameters(exercise: Any, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Every parameter of a run: an `app.exercise.Exercise`'s resolved settings + overrides.

    The scene is stored by file name (its absolute path belongs to one machine).
    """
    fields = (
        "name", "description", "q0", "duration", "control_rate", "seed", "controller",
        "fixtures", "operator", "force", "realism", "stratus",
    )  # fmt: skip
    values: dict[str, Any] = {name: getattr(exercise, name) for name in fields}
    values["scene"] = Path(exercise.scene).name
    # The robot profile by name (its numbers live in app/robots.py; absent: the default).
    robot = getattr(exercise, "robot", None)
    if robot is not None:
        values["robot"] = robot.name
    values["overrides"] = list(overrides)
    return cast(dict[str, Any], json.loads(to_json(values, "parameters")))


def _attempt(row: tuple[Any, ...]) -> Attempt:
    (attempt_id, trainee_id, exercise, guided, parameters, seed, started, ended, outcome,
     score) = row  # fmt: skip
    return Attempt(
        id=attempt_id,
        trainee_id=trainee_id,
        exercise=exercise,
        guided=bool(guided),
        parameters=json.loads(parameters),
        seed=seed,
        started=started,
        ended=ended,
        outcome=outcome,
        score=None if score is None else json.loads(score),
    )


def _float(value: Any) -> float:
    return math.nan if value is None else float(value)


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array
