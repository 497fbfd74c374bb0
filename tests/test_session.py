"""The Python API for scripted studies: load, drive the handle, step, read state and metrics."""

import numpy as np
import pytest

from app.errors import FixtureParameterError, InvalidPoseError, UnknownNameError
from app.exercise import load_exercise
from app.session import Session


def test_set_handle_moves_the_probe_and_nan_is_rejected_without_change() -> None:
    session = Session.load("free")
    start = session.state()
    target = start.tip_position + np.array([0.0, 0.02, 0.0])
    session.set_handle(target, start.tip_wxyz)
    session.run(1.0)
    assert np.linalg.norm(session.state().tip_position - target) < 1e-4
    before = session.state()
    with pytest.raises(InvalidPoseError, match="position"):
        session.set_handle(np.array([np.nan, 0.0, 0.0]), start.tip_wxyz)
    with pytest.raises(InvalidPoseError, match="wxyz"):
        session.set_handle(target, np.array([0.0, 0.0, 0.0, 0.0]))
    with pytest.raises(InvalidPoseError):
        session.set_velocity(np.array([np.inf, 0.0, 0.0]))
    np.testing.assert_array_equal(session.handle.position, before.handle_position)
    np.testing.assert_array_equal(session.sim.q, before.q)


def test_set_velocity_moves_the_handle_at_that_speed() -> None:
    session = Session.load("free")
    p0 = session.state().tip_position
    session.set_velocity(np.array([0.0, 0.01, 0.0]))
    session.run(2.0)
    np.testing.assert_allclose(session.handle.position - p0, [0.0, 0.02, 0.0], atol=1e-9)
    # The probe follows with the spring's lag, v/K = 0.5 mm.
    lag = session.handle.position[1] - session.state().tip_position[1]
    assert 0.0003 < lag < 0.0008


def test_fixture_parameters_change_live_and_bad_values_change_nothing() -> None:
    session = Session.load("stratus_line")
    line = session.fixture("lateral_line")
    line.set_params(eps=0.001)
    assert line.tolerance == pytest.approx(0.001 / np.cos(np.pi / 8))
    before = line.params()
    with pytest.raises(FixtureParameterError, match="eps"):
        line.set_params(eps=-1.0)
    with pytest.raises(FixtureParameterError, match="n"):
        line.set_params(eps=0.002, n=2)
    assert line.params() == before
    with pytest.raises(UnknownNameError, match="nope"):
        session.fixture("nope")


def test_disabled_fixture_stops_constraining() -> None:
    session = Session.load("stratus_line", overrides=["operator.pushes=[]"])
    start = session.state()
    session.fixture("lateral_line").enabled = False
    session.fixture("skin").enabled = False
    session.set_handle(start.tip_position + np.array([0.01, 0.0, 0.0]), start.tip_wxyz)
    session.run(1.0)
    assert session.state().tip_position[0] - start.tip_position[0] > 0.009
    assert "lateral_line" not in session.state().errors


def test_overrides_and_summary() -> None:
    exercise = load_exercise("stratus_line", ["controller.gain=10", "duration=1.0"])
    assert exercise.controller["gain"] == 10 and exercise.duration == 1.0
    session = Session(exercise, seed=2)
    session.run()
    summary = session.summary()
    assert summary["steps"] == 500
    assert summary["sim_time_s"] == pytest.approx(1.0)
    assert set(summary["fixtures"]) == {"lateral_line", "beam_axis", "skin"}
