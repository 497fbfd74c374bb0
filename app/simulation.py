"""The one owner of MuJoCo's model and data: joint servos, physics substeps, measurements.

Only the thread that owns a `Simulation` may call it; servers talk to it through commands.
"""

from __future__ import annotations

import mujoco
import numpy as np
from numba import njit

from .errors import InvalidPoseError
from .model import FOOTPRINT_GEOM
from .robots import ServoSettings

#: Farthest the servo reference may run ahead of the measured joints by default, [rad] (the
#: default `ServoSettings`, which is also the `ur5e` profile's; `servo=` sets another).
MAX_REFERENCE_LEAD = ServoSettings().max_reference_lead
#: Contact force [N] above which the servo's inertia feed-forward is off: a touch (landing on
#: the skin) keeps it, a scan's steady press (5 N) does not.
FEEDFORWARD_CONTACT_FORCE = 1.0


@njit(cache=True)
def servo_set_point(
    dq: np.ndarray,
    q_ref: np.ndarray,
    qpos: np.ndarray,
    max_lead: float,
    lead_half: np.ndarray,
    ctrl: np.ndarray,
    dq_prev: np.ndarray,
    acc_scale: float,
    acc: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """The servo law's arithmetic of one control period, in place (one call instead of nine).

    q_ref += dq, its lead on qpos bounded to ±max_lead [rad] (all of q_ref re-set from the
    clipped lead when any joint exceeds it); ctrl = q_ref + dq·lead_half, the set point;
    acc = (dq − dq_prev)·acc_scale, the reference's acceleration [rad/s²] times the
    feed-forward; dq_prev = dq. The IEEE operations of the numpy expressions, in their order.
    """
    n = dq.shape[0]
    blocked = False
    for i in range(n):
        q_ref[i] += dq[i]
        if abs(q_ref[i] - qpos[i]) > max_lead:
            blocked = True
    if blocked:  # rare: only a blocked arm gets here
        for i in range(n):
            lead = min(max(q_ref[i] - qpos[i], -max_lead), max_lead)
            q_ref[i] = qpos[i] + lead
    for i in range(n):
        ctrl[i] = q_ref[i] + dq[i] * lead_half[i]
        acc[i] = (dq[i] - dq_prev[i]) * acc_scale
        dq_prev[i] = dq[i]


class Simulation:
    """MuJoCo physics of the arm, stepped one control cycle at a time.

    The joint servo is UR-style (servoj): the controller sends a joint increment Δq for the next
    control period; the reference q_ref integrates the increments (bounded to
    ±`servo.max_reference_lead` of the measured joints, 10 mrad by default), and the scene's
    position servos track it with velocity feed-forward,
    τ = Kp (q_ref − Δq/2 − q) + Kv (Δq/Δt − q̇) + g(q), clipped to UR's torque limits. The
    feed-forward goes through the set point: ctrl = q_ref − Δq/2 + (Kv/Kp)·Δq/Δt. The servo law
    runs inside MuJoCo (gains, limits and gravity compensation are in the MJCF).

    Inertia feed-forward (`servo.inertia_feedforward`, 1 by default): the torque M(q)·q̈_ref
    that gives the reference's change of speed over the period, q̈_ref = (Δq_k − Δq_{k−1})/Δt²,
    is applied as `qfrc_applied` (MuJoCo's `mj_mulM`), as an industrial arm's joint controller
    feeds its dynamic model forward (UR asks for the payload's mass and centre of gravity for
    its dynamic model). Without it the PD alone let the arm run up to 0.1 mm past where the
    command stopped (`plane_guard`'s landing at 20 mm/s); with it, 0.1 µm at 500 Hz. It is off
    while the probe presses on anything harder than `FEEDFORWARD_CONTACT_FORCE`: there the gel's
    stiffness, not the arm's inertia, dominates, and the feed-forward set the force loop
    chattering (`stratus_force`: force std 6.4 N with it, 1.1 N without, 2026-12-15).

    Of a robot profile's `ServoSettings`, `max_reference_lead` and `inertia_feedforward` act on
    the physics. servoj's
    `lookahead_time` and `gain` are kept (`self.servo`) for a real robot's driver and the record,
    but not modelled: UR does not publish the law behind them, and this servo is the stiff PD
    above (its Kp, Kv and torque limits are the MJCF's, the same for every profile), not servoj.

    Args:
        model: MuJoCo model (its `opt.timestep` is the physics step).
        control_rate: Control rate in [Hz]; must be a whole fraction of the physics rate.
        servo: Servo settings (a robot profile's `servo`); default `ServoSettings()`, the
            servo of the `ur5e` profile and of the engine before profiles.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        control_rate: float = 500.0,
        servo: ServoSettings | None = None,
    ) -> None:
        if not np.isfinite(control_rate) or control_rate <= 0:
            raise ValueError(f"control_rate must be a finite number > 0 Hz, got {control_rate!r}")
        substeps = 1.0 / (control_rate * model.opt.timestep)
        if substeps < 1 - 1e-9 or abs(substeps - round(substeps)) > 1e-6:
            raise ValueError(
                f"control_rate {control_rate} Hz must divide the physics rate "
                f"{1 / model.opt.timestep:g} Hz"
            )
        self.model = model
        self.servo = servo if servo is not None else ServoSettings()
        self._max_lead = self.servo.max_reference_lead
        self.data = mujoco.MjData(model)
        self.substeps = int(round(substeps))
        self.control_dt = self.substeps * model.opt.timestep
        kp = model.actuator_gainprm[:, 0]
        kv = -model.actuator_biasprm[:, 2]
        # Set-point lead that turns the servo's damping into velocity feed-forward, [s].
        self._lead = kv / kp / self.control_dt
        self._q_ref = self.data.qpos.copy()
        self._footprint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, FOOTPRINT_GEOM)
        self._force6 = np.zeros(6)
        # With elliptic cones a contact's normal force is its first constraint force
        # (what mj_contactForce copies out); pyramidal ones are decoded by mj_contactForce.
        self._elliptic = model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
        self._contact_force: float | None = None  # of the current physics state
        self._feedforward = self.servo.inertia_feedforward
        self._dq_prev = np.zeros(model.nv)
        self._acc = np.zeros(model.nv)
        # Per-step buffers and MjData views, made once (an MjData attribute is a new array
        # object at every access).
        self._lead_half = self._lead - 0.5
        self._qpos, self._ctrl = self.data.qpos, self.data.ctrl
        self._qfrc_applied = self.data.qfrc_applied
        self._acc_scale = self._feedforward / self.control_dt**2
        # Compiled (or loaded from numba's cache) now, not in the first control period.
        servo_set_point(
            self._dq_prev,
            self._q_ref.copy(),
            self._qpos,
            1.0,
            self._lead_half,
            np.zeros(model.nv),
            np.zeros(model.nv),
            0.0,
            np.zeros(model.nv),
        )

    @property
    def time(self) -> float:
        """Simulated time in [s]."""
        return float(self.data.time)

    @property
    def q(self) -> np.ndarray:
        """Measured joint positions in [rad] (a copy)."""
        return self._qpos.copy()

    @property
    def qdot(self) -> np.ndarray:
        """Measured joint velocities in [rad/s] (a copy)."""
        return self.data.qvel.copy()

    def reset(self, q0: np.ndarray) -> None:
        """Put the arm at rest at q0 [rad], time 0."""
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (self.model.nq,) or not np.all(np.isfinite(q0)):
            raise InvalidPoseError(f"q0 must be {self.model.nq} finite angles in rad, got {q0!r}")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = q0
        self._q_ref = q0.copy()
        self._dq_prev[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self._contact_force = None

    def step(self, dq: np.ndarray) -> None:
        """Track the joint increment dq [rad] over one control period."""
        # The reference integrates the increments (UR's servoj tracks absolute targets), so a
        # steady load (gravity error, contact) leaves no steady error; the lead is bounded so a
        # blocked arm cannot wind it up. Set point at mid-period: moving exactly at Δq/Δt, the
        # position error averages to zero.
        # The kernel changes no contact; the force is the one the session read this cycle.
        touches = self._feedforward and self._probe_touches()
        servo_set_point(
            np.asarray(dq, dtype=float),
            self._q_ref,
            self._qpos,
            self._max_lead,
            self._lead_half,
            self._ctrl,
            self._dq_prev,
            self._acc_scale,
            self._acc,
        )
        if self._feedforward and not touches:
            # Inertia feed-forward: the torque M(q)·q̈_ref that gives the reference's change of
            # speed over this period, so the PD only corrects what the model gets wrong.
            mujoco.mj_mulM(self.model, self.data, self._qfrc_applied, self._acc)
        elif self._feedforward:
            self._qfrc_applied[:] = 0.0
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        self._contact_force = None

    def _probe_touches(self) -> bool:
        """Whether the probe presses on something with more than `FEEDFORWARD_CONTACT_FORCE`."""
        return self.probe_contact_force() > FEEDFORWARD_CONTACT_FORCE

    def probe_contact_force(self) -> float:
        """Total normal force [N] on the probe footprint from every contact it is in.

        Computed once per physics state: the session reads it, and `step` reads it again for
        the feed-forward, before the physics moves.
        """
        if self._contact_force is None:
            self._contact_force = self._sum_contact_force()
        return self._contact_force

    def _sum_contact_force(self) -> float:
        data = self.data
        if data.ncon == 0:
            return 0.0
        total = 0.0
        footprint = self._footprint
        # The contacts' fields as whole arrays (an item `data.contact[i]` costs a microsecond).
        contact = data.contact
        if self._elliptic:
            efc_force = data.efc_force
            pairs = contact.geom.tolist()
            for pair, address in zip(pairs, contact.efc_address.tolist(), strict=True):
                if footprint in pair and address >= 0:  # mj_contactForce's normal component
                    total += float(efc_force[address])
            return total
        for i, pair in enumerate(contact.geom.tolist()):
            if footprint in pair:
                mujoco.mj_contactForce(self.model, data, i, self._force6)
                total += float(self._force6[0])
        return total
