"""Synthetic-aperture reconstructions in a worker process, one at a time, with progress.

The live panel and the training report reconstruct recorded sweeps while a 500 Hz simulation
runs in the same server. A reconstruction is seconds of small numpy calls: in a thread it would
hold the GIL against the simulation thread, so it runs in its own process instead, spawned (the
server has threads, which fork would copy mid-lock) and niced (the simulation keeps its core).
The process starts on the first job and imports pymust once (≈ 2 s here), then serves every job.

    jobs = shared_jobs()   # or ReconstructionJobs() for a private worker
    request = ReconstructionRequest.from_trace(trace, columns, stratus=..., R_world_ideal=...)
    job = jobs.submit(request)
    jobs.status(job)   # JobStatus: state queued | running | done | failed, progress 0..1, stage
    jobs.status(job).result, .images["synthetic"]   # stratus.json's content, PNG bytes

Jobs are kept in memory (the last `keep` of them); a failed job keeps its error message.
"""

from __future__ import annotations

import contextlib
import itertools
import multiprocessing
import os
import queue
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from app.errors import ExerciseError

from .poses import Sweep

JobState = Literal["queued", "running", "done", "failed"]
#: The worker's niceness increment: the simulation thread wins its core.
WORKER_NICE = 10
#: Jobs kept for `status` (oldest dropped first).
KEEP_JOBS = 32


@dataclass(frozen=True)
class ReconstructionRequest:
    """A recorded sweep and how to reconstruct it (`app.stratus_sa.run.reconstruct_recording`).

    Attributes:
        t, p_world_probe, q_world_probe, q_joints: The recorded poses (`Sweep`), SI, wxyz.
        stratus: The exercise's `[stratus]` table.
        R_world_ideal: The ideal probe orientation (3, 3).
        options: Keyword options of `reconstruct_recording` (tracking_error_um, seed,
            spacing_mm, window_mm, n_speckle).
        source: Named in errors.
    """

    t: np.ndarray
    p_world_probe: np.ndarray
    q_world_probe: np.ndarray
    q_joints: np.ndarray | None
    stratus: dict[str, Any]
    R_world_ideal: np.ndarray
    options: dict[str, Any] = field(default_factory=dict)
    source: str = "recording"

    @classmethod
    def from_trace(
        cls,
        trace: np.ndarray,
        columns: Sequence[str],
        *,
        stratus: dict[str, Any],
        R_world_ideal: np.ndarray,
        options: dict[str, Any] | None = None,
        source: str = "recording",
    ) -> ReconstructionRequest:
        """A request from a trace (`app.recording` columns), from the `[stratus].start` on.

        Raises:
            ExerciseError: If there is no `[stratus]` table or the trace lacks pose columns.
        """
        if not stratus:
            raise ExerciseError(f"{source}: no [stratus] table: nothing to reconstruct")
        missing = {"t", "tip_x", "tip_y", "tip_z", "qw", "qx", "qy", "qz"} - set(columns)
        if missing:
            raise ExerciseError(f"{source}: the trace has no {', '.join(sorted(missing))} column")
        sweep = Sweep.from_trace(trace, columns, start=float(stratus.get("start", 0.0)))
        return cls(
            t=sweep.t,
            p_world_probe=sweep.p_world_probe,
            q_world_probe=sweep.q_world_probe,
            q_joints=sweep.q_joints,
            stratus=dict(stratus),
            R_world_ideal=np.asarray(R_world_ideal, dtype=float),
            options=dict(options or {}),
            source=source,
        )

    def sweep(self) -> Sweep:
        """The recorded poses."""
        return Sweep(self.t, self.p_world_probe, self.q_world_probe, self.q_joints)


@dataclass
class JobStatus:
    """Where a job is.

    Attributes:
        state: queued, running, done or failed.
        progress: Fraction done, 0..1.
        stage: What runs now (simulate, beamform, cyst, done).
        result: stratus.json's content (done), else None.
        images: PNG bytes by name: single, synthetic (done).
        error: The error message (failed).
    """

    state: JobState = "queued"
    progress: float = 0.0
    stage: str = "queued"
    result: dict[str, Any] | None = None
    images: dict[str, bytes] = field(default_factory=dict)
    error: str | None = None

    def public(self) -> dict[str, Any]:
        """JSON-able, without the image bytes (names only)."""
        return {
            "state": self.state,
            "progress": self.progress,
            "stage": self.stage,
            "result": self.result,
            "images": sorted(self.images),
            "error": self.error,
        }


