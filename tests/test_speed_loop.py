"""The control loop outside the controller is fast without changing a number.

Each case is run twice in this process, on two sessions built alike: once by `Session.step`,
once by `ReferenceLoop`, the cycle as it was written before its speed-up (numpy on every
3-vector, the operator, the STRATUS meter and the servo step in their former, straightforward
form). Both call the same controller, so the comparison holds whatever the controller becomes.
The traces (wall-clock columns apart), the summaries, the STRATUS results and the final states
must be bit-identical.
"""

from __future__ import annotations

import bisect
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
import pytest
from former_meter import former_stratus_update

from app.operators import (
    FreehandOperator,
    HandlePose,
    Push,
    StaticOperator,
    Tremor,
    WaypointOperator,
    freehand_operator,
)
from app.prediction import CommandPredictor
from app.recording import STATUS_CODES
from app.rotations import quat_from_rotvec, quat_mul, rotate_world
from app.session import Session
from app.simulation import FEEDFORWARD_CONTACT_FORCE, Simulation

#: Trace columns that are wall-clock times (they differ from run to run).
WALL_COLUMNS = ("solve_time_s", "step_time_s")
#: Summary entries that are wall-clock times.
WALL_SUMMARY_KEYS = ("solve_time_us", "step_time_us", "wall_time_s", "realtime_factor")


# ----- the reference cycle ------------------------------------------------------------------


def _tremor(tremor: Tremor, t: float) -> np.ndarray:
    if tremor.amplitude == 0.0:
        return np.zeros(3)
    angles = tremor._omega * t
    angles += tremor.phases
    return np.sin(angles).sum(axis=-1) * tremor.component_amplitudes


def _nominal(operator: WaypointOperator | StaticOperator, t: float) -> HandlePose:
    if isinstance(operator, StaticOperator):
        return HandlePose(position=operator._pose.position, wxyz=operator._pose.wxyz)
    index = bisect.bisect_right([s.t_start for s in operator._segments], t) - 1
    if index < 0:
        return HandlePose._trusted(operator._start.position.copy(), operator._start.wxyz.copy())
    segment = operator._segments[index]
    elapsed = t - segment.t_start
    if elapsed >= segment.length:
        return HandlePose._trusted(segment.p1.copy(), segment.q1.copy())
    s = elapsed / segment.length
    position = (1.0 - s) * segment.p0 + s * segment.p1
    if segment.rotates:
        wxyz = quat_mul(segment.q0, quat_from_rotvec(s * segment.rotvec))
    else:
        wxyz = segment.q0.copy()
    return HandlePose._trusted(position, wxyz)


def reference_handle_pose(operator: Any, t: float) -> HandlePose:
    """The scripted hand at ``t`` [s], every sum an array operation."""
    if isinstance(operator, FreehandOperator):
        nominal = _nominal(operator.script, t)
        onset = operator._onset(t)[..., None]
        drift_local = _tremor(operator._drift, t) * operator._drift_scale * onset
        drift = np.asarray(drift_local @ operator._R_world_start.T)
        wander = np.asarray(_tremor(operator._wander, t) * operator.wander * onset)
        position = nominal.position + _tremor(operator.tremor, t) + drift
        wxyz = quat_mul(nominal.wxyz, quat_from_rotvec(wander))
        return HandlePose._trusted(position, wxyz / np.linalg.norm(wxyz))
    nominal = _nominal(operator, t)
    displacement = _tremor(operator.tremor, t)
    for push in operator.pushes:
        weight = push.weight(t)
        if weight != 0.0:
            displacement = displacement + weight * push.offset
    return HandlePose._trusted(nominal.position + displacement, nominal.wxyz.copy())


