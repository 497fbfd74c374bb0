"""The scripted hand's compiled block kernel gives `handle_pose`'s numbers to the bit.

`Operator.poses` makes a block of poses in one call of `operator_kernels.perturbed_poses`; each
row must be `handle_pose` at that time, byte for byte (the session hands the rows out as the
handle's poses, and tests/test_speed_loop.py compares whole runs bit for bit). The cases cover
every operator type, random scripts and blocks, and the times where the path changes branch:
before the first segment, at segment and push boundaries, inside the push ramps, after the end.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_array_equal
from operator_cases import operator_cases

from app import operator_kernels
from app.errors import InvalidPoseError
from app.operators import (
    PUSH_RAMP_FRACTION,
    Operator,
    Push,
    StaticOperator,
    Waypoint,
    WaypointOperator,
)
from app.rotations import quat_from_rotvec, quat_mul

EXAMPLES = settings(max_examples=60, derandomize=True, deadline=None)

START_POSITION = np.array([-0.45, 0.1, 0.12])
START_WXYZ = np.array([0.0, 1.0, 0.0, 0.0])


def _assert_poses_are_handle_poses(operator: Operator, times: list[float]) -> None:
    """`poses` over the times (as a list and as an array) is `handle_pose` row by row."""
    expected_positions = np.array([operator.handle_pose(t).position for t in times])
    expected_wxyz = np.array([operator.handle_pose(t).wxyz for t in times])
    for given_times in (times, np.array(times)):
        positions, wxyz = operator.poses(given_times)
        # Byte equality: assert_array_equal does not tell -0.0 from 0.0.
        assert_array_equal(positions, expected_positions.reshape(-1, 3))
        assert_array_equal(wxyz, expected_wxyz.reshape(-1, 4))
        assert positions.tobytes() == expected_positions.tobytes()
        assert wxyz.tobytes() == expected_wxyz.tobytes()


def _boundaries(operator: WaypointOperator | StaticOperator) -> list[float]:
    """The times where the path or a push changes branch, and their neighbours (s ≥ 0)."""
    times = [0.0, operator.duration, operator.duration + 1.0, 1e3]
    if isinstance(operator, WaypointOperator):
        for segment in operator._segments:
            times += [segment.t_start, segment.t_start + segment.length]
        times += list(operator.arrival_times)
    for push in operator.pushes:
        ramp = PUSH_RAMP_FRACTION * push.duration
        times += [push.start, push.start + ramp, push.end - ramp, push.end]
        times += [push.start + 0.5 * ramp, push.end - 0.5 * ramp]  # inside the ramps
    around = []
    for t in times:
        around += [t, math.nextafter(t, math.inf), math.nextafter(t, -math.inf)]
    return sorted({t for t in around if t >= 0.0})


def _block(start: float, n: int, dt: float = 0.002) -> list[float]:
    """The session's time grid: start, start + dt, (start + dt) + dt, …"""
    times, t = [], start
    for _ in range(n):
        times.append(t)
        t += dt
    return times


# ----- strategies ----------------------------------------------------------------------------

_coordinate = st.floats(-0.05, 0.05, allow_nan=False)
_vector = st.tuples(_coordinate, _coordinate, _coordinate)
_angle = st.sampled_from([0.0, 0.0, 0.3, -0.5]) | st.floats(-1.0, 1.0, allow_nan=False)
_rotvec = st.tuples(_angle, _angle, _angle)


@st.composite
def _waypoint_operators(draw: st.DrawFn) -> WaypointOperator:
    """A random script: moves, turns, pauses, tremor (or none) and pushes within it."""
    waypoints = []
    for _ in range(draw(st.integers(0, 4))):
        kind = draw(st.sampled_from(["offset", "position", "none"]))
        vector = np.array(draw(_vector))
        waypoints.append(
            Waypoint(
                offset=vector if kind == "offset" else None,
                position=START_POSITION + vector if kind == "position" else None,
                rotvec=np.array(draw(_rotvec)) if draw(st.booleans()) else None,
                pause=draw(st.sampled_from([0.0, 0.25, 1.0])),
            )
        )
    quaternion = np.array(draw(st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4)))
    if np.linalg.norm(quaternion) < 0.1:
        quaternion = START_WXYZ
    operator = WaypointOperator(
        start_position=START_POSITION,
        start_wxyz=quaternion,
        waypoints=waypoints,
        speed=draw(st.sampled_from([0.005, 0.01, 0.02])),
        angular_speed=draw(st.sampled_from([0.2, 0.5])),
        hold=draw(st.sampled_from([0.0, 0.5])),
        tremor_amplitude=draw(st.sampled_from([0.0, 1e-4, 2e-4])),
        seed=draw(st.integers(0, 2**32)),
    )
    pushes = []
    for _ in range(draw(st.integers(0, 3))):
        duration = draw(st.floats(0.01, 2.0))
        start = draw(st.floats(0.0, 1.0)) * max(operator.duration - duration, 0.0)
        if start + duration <= operator.duration:
            pushes.append(Push(start=start, duration=duration, offset=np.array(draw(_vector))))
    if not pushes:
        return operator
    return WaypointOperator(
        start_position=START_POSITION,
        start_wxyz=quaternion,
        waypoints=waypoints,
        speed=operator.speed,
        angular_speed=operator.angular_speed,
        hold=operator.hold,
        tremor_amplitude=operator.tremor.amplitude,
        seed=draw(st.integers(0, 2**32)),
        pushes=pushes,
    )


