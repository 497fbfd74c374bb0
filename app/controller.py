"""One control cycle: a small QP, solved with daqp, that turns the operator's handle into Δq.

    argmin_Δq  ‖W (J Δq − Δx_d)‖² + λ‖Δq‖²
    s.t.       H_j J_j Δq ≥ h_j          every enabled fixture j (soft, see below)
               max(−q̇_max Δt, g(q_L − q)) ≤ Δq ≤ min(q̇_max Δt, g(q_U − q))   (hard)

The objective tracks this cycle's desired tip motion Δx_d: one bounded spring step toward the
handle, K·Δt·(target ⊖ current) with translation and rotation split in the world frame and each
clipped to its speed limit (`_spring_step`). The residual J Δq − Δx_d is weighted by a diagonal W
in the probe-tip frame. J is the tip's world-frame Jacobian (mj_jacSite), shared with the fixture
rows. With no fixtures the step equals `mink.solve_ik` with a `FrameTask` on the same goal pose
(`goal_pose`) and mink's standard limits, to 1e-6 (tests/test_controller.py).

Priority scheme, lexicographic (why the controller never raises, freezes or emits NaN, and never
trades a safety fixture for a guidance one):
1. Joint position and velocity limits are simple bounds: hard, always satisfiable because the box
   is clamped to contain Δq = 0.
2. Safety rows (fixtures with `priority = "safety"`: planes in mode "above" by default) are hard
   constraints (daqp sense 0). If they cannot all hold within the joint box (two contradictory
   safety fixtures), a first stage finds their least-squares achievable values: the safety rows
   alone, soft, under the joint box. The second stage then holds each safety row hard at
   min(h, achieved), so what stage 1 gave up is never given up further to a guidance row.
3. Guidance rows (all others) are daqp soft constraints (sense 8): daqp adds one slack per row,
   penalised by s²/(2ρ). With ρ = 1e-6 a feasible set is met to within ρ·λ (sub-nanometre here);
   a set that contradicts itself or the rows above is met in the least-squares sense.
   A guidance fixture left short while a safety row is at its bound is reported as having
   yielded to it (`StepResult.yielded`).
In the common case (the safety rows are feasible) this is one daqp call, the same size as a flat
soft QP; only contradictory safety fixtures cost two more.

Holding on the real motion (issue 10): a fixture's promise is about the measured tip.
- Latency: given `q_predicted` (`app.prediction.CommandPredictor`: the measured joints plus the
  commands still in flight), the objective, the rows and the position limits are linearised
  where this command will act, a Smith predictor; errors, violations and the status stay the
  measured tip's.
- The servo cannot stop dead: a row with room d to its wall may use only `approach_fraction`
  of it per cycle (a velocity damper), so the command nears a wall geometrically.
- The status is never "optimal" while the measured tip is outside a tolerance (beyond the
  alarm threshold of `app.alarms`).
- Near a singularity (σ_min of the tip Jacobian below `singularity_threshold`) the objective
  gets the damping λ_max·(1 − (σ_min/σ₀)²) on ‖Δq‖² (damped least squares): Δq stays bounded.

A violated fixture asks to close at most `recovery_speed · Δt` per cycle: its rows are relaxed
together (as if ε grew) until the worst row asks for exactly that, so a probe that starts off
its fixture returns at a bounded speed instead of jumping.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, Literal, NamedTuple

import daqp
import mink
import mujoco
import numpy as np
from scipy.linalg import lapack

from . import error_kernels, qp_direct, step_kernels
from .errors import InvalidPoseError
from .model import TIP_SITE, UR5_MAX_JOINT_SPEED, site_id
from .rotations import rotate_world
from .row_stack import SOFT, RowStack

if TYPE_CHECKING:
    from .fixtures import Fixture

SolverStatus = Literal["optimal", "relaxed", "fallback", "failed"]

#: daqp constraint senses.
_SOFT = SOFT
#: A row short by more than this after the solve [m or rad] counts as given up (yielded); far
#: above the soft rows' ρ·λ residual, far below any tolerance.
_SHORT = 1e-8
#: Primal feasibility tolerance of the hard (safety) rows [m or rad per cycle].
_PRIMAL_TOL = 1e-9


@dataclass
class ControllerParams:
    """Tunable parameters of the control cycle (all changeable live).

    Attributes:
        dt: Control period in [s].
        gain: Spring gain K toward the handle in [1/s].
        max_linear_speed: Clip of the commanded tip speed in [m/s].
        max_angular_speed: Clip of the commanded angular speed in [rad/s].
        weights: Diagonal of W: 3 position weights [1/m] then 3 orientation weights [1/rad],
            along the probe-tip frame's axes (x array/lateral, y elevation, z axial).
        damping: Regularisation λ on Δq in the objective, [1/rad²].
        recovery_speed: Fastest closing of a violated fixture, in [m/s] (or [rad/s]).
        joint_speed_limit: Joint speed limit q̇_max in [rad/s] (UR5: 180°/s).
        position_limit_gain: Fraction of the distance to a joint limit allowed per cycle, as
            mink's `ConfigurationLimit(gain=…)`.
        rho_soft: daqp soft-constraint parameter ρ; slack cost is s²/(2ρ).
        approach_fraction: Velocity damper, in (0, 1]: per cycle a fixture row with room d
            to its wall may close at most this fraction of d, so the command approaches a wall
            geometrically (halving the gap each cycle at 0.5) instead of stopping dead at it,
            which a servo cannot do without carrying the arm past (1: the paper's rows).
        singularity_threshold: σ₀, the smallest singular value of the tip Jacobian J below
            which damping starts (J's rows in m/rad and rad/rad; 0.04 is reached at
            |q5| ≈ 0.16 rad, 9° from the UR5's wrist singularity).
        singularity_damping: λ_max [1/rad²]: the damping added at σ_min = 0, growing as
            λ_max·(1 − (σ_min/σ₀)²) below σ₀ (damped least squares; Nakamura & Hanafusa 1986,
            Chiaverini 1997), so Δq stays bounded through a singularity instead of meeting the
            speed box; 0 turns it off.
        joint_acceleration_limit: q̈_max in [rad/s²]: a hard bound on the change of Δq between
            cycles, |Δq_k − Δq_{k−1}| ≤ q̈_max·Δt² (when the caller passes the previous command);
            inf: none. The robot profile sets it (`app.robots`).
        prediction: Linearise at the servo reference predicted for when the command acts
            (`app.prediction`), not at the measured joints (False: the paper's controller).
    """

    dt: float = 0.002
    gain: float = 20.0
    max_linear_speed: float = 0.10
    max_angular_speed: float = 1.0
    weights: tuple[float, float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    damping: float = 1e-8
    recovery_speed: float = 0.05
    joint_speed_limit: float = UR5_MAX_JOINT_SPEED
    position_limit_gain: float = 0.95
    rho_soft: float = 1e-6
    prediction: bool = True
    approach_fraction: float = 0.5
    singularity_threshold: float = 0.04
    singularity_damping: float = 0.01
    joint_acceleration_limit: float = math.inf


class StepResult(NamedTuple):
    """What one control cycle produced.

    Attributes:
        dq: Joint increment for this cycle in [rad], shape (nv,). Never NaN.
        status: "optimal" (every fixture's rows met, and the measured tip within every
            tolerance, to the alarm threshold of `app.alarms`), "relaxed" (the fixture set could
            not be met in full this cycle: contradictory, or the measured tip outside a
            tolerance, a violation being recovered), "fallback" (fixtures
            dropped after a solver failure), "failed" (Δq = 0).
        errors: Each enabled fixture's current true error (m or rad), before the step.
        violations: Each enabled fixture's error beyond its tolerance (≥ 0), before the step.
        active: Names of fixtures with at least one row at its bound after the step.
        solve_time: Wall time of the daqp call(s) in [s] (on the common path the one compiled
            call that also computes the report's shortfalls, a few dozen flops of it).
        iterations: daqp iterations (summed over the stages).
        shortfalls: Each enabled fixture's worst row shortfall in the solved step,
            max(0, h − H J Δq) in [m] (or [rad]): what the QP gave up this cycle (0 when met).
        yielded: (guidance fixture, safety fixture) pairs: the guidance fixture was left short
            while the safety fixture had a row at its bound.
        singular_value: σ_min of the tip Jacobian J where the step linearised, when it is below
            `singularity_threshold` (where damping acts); inf above it (proved, not computed)
            or when singularity damping is off.
    """

    # A NamedTuple: immutable like a frozen dataclass, and built at C speed every cycle.
    dq: np.ndarray
    status: SolverStatus
    errors: Mapping[str, float] = MappingProxyType({})
    violations: Mapping[str, float] = MappingProxyType({})
    active: tuple[str, ...] = ()
    solve_time: float = 0.0
    iterations: int = 0
    shortfalls: Mapping[str, float] = MappingProxyType({})
    yielded: tuple[tuple[str, str], ...] = ()
    singular_value: float = math.inf


def validate_pose(position: np.ndarray, wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return a finite position [m] and a unit wxyz quaternion, or raise InvalidPoseError."""
    p = np.asarray(position, dtype=float)
    q = np.asarray(wxyz, dtype=float)
    # A sum is NaN or inf whenever an element is: one cheap check on the hot path (of Python
    # floats: a numpy reduction costs more than the list).
    if p.shape != (3,) or not math.isfinite(sum(p.tolist())):
        raise InvalidPoseError(f"position must be 3 finite numbers in m, got {position!r}")
    if q.shape != (4,):
        raise InvalidPoseError(f"wxyz must be 4 finite numbers, got {wxyz!r}")
    w, x, y, z = q.tolist()
    if not math.isfinite(w + x + y + z):
        raise InvalidPoseError(f"wxyz must be 4 finite numbers, got {wxyz!r}")
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if norm < 1e-9:
        raise InvalidPoseError(f"wxyz must be a non-zero quaternion, got {wxyz!r}")
    return p, (q if norm == 1.0 else q / norm)  # q / 1.0 would be q itself


def _finite_sum(values: np.ndarray) -> bool:
    """Whether every element is finite (a sum is NaN or inf whenever an element is)."""
    return math.isfinite(sum(values.tolist()))


class Controller:
    """The virtual-fixture controller of the probe tip.

    The step is a function of (q, target, fixtures, params); the mink `Configuration` held here is
    only a kinematics workspace of its own (never the simulation's `MjData`).

    Speed (issue 12): the arithmetic of a step is tiny, so as numpy and MuJoCo calls it cost
    about a microsecond of call overhead per call, more than its flops. So every array is
    preallocated, with its views made once; the fixture rows are one stack refilled in place
    by compiled kernels (`RowStack`, `app.row_kernels`); the objective (spring step,
    weighting, normal equations, singularity test), the joint box and the fixtures' errors
    (`app.error_kernels`) are one compiled call each; the QP is solved by daqp's C solver
    from the compiled call that then makes the step's report (`app.qp_direct`,
    `step_kernels.solve_and_report`: daqp.solve's numbers, without its Python wrapper); and
    what is left in Python is control flow.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        params: ControllerParams | None = None,
        fixtures: Sequence[Fixture] = (),
        frame: str = TIP_SITE,
    ) -> None:
        self.model = model
        self.params = params if params is not None else ControllerParams()
        self.fixtures: list[Fixture] = list(fixtures)
        self.frame = frame
        site_id(model, frame)  # Validates the frame name.
        self.configuration = mink.Configuration(model)
        # Where the rows are linearised: the measured configuration itself, or (given a
        # predicted q, see `step`) a workspace of its own.
        self._predicted = mink.Configuration(model)
        self._lin = self.configuration
        nv = model.nv
        self._tip_wxyz = np.array([1.0, 0.0, 0.0, 0.0])
        self._lin_wxyz = self._tip_wxyz  # the same array unless a prediction is given
        self._predicted_wxyz = np.array([1.0, 0.0, 0.0, 0.0])
        self._measured_outside = False
        self._singular_value = math.inf
        self._jacobians: dict[str, np.ndarray] = {}
        self._jacobian_buffers: dict[str, np.ndarray] = {}
        self._site_ids: dict[str, int] = {}
        self._frame_views: dict[int, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
        # The objective's workspace (see `_objective`). Views into the buffers are made here
        # once: making a view costs as much as a small product.
        self._dx = np.zeros(6)
        self._dp, self._rotvec = self._dx[:3], self._dx[3:]
        self._H = np.zeros((nv, nv))
        self._f = np.zeros(nv)
        self._JtJ = np.zeros((nv, nv))
        # The tip's Jacobian buffer, with its halves as views.
        self._J = np.zeros((6, nv))
        self._J_halves = (self._J[:3], self._J[3:])
        self._jacobian_buffers[frame] = self._J
        self._frame_id = site_id(model, frame)
        self._qpos: dict[int, np.ndarray] = {}
        self._has_equality = model.neq > 0
        # The tip's (position, rotation, flat rotation) views in each kinematics workspace.
        self._tip_views = {
            id(c): (
                c.data.site_xpos[self._frame_id],
                c.data.site_xmat[self._frame_id].reshape(3, 3),
                c.data.site_xmat[self._frame_id],
            )
            for c in (self.configuration, self._predicted)
        }
        self._lin_tip = self._tip_views[id(self.configuration)]
        # Each workspace's site views by frame (filled by `_pose`).
        self._measured_views = self._frame_views.setdefault(id(self.configuration), {})
        self._predicted_views = self._frame_views.setdefault(id(self._predicted), {})
        self._lin_views = self._measured_views
        self._weights: tuple[float, ...] = ()
        self._w = np.ones(6)
        # The joint box's limits, [q_U; q_L] (see `_joint_box`), and a stand-in previous
        # command for a step without one.
        self._limits = np.ascontiguousarray(
            np.stack((model.jnt_range[:, 1], model.jnt_range[:, 0]))
        )
        self._no_previous = np.zeros(nv)
        # The row stack's slots as arrays, for the step's report (see `_solve`).
        self._owners: list[tuple[str, int, int, bool]] | None = None
        self._starts = self._stops = np.zeros(0, dtype=np.int64)
        self._worst = np.zeros(0)
        self._at_bound = np.zeros(0, dtype=np.bool_)
        # daqp's C solver called from the step's kernel (`app.qp_direct`), where this daqp's
        # structs are verified; its struct buffers, Δq and multiplier buffers, and the rho_soft
        # its settings hold. Otherwise daqp.solve, with the same numbers.
        self._qp = qp_direct.make_buffers(primal_tol=_PRIMAL_TOL) if qp_direct.AVAILABLE else None
        self._rho_soft = math.nan  # set at the first solve
        self._x = np.zeros(nv)
        self._multipliers = np.zeros(nv)
        self._stack = RowStack(nv, frame)
        for fixture in self.fixtures:
            self._site_ids[fixture.frame] = site_id(model, fixture.frame)
        step_kernels.warm_up()  # compiled (or loaded) now, not in the first control cycle

    def add_fixture(self, fixture: Fixture) -> None:
        """Add a fixture; its frame must be a site of the model."""
        sid = site_id(self.model, fixture.frame)
        self._site_ids[fixture.frame] = sid
        self.fixtures.append(fixture)

    def frame_pose(self, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """(position [m], rotation matrix) of a site at the last measured configuration.

        Read-only views into the kinematics workspace, refreshed by every `step`.
        """
        views = self._measured_views.get(frame)
        return views if views is not None else self._pose(self.configuration, frame)

    def _pose(self, configuration: mink.Configuration, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """Views of a site's (position [m], rotation matrix) in one kinematics workspace."""
        cache = self._frame_views.setdefault(id(configuration), {})
        views = cache.get(frame)
        if views is None:
            sid = self._site_ids.get(frame)
            if sid is None:
                sid = self._site_ids[frame] = site_id(self.model, frame)
            data = configuration.data
            views = cache[frame] = (data.site_xpos[sid], data.site_xmat[sid].reshape(3, 3))
        return views

    def _set_linearisation(self, predicted: bool) -> None:
        """Linearise at the measured configuration, or at the predicted one's workspace."""
        self._lin = self._predicted if predicted else self.configuration
        self._lin_wxyz = self._predicted_wxyz if predicted else self._tip_wxyz
        self._lin_tip = self._tip_views[id(self._lin)]
        self._lin_views = self._predicted_views if predicted else self._measured_views

    def _lin_pose(self, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """A site's pose where this step linearises."""
        views = self._lin_views.get(frame)
        return views if views is not None else self._pose(self._lin, frame)

    def frame_jacobian(self, frame: str) -> np.ndarray:
        """World-frame 6×nv Jacobian [∂p; ∂α] of a site where the last step linearised.

        Computed once per control step and shared by the objective and the fixture rows.
        """
        J = self._jacobians.get(frame)
        if J is None:
            sid = self._site_ids.get(frame)
            if sid is None:
                sid = self._site_ids[frame] = site_id(self.model, frame)
            J = self._jacobian_buffers.get(frame)
            if J is None:  # one (6, nv) buffer per frame; MuJoCo writes both halves in place
                J = self._jacobian_buffers[frame] = np.zeros((6, self.model.nv))
            mujoco.mj_jacSite(self.model, self._lin.data, J[:3], J[3:], sid)
            self._jacobians[frame] = J
        return J

    def _spring_step(
        self, target_position: np.ndarray, target_wxyz: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """This cycle's desired tip motion Δx_d = (Δp, r), world frame; and the tip's wxyz.

        Both from the linearisation point (the predicted tip, when a prediction is given).

        Δp = K·Δt·(p_target − p) and r = K·Δt·log(R_target R_tipᵀ), each clipped to its speed
        limit times Δt: a bounded spring toward the handle. Translation and rotation are split,
        so a large blocked offset (the operator pushing into a fixture) never turns into a
        rotation.

        Returns:
            (Δp, r, wxyz): views of the controller's buffers, overwritten by the next step.
        """
        p, _, R_flat = self._lin_tip
        step_kernels.spring_step(
            p, R_flat, target_position, target_wxyz, *self._spring(), self._dx, self._lin_wxyz
        )
        dp, rotvec, tip_wxyz = self._dp, self._rotvec, self._lin_wxyz
        return dp, rotvec, tip_wxyz

    def _spring(self) -> tuple[float, float, float]:
        """The spring's gain per cycle k = min(K·Δt, 1) and its linear [m] and angular [rad]
        steps, the speed limits times Δt (floats: an int would make the kernels compile anew,
        as would any scalar handed to them, hence the float() at each call)."""
        prm = self.params
        return (
            float(min(prm.gain * prm.dt, 1.0)),
            float(prm.max_linear_speed * prm.dt),
            float(prm.max_angular_speed * prm.dt),
        )

    @property
    def tip_wxyz(self) -> np.ndarray:
        """The tip orientation (wxyz) at the last step's measured configuration (a copy)."""
        return self._tip_wxyz.copy()

    def trace_view(self) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
        """What a trace row needs of the last step, as views overwritten by the next step:
        the measured tip's wxyz, the enabled fixtures' names in stack order, and their errors
        and violations in that order (the numbers of `StepResult.errors` and `violations`)."""
        stack = self._stack
        return self._tip_wxyz, stack.names, stack.errors, stack.violations

    def goal_pose(
        self, target_position: np.ndarray, target_wxyz: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The pose one spring step from the tip toward the handle: (position [m], wxyz).

        The objective tracks exactly this pose to first order; the peer test hands it to
        `mink.FrameTask` and checks that `mink.solve_ik` gives the same Δq.
        """
        dp, rotvec, tip_wxyz = self._spring_step(target_position, target_wxyz)
        p, _ = self._pose(self._lin, self.frame)
        return p + dp, rotate_world(tip_wxyz, rotvec)

    def _tip_jacobian(self) -> None:
        """The tip's world-frame Jacobian J where the step linearises, into its own buffer
        (shared with the rows through frame_jacobian)."""
        mujoco.mj_jacSite(self.model, self._lin.data, *self._J_halves, self._frame_id)
        self._jacobians[self.frame] = self._J

    def _objective(
        self, target_position: np.ndarray, target_wxyz: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(H, f) of ½ΔqᵀHΔq + fᵀΔq for ‖W (J Δq − Δx_d)‖² + λ‖Δq‖² (after `_tip_jacobian`).

        Δx_d is this cycle's spring step toward the handle (`_spring_step`). The residual is
        expressed in the probe-tip frame (so W weighs lateral, elevational and axial motion),
        J is the tip's world-frame Jacobian, shared with the fixture rows: with
        M = W·blockdiag(Rᵀ, Rᵀ) and Y = MJ, H = YᵀY + λI and f = −Yᵀ M Δx_d, in one compiled
        call (`step_kernels.tracking_objective`). H and f are the controller's buffers.
        """
        prm = self.params
        nv = self.model.nv
        H, f, JtJ = self._H, self._f, self._JtJ
        if prm.weights != self._weights:
            self._w = np.asarray(prm.weights, dtype=float).reshape(6)
            self._weights = prm.weights
        p, _, R_flat = self._lin_tip
        # Far from a singularity JᵀJ − σ₀²I is positive definite, which proves σ_min(J) > σ₀
        # at a third of an eigenvalue solve's cost (σ_min(J)² is the smallest eigenvalue of
        # JᵀJ: J, not W·J, as a zero weight, an axis left to the fixtures, is not a singularity
        # of the arm); only near one is σ_min computed.
        threshold = prm.singularity_threshold if prm.singularity_damping > 0.0 else 0.0
        far = step_kernels.tracking_objective(
            p,
            R_flat,
            target_position,
            target_wxyz,
            *self._spring(),
            self._w,
            self._J,
            float(prm.damping),
            float(threshold),
            self._dx,
            self._lin_wxyz,
            H,
            f,
            JtJ,
        )
        self._singular_value = math.inf
        if threshold > 0.0:
            sigma = math.inf
            if not far:
                smallest = lapack.dsyevr(JtJ, compute_v=0, range="I", il=1, iu=1)[0][0]
                sigma = math.sqrt(max(float(smallest), 0.0))
            self._singular_value = sigma
            if sigma < threshold:
                ratio = sigma / prm.singularity_threshold
                H.flat[:: nv + 1] += prm.singularity_damping * (1.0 - ratio * ratio)
        return H, f

    def _joint_box(self, q: np.ndarray, dq_previous: np.ndarray | None = None) -> None:
        """Simple bounds on Δq [rad], written into the stack's box (upper; lower): joint
        position limits (as mink's), speed limits and, given the previous command, the
        acceleration limit |Δq − Δq_prev| ≤ q̈_max·Δt²."""
        prm = self.params
        # Without a previous command (or an acceleration limit) the kernel skips the window.
        change = float(prm.joint_acceleration_limit * prm.dt * prm.dt)
        if dq_previous is None or not math.isfinite(change):
            dq_previous, change = self._no_previous, math.inf
        step_kernels.joint_box(
            self._limits,
            q,
            float(prm.position_limit_gain),
            float(prm.joint_speed_limit * prm.dt),
            dq_previous,
            change,
            self._stack.box,
        )

    def _fixture_errors(self) -> tuple[dict[str, float], dict[str, float]]:
        """Every enabled fixture's error and violation on the measured configuration.

        The line, plane and direction fixtures on the controller's frame in one compiled call
        (`app.error_kernels`); any other fixture by its Python `error`, written in first.
        """
        stack = self._stack
        if not stack.slots:
            self._measured_outside = False
            return {}, {}
        errors, tolerances = stack.errors, stack.tolerances
        views = self._measured_views
        for index, fixture in stack.python_errors:
            pose = views.get(fixture.frame)
            if pose is None:
                pose = self._pose(self.configuration, fixture.frame)
            errors[index] = fixture.error(*pose)
            tolerances[index] = fixture.tolerance  # may follow a commanded depth
        p, _, R_flat = self._tip_views[id(self.configuration)]
        self._measured_outside = error_kernels.fixture_errors(
            stack.error_kinds,
            stack.error_params,
            p,
            R_flat,
            tolerances,
            stack.alarms,
            errors,
            stack.violations,
        )
        names = stack.names
        return (
            dict(zip(names, errors.tolist(), strict=True)),
            dict(zip(names, stack.violations.tolist(), strict=True)),
        )

    def _kinematics(self, configuration: mink.Configuration, q: np.ndarray) -> None:
        """Site poses and what mj_jacSite needs (mink's `Configuration.update`, inlined)."""
        data = configuration.data
        qpos = self._qpos.get(id(configuration))
        if qpos is None:
            qpos = self._qpos[id(configuration)] = data.qpos  # a view: made once
        qpos[...] = q
        mujoco.mj_kinematics(self.model, data)
        mujoco.mj_comPos(self.model, data)
        if self._has_equality:
            mujoco.mj_makeConstraint(self.model, data)

    def step(
        self,
        q: np.ndarray,
        target_position: np.ndarray,
        target_wxyz: np.ndarray,
        q_predicted: np.ndarray | None = None,
        dq_previous: np.ndarray | None = None,
    ) -> StepResult:
        """Solve one control cycle.

        Args:
            q: Measured joint positions in [rad], shape (nv,): the fixtures' errors, the
                violations and the status are the measured tip's.
            target_position: Handle position in the world frame [m], shape (3,).
            target_wxyz: Handle orientation, unit wxyz quaternion, shape (4,).
            q_predicted: Where the joints will be when this command takes effect [rad]
                (`app.prediction.CommandPredictor`); the objective, the fixture rows and the
                position limits are linearised there, and Δq is an increment from it.
                Default: q.
            dq_previous: The previous cycle's command [rad]: with it, Δq is held to
                |Δq − dq_previous| ≤ `joint_acceleration_limit`·Δt² (a hard bound). Default:
                no acceleration bound.

        Returns:
            The cycle's `StepResult`.

        Raises:
            InvalidPoseError: q or the target is not finite (nothing is changed).
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (self.model.nq,) or not _finite_sum(q):
            raise InvalidPoseError(f"q must be {self.model.nq} finite joint angles, got {q!r}")
        q_lin = q
        if q_predicted is not None:
            q_lin = np.asarray(q_predicted, dtype=float)
            if q_lin.shape != q.shape or not _finite_sum(q_lin):
                raise InvalidPoseError(
                    f"q_predicted must be {self.model.nq} finite joint angles, got {q_predicted!r}"
                )
        target_position, target_wxyz = validate_pose(target_position, target_wxyz)
        self._kinematics(self.configuration, q)
        self._set_linearisation(q_predicted is not None)
        if q_predicted is not None:
            self._kinematics(self._predicted, q_lin)
        self._jacobians.clear()
        self._tip_jacobian()
        if q_predicted is not None:  # the measured tip's orientation, for `tip_wxyz`
            mujoco.mju_mat2Quat(self._tip_wxyz, self.frame_pose(self.frame)[1].reshape(9))
        stack = self._stack
        stack.sync(self.fixtures, self._lin_pose)
        self._joint_box(q_lin, dq_previous)
        prm = self.params
        stack.fill(
            self._lin_pose,
            self.frame_jacobian,
            approach=float(prm.approach_fraction),
            recovery=float(prm.recovery_speed * prm.dt),
        )
        H, f = self._objective(target_position, target_wxyz)
        errors, violations = self._fixture_errors()
        return self._solve(H, f, errors, violations)

    def _solve(
        self,
        H: np.ndarray,
        f: np.ndarray,
        errors: dict[str, float],
        violations: dict[str, float],
    ) -> StepResult:
        """The QP over the stack (see the module docstring's priority scheme), and its report."""
        stack = self._stack
        nv = self.model.nv
        A, h_rows, sense = stack.A, stack.h, stack.sense
        m = stack.m
        if stack.owners is not self._owners:  # a new layout: its slots as arrays
            self._owners = stack.owners
            self._starts = np.array([start for _, start, _, _ in stack.owners], dtype=np.int64)
            self._stops = np.array([stop for _, _, stop, _ in stack.owners], dtype=np.int64)
            self._worst = np.zeros(len(stack.owners))
            self._at_bound = np.zeros(len(stack.owners), dtype=np.bool_)
            self._multipliers = np.zeros(nv + m)
        t0 = time.perf_counter()
        reported = False  # whether the kernel reported on the Δq it returned
        if self._qp is not None:
            # The common path, in one compiled call: daqp's C solver, then the report.
            if self.params.rho_soft != self._rho_soft:
                self._rho_soft = self.params.rho_soft
                qp_direct.set_settings(self._qp.settings, float(self._rho_soft), _PRIMAL_TOL)
            exitflag, iterations, reported = step_kernels.solve_and_report(
                qp_direct.QUADPROG_ADDRESS,
                *self._qp,
                H,
                f,
                A,
                stack.upper,
                stack.lower,
                sense,
                self._x,
                self._multipliers,
                self._starts,
                self._stops,
                stack.short,
                self._worst,
                self._at_bound,
            )
            x: np.ndarray = self._x
            lam: np.ndarray = self._multipliers
        else:
            x, _, exitflag, info = daqp.solve(
                H,
                f,
                A,
                stack.upper,
                stack.lower,
                sense,
                rho_soft=self.params.rho_soft,
                primal_tol=_PRIMAL_TOL,
            )
            iterations, lam = int(info.get("iterations", 0)), info["lam"]
        status: SolverStatus
        if exitflag == 1:
            status = "optimal"
        elif exitflag == 2:
            status = "relaxed"
        elif stack.any_safety:
            # The safety rows contradict each other (or the joint box): meet them least-squares.
            x, exitflag, info, used = self._contradictory_safety(H, f)
            iterations += used + int(info.get("iterations", 0))
            lam = info["lam"]
            reported = False  # another x: the kernel's report is not of it
            status = "relaxed" if exitflag > 0 else "failed"
        if exitflag <= 0:
            # Should not happen with a box containing 0; never freeze on it.
            x, _, exitflag, info = daqp.solve(
                H, f, np.zeros((0, nv)), stack.upper[:nv], stack.lower[:nv]
            )
            iterations += int(info.get("iterations", 0))
            lam = info["lam"]
            reported = False
            status = "fallback" if exitflag > 0 else "failed"
            m = 0
        solve_time = time.perf_counter() - t0
        dq = np.array(x, dtype=float)  # a copy: x may be the kernel's buffer
        if status == "failed" or (not reported and not _finite_sum(dq)):  # (reported: finite)
            dq = np.zeros(nv)
            status = "failed"
            reported = False
        active: tuple[str, ...] = ()
        shortfalls: dict[str, float] = {}
        yielded: tuple[tuple[str, str], ...] = ()
        if stack.slots:
            if not reported:
                # daqp's working set: rows with a non-zero multiplier are at their bound.
                # (None of these rows' multipliers after a fallback, or when stage 1's answer
                # is kept.)
                offset = nv if m and len(lam) == nv + m else -1
                step_kernels.row_report(
                    A,
                    h_rows,
                    dq,
                    lam,
                    offset,
                    self._starts,
                    self._stops,
                    stack.short,
                    self._worst,
                    self._at_bound,
                )
            worst = self._worst.tolist()
            at_bound = self._at_bound.tolist()
            shortfalls = dict(zip(stack.names, worst, strict=True))
            # Mostly no row is at its bound and none short: nothing more to name.
            if True in at_bound or max(worst) > _SHORT:
                active_names, short_guidance, active_safety = [], [], []
                for (name, _, _, is_safety), shortfall, bound in zip(
                    stack.owners, worst, at_bound, strict=True
                ):
                    if bound:
                        active_names.append(name)
                        if is_safety:
                            active_safety.append(name)
                    if shortfall > _SHORT:
                        if not is_safety:
                            short_guidance.append(name)
                        elif status == "optimal":
                            status = "relaxed"
                active = tuple(active_names)
                if short_guidance and active_safety:
                    yielded = tuple((g, s) for g in short_guidance for s in active_safety)
            if status == "optimal" and self._measured_outside:
                # The QP met every row, but the measured tip is outside a tolerance (a
                # violation being recovered, or the servo past the wall): not "optimal".
                status = "relaxed"
        # Positional: a NamedTuple built from keywords costs three times as much.
        return StepResult(
            dq,
            status,
            errors,
            violations,
            active,
            solve_time,
            iterations,
            shortfalls,
            yielded,
            self._singular_value,
        )

    def _contradictory_safety(
        self, H: np.ndarray, f: np.ndarray
    ) -> tuple[np.ndarray, int, dict, int]:
        """Two-stage solve when the safety rows cannot all hold in the joint box.

        Stage 1: the safety rows alone, soft, under the joint box (the tracking objective only
        breaks ties: with ρ = 1e-6 the slack dominates, so their violation is least squares).
        Stage 2: each safety row hard at min(h, what stage 1 achieved), the guidance rows soft
        as usual: no guidance row can take back what safety kept.

        Returns:
            (x, exitflag, info, stage-1 iterations); exitflag ≤ 0 if stage 1 failed too.
        """
        stack = self._stack
        nv = self.model.nv
        A, safety, sense = stack.A, stack.safety, stack.sense
        bupper, blower = stack.upper, stack.lower
        rho = self.params.rho_soft
        A_safe = A[safety]
        n_safe = len(A_safe)
        stage1_sense = np.concatenate((sense[:nv], np.full(n_safe, _SOFT, dtype=np.int32)))
        stage1_lower = np.concatenate((blower[:nv], blower[nv:][safety]))
        stage1_upper = bupper[: nv + n_safe]
        x1, _, exitflag, info = daqp.solve(
            H, f, A_safe, stage1_upper, stage1_lower, stage1_sense, rho_soft=rho
        )
        if exitflag <= 0:
            return x1, exitflag, info, 0
        used = int(info.get("iterations", 0))
        held = blower.copy()
        achieved = A_safe @ np.asarray(x1) - 1e-12  # a hair below: x1 stays feasible
        held[nv:][safety] = np.minimum(blower[nv:][safety], achieved)
        x, _, exitflag2, info2 = daqp.solve(
            H, f, A, bupper, held, sense, rho_soft=rho, primal_tol=_PRIMAL_TOL
        )
        if exitflag2 <= 0:  # keep stage 1's answer: safety met as well as it can be
            return x1, exitflag, info, 0
        return x, exitflag2, info2, used
