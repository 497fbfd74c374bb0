"""Physics: servo tracking, probe–phantom contact force, no tunnelling, bad input."""

import numpy as np
import pytest

from app.errors import InvalidPoseError
from app.model import load_model
from app.session import Session
from app.simulation import Simulation, servo_set_point

SKIN_Z = 0.100  # flat phantom surface [m]


def _press(session: Session, depth: float, seconds: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    wxyz = session.start_wxyz
    session.set_handle(np.array([-0.45, -0.11, SKIN_Z - depth]), wxyz)
    session.run(seconds)
    n = int(0.4 / session.sim.control_dt)
    return session.recorder.column("force_n")[-n:], session.recorder.column("tip_z")[-n:]


def test_contact_force_is_stable_measurable_and_grows_with_indentation() -> None:
    session = Session.load("free")
    force, _ = _press(session, -0.002)  # 2 mm above the skin: no contact
    assert np.all(force == 0.0)
    means = []
    for depth in (0.0005, 0.001, 0.002):
        force, tip_z = _press(session, depth)
        indentation = SKIN_Z - tip_z.mean()
        assert force.std() < 0.02 * force.mean()  # stable: no chatter
        assert indentation > 0
        means.append((indentation, force.mean()))
    stiffness = [f / d for d, f in means]
    # A gel of about 5 N/mm that stiffens a little over the first millimetre, as tissue does.
    assert 3000 < stiffness[0] < 8000
    assert max(stiffness) / min(stiffness) < 1.25


def test_pushing_hard_never_tunnels_through_the_phantom() -> None:
    session = Session.load("free")
    force, tip_z = _press(session, 0.04, seconds=2.0)  # the hand 40 mm into a 50 mm gel block
    z = session.recorder.column("tip_z")
    # With no fixture the position-controlled arm presses hard, but the gel keeps pushing back:
    # the tip stays well inside the block (its bottom is at z = 0.05 m) and the force is large.
    assert z.min() > 0.05 + 0.01
    assert force.mean() > 50.0
    assert force.std() < 0.02 * force.mean()
    assert np.all(np.isfinite(session.recorder.array()))


def test_servo_tracks_a_joint_ramp() -> None:
    model = load_model()
    sim = Simulation(model)
    q0 = np.array([0.0679, -1.4962, 2.0572, -2.1318, -1.5708, 0.0679])
    sim.reset(q0)
    dq = np.full(6, -0.5 * sim.control_dt)  # 0.5 rad/s on every joint, lifting the probe
    for _ in range(250):
        sim.step(dq)
    # Increments, not absolute targets, are tracked: only the start transient is lost.
    np.testing.assert_allclose(sim.q, q0 + 250 * dq, atol=0.02)
    np.testing.assert_allclose(sim.qdot, -0.5, atol=0.02)


def test_control_rate_must_divide_the_physics_rate() -> None:
    model = load_model()
    assert Simulation(model, control_rate=125.0).substeps == 8  # the CB3 rate
    with pytest.raises(ValueError, match="control_rate"):
        Simulation(model, control_rate=300.0)
    with pytest.raises(InvalidPoseError, match="q0"):
        Simulation(model).reset(np.array([0, 0, np.nan, 0, 0, 0]))


@pytest.mark.parametrize("blocked", [False, True])
def test_servo_set_point_kernel_is_the_numpy_servo_law(blocked: bool) -> None:
    rng = np.random.default_rng(7 + blocked)
    max_lead = 0.01
    for _ in range(200):
        dq, qpos, lead_half, dq_prev = (rng.normal(0.0, 0.003, 6) for _ in range(4))
        q_ref = qpos + rng.uniform(-0.008, 0.008, 6)
        if blocked:
            q_ref[rng.integers(6)] += 0.02 * rng.choice([-1.0, 1.0])
        acc_scale = float(rng.uniform(0.0, 3e5))
        # The former numpy expressions.
        ref = q_ref + dq
        lead = ref - qpos
        if np.max(np.abs(lead)) > max_lead:
            ref = qpos + np.clip(lead, -max_lead, max_lead)
        expected = (ref, ref + dq * lead_half, (dq - dq_prev) * acc_scale, dq)
        ctrl, acc = np.zeros(6), np.zeros(6)
        servo_set_point(dq, q_ref, qpos, max_lead, lead_half, ctrl, dq_prev, acc_scale, acc)
        for got, want in zip((q_ref, ctrl, acc, dq_prev), expected, strict=True):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
            np.testing.assert_array_equal(got, want)  # in fact the same IEEE operations


def test_servo_kernel_is_compiled_once_before_the_loop() -> None:
    """The warm-up's argument types are the loop's: no compilation in a control cycle."""
    session = Session.load("stratus_force", overrides=["realism.latency=0.004"])
    before = len(servo_set_point.signatures)
    assert before >= 1
    session.run(0.2)
    assert len(servo_set_point.signatures) == before
