"""The loop's block and lazy pieces give the per-cycle numbers to the bit.

The scripted hand's poses are computed a block of cycles ahead (`Operator.poses`, handed out by
`Session._advance_handle`); the STRATUS meter stores poses and folds them into its statistics
when read (`StratusMeter._fold_pending`); the trace row is written into a reused buffer. Each is
compared here with the per-cycle form it replaces, byte for byte (so also the sign of a zero).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from former_meter import former_stratus_update
from operator_cases import operator_cases

from app.fixtures import PlaneFixture
from app.operators import (
    HandlePose,
    Operator,
    StaticOperator,
    WaypointOperator,
)
from app.recording import STATUS_CODES
from app.session import OPERATOR_BLOCK, Session
from app.stratus import StratusMeter, _fold, _Running, _store


def _times(n: int, dt: float = 0.002) -> list[float]:
    """The session's time grid: t summed cycle by cycle from 0."""
    times, t = [], 0.0
    for _ in range(n):
        times.append(t)
        t += dt
    return times


def _operators() -> dict[str, Operator]:
    return operator_cases(("stratus_line", "stratus_force", "rcm_pivot", "curve_follow"))


@pytest.mark.parametrize("name", sorted(_operators()))
def test_poses_over_a_whole_script_are_handle_pose_to_the_bit(name: str) -> None:
    operator = _operators()[name]
    times = _times(int(operator.duration / 0.002) + 300)  # past the end: the hold
    positions, wxyz = operator.poses(times)
    assert positions.shape == (len(times), 3) and wxyz.shape == (len(times), 4)
    for k, t in enumerate(times):
        pose = operator.handle_pose(t)
        assert positions[k].tobytes() == pose.position.tobytes(), (name, t)
        assert wxyz[k].tobytes() == pose.wxyz.tobytes(), (name, t)


def test_the_scripts_with_pushes_and_turns_are_in_the_cases() -> None:
    """The cases above hold what the block path does differently: pushes, turns, tremor."""
    operators = _operators()
    line = operators["stratus_line"]
    assert isinstance(line, WaypointOperator) and line.pushes and line.tremor.amplitude > 0
    pivot = operators["rcm_pivot"]
    assert isinstance(pivot, WaypointOperator)
    assert any(segment.rotates for segment in pivot._segments)
    assert operators["static_0.0"].poses_in_blocks and not operators["freehand"].poses_in_blocks


def test_poses_reject_a_bad_time_as_handle_pose_does() -> None:
    operator = _operators()["stratus_line"]
    for bad in (-0.002, math.nan, math.inf):
        with pytest.raises(Exception) as caught:
            operator.handle_pose(bad)
        with pytest.raises(caught.type):
            operator.poses([0.0, bad])
        with pytest.raises(caught.type):
            operator.poses(np.array([0.0, bad]))


def test_poses_take_a_list_or_an_array_of_times_alike() -> None:
    for name, operator in _operators().items():
        times = _times(300)
        from_list, from_array = operator.poses(times), operator.poses(np.array(times))
        for a, b in zip(from_list, from_array, strict=True):
            assert a.tobytes() == b.tobytes(), name


def test_the_session_hands_out_each_cycles_pose_across_blocks() -> None:
    session = Session.load("stratus_line")
    operator = session.operator
    assert operator is not None
    handles: list[HandlePose] = []
    times: list[float] = []
    for _ in range(OPERATOR_BLOCK + 20):  # into the second block
        times.append(session._t_operator)
        session.step()
        handles.append(session.handle)
    assert times == _times(len(times), session.sim.control_dt)
    assert session._block_times[:20] == times[OPERATOR_BLOCK:]  # the block's own times
    for t, handle in zip(times, handles, strict=True):  # earlier handles kept their numbers
        pose = operator.handle_pose(t)
        assert handle.position.tobytes() == pose.position.tobytes()
        assert handle.wxyz.tobytes() == pose.wxyz.tobytes()


def test_a_new_operator_takes_over_at_once() -> None:
    session = Session.load("stratus_line")
    session.run(0.1)
    other = StaticOperator(
        position=session.handle.position + 0.001, wxyz=session.start_wxyz, duration=1.0
    )
    session.operator = other
    t = session._t_operator
    session.step()
    assert session.handle.position.tobytes() == other.handle_pose(t).position.tobytes()
    session.set_handle(session.handle.position, session.handle.wxyz)  # and none at all
    held = session.handle.position.copy()
    session.step()
    np.testing.assert_array_equal(session.handle.position, held)


# ----- the STRATUS meter ------------------------------------------------------------------


class EagerMeter:
    """`StratusMeter` as it was: the statistics updated at every pose."""

    def __init__(self, meter: StratusMeter) -> None:
        self.meter = meter
        self.axial, self.elevational, self.rotation = _Running(), _Running(), _Running()
        self.last = (0.0, 0.0, 0.0)

    def update(self, t: float, p: np.ndarray, R: np.ndarray) -> None:
        former_stratus_update(self.meter, self, t, p, R)


def _statistics(meter: StratusMeter | EagerMeter) -> list[float]:
    numbers: list[float] = [*meter.last]
    for running in (meter.axial, meter.elevational, meter.rotation):
        numbers += (running.n, running.mean, running.m2, running.peak, running.std)
    return numbers