def reference_servo_step(sim: Simulation, dq: np.ndarray) -> None:
    """`Simulation.step` in its former form: one array operation per line of the servo law."""
    model, data = sim.model, sim.data
    sim._q_ref += dq
    lead = sim._q_ref - data.qpos
    if np.max(np.abs(lead)) > sim._max_lead:
        lead = np.clip(lead, -sim._max_lead, sim._max_lead)
        sim._q_ref[:] = data.qpos + lead
    data.ctrl[:] = sim._q_ref + dq * (sim._lead - 0.5)
    feedforward = sim.servo.inertia_feedforward
    if feedforward and not _contact_force(sim) > FEEDFORWARD_CONTACT_FORCE:
        acc = (dq - sim._dq_prev) * (feedforward / sim.control_dt**2)
        mujoco.mj_mulM(model, data, data.qfrc_applied, acc)
    elif feedforward:
        data.qfrc_applied[:] = 0.0
    sim._dq_prev[:] = dq
    mujoco.mj_step(model, data, nstep=sim.substeps)
    sim._contact_force = None


def _contact_force(sim: Simulation) -> float:
    if sim._contact_force is None:
        total = 0.0
        for i in range(sim.data.ncon):
            contact = sim.data.contact[i]
            if sim._footprint in (contact.geom1, contact.geom2):
                force6 = np.zeros(6)
                mujoco.mj_contactForce(sim.model, sim.data, i, force6)
                total += float(force6[0])
        sim._contact_force = total
    return sim._contact_force


class ReferenceLoop:
    """Steps a session the straightforward way; its rows are kept in `rows`."""

    def __init__(self, session: Session) -> None:
        self.session = session
        self.rows: list[tuple[float, ...]] = []
        self.predictor = CommandPredictor(
            session.sim.model.nv, latency_cycles=session.realism.latency_cycles
        )
        self.dq_sent = np.zeros(session.sim.model.nv)
        self.pending: deque[np.ndarray] = deque()  # commands in flight (`Realism.delay`)

    def delay(self, dq: np.ndarray) -> np.ndarray:
        latency = self.session.realism.latency_cycles
        if latency == 0:
            return dq
        self.pending.append(dq)
        return self.pending.popleft() if len(self.pending) > latency else np.zeros_like(dq)

    def step(self) -> None:
        s = self.session
        sim, controller = s.sim, s.controller
        t_start = time.perf_counter()
        dt = sim.control_dt
        if s.operator is not None:
            s._handle = reference_handle_pose(s.operator, s._t_operator)
            s._t_operator += dt
        elif s._velocity is not None:
            v, w = s._velocity
            s._handle = HandlePose(
                position=s._handle.position + v * dt, wxyz=rotate_world(s._handle.wxyz, w * dt)
            )
        t = float(sim.data.time)
        q = sim.data.qpos.copy()
        force = _contact_force(sim)
        if s.force_regulator is not None:
            s.force_regulator.update(force, dt)
        q_measured = q
        if s.realism.encoder_noise != 0.0:
            q_measured = q + s.realism._rng.normal(0.0, s.realism.encoder_noise, q.shape)
        predicting = controller.params.prediction and self.predictor.latency_cycles > 0
        result = controller.step(
            q_measured,
            s._handle.position,
            s._handle.wxyz,
            self.predictor.predict(q_measured) if predicting else None,
            self.dq_sent,
        )
        self.predictor.sent(result.dq)
        self.dq_sent = result.dq
        p, R = controller.frame_pose("probe_tip")
        wxyz = controller.tip_wxyz
        if s.stratus is not None:
            former_stratus_update(s.stratus, s.stratus, t, p, R)
        s._last_time, s._last_force = t, force
        reference_servo_step(sim, self.delay(result.dq))
        row = [t, *q.tolist(), *p.tolist(), *wxyz.tolist(), force]
        for name in s._fixture_names:
            row += (result.errors.get(name, 0.0), result.violations.get(name, 0.0))
        row += (STATUS_CODES[result.status], result.solve_time, time.perf_counter() - t_start)
        self.rows.append(tuple(row))
        s.recorder.append(tuple(row))
        s._last = result

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds / self.session.sim.control_dt))):
            self.step()


