"""The operator's browser view: a viser server over a `SimulationRunner`.

Threads (none of them touches MuJoCo data; only the simulation thread does):

- viser's event loop and thread pool run the callbacks. GUI callbacks call the command methods
  below, which call the runner's public API. Gizmo drag events are only queued (async callback,
  so they stay in phase order).
- the *handle relay* thread forwards queued drag samples to `runner.set_handle` /
  `runner.release_handle`, coalescing a backlog of updates to the newest pose.
- the *render* thread reads `runner.latest` at `render_hz` and is the only writer of scene and
  GUI handles: robot meshes, the gizmo (when nobody drags), fixture drawings, readouts, plot,
  and the probe's outputs (`ProbeView`: the B-mode image at ≤ 15 Hz from `imaging.latest`, in
  the panel and as a plane at the probe; the contact-force arrow; the STRATUS readout) and the
  STRATUS reconstruction's progress, images and numbers (`StratusReconstructionPanel`, whose
  button only submits to the worker process).

Usage::

    runner = SimulationRunner("stratus_line"); runner.start()
    app = ViserApp(runner, port=8080); app.start()   # open app.url
    ...
    app.stop(); runner.stop()
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, Literal

import viser

from app.errors import ScanguideError
from app.exercise import load_exercise
from app.model import load_model
from app.runtime import (
    BROWSER_HOLDER_PREFIX,
    HANDLE_HOLD_TIMEOUT,
    HandleBusyError,
    SimulationRunner,
    Snapshot,
)

from .imaging import ImagingService
from .security import AccessPolicy
from .stratus_live import LiveReconstructions
from .viser_fixtures import FixtureLayer
from .viser_guard import guarded
from .viser_gui import ControlPanel, fixture_structure
from .viser_hand import DragPhase, DragSample, HandleGizmo, HandleMarker, HandView
from .viser_probe import ProbeView
from .viser_scene import RobotView, apply_default_camera, default_camera, set_client_camera
from .viser_stratus import StratusReconstructionPanel

log = logging.getLogger(__name__)

__all__ = ["ReadOnlyViewError", "ViewMode", "ViserApp", "default_camera", "running_view"]

#: What a view may do. "operate": everything (the shared demo). "train": one attempt at one
#: exercise, so the exercise and reset are locked (they would end the recorded run). "watch":
#: nothing; an instructor sees the hand as a marker, not a gizmo, and every widget is disabled.
ViewMode = Literal["operate", "train", "watch"]
_LOCKED: dict[str, frozenset[str]] = {
    "operate": frozenset(),
    "train": frozenset({"exercise", "reset"}),
    "watch": frozenset({"all"}),
}

_SLOW_PERIOD = 0.1  # [s]: readouts, plot and widget sync at 10 Hz.
_RENEW_PERIOD = HANDLE_HOLD_TIMEOUT / 4  # [s]: a drag in progress renews its hold this often.


class ReadOnlyViewError(ScanguideError):
    """A command this view's mode does not allow (the message names the command and mode)."""