def _exercise_operators() -> dict[str, Operator]:
    """Every shipped exercise's operator, a freehand hand and static ones with pushes."""
    from app.exercise import list_exercises

    operators = operator_cases(list_exercises())
    operators["no_waypoints"] = WaypointOperator(
        start_position=START_POSITION,
        start_wxyz=START_WXYZ,
        waypoints=[],
        speed=0.01,
        tremor_amplitude=1e-4,
        pushes=[Push(start=0.1, duration=0.3, offset=np.array([0.01, 0.0, 0.0]))],
    )
    return operators


OPERATORS = _exercise_operators()


# ----- the kernel's pieces -----------------------------------------------------------------


@EXAMPLES
@given(
    q0=st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4),
    rotvec=_rotvec,
    s=st.floats(0.0, 1.0, exclude_max=True),
)
def test_a_turn_is_mujocos_quaternions_to_the_bit(
    q0: tuple[float, float, float, float], rotvec: tuple[float, float, float], s: float
) -> None:
    """`turn` is `quat_mul(q0, quat_from_rotvec(s·rotvec))` (mju_quatIntegrate, mju_mulQuat)."""
    q = np.array(q0)
    q = q / np.linalg.norm(q) if np.linalg.norm(q) > 1e-3 else np.array([1.0, 0.0, 0.0, 0.0])
    r = np.array(rotvec)
    expected = quat_mul(q, quat_from_rotvec(s * r))
    assert operator_kernels.turn(q, r, s).tobytes() == expected.tobytes()


def test_the_kernel_makes_the_turns_with_this_mujoco() -> None:
    """The import-time check found the kernel's turns equal to MuJoCo's: no Python fallback."""
    assert operator_kernels.TURNS_AS_MUJOCO


# ----- poses against handle_pose ------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(OPERATORS))
def test_every_operator_type_at_its_boundaries(name: str) -> None:
    operator = OPERATORS[name]
    if isinstance(operator, WaypointOperator | StaticOperator):
        times = _boundaries(operator)
    else:
        times = [0.0, 0.5, operator.duration, operator.duration + 1.0]
    _assert_poses_are_handle_poses(operator, times)


@pytest.mark.parametrize("name", sorted(OPERATORS))
def test_every_operator_over_random_blocks(name: str) -> None:
    operator = OPERATORS[name]
    rng = np.random.default_rng(sum(map(ord, name)))
    for start in rng.uniform(0.0, operator.duration + 1.0, size=3).tolist():
        _assert_poses_are_handle_poses(operator, _block(start, 200))
    _assert_poses_are_handle_poses(operator, sorted(rng.uniform(0.0, 2 * operator.duration, 50)))


def test_the_turning_exercises_are_in_the_cases() -> None:
    """The random-block cases hold turning segments, pushes, tremor and a path without
    segments (before the first segment: the start pose)."""
    turning = [
        name
        for name, operator in OPERATORS.items()
        if isinstance(operator, WaypointOperator) and any(s.rotates for s in operator._segments)
    ]
    assert {"rcm_pivot", "wrist_singularity", "free"} <= set(turning)
    line = OPERATORS["stratus_line"]
    assert isinstance(line, WaypointOperator) and line.pushes and line.tremor.amplitude > 0
    none = OPERATORS["no_waypoints"]
    assert isinstance(none, WaypointOperator) and not none._segments


@EXAMPLES
@given(operator=_waypoint_operators(), data=st.data())
def test_random_scripts_at_random_and_boundary_times(
    operator: WaypointOperator, data: st.DataObject
) -> None:
    end = operator.duration + 1.0
    times = data.draw(st.lists(st.floats(0.0, end), min_size=1, max_size=40))
    _assert_poses_are_handle_poses(operator, times + _boundaries(operator))
    start = data.draw(st.floats(0.0, end))
    _assert_poses_are_handle_poses(operator, _block(start, 200))