# ----- the cases ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """A session to build and what to do with it, given a function that steps it [s]."""

    load: Callable[[], Session]
    script: Callable[[Session, Callable[[float], object]], None]


def _loaded(name: str, *overrides: str) -> Callable[[], Session]:
    return lambda: Session.load(name, overrides=list(overrides))


def _for(seconds: float) -> Callable[[Session, Callable[[float], object]], None]:
    def script(session: Session, run: Callable[[float], object]) -> None:
        run(seconds)

    return script


def _freehand() -> Session:
    session = Session.load("stratus_line")
    session.operator = freehand_operator(
        session.exercise.operator,
        start_position=session.handle.position,
        start_wxyz=session.start_wxyz,
        seed=3,
    )
    return session


def _static() -> Session:
    session = Session.load("rcm_pivot")
    session.operator = StaticOperator(
        position=session.handle.position,
        wxyz=session.start_wxyz,
        duration=1.0,
        tremor_amplitude=1e-4,
        pushes=[Push(start=0.1, duration=0.4, offset=np.array([0.0, 0.004, -0.002]))],
        seed=5,
    )
    return session


def _velocity_then_pose(session: Session, run: Callable[[float], object]) -> None:
    run(0.3)
    session.set_velocity(np.array([0.0, 0.01, -0.002]), np.array([0.0, 0.0, 0.05]))
    run(0.3)
    session.set_handle(session.handle.position + np.array([0.002, 0.0, 0.0]), session.handle.wxyz)
    run(0.3)


CASES = {
    "stratus_line": Case(_loaded("stratus_line"), _for(2.0)),  # into the first push
    "stratus_force": Case(_loaded("stratus_force"), _for(3.0)),  # contact, then a push
    "curve_follow": Case(_loaded("curve_follow"), _for(1.5)),
    "rcm_pivot": Case(_loaded("rcm_pivot"), _for(1.5)),  # a turning segment
    "latency_noise": Case(
        _loaded("stratus_line", "realism.latency=0.02", "realism.encoder_noise=1e-5"), _for(1.0)
    ),
    "freehand": Case(_freehand, _for(1.0)),
    "static_push": Case(_static, _for(0.7)),
    "velocity_then_pose": Case(_loaded("stratus_line"), _velocity_then_pose),
}


def _numbers(session: Session) -> dict[str, Any]:
    summary = session.summary()
    for key in WALL_SUMMARY_KEYS:
        summary.pop(key)
    state = session.state_view()
    return {
        "summary": summary,
        "state": [
            state.time,
            state.contact_force,
            *state.q,
            *state.tip_position,
            *state.tip_wxyz,
            *state.handle_position,
            *state.handle_wxyz,
            state.status,
            state.active,
        ],
    }


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_loop_gives_the_reference_loops_numbers(name: str) -> None:
    case = CASES[name]
    fast, slow = case.load(), case.load()
    reference = ReferenceLoop(slow)
    case.script(fast, fast.run)
    case.script(slow, reference.run)
    columns = fast.recorder.columns
    keep = [i for i, column in enumerate(columns) if column not in WALL_COLUMNS]
    expected = np.array(reference.rows)[:, keep]
    np.testing.assert_array_equal(fast.recorder.array()[:, keep], expected)
    assert _numbers(fast) == _numbers(slow)


def test_the_reference_operator_is_the_operator_on_its_own_times() -> None:
    """The reference hand is the operator's (a check of this test's reference)."""
    for case in ("stratus_line", "rcm_pivot", "freehand", "static_push"):
        operator = CASES[case].load().operator
        assert isinstance(operator, WaypointOperator | StaticOperator | FreehandOperator)
        for t in (0.0, 0.1234, 0.7, 1.6, 2.2, 9.0):
            pose, expected = operator.handle_pose(t), reference_handle_pose(operator, t)
            np.testing.assert_array_equal(pose.position, expected.position)
            np.testing.assert_array_equal(pose.wxyz, expected.wxyz)
            assert math.isfinite(float(pose.position[0]))
