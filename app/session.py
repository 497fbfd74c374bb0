"""The Python API for headless runs: one exercise, one simulation, one controller.

    from app import Session
    session = Session.load("stratus_line", seed=1)
    session.run(2.0)                  # follow the exercise's scripted operator for 2 s
    session.set_handle(position, wxyz)  # or drive the handle yourself
    session.run(0.5)
    print(session.state().tip_position, session.summary())

The CLI and the server drive this same class. Everything here runs on the caller's thread, which
is then the one owner of MuJoCo's data.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from .controller import Controller, StepResult, validate_pose
from .errors import ExerciseError, FixtureParameterError, InvalidPoseError, UnknownNameError
from .exercise import Exercise, load_exercise
from .fixtures import Fixture, SurfaceFixture, make_fixture
from .force import ForceParams, ForceRegulator
from .model import TIP_SITE, load_model
from .operators import HandlePose, Operator, make_operator
from .prediction import CommandPredictor
from .realism import Realism
from .recording import STATUS_CODES, Recorder, summarize, write_outputs_atomically
from .rotations import rotate_world, rotation_angle
from .simulation import Simulation
from .stratus import StratusMeter, meter_from_spec
from .trace_row import write_trace_row

#: Control cycles of the scripted hand computed at once (0.4 s at 500 Hz): one array
#: operation per term for all of them instead of Python arithmetic per cycle. A block costs
#: ≈ 0.1 ms plus ≈ 1–3 µs a pose (turning scripts make each turn's quaternion with MuJoCo), so
#: 200 keeps the fixed part small per cycle and a block inside one 2 ms period of the live loop,
#: where 500 took up to 2 ms inside a run.
OPERATOR_BLOCK = 200
#: The status codes as the trace row's floats (an int would compile `write_trace_row` anew).
_STATUS_VALUES = {status: float(code) for status, code in STATUS_CODES.items()}


@dataclass(frozen=True)
class SessionState:
    """An immutable snapshot of the session after a control step (positions in m, wxyz)."""

    time: float
    q: np.ndarray
    tip_position: np.ndarray
    tip_wxyz: np.ndarray
    handle_position: np.ndarray
    handle_wxyz: np.ndarray
    contact_force: float
    status: str
    errors: dict[str, float]
    violations: dict[str, float]
    active: tuple[str, ...]
    solve_time: float
    #: (guidance fixture, safety fixture) pairs: the first yielded to the second this cycle.
    yielded: tuple[tuple[str, str], ...] = ()


class Session:
    """A running exercise: simulation + controller + fixtures + the operator's handle."""

    def __init__(
        self, exercise: Exercise, *, seed: int | None = None, max_trace_rows: int | None = None
    ) -> None:
        self.exercise = exercise
        self.seed = exercise.seed if seed is None else seed
        model = load_model(exercise.scene)
        fixtures: list[Fixture] = []
        for spec in exercise.fixtures:
            try:
                fixtures.append(make_fixture(spec))
            except (FixtureParameterError, UnknownNameError) as exc:
                raise ExerciseError(
                    f"{exercise.source}: fixtures.{spec.get('name')}: {exc}"
                ) from None
        # The robot profile's servo (ur5e, the default, is the servo every test was written on).
        self.sim = Simulation(model, control_rate=exercise.control_rate, servo=exercise.robot.servo)
        try:
            self.controller = Controller(
                model, params=exercise.controller_params(), fixtures=fixtures
            )
        except UnknownNameError as exc:
            raise ExerciseError(f"{exercise.source}: fixtures: {exc}") from None
        self.sim.reset(exercise.q0)
        self.controller.configuration.update(self.sim.q)
        self.realism = Realism(
            encoder_noise=exercise.realism.get("encoder_noise", 0.0),
            latency=exercise.realism.get("latency", 0.0),
            dt=self.sim.control_dt,
            seed=self.seed,
        )
        # The controller linearises where its command will act (`app.prediction`).
        self.predictor = CommandPredictor(model.nv, latency_cycles=self.realism.latency_cycles)
        self._dq_sent = np.zeros(model.nv)  # the last command, for the acceleration bound
        self.force_regulator: ForceRegulator | None = None
        if exercise.force:
            self.force_regulator = self._make_force_regulator(exercise)
        p_start, R_start = self._tip_pose()
        self.R_world_start = R_start.copy()
        self.stratus: StratusMeter | None = None
        if exercise.stratus:
            self.stratus = meter_from_spec(exercise.stratus, self.R_world_start, exercise.source)
        self.start_wxyz = _wxyz(R_start)
        try:
            self.operator: Operator | None = make_operator(
                exercise.operator,
                start_position=p_start,
                start_wxyz=self.start_wxyz,
                seed=self.seed,
            )
        except (ExerciseError, InvalidPoseError, UnknownNameError) as exc:
            raise ExerciseError(f"{exercise.source}: {exc}") from None
        self._handle_pose: HandlePose | None = HandlePose(
            position=p_start.copy(), wxyz=self.start_wxyz.copy()
        )
        self._velocity: tuple[np.ndarray, np.ndarray] | None = None
        self._t_operator = 0.0
        # The scripted hand's poses for a block of cycles ahead (`_advance_handle`): the
        # operator they are of, the times they are at [s], the positions (N, 3) and wxyz
        # (N, 4), and the next cycle's index.
        self._block_operator: Operator | None = None
        self._block_times: list[float] = []
        self._block_positions = np.zeros((0, 3))
        self._block_wxyz = np.zeros((0, 4))
        self._block_index = 0
        self._fixture_names = [f.name for f in fixtures]
        self.recorder = Recorder(self._fixture_names, max_rows=max_trace_rows)
        # The cycle's trace row, written in place (`app.trace_row`) and copied in by
        # `Recorder.append`; and the recorder's column of each fixture the controller reports
        # (remade when its stack's layout, hence its list of names, changes).
        self._row = np.zeros(len(self.recorder.columns))
        self._reported: list[str] | None = None
        self._columns = np.zeros(0, dtype=np.int64)
        self._wall_time = 0.0
        self._last: StepResult | None = None
        self._last_time = 0.0
        self._last_force = self.sim.probe_contact_force()

    def _make_force_regulator(self, exercise: Exercise) -> ForceRegulator:
        settings = dict(exercise.force)
        name = settings.pop("fixture", None)
        surface = next(
            (
                f
                for f in self.controller.fixtures
                if isinstance(f, SurfaceFixture) and f.name == name
            ),
            None,
        )
        if surface is None:
            raise ExerciseError(
                f"{exercise.source}: force.fixture: must name a fixture of type 'surface', "
                f"got {name!r}"
            )
        try:
            params = ForceParams(**settings)
        except TypeError:
            valid = [f.name for f in dataclasses.fields(ForceParams)]
            raise ExerciseError(
                f"{exercise.source}: force: unknown key in {sorted(settings)}; valid keys: "
                f"{['fixture', *valid]}"
            ) from None
        params.validate(f"{exercise.source}: force")
        # Start from where the probe is, so the law takes over without a jump.
        p, _ = self._tip_pose()
        surface.set_depth(surface.indentation(p))
        regulator = ForceRegulator(surface, params)
        if any(f.name == regulator.cap_fixture.name for f in self.controller.fixtures):
            raise ExerciseError(
                f"{exercise.source}: fixtures: the name {regulator.cap_fixture.name!r} is the "
                "force law's cap; rename that fixture"
            )
        # The cap is a safety row of the controller, after the exercise's own fixtures.
        self.controller.add_fixture(regulator.cap_fixture)
        return regulator

    @classmethod
    def load(
        cls, name_or_path: str | Path, *, overrides: Sequence[str] = (), seed: int | None = None
    ) -> Session:
        """Load an exercise by name (or .toml path), with `key=value` overrides."""
        return cls(load_exercise(name_or_path, overrides), seed=seed)

    # ----- inputs -------------------------------------------------------------------------

    @property
    def fixtures(self) -> list[Fixture]:
        return self.controller.fixtures

    def fixture(self, name: str) -> Fixture:
        for fixture in self.controller.fixtures:
            if fixture.name == name:
                return fixture
        known = [f.name for f in self.controller.fixtures]
        raise UnknownNameError(f"unknown fixture {name!r}; fixtures: {known}")

    @property
    def duration(self) -> float:
        """The exercise's duration in [s] (its own, or its operator script's)."""
        if self.exercise.duration is not None:
            return self.exercise.duration
        return self.operator.duration if self.operator is not None else 0.0

    def set_handle(self, position: np.ndarray, wxyz: np.ndarray) -> None:
        """Take the handle from the scripted operator and put it at a pose (m, wxyz).

        Raises:
            InvalidPoseError: Non-finite values or a zero quaternion; nothing changes.
        """
        p, q = validate_pose(position, wxyz)
        self.operator = None
        self._velocity = None
        self._handle = HandlePose(position=p.copy(), wxyz=q.copy())

    def set_velocity(self, linear: np.ndarray, angular: np.ndarray | None = None) -> None:
        """Move the handle at a velocity: linear [m/s] and angular [rad/s], world frame.

        Raises:
            InvalidPoseError: Non-finite values; nothing changes.
        """
        v = np.asarray(linear, dtype=float)
        w = np.zeros(3) if angular is None else np.asarray(angular, dtype=float)
        if (
            v.shape != (3,)
            or w.shape != (3,)
            or not (np.all(np.isfinite(v)) and np.all(np.isfinite(w)))
        ):
            raise InvalidPoseError(
                f"velocity must be two finite 3-vectors, got {linear!r}, {angular!r}"
            )
        self.operator = None
        self._velocity = (v.copy(), w.copy())

    @property
    def handle(self) -> HandlePose:
        return self._handle

    @property
    def _handle(self) -> HandlePose:
        """The handle's pose; a scripted one is made from its block's rows when first read."""
        pose = self._handle_pose
        if pose is None:
            i = self._block_index - 1
            pose = HandlePose._trusted(self._block_positions[i], self._block_wxyz[i])
            self._handle_pose = pose
        return pose

    @_handle.setter
    def _handle(self, pose: HandlePose) -> None:
        self._handle_pose = pose

    # ----- stepping -----------------------------------------------------------------------

    def _tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.controller.frame_pose(TIP_SITE)

    def _advance_handle(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Move the handle on by one cycle of dt [s]; its new (position [m], wxyz)."""
        operator = self.operator
        if operator is not None:
            i = self._block_index
            t = self._t_operator
            times = self._block_times
            if operator is not self._block_operator or i >= len(times) or times[i] != t:
                self._next_block(operator, t, dt)
                i = 0
            self._handle_pose = None  # a HandlePose only if someone reads it (`_handle`)
            self._block_index = i + 1
            self._t_operator = t + dt
            return self._block_positions[i], self._block_wxyz[i]
        if self._velocity is not None:
            v, w = self._velocity  # world frame: q ← exp(w·dt) ⊗ q
            self._handle = HandlePose(
                position=self._handle.position + v * dt,
                wxyz=rotate_world(self._handle.wxyz, w * dt),
            )
        handle = self._handle
        return handle.position, handle.wxyz

    def _next_block(self, operator: Operator, t: float, dt: float) -> None:
        """The operator's poses for the next `OPERATOR_BLOCK` cycles from t [s], dt [s] apart
        (one cycle's for an operator without `poses_in_blocks`).

        The times are summed as `_advance_handle` sums them (t += dt), so each pose is the one
        `operator.handle_pose` gives at that cycle's time, to the bit. The rows are views of new
        arrays each block: a handle handed out before keeps its numbers.
        """
        if not operator.poses_in_blocks:  # no cheaper over many times: one at a time
            pose = operator.handle_pose(t)
            self._block_positions, self._block_wxyz = pose.position[None], pose.wxyz[None]
            self._block_operator, self._block_times, self._block_index = operator, [t], 0
            return
        # t, t + dt, (t + dt) + dt, …: accumulate adds left to right, as the cycles do.
        steps = np.full(OPERATOR_BLOCK, dt)
        steps[0] = t
        times = np.add.accumulate(steps)
        positions, wxyz = operator.poses(times)
        # Arrays, a row view made per cycle: 400 views made at once were a 0.1 ms cycle.
        self._block_positions, self._block_wxyz = positions, wxyz
        self._block_operator, self._block_times, self._block_index = operator, times.tolist(), 0

    def step(self) -> StepResult:
        """One control cycle: handle → QP → joint servos → physics, recorded."""
        t_start = time.perf_counter()
        sim, controller, predictor = self.sim, self.controller, self.predictor
        realism = self.realism
        dt = sim.control_dt
        handle_position, handle_wxyz = self._advance_handle(dt)
        t = sim.time
        q = sim.q
        force = sim.probe_contact_force()
        if self.force_regulator is not None:
            self.force_regulator.update(force, dt)
        q_measured = realism.measure(q) if realism.encoder_noise != 0.0 else q
        # Without latency nothing is in flight: the prediction is the measurement, and the
        # controller's one-configuration path is the cheaper one.
        latency = predictor.latency_cycles > 0
        result = controller.step(
            q_measured,
            handle_position,
            handle_wxyz,
            predictor.predict(q_measured) if latency and controller.params.prediction else None,
            self._dq_sent,
        )
        dq = result.dq
        if latency:  # nothing to keep in flight otherwise (`CommandPredictor.sent`)
            predictor.sent(dq)
        self._dq_sent = dq
        p, R = controller.frame_pose(TIP_SITE)
        if self.stratus is not None:
            self.stratus.update(t, p, R)
        self._last_time, self._last_force = t, force
        sim.step(realism.delay(dq) if realism.latency_cycles != 0 else dq)
        # The row in place (`Recorder` columns), the fixtures' pairs in fixture order.
        tip_wxyz, names, errors, violations = controller.trace_view()
        if names is not self._reported:
            column_of = {name: i for i, name in enumerate(self._fixture_names)}
            self._columns = np.array([column_of.get(n, -1) for n in names], dtype=np.int64)
            self._reported = names
        row = self._row
        write_trace_row(
            row,
            t,
            q,
            p,
            tip_wxyz,  # computed by the step already
            force,
            errors,
            violations,
            self._columns,
            _STATUS_VALUES[result.status],
            result.solve_time,
            time.perf_counter() - t_start,
        )
        self.recorder.append(row)
        self._last = result
        self._wall_time += time.perf_counter() - t_start
        return result

    def run(self, seconds: float | None = None) -> StepResult | None:
        """Step for `seconds` of simulated time (default: the exercise's duration)."""
        seconds = self.duration if seconds is None else seconds
        if not np.isfinite(seconds) or seconds < 0:
            raise ValueError(f"seconds must be a finite number ≥ 0, got {seconds!r}")
        n = int(round(seconds / self.sim.control_dt))
        for _ in range(n):
            self.step()
        return self._last

    # ----- outputs ------------------------------------------------------------------------

    def state(self) -> SessionState:
        """Snapshot of the latest measured state (arrays are copies)."""
        self.controller.configuration.update(self.sim.q)
        return self.state_view()

    def state_view(self) -> SessionState:
        """State at the configuration the controller last evaluated (no kinematics rerun).

        After `step`, that is the measured state at the start of the cycle: time, q, tip pose,
        errors and violations all belong to the same instant.
        """
        data = self.controller.configuration.data
        p, R = self._tip_pose()
        last = self._last
        return SessionState(
            time=self._last_time,
            q=data.qpos.copy(),
            tip_position=p.copy(),
            tip_wxyz=_wxyz(R),
            handle_position=self._handle.position.copy(),
            handle_wxyz=self._handle.wxyz.copy(),
            contact_force=self._last_force,
            status=last.status if last else "optimal",
            errors=dict(last.errors) if last else {},
            violations=dict(last.violations) if last else {},
            active=last.active if last else (),
            solve_time=last.solve_time if last else 0.0,
            yielded=last.yielded if last else (),
        )

    def orientation_error(self) -> float:
        """Angle [rad] between the probe's orientation now and at the start."""
        return rotation_angle(self.R_world_start, self._tip_pose()[1])

    def summary(self) -> dict[str, Any]:
        """Metrics of everything stepped so far (see `recording.summarize`)."""
        summary = summarize(
            self.recorder,
            exercise=self.exercise.name,
            tolerances={f.name: float(f.tolerance) for f in self.controller.fixtures},
            R_world_reference=self.R_world_start,
            wall_time=self._wall_time,
        )
        if self.stratus is not None:
            summary["stratus"] = self.stratus.result()
        return summary

    def write_outputs(self, out_dir: Path, *, interrupted: bool = False) -> tuple[Path, Path]:
        """Write `trace.csv` and `summary.json` into out_dir, crash-safely, as one unit.

        Both files go to a temporary sibling directory first, are fsynced, and the sibling is
        swapped into place (see `recording.write_outputs_atomically`): a crash at any moment
        leaves out_dir with the complete old pair or the complete new pair, never a mix.

        Args:
            out_dir: Output directory (created if needed; it must hold nothing but a previous
                run's two files).
            interrupted: Mark the summary as a partial run (``"interrupted": true``).

        Returns:
            The paths of the trace and of the summary.
        """
        summary = self.summary()
        summary["interrupted"] = bool(interrupted)
        return write_outputs_atomically(out_dir, self.recorder, summary)


def _wxyz(R: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R).reshape(9))
    return quat