def run_request(
    request: ReconstructionRequest, progress: Any = None
) -> tuple[dict[str, Any], dict[str, bytes]]:
    """Reconstruct a request here (the worker calls this): (result, PNG bytes by name)."""
    from .run import reconstruct_recording

    with tempfile.TemporaryDirectory(prefix="scanguide-stratus-") as folder:
        result = reconstruct_recording(
            request.sweep(),
            stratus=request.stratus,
            R_world_ideal=request.R_world_ideal,
            out=folder,
            source=request.source,
            progress=progress,
            **request.options,
        )
        names = ("single", "synthetic")
        images = {name: (Path(folder) / f"{name}.png").read_bytes() for name in names}
    return result, images


def _worker(requests: Any, events: Any) -> None:
    """The worker process: one job at a time from `requests`, events back on `events`."""
    with contextlib.suppress(OSError):  # not permitted: run at the same priority
        os.nice(WORKER_NICE)
    while True:
        item = requests.get()
        if item is None:
            return
        job_id, request = item
        events.put((job_id, "running", 0.0, "simulate"))

        def progress(fraction: float, stage: str, job_id: int = job_id) -> None:
            events.put((job_id, "running", float(fraction), stage))

        try:
            result, images = run_request(request, progress)
        except Exception as error:  # every failure is reported, and the worker serves on
            events.put((job_id, "failed", 1.0, f"{type(error).__name__}: {error}"))
        else:
            events.put((job_id, "done", 1.0, (result, images)))


class ReconstructionJobs:
    """A queue of reconstructions served by one worker process (see the module docstring)."""

    def __init__(self, *, keep: int = KEEP_JOBS) -> None:
        self._keep = keep
        self._lock = threading.Lock()
        self._jobs: OrderedDict[int, JobStatus] = OrderedDict()
        self._ids = itertools.count(1)
        self._context = multiprocessing.get_context("spawn")
        self._process: Any = None
        self._requests: Any = None
        self._events: Any = None
        self._reader: threading.Thread | None = None

    def _start(self) -> None:
        self._requests = self._context.Queue()
        self._events = self._context.Queue()
        self._process = self._context.Process(
            target=_worker, args=(self._requests, self._events), name="stratus-worker", daemon=True
        )
        self._process.start()
        self._reader = threading.Thread(target=self._read, name="stratus-events", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        events, process = self._events, self._process
        while True:
            try:
                job_id, state, fraction, payload = events.get(timeout=0.5)
            except queue.Empty:
                if not process.is_alive():
                    self._fail_unfinished(f"the worker process exited ({process.exitcode})")
                    return
                continue
            except (EOFError, OSError):
                return
            with self._lock:
                job = self._jobs.get(job_id)
                if job is None:
                    continue
                job.state, job.progress = state, fraction
                if state == "running":
                    job.stage = str(payload)
                elif state == "failed":
                    job.stage, job.error = "failed", str(payload)
                else:
                    job.stage = "done"
                    job.result, job.images = payload

    def _fail_unfinished(self, message: str) -> None:
        with self._lock:
            for job in self._jobs.values():
                if job.state in ("queued", "running"):
                    job.state, job.stage, job.error = "failed", "failed", message
            self._process = None

    def submit(self, request: ReconstructionRequest) -> int:
        """Queue a reconstruction; returns its job id."""
        with self._lock:
            if self._process is None or not self._process.is_alive():
                self._start()
            job_id = next(self._ids)
            self._jobs[job_id] = JobStatus()
            while len(self._jobs) > self._keep:
                self._jobs.popitem(last=False)
            self._requests.put((job_id, request))
        return job_id

    def status(self, job_id: int) -> JobStatus | None:
        """A copy of the job's status (None: unknown or dropped)."""
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                return None
            return JobStatus(
                job.state, job.progress, job.stage, job.result, dict(job.images), job.error
            )

    def close(self, timeout: float = 5.0) -> None:
        """Stop the worker (a running job is abandoned)."""
        with self._lock:
            process, requests = self._process, self._requests
            self._process = None
        if process is None:
            return
        requests.put(None)
        process.join(timeout)
        if process.is_alive():
            process.terminate()
            process.join(timeout)


_shared: ReconstructionJobs | None = None
_shared_lock = threading.Lock()


def shared_jobs() -> ReconstructionJobs:
    """The process's one job queue (created on first use): the server's panels and the training
    report share one worker, so two reconstructions never compete for the simulation's cores."""
    global _shared
    with _shared_lock:
        if _shared is None:
            _shared = ReconstructionJobs()
        return _shared
