"""The one owner of MuJoCo's model and data: joint servos, physics substeps, measurements.

Only the thread that owns a `Simulation` may call it; servers talk to it through commands.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .errors import InvalidPoseError
from .model import FOOTPRINT_GEOM

#: Joint servo gains, UR5-like (stiff joint servos on top of gravity/Coriolis compensation).
DEFAULT_KP = np.array([4000.0, 4000.0, 4000.0, 800.0, 800.0, 800.0])  # [N m/rad]
DEFAULT_KD = np.array([120.0, 120.0, 120.0, 16.0, 16.0, 16.0])  # [N m s/rad]


class Simulation:
    """MuJoCo physics of the arm, stepped one control cycle at a time.

    The joint servo is UR-style: the controller sends a joint increment Δq for the next control
    period; each physics substep tracks the ramp q_meas + Δq·s/N with
    τ = Kp (q_ref − q) + Kd (Δq/Δt − q̇) + c(q, q̇)  (c: gravity and Coriolis from the model),
    clipped to the actuators' torque limits (UR5: 150 N m on joints 1–3, 28 N m on the wrist).

    Args:
        model: MuJoCo model (its `opt.timestep` is the physics step).
        control_rate: Control rate in [Hz]; must be a whole fraction of the physics rate.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        control_rate: float = 500.0,
        kp: np.ndarray = DEFAULT_KP,
        kd: np.ndarray = DEFAULT_KD,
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
        self.data = mujoco.MjData(model)
        self.substeps = int(round(substeps))
        self.control_dt = self.substeps * model.opt.timestep
        self.kp = np.asarray(kp, dtype=float)
        self.kd = np.asarray(kd, dtype=float)
        self._torque_low = model.actuator_ctrlrange[:, 0].copy()
        self._torque_high = model.actuator_ctrlrange[:, 1].copy()
        self._footprint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, FOOTPRINT_GEOM)
        self._force6 = np.zeros(6)

    @property
    def time(self) -> float:
        """Simulated time in [s]."""
        return float(self.data.time)

    @property
    def q(self) -> np.ndarray:
        """Measured joint positions in [rad] (a copy)."""
        return self.data.qpos.copy()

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
        mujoco.mj_forward(self.model, self.data)

    def step(self, dq: np.ndarray) -> None:
        """Track the joint increment dq [rad] over one control period."""
        data = self.data
        q_start = data.qpos.copy()
        qdot_ref = dq / self.control_dt
        for s in range(1, self.substeps + 1):
            q_ref = q_start + dq * (s / self.substeps)
            tau = self.kp * (q_ref - data.qpos) + self.kd * (qdot_ref - data.qvel) + data.qfrc_bias
            np.clip(tau, self._torque_low, self._torque_high, out=data.ctrl)
            mujoco.mj_step(self.model, data)

    def site_pose(self, site: int) -> tuple[np.ndarray, np.ndarray]:
        """(position [m], rotation matrix) of a site in the world frame, copies."""
        return self.data.site_xpos[site].copy(), self.data.site_xmat[site].reshape(3, 3).copy()

    def probe_contact_force(self) -> float:
        """Total normal force [N] on the probe footprint from every contact it is in."""
        data = self.data
        total = 0.0
        for i in range(data.ncon):
            contact = data.contact[i]
            if self._footprint in (contact.geom1, contact.geom2):
                mujoco.mj_contactForce(self.model, data, i, self._force6)
                total += float(self._force6[0])
        return total