def _poses(n: int, seed: int) -> list[tuple[float, np.ndarray, np.ndarray]]:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    rotations = Rotation.from_rotvec(rng.normal(0.0, 0.05, (n, 3))).as_matrix()
    return [
        (0.002 * k, np.array([-0.45, -0.11, 0.08]) + rng.normal(0.0, 0.01, 3), rotations[k])
        for k in range(n)
    ]


@pytest.mark.parametrize("read_every", [1, 7, 25, 511, 512, 513, 0])
def test_the_meter_read_often_or_rarely_gives_the_per_pose_numbers(read_every: int) -> None:
    R_ideal = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    meter = StratusMeter(
        point=np.array([-0.45, -0.11, 0.08]),
        direction=np.array([1.0, 0.2, 0.0]),
        R_world_ideal=R_ideal,
        start=0.3,
    )
    eager = EagerMeter(meter)
    for k, (t, p, R) in enumerate(_poses(1300, seed=read_every)):
        meter.update(t, p, R)
        eager.update(t, p, R)
        if read_every and k % read_every == 0:
            assert _statistics(meter) == _statistics(eager)
    assert _statistics(meter) == _statistics(eager)
    assert meter.result()["poses"] == eager.axial.n


def test_the_session_meter_is_current_whenever_read() -> None:
    """What the live server reads (`last`, `result()`) includes the cycle just stepped."""
    fast, slow = Session.load("stratus_line"), Session.load("stratus_line")
    assert fast.stratus is not None and slow.stratus is not None
    eager = EagerMeter(slow.stratus)
    for k in range(700):
        fast.step()
        p, R = fast.controller.frame_pose("probe_tip")
        eager.update(fast._last_time, p, R)
        if k % 25 == 0 or k > 690:
            assert fast.stratus.last == eager.last
            assert _statistics(fast.stratus) == _statistics(eager)


def test_the_fold_kernel_is_compiled_before_the_loop() -> None:
    session = Session.load("stratus_line")
    before = [len(_fold.signatures), len(_store.signatures)]
    assert min(before) >= 1
    session.run(1.2)  # folds on a full store
    assert session.stratus is not None and session.stratus.result()["poses"] > 0
    assert [len(_fold.signatures), len(_store.signatures)] == before


# ----- the trace row ----------------------------------------------------------------------


def test_the_reused_row_buffer_never_aliases_the_stored_rows() -> None:
    session = Session.load("stratus_line", seed=1)
    session.run(0.2)
    views = session.recorder.views()
    kept = np.concatenate(views).copy()
    session.run(0.2)  # the buffer is rewritten every cycle
    np.testing.assert_array_equal(np.concatenate(views), kept)
    data = session.recorder.array()
    np.testing.assert_array_equal(data[: len(kept)], kept)
    columns = session.recorder.columns
    state = session.state_view()
    last = data[-1]
    assert last[columns.index("t")] == state.time
    np.testing.assert_array_equal(last[1:7], state.q)
    np.testing.assert_array_equal(last[7:10], state.tip_position)
    assert last[columns.index("force_n")] == state.contact_force
    for name in session._fixture_names:
        assert last[columns.index(f"{name}_error")] == state.errors.get(name, 0.0)
        assert last[columns.index(f"{name}_violation")] == state.violations.get(name, 0.0)


def test_the_row_follows_fixtures_toggled_and_added_mid_run() -> None:
    """The row's fixture columns come from the controller's arrays through a column map
    remade with the stack's layout: a disabled fixture reads 0, a re-enabled one its error,
    and a fixture the recorder lacks (the force law's cap, one added live) none."""
    session = Session.load("stratus_force", seed=2)  # with the force law's cap fixture
    columns = session.recorder.columns
    recorded = session._fixture_names
    assert len(session.fixtures) > len(recorded)  # the cap is reported, not recorded
    first = session.fixtures[0]
    script = [lambda: None, lambda: setattr(first, "enabled", False)]
    script.append(lambda: setattr(first, "enabled", True))
    script.append(
        lambda: session.controller.add_fixture(
            PlaneFixture("late", "probe_tip", point=[0, 0, -1.0], normal=[0, 0, 1])
        )
    )
    for change in script:
        change()
        for _ in range(3):
            result = session.step()
            last = session.recorder.array()[-1]
            for name in recorded:
                assert last[columns.index(f"{name}_error")] == result.errors.get(name, 0.0)
                violation = result.violations.get(name, 0.0)
                assert last[columns.index(f"{name}_violation")] == violation
            assert last[columns.index("status")] == STATUS_CODES[result.status]
        assert (first.name in result.errors) == first.enabled
    assert "late" in result.errors and "late_error" not in columns


# ----- the probe's contact force ----------------------------------------------------------


@pytest.mark.parametrize("cone", ["elliptic", "pyramidal"])
def test_the_contact_force_is_mj_contact_forces_sum_to_the_bit(cone: str) -> None:
    import mujoco

    session = Session.load("stratus_force")
    sim = session.sim
    if cone == "pyramidal":
        sim.model.opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
        sim._elliptic = False
    force6 = np.zeros(6)
    touched = 0
    for _ in range(40):
        session.run(0.05)
        expected = 0.0
        for i in range(sim.data.ncon):
            contact = sim.data.contact[i]
            if sim._footprint in (contact.geom1, contact.geom2):
                mujoco.mj_contactForce(sim.model, sim.data, i, force6)
                expected += float(force6[0])
        got = sim._sum_contact_force()
        assert got == expected and math.copysign(1.0, got) == math.copysign(1.0, expected)
        touched += expected > 0.0
    assert touched > 10  # the probe pressed for most of the run
