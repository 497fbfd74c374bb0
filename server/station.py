"""A training station: one trainee's attempt in a process of its own.

Why a process: four 500 Hz simulation threads in one Python process share one GIL, and
measured on the 2-core VM they ran at 93 % of real time with half their cycles late; four
processes held 500 Hz. So each attempt gets its own simulation thread, image worker and
3-D view (viser, on a port of its own) in its own process, and the trainee's browser talks to
that view directly. The records go into the same SQLite file (WAL: one writer at a time,
readers never blocked).

`station_main` is the child's entry point. The parent (`server.stations.StationPool`) sends
requests down a pipe and gets one reply each:

    ("finish",)  → ("ok", None)        samples flushed, scored, marked finished; then it exits
    ("abort",)   → ("ok", None)        marked aborted; then it exits
    ("watch",)   → ("ok", url)         a read-only view of the same simulation (made once)
    ("status",)  → ("ok", {...})       t [s], running score (None until scorable), status
    ("stats", n) → ("ok", {...})       cycles, overruns, t [s] and the lateness of the last n
                                       cycles [s] (benchmarks)

A parent that dies (even by ``kill -9``) closes the pipe: the station then flushes what it
has, marks the attempt interrupted and exits, so no station outlives its server.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: How often the running score is recomputed from the stored samples [s].
RUNNING_SCORE_PERIOD = 2.0
#: A station's B-mode frame rate and 3-D view update rate [Hz] (see `bench_stations`).
IMAGE_RATE = 30.0
RENDER_HZ = 30.0


@dataclass(frozen=True)
class StationConfig:
    """What a station runs (picklable: it crosses into the child process).

    Attributes:
        db_path: The training records (SQLite file).
        trainee_id: Who makes the attempt.
        exercise: The exercise's name.
        guided: Virtual fixtures on (False: off, still measured and scored).
        overrides: ``--set``-style overrides (a plan step's).
        plan_step: ``(plan, step)`` when the attempt is a step of a training plan.
        host: Interface the station's views bind to (the server's own).
        server_ports: The parent server's ports (their pages are trusted origins).
        allow_origins: Extra trusted origins (the server's ``--allow-origin``).
        token: The server's access token (None on loopback).
        image_rate: B-mode frames per second [Hz].
        render_hz: 3-D view updates per second [Hz].
    """

    db_path: str
    trainee_id: int
    exercise: str
    guided: bool
    overrides: tuple[str, ...] = ()
    plan_step: tuple[str, str] | None = None
    host: str = "127.0.0.1"
    server_ports: tuple[int, ...] = ()
    allow_origins: tuple[str, ...] = ()
    token: str | None = None
    image_rate: float = IMAGE_RATE
    render_hz: float = RENDER_HZ


def station_main(conn: Connection, config: StationConfig) -> None:
    """Run one attempt until the parent asks to finish or abort it, or goes away.

    Sends ``("ready", {"attempt_id", "url", "pid"})`` once the view serves, or
    ``("error", message)`` if the attempt cannot start (nothing is left running).
    """
    # Ctrl-C in a terminal reaches the whole process group: the server decides what happens
    # to a running attempt (it aborts it through the pipe), not the interrupt.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING)
    sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (viser's banner; errors go to stderr)
    try:
        station = _Station(config)
    except Exception as exc:  # Reported to the parent, which turns it into a 4xx/5xx.
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        conn.close()
        return
    try:
        conn.send(("ready", {"attempt_id": station.attempt_id, "url": station.url, "pid": _pid()}))
        gc.freeze()  # as in `scanguide serve`: keep the long-lived objects out of full passes
        station.serve(conn)
    finally:
        station.stop()
        conn.close()


def _pid() -> int:
    return os.getpid()


class _Station:
    """The parts of one station (built in the child process)."""

    def __init__(self, config: StationConfig) -> None:
        from app.runtime import SimulationRunner
        from app.training.attempts import AttemptRecording
        from app.training.store import TrainingStore

        from .imaging import ImagingService
        from .security import AccessPolicy
        from .viser_app import ViserApp

        self.config = config
        self._parts = contextlib.ExitStack()
        self._score: float | None = None
        self._score_lock = threading.Lock()
        self._watch: Any = None
        self.ended = False
        try:
            self.store = TrainingStore(config.db_path)
            self._parts.callback(self.store.close)
            self.store.trainee(config.trainee_id)  # unknown: fails before anything runs
            self.session = SimulationRunner.new_session(config.exercise, config.overrides)
            self.runner = SimulationRunner(config.exercise)
            self.runner.start()
            self._parts.callback(self.runner.stop)
            self.imaging = ImagingService(self.runner, rate=config.image_rate)
            self.imaging.start()
            self._parts.callback(self.imaging.stop)
            self.access = AccessPolicy(
                config.host,
                ports=config.server_ports,
                allow_origins=config.allow_origins,
                token=config.token,
            )
            self.recording = AttemptRecording(
                self.store,
                self.session,
                trainee_id=config.trainee_id,
                guided=config.guided,
                overrides=config.overrides,
                plan_step=config.plan_step,
            )
            self.attempt_id = self.recording.attempt.id
            self.runner.run_session(self.session, self.recording)
            self.view = ViserApp(
                self.runner,
                host=config.host,
                port=0,
                imaging=self.imaging,
                access=self.access,
                render_hz=config.render_hz,
                mode="train",
                notes=self.notes,
            )
            self._parts.callback(self.view.stop)
            self.view.start()
        except BaseException:
            self._end("abort")
            self._parts.close()
            raise

    @property
    def url(self) -> str:
        return self.access.url_with_token(self.view.url)

    def notes(self) -> str:
        """The panel's top line: whose attempt, and the score so far."""
        with self._score_lock:
            score = self._score
        mode = "guided" if self.config.guided else "unguided"
        shown = "—" if score is None else f"{score:.0f} / 100"
        return f"**attempt {self.attempt_id}** ({mode}) · score so far: **{shown}**"

    def serve(self, conn: Connection) -> None:
        """Answer the parent's requests; rescore every `RUNNING_SCORE_PERIOD` s meanwhile."""
        next_score = time.monotonic() + RUNNING_SCORE_PERIOD
        while not self.ended:
            try:
                ready = conn.poll(max(0.0, next_score - time.monotonic()))
                request = conn.recv() if ready else None
            except (EOFError, OSError):  # The server is gone: keep what was recorded.
                self._end("interrupt")
                return
            if request is None:
                self._rescore()
                next_score = time.monotonic() + RUNNING_SCORE_PERIOD
                continue
            try:
                reply: tuple[str, Any] = ("ok", self._answer(*request))
            except Exception as exc:  # One bad request must not end the attempt.
                reply = ("error", f"{type(exc).__name__}: {exc}")
            with contextlib.suppress(OSError):
                conn.send(reply)

    def _answer(self, request: str, *args: Any) -> Any:
        if request in ("finish", "abort"):
            self._end(request)
            return None
        if request == "watch":
            return self._watch_url()
        if request == "status":
            snapshot = self.runner.latest
            with self._score_lock:
                score = self._score
            t = snapshot.time - self.recording.t0
            return {"t": t, "score": score, "status": snapshot.status}
        if request == "stats":
            snapshot = self.runner.latest
            last = int(args[0]) if args else 0
            lateness = self.runner.cycle_lateness()[-last:] if last > 0 else np.zeros(0)
            return {
                "t": snapshot.time,
                "cycles": snapshot.cycles,
                "overruns": snapshot.overruns,
                "lateness": list(map(float, lateness)),
            }
        raise ValueError(f"unknown station request {request!r}")

    def _rescore(self) -> None:
        from app.training.attempts import score_stored_attempt
        from app.training.trace import ScoringError

        try:
            total = score_stored_attempt(self.store, self.attempt_id, self.session.exercise).total
        except ScoringError:  # Too few samples yet.
            return
        with self._score_lock:
            self._score = float(total)

    def _watch_url(self) -> str:
        from .viser_app import ViserApp

        if self._watch is None:
            self._watch = ViserApp(
                self.runner,
                host=self.config.host,
                port=0,
                imaging=self.imaging,
                access=self.access,
                render_hz=self.config.render_hz,
                mode="watch",
                notes=self.notes,
            )
            self._parts.callback(self._watch.stop)
            self._watch.start()
        return self.access.url_with_token(self._watch.url)

    def _end(self, how: str) -> None:
        """Detach the recording and end it: finished (scored), aborted or interrupted."""
        if self.ended:
            return
        self.ended = True
        recording = getattr(self, "recording", None)
        if recording is None:
            return
        runner = getattr(self, "runner", None)
        if runner is not None and runner.running:
            with contextlib.suppress(Exception):
                runner.detach_recorder(recording)
        if how == "finish":
            try:
                recording.finish()
            except Exception:  # e.g. too short to score: ended as aborted, and reported
                with contextlib.suppress(Exception):
                    self.store.abort_attempt(self.attempt_id)
                raise
        elif how == "abort":
            recording.abort()
        else:
            recording.interrupt()

    def stop(self) -> None:
        self._parts.close()
