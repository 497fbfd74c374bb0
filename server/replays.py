"""Replays of recorded attempts for the server: each in a process of its own (`server.replay`).

A replay never touches a live simulation: it reads the attempt's samples from the training
file and poses its own model. It runs in its own process so that its rendering and B-mode
synthesis never take the GIL from the server's 500 Hz loop. One replay per attempt is kept
(a second visit reuses it); past `MAX_REPLAYS` the least recently opened one is stopped.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from pathlib import Path

from app.errors import ScanguideError

from .children import spawn_child, stop_child
from .replay import replay_main

#: Replays kept running at once.
MAX_REPLAYS = 4
#: A replay has this long to come up [s].
START_TIMEOUT = 60.0


class ReplayError(ScanguideError):
    """A replay could not be started; the message says why (e.g. an attempt without samples)."""


@dataclass
class _Replay:
    process: BaseProcess
    conn: Connection
    url: str


class ReplayPool:
    """Replay processes, started on demand.

    Args:
        db_path: The training records (SQLite file).
        host: The interface the replays bind to (the server's own).
        server_ports: The server's own ports (trusted origins).
        allow_origins: Extra trusted origins.
        token: The server's access token (None on loopback).
        max_replays: Most replays running at once.
    """

    def __init__(
        self,
        db_path: str | Path,
        *,
        host: str = "127.0.0.1",
        server_ports: Sequence[int] = (),
        allow_origins: Sequence[str] = (),
        token: str | None = None,
        max_replays: int = MAX_REPLAYS,
    ) -> None:
        if max_replays < 1:
            raise ValueError(f"max_replays must be at least 1, got {max_replays!r}")
        self.db_path = str(db_path)
        self.host = host
        self.server_ports = tuple(server_ports)
        self.allow_origins = list(allow_origins)
        self.token = token
        self.max_replays = max_replays
        self._lock = threading.Lock()
        self._replays: OrderedDict[int, _Replay] = OrderedDict()

    def url(self, attempt_id: int) -> str:
        """The address of the attempt's replay, started if it is not running.

        Raises:
            ReplayError: it could not start (an unknown attempt, one without samples, …).
        """
        with self._lock:
            replay = self._replays.get(attempt_id)
            if replay is not None and replay.process.is_alive():
                self._replays.move_to_end(attempt_id)
                return replay.url
            if replay is not None:
                self._stop(attempt_id)
            replay = self._start(attempt_id)
            self._replays[attempt_id] = replay
            while len(self._replays) > self.max_replays:
                self._stop(next(iter(self._replays)))
            return replay.url

    def _start(self, attempt_id: int) -> _Replay:
        process, conn, url = spawn_child(
            replay_main,
            (self.db_path, attempt_id, self.host, self.allow_origins),
            kwargs={"token": self.token, "server_ports": self.server_ports},
            name=f"replay-{attempt_id}",
            daemon=True,
            timeout=START_TIMEOUT,
            error=ReplayError,
            what=f"the replay of attempt {attempt_id}",
        )
        return _Replay(process=process, conn=conn, url=str(url))

    def _stop(self, attempt_id: int) -> None:
        replay = self._replays.pop(attempt_id)
        stop_child(replay.process, replay.conn, "stop", timeout=5.0)

    def close(self) -> None:
        """Stop every replay."""
        with self._lock:
            for attempt_id in list(self._replays):
                self._stop(attempt_id)