@EXAMPLES
@given(
    tremor=st.sampled_from([0.0, 1e-4]),
    start=st.floats(0.0, 0.5),
    duration=st.floats(0.01, 0.5),
    offset=_vector,
    data=st.data(),
)
def test_random_static_operators(
    tremor: float,
    start: float,
    duration: float,
    offset: tuple[float, float, float],
    data: st.DataObject,
) -> None:
    operator = StaticOperator(
        position=START_POSITION,
        wxyz=START_WXYZ,
        duration=1.0,
        tremor_amplitude=tremor,
        pushes=[Push(start=start, duration=duration, offset=np.array(offset))],
        seed=data.draw(st.integers(0, 2**32)),
    )
    times = data.draw(st.lists(st.floats(0.0, 2.0), min_size=1, max_size=40))
    _assert_poses_are_handle_poses(operator, times + _boundaries(operator))


def test_other_arrays_of_times_give_the_same_poses() -> None:
    """A strided, float32 or integer array (or a list of ints) is checked and copied first."""
    operator = OPERATORS["rcm_pivot"]
    times = np.array(_block(0.0, 400))
    expected = operator.poses(times[::2].copy())
    for a, b in zip(operator.poses(times[::2]), expected, strict=True):
        assert a.tobytes() == b.tobytes()
    integers = [0, 1, 2, 3]
    expected = operator.poses([0.0, 1.0, 2.0, 3.0])
    for other in (integers, np.array(integers)):
        for a, b in zip(operator.poses(other), expected, strict=True):
            assert a.tobytes() == b.tobytes()
    empty_positions, empty_wxyz = operator.poses(np.zeros(0))
    assert empty_positions.shape == (0, 3) and empty_wxyz.shape == (0, 4)


@pytest.mark.parametrize("bad", [-0.002, -math.inf, math.nan, math.inf])
@pytest.mark.parametrize("at", [0, 1, 199])
def test_a_bad_time_anywhere_in_a_block_is_refused(bad: float, at: int) -> None:
    operator = OPERATORS["stratus_line"]
    times = np.array(_block(1.0, 200))
    times[at] = bad
    with pytest.raises(InvalidPoseError):
        operator.poses(times)
    with pytest.raises(InvalidPoseError):
        operator.poses(times.tolist())


def test_without_the_kernels_turns_the_poses_are_made_in_python(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With a MuJoCo whose quaternion products differ from the kernel's, a turning script's
    poses come from `handle_pose` time by time (still to the bit); the others stay compiled."""
    monkeypatch.setattr(operator_kernels, "TURNS_AS_MUJOCO", False)
    fresh = {name: _exercise_operators()[name] for name in ("rcm_pivot", "stratus_line")}
    pivot, line = fresh["rcm_pivot"], fresh["stratus_line"]
    assert isinstance(pivot, WaypointOperator) and isinstance(line, WaypointOperator)
    assert pivot._turns_in_python and not line._turns_in_python
    for operator in (pivot, line):
        _assert_poses_are_handle_poses(operator, _block(0.5, 200))
    with pytest.raises(InvalidPoseError):
        pivot.poses(np.array([0.0, -1.0]))


# ----- compiled before the loop --------------------------------------------------------------


def test_the_loop_compiles_none_of_them() -> None:
    """Every shipped exercise runs its scripted hand on the kernels compiled at import: a
    compilation mid-run would stall the 500 Hz loop for a second or more. Times given as
    lists, integers or strided arrays compile nothing either."""
    from numba.core.registry import CPUDispatcher

    from app.exercise import list_exercises
    from app.session import Session

    kernels = {
        name: k for name, k in vars(operator_kernels).items() if isinstance(k, CPUDispatcher)
    }
    assert {"perturbed_poses", "_turn", "_mul_quat", "_push_weight", "_segment"} <= set(kernels)
    sessions = [Session.load(name) for name in list_exercises()]
    integers = ["operator.hold=1", "operator.angular_speed=1"]  # TOML or --set integers
    sessions.append(Session.load("stratus_line", overrides=integers))
    before = {name: len(k.signatures) for name, k in kernels.items()}
    for session in sessions:
        for _ in range(20):
            session.step()
    operator = sessions[0].operator
    assert operator is not None
    others: list[list[int] | np.ndarray] = [[0, 1], np.array([0, 1]), np.arange(3.0)[::2]]
    others.append(np.array([0.5], dtype=np.float32))
    for times in others:
        operator.poses(times)
    assert {name: len(k.signatures) for name, k in kernels.items()} == before
