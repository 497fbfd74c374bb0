"""The live B-mode image, fed by the simulation's snapshots (never by MuJoCo).

At `rate` Hz a thread takes the latest snapshot's probe-tip pose and contact force, and a worker
*process* synthesises the image (app/ultrasound): ~8 ms of numpy per frame would otherwise hold
the GIL in chunks long enough to make the 2 ms control cycle overrun. No contact, no image, as
with no gel. The newest frame is kept with the snapshot sequence number it belongs to; PNG bytes
are encoded on demand and cached.
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection

import numpy as np
from PIL import Image

from app.rotations import quat_to_mat
from app.runtime import SimulationRunner
from app.ultrasound import MIN_CONTACT_FORCE, BModeImager, Phantom


def _image_worker(conn: Connection, seed: int) -> None:
    """The worker process: (position, rotation matrix, force) in, pixels or None out."""
    imager = BModeImager(Phantom(seed=seed))
    while True:
        request = conn.recv()
        if request is None:
            return
        position, R, force = request
        conn.send(imager.image_or_none(position, R, force))


@dataclass(frozen=True)
class Frame:
    """One B-mode frame: pixels (rows = depth, cols = lateral), or None without contact."""

    seq: int
    time: float
    pixels: np.ndarray | None
    tip_position: tuple[float, float, float]
    tip_wxyz: tuple[float, float, float, float]
    contact_force: float = 0.0

    @property
    def inputs(self) -> tuple[object, ...]:
        """What the image depends on: the tip pose and the contact force."""
        return (self.tip_position, self.tip_wxyz, self.contact_force)


class ImagingService:
    """Synthesises the B-mode image of the latest state at a fixed rate, on its own thread.

    Args:
        runner: The simulation (read through `runner.latest` only).
        rate: Frames per second.
        seed: Phantom seed (same seed, same tissue, same image).
    """

    def __init__(self, runner: SimulationRunner, *, rate: float = 30.0, seed: int = 0) -> None:
        self.runner = runner
        self.rate = rate
        self.seed = seed
        # Geometry (shape, pixel ↔ world) for the views; the worker has its own copy.
        self.imager = BModeImager(Phantom(seed=seed))
        self._conn: Connection | None = None
        self._worker: multiprocessing.process.BaseProcess | None = None
        self._request_lock = threading.Lock()
        self._frame: Frame | None = None
        self._png: tuple[int, bytes] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = 0

    def start(self) -> None:
        if self._thread is not None:
            return
        # spawn, not fork: this process already runs threads (simulation, servers).
        context = multiprocessing.get_context("spawn")
        parent, child = context.Pipe()
        self._worker = context.Process(
            target=_image_worker, args=(child, self.seed), name="bmode", daemon=True
        )
        self._worker.start()
        self._conn = parent
        self._thread = threading.Thread(target=self._run, name="imaging", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if self._conn is not None:
            with contextlib.suppress(BrokenPipeError, OSError):  # the worker may be gone
                self._conn.send(None)
        if self._worker is not None:
            self._worker.join(5.0)
            if self._worker.is_alive():
                self._worker.terminate()
            self._worker = None
        self._conn = None

    @property
    def latest(self) -> Frame | None:
        return self._frame

    def render_now(self) -> Frame:
        """Synthesise the frame of the current snapshot (also what the thread does)."""
        snapshot = self.runner.latest
        previous = self._frame
        if previous is not None and previous.inputs == (
            snapshot.tip_position,
            snapshot.tip_wxyz,
            snapshot.contact_force,
        ):
            return previous  # nothing moved (paused): the same image, not a new frame
        if self._conn is None:
            raise RuntimeError("the imaging service is not started")
        pixels = None
        if snapshot.contact_force >= MIN_CONTACT_FORCE:  # no contact: no image, no round trip
            request = (
                np.asarray(snapshot.tip_position),
                quat_to_mat(np.asarray(snapshot.tip_wxyz)),
                snapshot.contact_force,
            )
            with self._request_lock:  # the thread and a caller may both ask
                self._conn.send(request)
                pixels = self._conn.recv()  # waits without the GIL
        frame = Frame(
            seq=snapshot.seq,
            time=snapshot.time,
            pixels=pixels,
            tip_position=snapshot.tip_position,
            tip_wxyz=snapshot.tip_wxyz,
            contact_force=snapshot.contact_force,
        )
        self._frame = frame
        self.frames += 1
        return frame

    def png(self, frame: Frame) -> bytes | None:
        """PNG of a frame (cached for the newest), or None without contact."""
        if frame.pixels is None:
            return None
        with self._lock:
            if self._png is None or self._png[0] != frame.seq:
                buffer = io.BytesIO()
                Image.fromarray(frame.pixels).save(buffer, format="PNG")  # uint8 2-D: gray
                self._png = (frame.seq, buffer.getvalue())
            return self._png[1]

    def _run(self) -> None:
        period = 1.0 / self.rate
        next_time = time.perf_counter()
        while not self._stop.is_set():
            self.render_now()
            next_time += period
            delay = next_time - time.perf_counter()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_time = time.perf_counter()  # behind: skip, do not queue frames up
