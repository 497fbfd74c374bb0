"""Reconstructing the live session's STRATUS sweep: the panel's button and the HTTP API share it.

The running session's trace comes over from the simulation thread (`SimulationRunner.
recorded_trace`: views of the recorder's blocks, nothing more on that thread); the request is built
here, on the caller's thread, and reconstructed in the process-wide worker
(`app.stratus_sa.jobs.shared_jobs`: one niced process, so the 500 Hz loop keeps its core).

One live reconstruction at a time: while one is queued or running, `submit` refuses another
(`ReconstructionBusyError`, naming the job), so a double click or a script's retry never queues a
second one.

    live = LiveReconstructions(runner)
    job = live.submit(tracking_error_um=20.0, seed=1)
    live.status(job)   # app.stratus_sa.jobs.JobStatus, None for a job not submitted here
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

from app.errors import ScanguideError
from app.runtime import SimulationRunner

if TYPE_CHECKING:  # app.stratus_sa loads pymust and matplotlib (~1 s): only on the first submit
    from app.stratus_sa.jobs import JobStatus, ReconstructionJobs, ReconstructionRequest

#: Job ids kept for `status` (the worker's own store keeps the results, `KEEP_JOBS` of them).
KEEP_IDS = 32


class NoStratusError(ScanguideError):
    """The running exercise has no ``[stratus]`` table: there is no sweep to reconstruct."""


class ReconstructionBusyError(ScanguideError):
    """A live reconstruction is queued or running.

    Attributes:
        job: Its id.
    """

    def __init__(self, job: int) -> None:
        super().__init__(f"reconstruction {job} is still running: wait for it to finish")
        self.job = job


class LiveReconstructions:
    """Reconstructions of the running session's sweep, one at a time (thread-safe).

    Args:
        runner: The simulation thread's owner.
        jobs: Where to reconstruct (None: the process's shared worker, started on first use).
    """

    def __init__(self, runner: SimulationRunner, *, jobs: ReconstructionJobs | None = None) -> None:
        self.runner = runner
        self._jobs = jobs
        self._submitting = threading.Lock()  # one submit at a time
        self._lock = threading.Lock()  # guards _ids only: readers never wait for a submit
        self._ids: list[int] = []  # submitted here, oldest first

    @property
    def jobs(self) -> ReconstructionJobs:
        if self._jobs is None:
            from app.stratus_sa.jobs import shared_jobs

            self._jobs = shared_jobs()
        return self._jobs

    def request(self, *, tracking_error_um: float = 0.0, seed: int = 0) -> ReconstructionRequest:
        """The running session's sweep so far, from its ``[stratus].start`` on.

        Raises:
            NoStratusError: The exercise has no ``[stratus]`` table.
            CommandTimeoutError, RuntimeError: The simulation thread did not hand the trace over.
        """
        from app.stratus_sa.jobs import ReconstructionRequest

        recorded = self.runner.recorded_trace()
        if not recorded.stratus:
            raise NoStratusError(
                f"exercise {recorded.exercise!r} has no [stratus] table: no sweep to reconstruct;"
                " load stratus_line or stratus_force"
            )
        return ReconstructionRequest.from_trace(
            recorded.trace,
            recorded.columns,
            stratus=dict(recorded.stratus),
            R_world_ideal=recorded.R_world_start,
            options={"tracking_error_um": float(tracking_error_um), "seed": int(seed)},
            source=f"exercise {recorded.exercise!r}",
        )

    def running(self) -> int | None:
        """The live job queued or running, if any."""
        with self._lock:
            ids = list(self._ids)
        if not ids:  # (nothing submitted: nothing imported yet either)
            return None
        for job in reversed(ids):
            status = self.jobs.status(job)
            if status is not None and status.state in ("queued", "running"):
                return job
        return None

    def submit(self, *, tracking_error_um: float = 0.0, seed: int = 0) -> int:
        """Reconstruct the sweep recorded so far; returns the job id.

        Raises:
            ReconstructionBusyError: A live reconstruction is queued or running (nothing queued).
            NoStratusError: The exercise has no ``[stratus]`` table.
        """
        with self._submitting:  # a second click waits for the first's submit, then refuses
            busy = self.running()
            if busy is not None:
                raise ReconstructionBusyError(busy)
            job = self.jobs.submit(self.request(tracking_error_um=tracking_error_um, seed=seed))
            with self._lock:
                self._ids.append(job)
                del self._ids[:-KEEP_IDS]
            return job

    def status(self, job: int) -> JobStatus | None:
        """The job's status; None for a job not submitted here (or dropped since)."""
        with self._lock:
            known = job in self._ids
        return self.jobs.status(job) if known else None

    def latest(self) -> tuple[int, JobStatus] | None:
        """The newest live job and its status, if any."""
        with self._lock:
            job = self._ids[-1] if self._ids else None
        if job is None:
            return None
        status = self.jobs.status(job)
        return None if status is None else (job, status)
