"""Numbered schema migrations of the training store, applied in order, one transaction each.

Why this and not alembic: the store is one SQLite file with a handful of tables. A `schema_version`
table and an ordered tuple of SQL steps give the same guarantees alembic would at this size
(each migration applied exactly once, atomically, in order; a newer file refused by older code)
without a dependency, an `env.py`, or a versions folder. SQLite's DDL is transactional, so a
migration that fails half way leaves the file at the previous version.

Rules: never edit a shipped migration; append a new one. Each step is one SQL statement.
"""

from __future__ import annotations

import sqlite3
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class Migration:
    """One schema change.

    Attributes:
        version: Its number, 1, 2, … (consecutive).
        description: One line saying what it does.
        steps: SQL statements, executed in order inside one transaction.
    """

    version: int
    description: str
    steps: tuple[str, ...]


MIGRATIONS: tuple[Migration, ...] = (
    Migration(
        1,
        "trainees, attempts, samples (100 Hz), events",
        (
            """
            CREATE TABLE trainees (
                id INTEGER PRIMARY KEY,
                name TEXT NOT NULL UNIQUE COLLATE NOCASE
                    CHECK (length(name) BETWEEN 1 AND 100),
                created REAL NOT NULL
            )
            """,
            """
            CREATE TABLE attempts (
                id INTEGER PRIMARY KEY,
                trainee_id INTEGER NOT NULL REFERENCES trainees (id),
                exercise TEXT NOT NULL CHECK (length(exercise) BETWEEN 1 AND 100),
                guided INTEGER NOT NULL CHECK (guided IN (0, 1)),
                parameters TEXT NOT NULL,
                seed INTEGER NOT NULL,
                started REAL NOT NULL,
                ended REAL,
                outcome TEXT NOT NULL DEFAULT 'running'
                    CHECK (outcome IN ('running', 'finished', 'interrupted', 'aborted')),
                score TEXT,
                owner TEXT NOT NULL DEFAULT '',
                CHECK ((outcome = 'running') = (ended IS NULL))
            )
            """,
            "CREATE INDEX attempts_by_trainee ON attempts (trainee_id, id)",
            "CREATE INDEX attempts_running ON attempts (outcome) WHERE outcome = 'running'",
            """
            CREATE TABLE samples (
                attempt_id INTEGER NOT NULL REFERENCES attempts (id) ON DELETE CASCADE,
                seq INTEGER NOT NULL,
                t REAL NOT NULL,
                q1 REAL NOT NULL, q2 REAL NOT NULL, q3 REAL NOT NULL,
                q4 REAL NOT NULL, q5 REAL NOT NULL, q6 REAL NOT NULL,
                tip_x REAL NOT NULL, tip_y REAL NOT NULL, tip_z REAL NOT NULL,
                tip_qw REAL NOT NULL, tip_qx REAL NOT NULL, tip_qy REAL NOT NULL,
                tip_qz REAL NOT NULL,
                handle_x REAL NOT NULL, handle_y REAL NOT NULL, handle_z REAL NOT NULL,
                handle_qw REAL NOT NULL, handle_qx REAL NOT NULL, handle_qy REAL NOT NULL,
                handle_qz REAL NOT NULL,
                force_n REAL NOT NULL,
                fixture_errors TEXT NOT NULL,
                status TEXT NOT NULL CHECK (length(status) > 0),
                PRIMARY KEY (attempt_id, seq)
            ) WITHOUT ROWID
            """,
            """
            CREATE TABLE events (
                id INTEGER PRIMARY KEY,
                attempt_id INTEGER NOT NULL REFERENCES attempts (id) ON DELETE CASCADE,
                t REAL NOT NULL,
                kind TEXT NOT NULL CHECK (length(kind) > 0),
                detail TEXT NOT NULL
            )
            """,
            "CREATE INDEX events_by_attempt ON events (attempt_id, id)",
        ),
    ),
    Migration(
        2,
        "attempt_images (an attempt's synthetic-aperture images and measures), image_references",
        (
            """
            CREATE TABLE attempt_images (
                attempt_id INTEGER PRIMARY KEY REFERENCES attempts (id) ON DELETE CASCADE,
                state TEXT NOT NULL CHECK (state IN ('pending', 'done', 'failed')),
                measures TEXT NOT NULL,
                single_png BLOB,
                synthetic_png BLOB,
                error TEXT,
                updated REAL NOT NULL
            )
            """,
            """
            CREATE TABLE image_references (
                key TEXT PRIMARY KEY,
                exercise TEXT NOT NULL,
                result TEXT NOT NULL,
                single_png BLOB NOT NULL,
                synthetic_png BLOB NOT NULL,
                created REAL NOT NULL
            )
            """,
        ),
    ),
)

LATEST_VERSION = MIGRATIONS[-1].version

_VERSION_TABLE = """
CREATE TABLE IF NOT EXISTS schema_version (
    version INTEGER PRIMARY KEY,
    description TEXT NOT NULL,
    applied REAL NOT NULL
)
"""


def current_version(conn: sqlite3.Connection) -> int:
    """The highest applied migration, 0 for a file without the `schema_version` table."""
    exists = conn.execute(
        "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'schema_version'"
    ).fetchone()
    if exists is None:
        return 0
    row = conn.execute("SELECT COALESCE(MAX(version), 0) FROM schema_version").fetchone()
    return int(row[0])


def apply_migrations(
    conn: sqlite3.Connection, migrations: tuple[Migration, ...] = MIGRATIONS
) -> list[int]:
    """Apply every pending migration, each in its own transaction.

    Args:
        conn: A connection in autocommit mode (``isolation_level=None``).
        migrations: The ordered migrations (consecutive versions from 1).

    Returns:
        The versions applied now (empty when the file was up to date).

    Raises:
        sqlite3.Error: A step failed; that migration was rolled back, earlier ones stay.
    """
    applied = []
    for migration in migrations:
        # BEGIN IMMEDIATE takes the write lock first, so two processes opening the same new
        # file cannot both apply a migration: the second re-reads the version and skips it.
        conn.execute("BEGIN IMMEDIATE")
        try:
            conn.execute(_VERSION_TABLE)
            if current_version(conn) >= migration.version:
                conn.execute("COMMIT")
                continue
            for step in migration.steps:
                conn.execute(step)
            conn.execute(
                "INSERT INTO schema_version (version, description, applied) VALUES (?, ?, ?)",
                (migration.version, migration.description, time.time()),
            )
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        applied.append(migration.version)
    return applied
