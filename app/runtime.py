"""The simulation thread: one owner of the Session, at real time, commands in, snapshots out.

Servers (viser, FastAPI) never touch MuJoCo. They `submit` commands, which the simulation thread
runs between control cycles (each returns a `Future` with the result or the exception), and they
read `latest`, an immutable `Snapshot` replaced after every cycle.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import math
import queue
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeoutError
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from .alarms import alarm_threshold, disabled_fixture_errors
from .controller import ControllerParams, validate_pose
from .errors import FixtureParameterError, ScanguideError
from .exercise import DEFAULT_EXERCISE, list_exercises, load_exercise
from .force import ForceParams
from .session import Session

log = logging.getLogger(__name__)

FixtureState = Literal["satisfied", "active", "violated", "disabled"]

#: Controller parameters that may be changed live, with their valid ranges (inclusive).
LIVE_PARAMS: dict[str, tuple[float, float]] = {
    "gain": (0.1, 500.0),
    "max_linear_speed": (0.001, 1.0),
    "max_angular_speed": (0.01, 6.0),
    "recovery_speed": (0.001, 0.5),
}

#: An idle hold of the handle lapses after this long, [s]. Every handle command of the holder
#: renews it; a browser renews it while its mouse button is down, moving or not.
HANDLE_HOLD_TIMEOUT = 2.0

#: Holder ids of people at the 3-D view start with this. The take-over rule: a browser that
#: starts a drag takes the handle from a script (an API client), never from another browser; a
#: script never takes it from anyone before the hold is released or lapses.
BROWSER_HOLDER_PREFIX = "viser-"

DEFAULT_FORCE_PARAMS = ForceParams()

#: GIL switch interval while the simulation thread runs, [s].
GIL_SWITCH_INTERVAL = 0.0005

#: Cycles whose lateness is kept (32 s at 500 Hz).
LATENESS_LOG = 16_384

TRACE_ROWS = 30_000  # 60 s at 500 Hz: the server keeps the last minute.


class CycleRecorder(Protocol):
    """Records a running session (app/training/attempts.py: a trainee's attempt).

    ``after_step`` and ``event`` run on the simulation thread and must only queue work.
    """

    def after_step(self) -> None: ...

    def event(self, kind: str, detail: Mapping[str, Any] | None = None) -> None: ...

    def abort(self) -> Any: ...


def _abort_off_loop(recorder: CycleRecorder) -> None:
    """Close a recorder whose session ended (disk work: never on the simulation thread)."""
    threading.Thread(target=recorder.abort, name="recording-abort", daemon=True).start()


class HandleBusyError(ScanguideError):
    """Another operator holds the handle.

    Attributes:
        holder: Who holds it.
    """

    def __init__(self, holder: str) -> None:
        super().__init__(f"the handle is held by {holder}")
        self.holder = holder


class CommandTimeoutError(ScanguideError):
    """The simulation thread did not take a command in time; the command was not applied."""


class StaleCommandError(ScanguideError):
    """The exercise changed while a command was being prepared; nothing was applied."""


@dataclass(frozen=True)
class FixtureSnapshot:
    """One fixture's parameters and state at a control cycle (m, rad).

    Attributes:
        error: The true error [m or rad], measured for a disabled fixture too.
        violation: ``max(0, error − tolerance)`` [m or rad], unrounded (0 when disabled).
        alarm_threshold: The violation beyond which ``state`` is "violated" [m or rad]
            (`app.alarms`: the readout's last digit, 1 µm or 0.01°).
    """

    name: str
    type: str
    frame: str
    enabled: bool
    params: Mapping[str, Any]
    error: float
    violation: float
    tolerance: float
    state: FixtureState
    alarm_threshold: float


@dataclass(frozen=True)
class Snapshot:
    """Immutable state published after each control cycle.

    Attributes:
        seq: Cycle counter since the server started.
        published: `time.perf_counter()` when this snapshot was published, [s].
        handle_seq: Id of the newest handle command this state reflects.
        scripted: Whether the exercise's scripted operator drives the handle (until someone
            takes it: a drag, an API handle command or a snap).
        body_xpos: (nbody, 3) body positions [m], read-only.
        body_xmat: (nbody, 9) body rotation matrices, read-only.
        yielded: (guidance fixture, safety fixture) pairs of the last cycle: the guidance
            fixture was left short because the safety one holds (strict priorities).
    """

    seq: int
    published: float
    exercise: str
    exercises: tuple[str, ...]
    time: float
    paused: bool
    q: tuple[float, ...]
    tip_position: tuple[float, float, float]
    tip_wxyz: tuple[float, float, float, float]
    handle_position: tuple[float, float, float]
    handle_wxyz: tuple[float, float, float, float]
    handle_holder: str | None
    handle_seq: int
    scripted: bool
    status: str
    solve_time: float
    contact_force: float
    orientation_error: float
    fixtures: tuple[FixtureSnapshot, ...]
    controller: Mapping[str, Any]
    cycles: int
    overruns: int
    force_target: float | None
    force_warning: bool
    stratus: Mapping[str, Any] | None
    body_xpos: np.ndarray = field(repr=False)
    body_xmat: np.ndarray = field(repr=False)
    yielded: tuple[tuple[str, str], ...] = ()

    def fixture(self, name: str) -> FixtureSnapshot:
        for fixture in self.fixtures:
            if fixture.name == name:
                return fixture
        raise KeyError(name)


@dataclass(frozen=True)
class RecordedTrace:
    """The running session's trace so far, as the simulation thread handed it over.

    Attributes:
        exercise: The exercise's name.
        trace: The kept rows (`app.recording.Recorder.array`), a read-only copy, oldest first.
        columns: The trace's column names.
        stratus: The exercise's ``[stratus]`` table (None: the exercise has none).
        R_world_start: The probe orientation at the start (3, 3): the ideal sweep's.
    """

    exercise: str
    trace: np.ndarray
    columns: tuple[str, ...]
    stratus: Mapping[str, Any] | None
    R_world_start: np.ndarray


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


class SimulationRunner:
    """Runs a Session on its own thread at real time (or as fast as possible).

    Args:
        exercise: Exercise to load first.
        realtime: Hold the control rate against the wall clock (False: run flat out).
    """

    def __init__(self, exercise: str = DEFAULT_EXERCISE, *, realtime: bool = True) -> None:
        self.realtime = realtime
        self._session = self.new_session(exercise)
        self._commands: queue.SimpleQueue[tuple[Callable[[], Any], Future[Any]]] = (
            queue.SimpleQueue()
        )
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._paused = False
        self._holder: str | None = None
        self._held_until = 0.0
        self._handle_seq = 0
        self._seq = 0
        self._cycles = 0
        self._overruns = 0
        self._exercises = tuple(list_exercises())
        self._stratus_cache: dict[str, Any] | None = None
        self._recorder: CycleRecorder | None = None
        self._lateness = np.zeros(LATENESS_LOG)
        self._lateness_index = 0
        self._published = threading.Condition()
        self.latest = self._snapshot()

    # ----- lifecycle ----------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            return
        # Python hands the GIL over every 5 ms by default: longer than a 2 ms control period.
        # Other threads (viser, uvicorn, imaging) must give it back well within one period.
        sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL))
        # What exists now (imports, the session) lives as long as the loop: kept out of the
        # cyclic collector, whose full passes over ~150k such objects held the GIL ~50 ms.
        # (`scanguide serve` freezes again once its servers are up. Sessions have no reference
        # cycles, so a replaced one is still freed.)
        gc.freeze()
        self._thread = threading.Thread(target=self._run, name="simulation", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ----- commands (any thread) ----------------------------------------------------------

    def submit(self, command: Callable[[], Any]) -> Future[Any]:
        """Queue a callable to run on the simulation thread between two cycles."""
        future: Future[Any] = Future()
        if not self.running:
            future.set_exception(RuntimeError("the simulation thread is not running"))
            return future
        self._commands.put((command, future))
        return future

    def call(self, command: Callable[[], Any], timeout: float = 5.0) -> Any:
        """Submit and wait for the result (re-raises the command's exception).

        Raises:
            CommandTimeoutError: the simulation thread did not start the command within
                ``timeout`` seconds; it is withdrawn, so it is never applied later.
        """
        future = self.submit(command)
        try:
            return future.result(timeout)
        except FutureTimeoutError:
            if future.cancel():
                raise CommandTimeoutError(
                    f"the simulation thread did not take the command within {timeout} s; "
                    "it was not applied"
                ) from None
            # Already running between two cycles: it finishes there, so report its outcome.
            return future.result()

    def load_exercise(self, name: str) -> None:
        """Replace the session with a new one of the exercise (an attempt running ends)."""
        self.run_session(self.new_session(name))  # Parse and build off the simulation thread.

    def run_session(self, session: Session, recorder: CycleRecorder | None = None) -> None:
        """Swap in a session built elsewhere, and what records it (None: nothing).

        A recorder that was running is closed as aborted, off the simulation thread: its
        attempt ended when its session was replaced.
        """

        def swap() -> CycleRecorder | None:
            replaced, self._recorder = self._recorder, recorder
            self._session = session
            self._holder = None
            self._stratus_cache = None
            return replaced

        replaced = self.call(swap)
        if replaced is not None:
            _abort_off_loop(replaced)

    @property
    def recorder(self) -> CycleRecorder | None:
        """What records the running session (e.g. a trainee's attempt), if anything."""
        return self._recorder

    def detach_recorder(self, recorder: CycleRecorder) -> bool:
        """Stop feeding ``recorder`` (the session runs on); False if it was not attached."""

        def apply() -> bool:
            if self._recorder is not recorder:
                return False
            self._recorder = None
            return True

        return bool(self.call(apply))

    def _feed_recorder(self, recorder: CycleRecorder) -> None:
        """The recorder's per-cycle hook; a failing recorder is dropped, never the loop."""
        try:
            recorder.after_step()
        except Exception:
            log.exception("the recorder failed: recording stops, the simulation goes on")
            self._recorder = None
            _abort_off_loop(recorder)

    def _record_event(self, kind: str, detail: Mapping[str, Any]) -> None:
        if self._recorder is not None:  # simulation thread: a queue append
            self._recorder.event(kind, detail)

    def _claim(self, holder: str, *, take_over: bool = False) -> None:
        """Make ``holder`` the handle's holder, renewed (simulation thread only).

        Raises HandleBusyError unless the handle is free, lapsed, already ``holder``'s, or held by
        a script while a browser asks to take over (``take_over``, see BROWSER_HOLDER_PREFIX).
        """
        now = time.monotonic()
        current = self._current_holder(now)
        if current is not None and current != holder:
            scripted = not current.startswith(BROWSER_HOLDER_PREFIX)
            if not (take_over and holder.startswith(BROWSER_HOLDER_PREFIX) and scripted):
                raise HandleBusyError(current)
        self._holder = holder
        self._held_until = now + HANDLE_HOLD_TIMEOUT

    def take_handle(self, holder: str, *, take_over: bool = False) -> None:
        """Hold the handle (renews an own hold). Raises HandleBusyError if another holds it."""
        self.call(lambda: self._claim(holder, take_over=take_over))

    def renew_handle(self, holder: str) -> bool:
        """Extend ``holder``'s hold by HANDLE_HOLD_TIMEOUT; False if it does not hold it."""

        def apply() -> bool:
            now = time.monotonic()
            if self._current_holder(now) != holder:
                return False
            self._held_until = now + HANDLE_HOLD_TIMEOUT
            return True

        return bool(self.call(apply))

    def _current_holder(self, now: float) -> str | None:
        """Who holds the handle at ``now`` (time.monotonic()): None once a hold has lapsed."""
        return self._holder if now < self._held_until else None

    def set_handle(self, position: Any, wxyz: Any, *, holder: str) -> int:
        """Move the handle (m, wxyz), holding it. Returns the handle command id.

        Raises:
            InvalidPoseError: a bad pose (nothing changes).
            HandleBusyError: another client holds the handle (nothing changes).
        """
        p, q = validate_pose(np.asarray(position, dtype=float), np.asarray(wxyz, dtype=float))

        def apply() -> int:
            self._claim(holder)
            self._session.set_handle(p, q)
            self._handle_seq += 1
            return self._handle_seq

        return int(self.call(apply))

    def release_handle(self, holder: str) -> None:
        """Let go of the handle (nothing happens if ``holder`` does not hold it)."""

        def apply() -> None:
            if self._holder == holder:
                self._holder = None

        self.call(apply)

    def snap_handle(self, holder: str, *, take_over: bool = False) -> None:
        """Put the handle back on the probe tip (the probe stops where it is), holding it.

        Raises HandleBusyError if another client holds the handle (see `_claim`).
        """

        def apply() -> None:
            self._claim(holder, take_over=take_over)
            state = self._session.state()
            self._session.set_handle(state.tip_position, state.tip_wxyz)
            self._handle_seq += 1

        self.call(apply)

    def patch_fixture(
        self, name: str, *, enabled: bool | None = None, params: Mapping[str, Any] | None = None
    ) -> None:
        """Enable/disable a fixture and/or change its parameters (validated, atomic).

        The new parameters are validated and the fixture rebuilt here, on the caller's thread
        (a curve's spline can take milliseconds); the simulation thread only swaps the result
        in between two cycles.

        Raises:
            UnknownNameError, FixtureParameterError: nothing changes.
            StaleCommandError: the exercise was replaced meanwhile; nothing changes.
        """
        fixture = self._session.fixture(name)
        prepared = fixture.prepared(**params) if params else None

        def apply() -> None:
            live = self._session.fixture(name)
            if live is not fixture:
                raise StaleCommandError(
                    f"fixture {name!r} was replaced (exercise reloaded) meanwhile; not applied"
                )
            if prepared is not None:
                live.adopt(prepared)
                self._record_event("parameter_changed", {"fixture": name, **dict(params or {})})
            if enabled is not None:
                live.enabled = enabled
                self._record_event("fixture_toggled", {"fixture": name, "enabled": enabled})

        self.call(apply)

    def set_controller(self, **values: Any) -> None:
        """Change live controller parameters (see LIVE_PARAMS and `weights`)."""
        checked: dict[str, Any] = {}
        for key, value in values.items():
            if key == "weights":
                w = tuple(float(v) for v in value)
                if len(w) != 6 or not all(math.isfinite(v) and 0.0 <= v <= 1e3 for v in w):
                    raise FixtureParameterError(
                        f"weights must be 6 numbers in [0, 1000], got {value!r}"
                    )
                checked[key] = w
            elif key in LIVE_PARAMS:
                lo, hi = LIVE_PARAMS[key]
                if not (isinstance(value, int | float) and lo <= float(value) <= hi):
                    raise FixtureParameterError(f"{key} must be in [{lo}, {hi}], got {value!r}")
                checked[key] = float(value)
            else:
                live = [*sorted(LIVE_PARAMS), "weights"]
                raise FixtureParameterError(f"unknown controller parameter {key!r}; live: {live}")

        def apply() -> None:
            params = self._session.controller.params
            self._session.controller.params = dataclasses.replace(params, **checked)
            self._record_event("parameter_changed", {"controller": checked})

        self.call(apply)

    def recorded_trace(self) -> RecordedTrace:
        """The running session's trace so far (e.g. to reconstruct its STRATUS sweep).

        The simulation thread only takes views of the recorder's blocks (microseconds); they are
        joined here, on the caller's thread (milliseconds for the 60 s kept).
        """

        def take() -> tuple[Session, list[np.ndarray]]:
            return self._session, self._session.recorder.views()

        session, views = self.call(take)
        stratus = session.exercise.stratus  # (the exercise and its start pose never change)
        trace = np.concatenate(views) if views else np.empty((0, len(session.recorder.columns)))
        return RecordedTrace(
            exercise=session.exercise.name,
            trace=_readonly(trace),
            columns=tuple(session.recorder.columns),
            stratus=dict(stratus) if stratus else None,
            R_world_start=_readonly(session.R_world_start.copy()),
        )

    def reset(self) -> None:
        name = self._session.exercise.name
        self.load_exercise(name)

    def pause(self, paused: bool) -> None:
        def apply() -> None:
            if paused != self._paused:
                self._record_event("pause" if paused else "resume", {})
            self._paused = paused

        self.call(apply)

    def wait_for(self, predicate: Callable[[Snapshot], bool], timeout: float = 5.0) -> Snapshot:
        """Block until a published snapshot satisfies the predicate (TimeoutError if not)."""
        deadline = time.monotonic() + timeout
        with self._published:
            while not predicate(self.latest):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError("no snapshot satisfied the condition in time")
                self._published.wait(remaining)
            return self.latest

    # ----- the simulation thread ----------------------------------------------------------

    @staticmethod
    def new_session(name: str, overrides: Sequence[str] = ()) -> Session:
        """A session of the exercise (with ``--set``-style overrides) as this runner keeps
        them (built on the caller's thread)."""
        return Session(load_exercise(name, overrides), max_trace_rows=TRACE_ROWS)

    def _drain(self) -> None:
        while True:
            try:
                command, future = self._commands.get_nowait()
            except queue.Empty:
                return
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(command())
            except BaseException as exc:  # Handed to the caller; the loop goes on.
                future.set_exception(exc)

    def _run(self) -> None:
        next_deadline = time.perf_counter()
        while not self._stop.is_set():
            self._drain()
            period = self._session.sim.control_dt
            if not self._paused:
                self._session.step()
                self._cycles += 1
                if self._recorder is not None:
                    self._feed_recorder(self._recorder)
            self._publish()
            next_deadline += period
            now = time.perf_counter()
            self._lateness[self._lateness_index % LATENESS_LOG] = now - next_deadline
            self._lateness_index += 1
            if not self.realtime:
                next_deadline = now
                continue
            if now > next_deadline:
                if not self._paused:
                    self._overruns += 1
                if now - next_deadline > 0.1:  # Far behind (e.g. a stall): do not try to catch up.
                    next_deadline = now
            else:
                time.sleep(next_deadline - now)
        # Fail whatever is still queued: nobody will run it.
        while True:
            try:
                _, future = self._commands.get_nowait()
            except queue.Empty:
                break
            future.set_exception(RuntimeError("the simulation thread stopped"))

    def cycle_lateness(self) -> np.ndarray:
        """How late each of the last cycles (up to LATENESS_LOG) finished, oldest first, [s]:
        time after its deadline (negative: early). A copy; for benchmarks and health."""
        n = min(self._lateness_index, LATENESS_LOG)
        start = self._lateness_index - n
        return np.roll(self._lateness, -(start % LATENESS_LOG))[:n]  # roll makes a copy

    def _publish(self) -> None:
        snapshot = self._snapshot()
        with self._published:
            self.latest = snapshot
            self._published.notify_all()

    def _stratus(self, session: Session) -> Mapping[str, Any] | None:
        """Sweep quality so far; refreshed every 25 cycles (20 Hz) to keep the loop light."""
        if session.stratus is None:
            return None
        if self._stratus_cache is None or self._seq % 25 == 0:
            axial, elevational, rotation = session.stratus.last
            self._stratus_cache = {
                **session.stratus.result(),
                "now": {"axial_m": axial, "elevational_m": elevational, "rotation_rad": rotation},
            }
        return self._stratus_cache

    def _snapshot(self) -> Snapshot:
        session = self._session
        state = session.state_view()
        active = set(state.active)
        # The controller measures only the fixtures it uses: those that are off are measured
        # here, at the same configuration, as a trainee's attempt records them.
        errors = {**state.errors, **disabled_fixture_errors(session.controller)}
        fixtures = []
        for fixture in session.fixtures:
            error = errors.get(fixture.name, 0.0)
            violation = state.violations.get(fixture.name, 0.0)
            threshold = alarm_threshold(fixture.type_name)
            fixture_state: FixtureState
            if not fixture.enabled:
                fixture_state = "disabled"
            elif violation > threshold:  # display rule: see app/alarms.py
                fixture_state = "violated"
            elif fixture.name in active:
                fixture_state = "active"
            else:
                fixture_state = "satisfied"
            fixtures.append(
                FixtureSnapshot(
                    name=fixture.name,
                    type=fixture.type_name,
                    frame=fixture.frame,
                    enabled=fixture.enabled,
                    params=fixture.params_view(),
                    error=float(error),
                    violation=float(violation),
                    tolerance=float(fixture.tolerance),
                    state=fixture_state,
                    alarm_threshold=threshold,
                )
            )
        params: ControllerParams = session.controller.params
        regulator = session.force_regulator
        data = session.controller.configuration.data
        self._seq += 1
        return Snapshot(
            seq=self._seq,
            published=time.perf_counter(),
            exercise=session.exercise.name,
            exercises=self._exercises,
            time=state.time,
            paused=self._paused,
            q=tuple(state.q.tolist()),
            tip_position=tuple(state.tip_position.tolist()),  # type: ignore[arg-type]
            tip_wxyz=tuple(state.tip_wxyz.tolist()),  # type: ignore[arg-type]
            handle_position=tuple(state.handle_position.tolist()),  # type: ignore[arg-type]
            handle_wxyz=tuple(state.handle_wxyz.tolist()),  # type: ignore[arg-type]
            handle_holder=self._current_holder(time.monotonic()),
            handle_seq=self._handle_seq,
            scripted=session.operator is not None,
            status=state.status,
            solve_time=state.solve_time,
            contact_force=state.contact_force,
            orientation_error=session.orientation_error(),
            fixtures=tuple(fixtures),
            controller={
                "gain": params.gain,
                "max_linear_speed": params.max_linear_speed,
                "max_angular_speed": params.max_angular_speed,
                "recovery_speed": params.recovery_speed,
                "weights": list(params.weights),
                "rate_hz": 1.0 / params.dt,
            },
            cycles=self._cycles,
            overruns=self._overruns,
            force_target=regulator.params.target if regulator is not None else None,
            # Without a force law the warning still applies, at the default threshold.
            force_warning=(
                regulator.warning
                if regulator is not None
                else state.contact_force > DEFAULT_FORCE_PARAMS.warn
            ),
            stratus=self._stratus(session),
            body_xpos=_readonly(data.xpos.copy()),
            body_xmat=_readonly(data.xmat.copy()),
            yielded=state.yielded,
        )