class ViserApp:
    """Browser teleoperation: the 3-D scene, the 6-DoF handle and the control panel.

    Args:
        runner: The simulation thread's owner (already started, or started later).
        host: Interface to serve on.
        port: TCP port (0: any free port; a busy port makes viser try the next ones, so read
            :attr:`url`).
        render_hz: Scene update rate, [Hz] (30–60 is plenty; drags arrive at ~20 Hz).
        imaging: The B-mode image source, shown in the panel and as a plane at the probe
            (None: no image, the panel shows a placeholder).
        access: Who may load the page and open its WebSocket (`server.security`); by default
            this server's own origin on ``host``, with a token when ``host`` is not loopback.
            The bound port is added to it.
        mode: What this view may do (:data:`ViewMode`).
        notes: Markdown shown at the top of the panel, refreshed at 10 Hz by the render
            thread (e.g. an attempt's running score); None: no notes.
        reconstructions: The live STRATUS reconstructions behind the panel's "Reconstruct
            sweep" (`server.stratus_live`), shared with the HTTP API (None: this view's own).
    """

    def __init__(
        self,
        runner: SimulationRunner,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        render_hz: float = 30.0,
        imaging: ImagingService | None = None,
        access: AccessPolicy | None = None,
        mode: ViewMode = "operate",
        notes: Callable[[], str] | None = None,
        reconstructions: LiveReconstructions | None = None,
    ) -> None:
        if mode not in _LOCKED:
            raise ValueError(f"mode must be one of {sorted(_LOCKED)}, got {mode!r}")
        if not 1.0 <= render_hz <= 240.0:
            raise ValueError(f"render_hz must be in [1, 240] Hz, got {render_hz!r}")
        self.runner = runner
        self.imaging = imaging
        self.render_hz = render_hz
        self.mode = mode
        self._notes = notes
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._samples: queue.SimpleQueue[DragSample] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._drag_holder: str | None = None  # holder of an accepted drag in progress
        self._renewed = 0.0  # time.monotonic() of its last renewal, [s]
        #: When a drag ends, put the handle back on the probe (the panel's checkbox).
        self.snap_back = True

        snapshot = runner.latest
        self.access = access if access is not None else AccessPolicy(host, ports=[port])
        with guarded(self.access):
            self.server = viser.ViserServer(host=host, port=port, label="scanguide", verbose=False)
        self.access.allow_port(self.server.get_port())
        try:
            apply_default_camera(self.server)
            self.server.on_client_connect(set_client_camera)
            self.server.on_client_disconnect(self._on_disconnect)
            # The geometry: the model (not data) of the exercise's scene, in this thread.
            self.robot = RobotView(self.server, load_model(load_exercise(snapshot.exercise).scene))
            self.gizmo: HandleGizmo | HandleMarker = (
                HandleMarker(self.server)
                if mode == "watch"
                else HandleGizmo(self.server, on_sample=self._samples.put)
            )
            self.gizmo.show(snapshot.handle_position, snapshot.handle_wxyz)
            self.hand = HandView(self.server, self.robot.model)
            self.hand.update(snapshot)
            self.fixtures = FixtureLayer(self.server, site_pose=self.robot.site_pose)
            self.robot.update(snapshot)
            self.fixtures.sync(snapshot)  # Nodes exist before the first render tick.
            self.notes = None if notes is None else self.server.gui.add_markdown(notes(), order=-1)
            self.panel = ControlPanel(
                self.server,
                commands=self,
                snapshot=snapshot,
                rate_hz=render_hz,
                locked=_LOCKED[mode],
            )
            # A watcher's sliders would change the trainee's image: watchers get none.
            self.probe = ProbeView(
                self.server,
                imaging=imaging,
                snapshot=snapshot,
                order=4.5,
                controls=mode != "watch",
            )
            self.reconstructions = reconstructions or LiveReconstructions(runner)
            self.stratus = StratusReconstructionPanel(
                self.server,
                folder=self.probe.stratus_folder,
                live=self.reconstructions,
                enabled=mode != "watch",
            )
        except BaseException:
            self.server.stop()  # Don't leak the port on a failed construction.
            raise

    @property
    def url(self) -> str:
        """Address of the viewer, e.g. ``http://127.0.0.1:8080``."""
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    @property
    def alive(self) -> bool:
        """Whether viser's server thread and this app's threads are running (for health)."""
        thread = getattr(self.server._websock_server, "_server_thread", None)
        serving = thread is not None and thread.is_alive()
        return serving and bool(self._threads) and all(t.is_alive() for t in self._threads)

    # ----- lifecycle ----------------------------------------------------------------------

    def start(self) -> None:
        """Start the render and handle-relay threads (daemons). Idempotent."""
        if self._threads:
            return
        self._stop.clear()
        for target, name in (
            (self._render_loop, "viser-render"),
            (self._relay_loop, "viser-handle"),
        ):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self) -> None:
        """Stop the threads and the viser server (frees the port)."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads.clear()
        self.server.stop()

    # ----- commands (any thread; each raises the runner's error on bad input) -----------------

    def _allow(self, command: str) -> None:
        locked = _LOCKED[self.mode]
        if "all" in locked or command in locked:
            raise ReadOnlyViewError(f"{command!r} is not allowed in a {self.mode!r} view")

    def toggle_fixture(self, name: str, enabled: bool) -> None:
        """Enable or disable a fixture."""
        self._allow("fixtures")
        self.runner.patch_fixture(name, enabled=bool(enabled))

    def set_fixture_param(self, name: str, key: str, value: float) -> None:
        """Set one fixture parameter in SI units (``eps`` in [m] or [rad], ``n`` an integer)."""
        self._allow("fixtures")
        self.runner.patch_fixture(name, params={key: int(value) if key == "n" else float(value)})

    def set_controller(self, **values: Any) -> None:
        """Live controller parameters (gain [1/s], speeds [m/s], [rad/s], ``weights`` [6])."""
        self._allow("controller")
        self.runner.set_controller(**values)

    def load_exercise(self, name: str) -> None:
        """Switch exercise (no-op if it is loaded: use `reset`); the render thread rebuilds."""
        self._allow("exercise")
        if name != self.runner.latest.exercise:
            self.runner.load_exercise(name)

    def reset(self) -> None:
        """Reload the current exercise from its file."""
        self._allow("reset")
        self.runner.reset()

    def toggle_pause(self) -> bool:
        """Pause or resume the simulation; returns the new paused state."""
        self._allow("pause")
        paused = not self.runner.latest.paused
        self.runner.pause(paused)
        return paused

    def snap_handle(self) -> None:
        """Put the handle back on the probe tip (the panel's button: a person, who may take
        the handle from a script)."""
        self._allow("snap")
        self.runner.snap_handle(f"{BROWSER_HOLDER_PREFIX}panel", take_over=True)

    def set_snap_back(self, enabled: bool) -> None:
        """Whether a drag's end puts the handle back on the probe (the probe stops where it is)
        or leaves it where the mouse let go (the probe keeps pulling towards it)."""
        self._allow("snap")
        self.snap_back = bool(enabled)

    def drag(
        self,
        *,
        client_id: int | str,
        phase: DragPhase,
        position: tuple[float, float, float],
        wxyz: tuple[float, float, float, float],
    ) -> bool:
        """Apply one gizmo event of a browser: the update handler behind the gizmo.

        "start"/"update" ask for the handle at the pose (m, wxyz, world); the engine turns it
        into a bounded spring, so samples are never differenced here. "end" releases it, after
        putting it back on the probe if `snap_back` is on.

        Returns:
            False if another holder has the handle (the drag is ignored; the render thread
            puts the gizmo back at the real handle pose), else True.
        """
        if self.mode == "watch":
            return False  # (a marker sends no drags; this guards the method itself)
        holder = f"{BROWSER_HOLDER_PREFIX}{client_id}"
        if phase == "end":
            with self._lock:
                dragged = self._drag_holder == holder
                if dragged:
                    self._drag_holder = None
            # Only the end of this client's own drag snaps: a closed tab that dragged nothing
            # sends an "end" too, and must not touch the handle.
            if self.snap_back and dragged:
                with contextlib.suppress(HandleBusyError):  # someone else's: not ours to move
                    self.runner.snap_handle(holder)
            self.runner.release_handle(holder)
            return True
        try:
            if phase == "start":  # A person at the view takes the handle from a script.
                self.runner.take_handle(holder, take_over=True)
            self.runner.set_handle(position, wxyz, holder=holder)
        except HandleBusyError:
            return False
        with self._lock:
            self._drag_holder, self._renewed = holder, time.monotonic()
        return True

    def _dragging(self) -> bool:
        with self._lock:
            return self._drag_holder is not None

    def _renew_drag(self) -> None:
        """Keep a drag's hold while the mouse button is down, moving or not (relay thread)."""
        with self._lock:
            holder = self._drag_holder
            due = holder is not None and time.monotonic() - self._renewed >= _RENEW_PERIOD
        if not due or holder is None:
            return
        held = self.runner.renew_handle(holder)
        with self._lock:
            self._renewed = time.monotonic()
            if not held and self._drag_holder == holder:
                self._drag_holder = None  # lost (e.g. exercise reloaded): the gizmo follows again

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        # A closed tab sends no drag end: release its hold (harmless if it held nothing).
        self._samples.put(DragSample("end", int(client.client_id), (0.0, 0.0, 0.0), (1, 0, 0, 0)))

    # ----- threads -----------------------------------------------------------------------

    def _relay_loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._renew_drag()
            except Exception as exc:  # Stopped runner: the next sample will tell.
                log.warning("handle renewal failed: %s", exc)
            try:
                batch = [self._samples.get(timeout=0.1)]
            except queue.Empty:
                continue
            while True:
                try:
                    batch.append(self._samples.get_nowait())
                except queue.Empty:
                    break
            merged: list[DragSample] = []
            for sample in batch:  # Only the newest of consecutive updates matters.
                last = merged[-1] if merged else None
                same = last is not None and last.client_id == sample.client_id
                if same and last is not None and last.phase == sample.phase == "update":
                    merged[-1] = sample
                else:
                    merged.append(sample)
            for sample in merged:
                try:
                    self.drag(
                        client_id=sample.client_id,
                        phase=sample.phase,
                        position=sample.position,
                        wxyz=sample.wxyz,
                    )
                except Exception as exc:  # Bad pose, stopped runner: drop the sample.
                    log.warning("handle sample dropped: %s", exc)

    def _render_loop(self) -> None:
        period = 1.0 / self.render_hz
        next_tick = time.perf_counter()
        last_seq, last_slow = -1, 0.0
        while not self._stop.is_set():
            snapshot = self.runner.latest
            if snapshot.seq != last_seq:
                last_seq = snapshot.seq
                now = time.perf_counter()
                slow = now - last_slow >= _SLOW_PERIOD
                if slow:
                    last_slow = now
                try:
                    self.render(snapshot, slow=slow)
                except Exception:  # Keep drawing: one bad frame must not freeze every browser.
                    log.exception("render failed")
            next_tick += period
            delay = next_tick - time.perf_counter()
            if delay < -period:  # Far behind: don't try to catch up.
                next_tick, delay = time.perf_counter(), 0.0
            self._stop.wait(max(delay, 0.0))

    def render(self, snapshot: Snapshot, *, slow: bool = True) -> None:
        """Draw one snapshot (render thread only; tests call it directly when not started).

        Args:
            snapshot: The state to show.
            slow: Also refresh readouts, the plot and the widgets (the render loop does that
                at 10 Hz).
        """
        if fixture_structure(snapshot) != self.panel.structure:
            self.panel.rebuild_fixtures(snapshot)  # exercise changed
        self.robot.update(snapshot)
        if not self._dragging():  # The dragging browser owns the gizmo pose until it lets go.
            self.gizmo.show(snapshot.handle_position, snapshot.handle_wxyz)
        self.hand.update(snapshot)
        self.fixtures.sync(snapshot)
        self.panel.plot.sample(snapshot)
        self.probe.update(snapshot, slow=slow)
        if slow:
            self.panel.sync(snapshot)
            self.stratus.update()
            if self.notes is not None and self._notes is not None:
                text = self._notes()
                if self.notes.content != text:
                    self.notes.content = text


@contextlib.contextmanager
def running_view(exercise: str) -> Iterator[ViserApp]:
    """A whole local view, started: the simulation thread on ``exercise``, the image worker and
    a viser app on a free port (127.0.0.1); all stopped, in reverse order, on exit."""
    runner = SimulationRunner(exercise)
    runner.start()
    imaging = ImagingService(runner)
    try:
        imaging.start()
        app = ViserApp(runner, port=0, imaging=imaging)
        app.start()
        try:
            yield app
        finally:
            app.stop()
    finally:
        imaging.stop()
        runner.stop()
