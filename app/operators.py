"""Scripted operators: the simulated hand that drives headless runs.

An operator maps time since the start of a run ``t`` (s) to a *handle pose*: the target the
controller follows with a bounded spring. Every operator is a pure function of ``t`` (given
its seed), so a run can be replayed exactly and sampled at any rate.

Conventions: positions in metres (world frame), quaternions ``wxyz``, rotation vectors in rad,
time in s.

Three operators exist:

* :class:`WaypointOperator` moves through a list of :class:`Waypoint` with constant velocity
  segments, then holds. Optional physiological tremor and sideways :class:`Push` es are added on
  top of the nominal path.
* :class:`StaticOperator` holds one pose (the "free" baseline), with the same optional
  perturbations.
* :class:`FreehandOperator` follows a waypoint script the way an unguided hand would: tremor,
  slow drift off the line (elevation and axial) and slow rotational wander, all seeded. It is
  meant to run with the fixtures off (`scanguide stratus EXERCISE --operator freehand`).

:func:`make_operator` builds any of them from the ``[operator]`` table of an exercise file;
:func:`freehand_operator` turns an exercise's scripted ``waypoints`` table into a freehand hand.
"""

from __future__ import annotations

import abc
import bisect
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from app import operator_kernels
from app.errors import ExerciseError, InvalidPoseError, UnknownNameError
from app.rotations import quat_conj, quat_from_rotvec, quat_mul, rotvec_from_quat

__all__ = [
    "FREEHAND_DRIFT_AXIAL",
    "FREEHAND_DRIFT_ELEVATION",
    "FREEHAND_DRIFT_HZ",
    "FREEHAND_TREMOR",
    "FREEHAND_TREMOR_HZ",
    "FREEHAND_WANDER",
    "FREEHAND_WANDER_HZ",
    "FreehandOperator",
    "HandlePose",
    "Operator",
    "Push",
    "StaticOperator",
    "Tremor",
    "Waypoint",
    "WaypointOperator",
    "freehand_operator",
    "make_operator",
]

#: Fraction of a push's duration spent ramping in (and, separately, ramping out).
PUSH_RAMP_FRACTION = 0.2
#: Number of sinusoids summed per translational axis in the tremor model.
TREMOR_COMPONENTS = 3

_OPERATOR_TYPES = ("freehand", "static", "waypoints")


# --------------------------------------------------------------------------------------------
# Small validation helpers (shared by the constructors and the factory)
# --------------------------------------------------------------------------------------------


def _is_number(value: object) -> bool:
    """Return True for real numbers (int/float/numpy scalars), False for bools and the rest."""
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_
    )


def _float(
    value: object, name: str, *, minimum: float | None = None, strict: bool = False
) -> float:
    """Validate a finite real number, optionally bounded below.

    Args:
        value: The value to check.
        name: Key named in the error message (e.g. ``"operator.speed"``).
        minimum: Lower bound, or None for no bound.
        strict: If True the bound is exclusive (``value > minimum``).

    Returns:
        The value as a Python float.

    Raises:
        ExerciseError: If the value is not a finite number or violates the bound.
    """
    if minimum is None:
        requirement = "a finite number"
    else:
        requirement = f"a finite number {'>' if strict else '≥'} {minimum:g}"
    if not _is_number(value):
        raise ExerciseError(f"{name} must be {requirement}, got {value!r}")
    number = float(value)  # type: ignore[arg-type]
    if not math.isfinite(number):
        raise ExerciseError(f"{name} must be {requirement}, got {value!r}")
    if minimum is not None and (number <= minimum if strict else number < minimum):
        raise ExerciseError(f"{name} must be {requirement}, got {value!r}")
    return number


def _vector3(value: object, name: str) -> np.ndarray:
    """Validate a length-3 vector of finite numbers.

    Args:
        value: A sequence or array of three numbers.
        name: Key named in the error message.

    Returns:
        A new float64 array of shape (3,).

    Raises:
        ExerciseError: If the value is not three finite numbers.
    """

    def error() -> ExerciseError:
        return ExerciseError(f"{name} must be a 3-vector of finite numbers, got {value!r}")

    if isinstance(value, str | bytes | Mapping):
        raise error()
    try:
        items = list(value)  # type: ignore[call-overload]
    except TypeError:
        raise error() from None
    if len(items) != 3 or not all(_is_number(item) for item in items):
        raise error()
    array = np.array([float(item) for item in items], dtype=float)
    if not np.all(np.isfinite(array)):
        raise error()
    return array


def _pose_position(value: object, name: str) -> np.ndarray:
    """Validate a position.

    Args:
        value: Three finite numbers, m.
        name: Argument named in the error message.

    Returns:
        A new float64 array of shape (3,).

    Raises:
        InvalidPoseError: If the value is not three finite numbers.
    """

    def error() -> InvalidPoseError:
        return InvalidPoseError(f"{name} must be 3 finite numbers (m), got {value!r}")

    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise error() from None
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise error()
    return array


def _pose_quaternion(value: object, name: str) -> np.ndarray:
    """Validate and normalise a wxyz quaternion.

    Args:
        value: Four finite numbers, not all (close to) zero.
        name: Argument named in the error message.

    Returns:
        A new unit quaternion array, shape (4,), wxyz.

    Raises:
        InvalidPoseError: If the value is not four finite numbers or has (near) zero norm.
    """

    def error() -> InvalidPoseError:
        return InvalidPoseError(
            f"{name} must be a non-zero wxyz quaternion of 4 finite numbers, got {value!r}"
        )

    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise error() from None
    if array.shape != (4,) or not np.all(np.isfinite(array)):
        raise error()
    norm = float(np.linalg.norm(array))
    if norm < 1e-9:
        raise error()
    unit = array / norm
    return unit


def _check_time(t: float) -> float:
    """Validate a query time ``t`` (s since start) and return it as float."""
    if type(t) is float and 0.0 <= t < math.inf:  # the 500 Hz path: one cheap test
        return t
    if not _is_number(t) or not math.isfinite(float(t)) or float(t) < 0.0:
        raise InvalidPoseError(f"t must be a finite time ≥ 0 s, got {t!r}")
    return float(t)


def _check_times(times: Sequence[float] | np.ndarray) -> np.ndarray:
    """Validate query times (s since start) as `_check_time` does; return them as an array."""
    if isinstance(times, np.ndarray) and times.dtype == np.float64:
        t = times  # the session's blocks: one test over the array
        if bool(np.all(t >= 0.0) & np.all(t < math.inf)):
            return t.copy()
        return np.array([_check_time(time) for time in t.tolist()], dtype=float)
    t = np.array(times, dtype=float)
    if set(map(type, times)) <= {float} and bool(np.all(t >= 0.0) & np.all(t < math.inf)):
        return t
    return np.array([_check_time(time) for time in times], dtype=float)


# --------------------------------------------------------------------------------------------
# Public value types
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HandlePose:
    """Pose of the operator's handle.

    Attributes:
        position: (3,) position in m, world frame.
        wxyz: (4,) unit quaternion, world frame. Its sign is continuous along a path, not
            canonicalised: compare rotations, not components.
    """

    position: np.ndarray
    wxyz: np.ndarray

    def __post_init__(self) -> None:
        """Store float copies; raise InvalidPoseError on malformed input."""
        object.__setattr__(self, "position", _pose_position(self.position, "HandlePose.position"))
        object.__setattr__(self, "wxyz", _pose_quaternion(self.wxyz, "HandlePose.wxyz"))

    @classmethod
    def _trusted(cls, position: np.ndarray, wxyz: np.ndarray) -> HandlePose:
        """A pose from values this module computed itself: skips validation (500 Hz path)."""
        pose = object.__new__(cls)
        object.__setattr__(pose, "position", position)
        object.__setattr__(pose, "wxyz", wxyz)
        return pose


@dataclass(frozen=True)
class Waypoint:
    """One target of a :class:`WaypointOperator`.

    Attributes:
        offset: (3,) m, world frame, relative to the operator's start position.
        position: (3,) m, absolute world position. At most one of ``offset``/``position``;
            neither keeps the previous position.
        rotvec: (3,) rad, rotation relative to the start orientation expressed in the start
            probe frame, ``R = R_start @ Rot.from_rotvec(rotvec)``. None keeps the previous
            orientation.
        pause: Dwell time at this waypoint after reaching it, s (≥ 0).

    Raises:
        ExerciseError: On non-finite values, wrong lengths, a negative pause, or when both
            ``offset`` and ``position`` are given.
    """

    offset: np.ndarray | None = None
    position: np.ndarray | None = None
    rotvec: np.ndarray | None = None
    pause: float = 0.0

    def __post_init__(self) -> None:
        """Validate and store float copies (the caller's arrays are not aliased)."""
        if self.offset is not None and self.position is not None:
            raise ExerciseError(
                "Waypoint takes at most one of offset and position, got both "
                f"(offset={self.offset!r}, position={self.position!r})"
            )
        for key in ("offset", "position", "rotvec"):
            value = getattr(self, key)
            if value is not None:
                object.__setattr__(self, key, _vector3(value, f"Waypoint.{key}"))
        object.__setattr__(self, "pause", _float(self.pause, "Waypoint.pause", minimum=0.0))


@dataclass(frozen=True)
class Push:
    """A sideways push of the handle.

    The hand is displaced by ``offset`` with a raised-cosine ramp in over the first 20 % of
    ``duration``, a plateau, and a raised-cosine ramp out over the last 20 %.

    Attributes:
        start: Time the push begins, s (≥ 0).
        duration: Total push duration, s (> 0).
        offset: (3,) displacement at the plateau, m, world frame.

    Raises:
        ExerciseError: On non-finite or out-of-range values.
    """

    start: float
    duration: float
    offset: np.ndarray

    def __post_init__(self) -> None:
        """Validate and store float copies (the caller's arrays are not aliased)."""
        object.__setattr__(self, "start", _float(self.start, "Push.start", minimum=0.0))
        object.__setattr__(
            self, "duration", _float(self.duration, "Push.duration", minimum=0.0, strict=True)
        )
        object.__setattr__(self, "offset", _vector3(self.offset, "Push.offset"))

    @property
    def end(self) -> float:
        """Time the push is over, s."""
        return self.start + self.duration

    @functools.cached_property
    def offset_xyz(self) -> tuple[float, float, float]:
        """``offset`` as three Python floats, m (for the scalar path)."""
        x, y, z = self.offset.tolist()
        return (x, y, z)

    def weight(self, t: float) -> float:
        """Fraction of ``offset`` applied at time ``t`` (s), in [0, 1]."""
        u = (t - self.start) / self.duration
        if u <= 0.0 or u >= 1.0:
            return 0.0
        ramp = PUSH_RAMP_FRACTION
        if u < ramp:
            return 0.5 * (1.0 - math.cos(math.pi * u / ramp))
        if u > 1.0 - ramp:
            return 0.5 * (1.0 - math.cos(math.pi * (1.0 - u) / ramp))
        return 1.0


class Tremor:
    """Physiological tremor: a sum of sinusoids per translational axis.

    Each of the three world axes is the sum of :data:`TREMOR_COMPONENTS` sinusoids with
    frequencies drawn uniformly in ``band`` (stratified: one per equal sub-band) and uniformly
    random phases; the axes are independent. The common component
    amplitude is scaled so that the long-time RMS of every axis equals ``amplitude`` exactly
    (components at exactly equal frequencies are combined before scaling, so a zero-width
    band works too). Over a finite window the RMS fluctuates around ``amplitude``.

    Args:
        amplitude: RMS displacement per axis, m (≥ 0). 0 gives exactly no tremor.
        band: (low, high) frequency band, Hz, with 0 < low ≤ high.
        seed: Seed of the numpy Generator drawing frequencies and phases.

    Raises:
        ExerciseError: On invalid amplitude or band.
    """

    def __init__(self, *, amplitude: float, band: tuple[float, float], seed: int) -> None:
        self.amplitude = _float(amplitude, "tremor_amplitude", minimum=0.0)
        self.band = _band(band, "tremor_hz")
        rng = np.random.default_rng(_seed(seed))
        low, high = self.band
        shape = (3, TREMOR_COMPONENTS)
        #: (3, K) component frequencies, Hz.
        # Component k is drawn uniformly in the k-th of K equal sub-bands (stratified): the
        # pooled frequencies stay uniform over the band while near-coincident frequencies,
        # whose slow beats would make the RMS wander over tens of seconds, become rare.
        strata = np.arange(TREMOR_COMPONENTS) + rng.uniform(0.0, 1.0, size=shape)
        self.frequencies = low + (high - low) * strata / TREMOR_COMPONENTS
        #: (3, K) component phases, rad.
        self.phases = rng.uniform(0.0, 2.0 * math.pi, size=shape)
        #: (3,) per-axis component amplitude, m.
        self.component_amplitudes = np.zeros(3)
        if self.amplitude > 0.0:
            for axis in range(3):
                mean_square = _asymptotic_mean_square(self.frequencies[axis], self.phases[axis])
                self.component_amplitudes[axis] = self.amplitude / math.sqrt(mean_square)
        self._omega = 2.0 * math.pi * self.frequencies
        # The scalar path's constants as Python floats: per axis its amplitude and its
        # components' (angular frequency [rad/s], phase [rad]).
        self._axes = tuple(
            (float(amplitude), tuple(zip(omega, phase, strict=True)))
            for amplitude, omega, phase in zip(
                self.component_amplitudes.tolist(),
                self._omega.tolist(),
                self.phases.tolist(),
                strict=True,
            )
        )

    def at(self, t: float) -> tuple[float, float, float]:
        """Tremor displacement at one time ``t`` (s), m, world frame, as three floats.

        The 500 Hz path: the same operations as the array path, in the same order, on Python
        floats (each numpy call on a 3×3 array costs more than its arithmetic).
        """
        if self.amplitude == 0.0:
            return (0.0, 0.0, 0.0)
        sin = math.sin
        displacement = []
        for amplitude, components in self._axes:
            total = 0.0  # Σ sin(ω_k t + φ_k), left to right as numpy's sum over the components
            for omega, phase in components:
                total += sin(omega * t + phase)
            displacement.append(amplitude * total)
        x, y, z = displacement
        return (x, y, z)

    def __call__(self, t: float | np.ndarray) -> np.ndarray:
        """Tremor displacement, m, world frame.

        Args:
            t: Time (s), scalar or array of shape (N,).

        Returns:
            (3,) for scalar ``t``, (N, 3) for an array.
        """
        if type(t) is float:
            return np.array(self.at(t))
        times = np.asarray(t, dtype=float)
        if self.amplitude == 0.0:
            return np.zeros((*times.shape, 3))
        angles = times[..., None, None] * self._omega + self.phases  # (..., 3, K)
        return np.sin(angles).sum(axis=-1) * self.component_amplitudes


def _asymptotic_mean_square(frequencies: np.ndarray, phases: np.ndarray) -> float:
    """Long-time mean square of ``Σ sin(2π f_k t + φ_k)`` (unit amplitudes).

    Components at exactly equal frequencies add as phasors; distinct ones contribute 1/2 each.
    """
    total = 0.0
    for frequency in np.unique(frequencies):
        phasor = np.exp(1j * phases[frequencies == frequency]).sum()
        total += 0.5 * abs(phasor) ** 2
    # Equal frequencies with cancelling phases are measure-zero; guard against division by 0.
    return max(total, 1e-12)


def _band(value: object, name: str) -> tuple[float, float]:
    """Validate a (low, high) frequency band in Hz with 0 < low ≤ high."""

    def error() -> ExerciseError:
        return ExerciseError(
            f"{name} must be [low, high] finite numbers in Hz with 0 < low ≤ high, got {value!r}"
        )

    if isinstance(value, str | bytes | Mapping):
        raise error()
    try:
        items = list(value)  # type: ignore[call-overload]
    except TypeError:
        raise error() from None
    if len(items) != 2 or not all(_is_number(item) for item in items):
        raise error()
    low, high = float(items[0]), float(items[1])
    if not (math.isfinite(low) and math.isfinite(high) and 0.0 < low <= high):
        raise error()
    return low, high


def _seed(value: object) -> int:
    """Validate a non-negative integer seed."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer) or value < 0:
        raise ExerciseError(f"seed must be a non-negative integer, got {value!r}")
    return int(value)


# --------------------------------------------------------------------------------------------
# Operators
# --------------------------------------------------------------------------------------------


class Operator(abc.ABC):
    """A scripted hand: handle pose as a pure function of time."""

    #: Whether `poses` over many times costs less than `handle_pose` time by time (a session
    #: then asks for its poses a block of cycles ahead).
    poses_in_blocks = False

    @abc.abstractmethod
    def handle_pose(self, t: float) -> HandlePose:
        """Handle pose at time ``t``.

        Args:
            t: Time since the start of the run, s (finite, ≥ 0).

        Returns:
            The handle pose (world frame). Deterministic for a given seed.

        Raises:
            InvalidPoseError: If ``t`` is not a finite number ≥ 0.
        """

    @property
    @abc.abstractmethod
    def duration(self) -> float:
        """Time the script needs to finish, s."""

    def poses(self, times: Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Handle poses at many times [s]: (N, 3) positions [m] and (N, 4) wxyz, world frame.

        Row k is ``handle_pose(times[k])`` to the bit. This default asks `handle_pose` time by
        time; operators whose pose is cheaper over an array of times override it.
        """
        positions = np.empty((len(times), 3))
        wxyz = np.empty((len(times), 4))
        for k, t in enumerate(times.tolist() if isinstance(times, np.ndarray) else times):
            pose = self.handle_pose(t)
            positions[k] = pose.position
            wxyz[k] = pose.wxyz
        return positions, wxyz


class _Perturbed(Operator):
    """Shared tremor + push machinery on top of a nominal pose."""

    poses_in_blocks = True

    def __init__(
        self,
        *,
        tremor_amplitude: float,
        tremor_hz: tuple[float, float],
        pushes: Sequence[Push],
        seed: int,
    ) -> None:
        self.tremor = Tremor(amplitude=tremor_amplitude, band=tremor_hz, seed=seed)
        checked: list[Push] = []
        for index, push in enumerate(pushes):
            if not isinstance(push, Push):
                raise ExerciseError(f"pushes[{index}] must be a Push, got {push!r}")
            # Own copy, so later edits of the caller's push cannot change the script.
            checked.append(Push(start=push.start, duration=push.duration, offset=push.offset))
        self.pushes: tuple[Push, ...] = tuple(checked)

    def _check_pushes_fit(self, duration: float) -> None:
        """Reject pushes that would end after the script is over (they would never run)."""
        for index, push in enumerate(self.pushes):
            if push.end > duration + 1e-9:
                raise ExerciseError(
                    f"pushes[{index}] ends at {push.end:g} s, after the operator's duration "
                    f"{duration:g} s"
                )

    @abc.abstractmethod
    def _nominal(self, t: float) -> tuple[tuple[float, float, float], np.ndarray]:
        """Nominal position at a checked time ``t`` (s), m as three floats, and a new wxyz."""

    def nominal_pose(self, t: float) -> HandlePose:
        """Handle pose at ``t`` (s) without tremor or pushes.

        Raises:
            InvalidPoseError: If ``t`` is not a finite number ≥ 0.
        """
        position, wxyz = self._nominal(_check_time(t))
        return HandlePose._trusted(np.array(position), wxyz)

    def _displacement(self, t: float) -> tuple[float, float, float]:
        """Tremor plus push displacement at a checked time ``t`` (s), m, as three floats."""
        x, y, z = self.tremor.at(t)
        for push in self.pushes:
            weight = push.weight(t)
            if weight != 0.0:
                ox, oy, oz = push.offset_xyz
                x, y, z = x + weight * ox, y + weight * oy, z + weight * oz
        return x, y, z

    def perturbation(self, t: float) -> np.ndarray:
        """Tremor plus push displacement at ``t`` (s), (3,) m, world frame."""
        return np.array(self._displacement(_check_time(t)))

    @abc.abstractmethod
    def _path(self) -> operator_kernels.Path:
        """The nominal path as `operator_kernels.perturbed_poses` takes it (new arrays)."""

    @functools.cached_property
    def _kernel_inputs(self) -> tuple[operator_kernels.Path, operator_kernels.Perturbation]:
        """The block kernel's path and perturbation (tremor and pushes), made once."""
        tremor = self.tremor
        pushes = self.pushes
        perturbation = operator_kernels.Perturbation(
            tremor_on=bool(tremor.amplitude != 0.0),
            tremor_amplitudes=np.array(tremor.component_amplitudes, dtype=float),
            tremor_omega=np.array(tremor._omega, dtype=float),
            tremor_phases=np.array(tremor.phases, dtype=float),
            push_starts=np.array([push.start for push in pushes], dtype=float),
            push_durations=np.array([push.duration for push in pushes], dtype=float),
            push_offsets=np.array([push.offset_xyz for push in pushes], dtype=float).reshape(-1, 3),
            ramp=float(PUSH_RAMP_FRACTION),
        )
        return self._path(), perturbation

    @functools.cached_property
    def _turns_in_python(self) -> bool:
        """Whether the path turns and the kernel's turns are not MuJoCo's here: then `poses`
        asks `handle_pose` time by time."""
        return not operator_kernels.TURNS_AS_MUJOCO and bool(self._kernel_inputs[0].rotates.any())

    def poses(self, times: Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Handle poses at many times [s]: (N, 3) positions [m] and (N, 4) wxyz, world frame.

        One compiled call for the block (`operator_kernels.perturbed_poses`). Row k is
        ``handle_pose(times[k])`` to the bit: the same IEEE operations in the same order
        (tests/test_operator_kernels.py checks).

        Raises:
            InvalidPoseError: If a time is not a finite number ≥ 0.
        """
        if (
            isinstance(times, np.ndarray)
            and times.dtype == np.float64
            and times.ndim == 1
            and times.flags.c_contiguous
        ):
            t = times  # the session's blocks: checked by the kernel
        else:
            t = _check_times(times)
        if self._turns_in_python:
            return super().poses(t)
        positions, wxyz = np.empty((len(t), 3)), np.empty((len(t), 4))
        if not operator_kernels.poses(t, *self._kernel_inputs, positions, wxyz):
            _check_times(t)  # raises InvalidPoseError naming the bad time
        return positions, wxyz

    def handle_pose(self, t: float) -> HandlePose:
        """Nominal pose plus tremor and pushes (translation only) at ``t`` (s).

        Args:
            t: Time since the start of the run, s (finite, ≥ 0).

        Returns:
            The handle pose (world frame).

        Raises:
            InvalidPoseError: If ``t`` is not a finite number ≥ 0.
        """
        # Python floats for the 3-vectors: one array at the end instead of a numpy call per sum.
        t = _check_time(t)
        (x, y, z), wxyz = self._nominal(t)
        dx, dy, dz = self._displacement(t)
        return HandlePose._trusted(np.array((x + dx, y + dy, z + dz)), wxyz)


class StaticOperator(_Perturbed):
    """Holds one pose; optional tremor and pushes. The "free" baseline.

    Args:
        position: (3,) held position, m, world frame.
        wxyz: (4,) held orientation, quaternion (normalised here).
        duration: Script duration, s (≥ 0).
        tremor_amplitude: Per-axis tremor RMS, m (≥ 0).
        tremor_hz: Tremor band (low, high), Hz.
        pushes: Pushes to apply; each must end by ``duration``.
        seed: Seed of the tremor's random draws.

    Raises:
        InvalidPoseError: On a malformed pose.
        ExerciseError: On invalid parameters.
    """

    def __init__(
        self,
        *,
        position: Sequence[float] | np.ndarray,
        wxyz: Sequence[float] | np.ndarray,
        duration: float = 1.0,
        tremor_amplitude: float = 0.0,
        tremor_hz: tuple[float, float] = (8.0, 12.0),
        pushes: Sequence[Push] = (),
        seed: int = 0,
    ) -> None:
        super().__init__(
            tremor_amplitude=tremor_amplitude, tremor_hz=tremor_hz, pushes=pushes, seed=seed
        )
        self._pose = HandlePose(
            position=_pose_position(position, "position"), wxyz=_pose_quaternion(wxyz, "wxyz")
        )
        self._duration = _float(duration, "duration", minimum=0.0)
        self._check_pushes_fit(self._duration)
        # The held pose as `HandlePose` hands it out (the quaternion normalised once more).
        held = HandlePose(position=self._pose.position, wxyz=self._pose.wxyz)
        x, y, z = held.position.tolist()
        self._held_xyz = (x, y, z)
        self._held_wxyz = held.wxyz

    @property
    def duration(self) -> float:
        """Script duration, s."""
        return self._duration

    def _nominal(self, t: float) -> tuple[tuple[float, float, float], np.ndarray]:
        """The held pose (for any valid ``t``, s), a fresh quaternion."""
        return self._held_xyz, self._held_wxyz.copy()

    def _path(self) -> operator_kernels.Path:
        """The held pose, no segments."""
        return _kernel_path(np.array(self._held_xyz), self._held_wxyz, ())


@dataclass(frozen=True)
class _Segment:
    """Constant-velocity move from one waypoint pose to the next."""

    t_start: float  # s
    length: float  # s, travel time (0 for a pure pause)
    p0: np.ndarray  # (3,) m
    p1: np.ndarray  # (3,) m
    q0: np.ndarray  # (4,) wxyz
    q1: np.ndarray  # (4,) wxyz, sign-aligned with q0
    rotvec: np.ndarray  # (3,) rad, q1 = q0 ⊗ exp(rotvec), expressed in the q0 frame

    @functools.cached_property
    def rotates(self) -> bool:
        """Whether the segment turns at all (rotvec ≠ 0)."""
        return bool(np.any(self.rotvec))

    @functools.cached_property
    def xyz0(self) -> tuple[float, float, float]:
        """``p0`` as three Python floats, m."""
        x, y, z = self.p0.tolist()
        return (x, y, z)

    @functools.cached_property
    def xyz1(self) -> tuple[float, float, float]:
        """``p1`` as three Python floats, m."""
        x, y, z = self.p1.tolist()
        return (x, y, z)


def _kernel_path(
    start_position: np.ndarray, start_wxyz: np.ndarray, segments: Sequence[_Segment]
) -> operator_kernels.Path:
    """The nominal path for the block kernel: the start pose and the segments as arrays."""

    def rows(key: str, width: int) -> np.ndarray:
        values = [getattr(segment, key) for segment in segments]
        return np.array(values, dtype=float).reshape(len(segments), width)

    return operator_kernels.Path(
        start_position=np.array(start_position, dtype=float),
        start_wxyz=np.array(start_wxyz, dtype=float),
        starts=np.array([segment.t_start for segment in segments], dtype=float),
        lengths=np.array([segment.length for segment in segments], dtype=float),
        p0=rows("p0", 3),
        p1=rows("p1", 3),
        q0=rows("q0", 4),
        q1=rows("q1", 4),
        rotvecs=rows("rotvec", 3),
        rotates=np.array([segment.rotates for segment in segments], dtype=np.bool_),
    )


class WaypointOperator(_Perturbed):
    """Moves through waypoints with constant-velocity segments, then holds.

    Each segment runs from the previous pose (the start pose for the first) to the next
    waypoint: a straight line at exactly ``speed`` and a geodesic slerp at no more than
    ``angular_speed``; its duration is the larger of the two times, so position and
    orientation arrive together (the faster one is slowed down). The profile is constant
    velocity (velocity steps at the waypoints — the controller's bounded spring smooths them).
    After arriving the hand dwells ``pause`` s; after the last waypoint it holds ``hold`` s.
    After :attr:`duration` it stays at the final pose. Tremor and pushes are added to the
    position for all ``t``.

    Args:
        start_position: (3,) pose at t = 0, m, world frame.
        start_wxyz: (4,) orientation at t = 0, quaternion (normalised here).
        waypoints: Targets, visited in order (may be empty: the hand just holds).
        speed: Translational speed, m/s (> 0).
        angular_speed: Maximum angular speed, rad/s (> 0).
        hold: Hold after the last waypoint, s (≥ 0).
        tremor_amplitude: Per-axis tremor RMS, m (≥ 0).
        tremor_hz: Tremor band (low, high), Hz.
        pushes: Pushes to apply; each must end by :attr:`duration`.
        seed: Seed of the tremor's random draws.

    Raises:
        InvalidPoseError: On a malformed start pose.
        ExerciseError: On invalid parameters.
    """

    def __init__(
        self,
        *,
        start_position: Sequence[float] | np.ndarray,
        start_wxyz: Sequence[float] | np.ndarray,
        waypoints: Sequence[Waypoint],
        speed: float,
        angular_speed: float = 0.5,
        hold: float = 0.5,
        tremor_amplitude: float = 0.0,
        tremor_hz: tuple[float, float] = (8.0, 12.0),
        pushes: Sequence[Push] = (),
        seed: int = 0,
    ) -> None:
        super().__init__(
            tremor_amplitude=tremor_amplitude, tremor_hz=tremor_hz, pushes=pushes, seed=seed
        )
        self._start = HandlePose(
            position=_pose_position(start_position, "start_position"),
            wxyz=_pose_quaternion(start_wxyz, "start_wxyz"),
        )
        self.speed = _float(speed, "speed", minimum=0.0, strict=True)
        self.angular_speed = _float(angular_speed, "angular_speed", minimum=0.0, strict=True)
        self.hold = _float(hold, "hold", minimum=0.0)
        if isinstance(waypoints, str | bytes) or not isinstance(waypoints, Sequence):
            raise ExerciseError(f"waypoints must be a sequence of Waypoint, got {waypoints!r}")
        for index, waypoint in enumerate(waypoints):
            if not isinstance(waypoint, Waypoint):
                raise ExerciseError(f"waypoints[{index}] must be a Waypoint, got {waypoint!r}")
        self.waypoints: tuple[Waypoint, ...] = tuple(waypoints)

        segments: list[_Segment] = []
        arrivals: list[float] = []
        targets: list[HandlePose] = []
        t = 0.0
        p_prev = self._start.position
        q_prev = self._start.wxyz
        for waypoint in self.waypoints:
            if waypoint.position is not None:
                p_next = waypoint.position.copy()
            elif waypoint.offset is not None:
                p_next = self._start.position + waypoint.offset
            else:
                p_next = p_prev
            if waypoint.rotvec is not None:
                q_next = quat_mul(self._start.wxyz, quat_from_rotvec(waypoint.rotvec))
                q_next = q_next / np.linalg.norm(q_next)
            else:
                q_next = q_prev
            if float(np.dot(q_next, q_prev)) < 0.0:
                q_next = -q_next  # shortest path, and a sign-continuous quaternion
            rotvec = rotvec_from_quat(quat_mul(quat_conj(q_prev), q_next))
            length = max(
                float(np.linalg.norm(p_next - p_prev)) / self.speed,
                float(np.linalg.norm(rotvec)) / self.angular_speed,
            )
            segments.append(_Segment(t, length, p_prev, p_next, q_prev, q_next, rotvec))
            t += length
            arrivals.append(t)
            targets.append(HandlePose(position=p_next, wxyz=q_next))
            t += waypoint.pause
            p_prev, q_prev = p_next, q_next
        self._segments = tuple(segments)
        self._starts = [segment.t_start for segment in segments]
        self._final = HandlePose(position=p_prev, wxyz=q_prev)
        self._duration = t + self.hold
        #: Time each waypoint is reached, s.
        self.arrival_times: tuple[float, ...] = tuple(arrivals)
        #: Nominal pose of each waypoint (world frame).
        self.targets: tuple[HandlePose, ...] = tuple(targets)
        self._check_pushes_fit(self._duration)

    @property
    def start(self) -> HandlePose:
        """Pose at t = 0 (a copy)."""
        return HandlePose(position=self._start.position, wxyz=self._start.wxyz)

    @property
    def duration(self) -> float:
        """Time until the last waypoint is reached plus its pause and the final hold, s."""
        return self._duration

    def _nominal(self, t: float) -> tuple[tuple[float, float, float], np.ndarray]:
        """Scripted position (m, three floats) and a new wxyz at a checked time ``t`` (s)."""
        index = bisect.bisect_right(self._starts, t) - 1
        if index < 0:
            x, y, z = self._start.position.tolist()
            return (x, y, z), self._start.wxyz.copy()
        segment = self._segments[index]
        elapsed = t - segment.t_start
        if elapsed >= segment.length:
            return segment.xyz1, segment.q1.copy()
        s = elapsed / segment.length
        r = 1.0 - s  # (1 − s)·p0 + s·p1, per coordinate
        (x0, y0, z0), (x1, y1, z1) = segment.xyz0, segment.xyz1
        position = (r * x0 + s * x1, r * y0 + s * y1, r * z0 + s * z1)
        if segment.rotates:
            wxyz = quat_mul(segment.q0, quat_from_rotvec(s * segment.rotvec))
        else:  # a pure translation: q0 ⊗ exp(0) is q0
            wxyz = segment.q0.copy()
        return position, wxyz

    def _path(self) -> operator_kernels.Path:
        """The start pose and the segments."""
        return _kernel_path(self._start.position, self._start.wxyz, self._segments)


# --------------------------------------------------------------------------------------------
# Freehand: a scripted sweep as an unguided hand would make it
# --------------------------------------------------------------------------------------------

# Amplitudes of the freehand hand (RMS per axis, the stationary value of each seeded process).
#
# Tremor. Growdon et al. 2000 (Electromyogr Clin Neurophysiol 40(5):295–303): physiological
# finger tremor ≈ 30 µm mean at rest, about doubled with the hand extended, 4–5× with the arm
# extended. A sonographer holds the probe with the hand out and the forearm usually resting on
# the patient or the couch: "hand extended", 2 × 30 µm = 60 µm. Check against the 2024 probe-
# motion study ("Probe motion during mid-trimester fetal anomaly scan in the clinical setting":
# mean probe acceleration 170 mm/s² for consultants, 329 mm/s² for fellows): 60 µm at 9 Hz is an
# acceleration of 60 µm · (2π · 9 Hz)² ≈ 190 mm/s² RMS per axis, the consultants' order.
#: Freehand tremor RMS per translational axis [m] (Growdon et al. 2000, hand extended).
FREEHAND_TREMOR = 60e-6
#: Freehand tremor band [Hz]: physiological hand tremor peaks at 6–12 Hz (Lakie et al. 2015,
#: J Physiol 593(19):4411).
FREEHAND_TREMOR_HZ = (6.0, 12.0)
# Drift and wander: ASSUMPTIONS, no measured source found. A hand that keeps a 60 mm line by eye
# corrects it at about 1 Hz and lower (slower than tremor, the speed of visual feedback), so the
# error it leaves is a slow wander of about a millimetre: the size of what a freehand 3-D system
# itself resolves (context only, not a measurement of drift: Treece et al. 2003, Ultrasound Med
# Biol, "High-definition freehand 3-D ultrasound", reconstruction accuracy ≈ 0.5 mm) and of a
# skin marking the line is drawn with. Axial drift is taken smaller: the probe rides on the gel
# and skin, which push back.
#: Freehand drift RMS off the line, along the probe's elevation axis [m] (assumption).
FREEHAND_DRIFT_ELEVATION = 1.0e-3
#: Freehand drift RMS along the probe's beam (axial) axis [m] (assumption).
FREEHAND_DRIFT_AXIAL = 0.5e-3
#: Freehand drift band [Hz] (assumption: slower than the ≈ 1 Hz visual corrections).
FREEHAND_DRIFT_HZ = (0.05, 0.5)
# Rotational wander: ASSUMPTION, 1° RMS about each probe axis. A sonographer's deliberate angle
# changes are several degrees; an unintended 1° while sweeping is below what the eye notices on
# the probe (and what the image shows at once), and a few degrees would be seen and corrected.
#: Freehand rotational wander RMS about each probe axis [rad] (assumption: 1°).
FREEHAND_WANDER = math.radians(1.0)
#: Freehand rotational wander band [Hz] (assumption, as the drift).
FREEHAND_WANDER_HZ = (0.05, 0.5)
#: Time over which drift and wander grow in from zero [s]: the hand starts on the line.
FREEHAND_ONSET = 1.0


class FreehandOperator(Operator):
    """A waypoint script swept by an unguided hand: tremor, drift and rotational wander.

    The nominal path is ``script.nominal_pose(t)`` (the scripted sweep without its tremor or
    pushes: a freehand sweep has no fixtures to take pushes, so the hand's own errors replace
    them). On top of it, three seeded, independent processes (each a :class:`Tremor`: sums of
    sinusoids with an exact long-time RMS):

    * tremor: world-frame translation, ``tremor_amplitude`` RMS per axis in ``tremor_hz``;
    * drift: translation along the start probe frame's elevation (y) and axial (z) axes,
      perpendicular to a sweep along the array (x), ``drift_elevation`` and ``drift_axial``
      RMS in ``drift_hz``;
    * wander: a rotation vector in the probe frame, ``wander`` RMS per axis [rad] in
      ``wander_hz``, applied on the right of the nominal orientation (``q = q_nominal ⊗
      exp(r)``).

    Drift and wander are multiplied by a raised-cosine onset over :data:`FREEHAND_ONSET` s, so
    the hand starts on the line, and are stationary after it. The robot's handle spring
    low-passes the hand (gain 20 1/s: ≈ 3 Hz), so the tip trembles less than the hand.

    Args:
        script: The scripted sweep (its nominal path and duration are used).
        tremor_amplitude: Tremor RMS per world axis [m] (≥ 0).
        tremor_hz: Tremor band (low, high) [Hz].
        drift_elevation: Drift RMS along probe y [m] (≥ 0).
        drift_axial: Drift RMS along probe z [m] (≥ 0).
        drift_hz: Drift band [Hz].
        wander: Rotational wander RMS per probe axis [rad] (≥ 0).
        wander_hz: Wander band [Hz].
        seed: Seed of all three processes (non-negative integer).

    Raises:
        ExerciseError: On a negative or non-finite amplitude, a bad band or seed, or a script
            that is not a WaypointOperator.
    """

    def __init__(
        self,
        script: WaypointOperator,
        *,
        tremor_amplitude: float = FREEHAND_TREMOR,
        tremor_hz: tuple[float, float] = FREEHAND_TREMOR_HZ,
        drift_elevation: float = FREEHAND_DRIFT_ELEVATION,
        drift_axial: float = FREEHAND_DRIFT_AXIAL,
        drift_hz: tuple[float, float] = FREEHAND_DRIFT_HZ,
        wander: float = FREEHAND_WANDER,
        wander_hz: tuple[float, float] = FREEHAND_WANDER_HZ,
        seed: int = 0,
    ) -> None:
        if not isinstance(script, WaypointOperator):
            raise ExerciseError(f"freehand script must be a WaypointOperator, got {script!r}")
        self.script = script
        seed = _seed(seed)
        # Three independent streams from one seed (SeedSequence: no accidental overlap).
        streams = np.random.SeedSequence(seed).generate_state(3)
        self.tremor = Tremor(amplitude=tremor_amplitude, band=tremor_hz, seed=int(streams[0]))
        self.drift_elevation = _float(drift_elevation, "drift_elevation", minimum=0.0)
        self.drift_axial = _float(drift_axial, "drift_axial", minimum=0.0)
        # Unit-RMS processes, scaled per axis below (only their y and z are used for drift).
        self._drift = Tremor(amplitude=1.0, band=_band(drift_hz, "drift_hz"), seed=int(streams[1]))
        self.wander = _float(wander, "wander", minimum=0.0)
        self._wander = Tremor(
            amplitude=1.0, band=_band(wander_hz, "wander_hz"), seed=int(streams[2])
        )
        self._drift_scale = np.array([0.0, self.drift_elevation, self.drift_axial])
        R = _matrix(script.start.wxyz)
        self._R_world_start = R  # drift axes: the probe's start frame, the line's frame

    @property
    def duration(self) -> float:
        """The script's duration [s]."""
        return self.script.duration

    @staticmethod
    def _onset(t: float | np.ndarray) -> np.ndarray:
        u = np.clip(np.asarray(t, dtype=float) / FREEHAND_ONSET, 0.0, 1.0)
        return 0.5 * (1.0 - np.cos(np.pi * u))

    def drift(self, t: float | np.ndarray) -> np.ndarray:
        """Drift displacement [m], world frame: (3,) for scalar ``t`` [s], (N, 3) for arrays."""
        local = self._drift(t) * self._drift_scale * self._onset(t)[..., None]
        return np.asarray(local @ self._R_world_start.T)

    def wander_rotvec(self, t: float | np.ndarray) -> np.ndarray:
        """Wander rotation vector [rad], probe frame: (3,) or (N, 3)."""
        return np.asarray(self._wander(t) * self.wander * self._onset(t)[..., None])

    def handle_pose(self, t: float) -> HandlePose:
        """Scripted nominal pose plus tremor, drift (translation) and wander (rotation).

        Raises:
            InvalidPoseError: If ``t`` is not a finite number ≥ 0.
        """
        t = _check_time(t)
        nominal = self.script.nominal_pose(t)
        position = nominal.position + self.tremor(t) + self.drift(t)
        wxyz = quat_mul(nominal.wxyz, quat_from_rotvec(self.wander_rotvec(t)))
        return HandlePose._trusted(position, wxyz / np.linalg.norm(wxyz))


def _matrix(wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit wxyz quaternion."""
    w, x, y, z = (float(v) for v in wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


_FREEHAND_KEYS = frozenset(
    {
        "tremor_amplitude",
        "tremor_hz",
        "drift_elevation",
        "drift_axial",
        "drift_hz",
        "wander",
        "wander_hz",
    }
)


def freehand_operator(
    spec: Mapping[str, object],
    *,
    start_position: Sequence[float] | np.ndarray,
    start_wxyz: Sequence[float] | np.ndarray,
    seed: int,
    **amplitudes: object,
) -> FreehandOperator:
    """The freehand version of an exercise's scripted ``waypoints`` operator.

    The script's ``speed``, ``angular_speed``, ``hold`` and ``waypoints`` are kept; its
    ``tremor_*`` and ``pushes`` are dropped (the freehand hand has its own tremor, and no
    fixtures take pushes). ``amplitudes`` override the freehand defaults (keys as
    :class:`FreehandOperator`'s: ``tremor_amplitude``, ``drift_elevation``, ``drift_axial``,
    ``wander`` and the ``*_hz`` bands).

    Args:
        spec: The exercise's ``[operator]`` table (``type = "waypoints"`` or ``"freehand"``).
        start_position: (3,) start position [m], world frame.
        start_wxyz: (4,) start orientation, wxyz.
        seed: Seed of the freehand processes.

    Raises:
        ExerciseError: If the table is not a waypoint script, or on a bad amplitude (the
            message names the key and value).
        UnknownNameError: On an unknown amplitude key.
    """
    if not isinstance(spec, Mapping):
        raise ExerciseError(f"operator must be a table, got {spec!r}")
    kind = spec.get("type")
    if kind not in ("waypoints", "freehand"):
        raise ExerciseError(
            f"a freehand hand needs a 'waypoints' script to follow, got operator.type {kind!r}"
        )
    for key in amplitudes:
        if key not in _FREEHAND_KEYS:
            raise UnknownNameError(
                f"unknown freehand parameter {key!r}; valid: {', '.join(sorted(_FREEHAND_KEYS))}"
            )
    table: dict[str, object] = {
        key: value for key, value in spec.items() if key not in ("tremor_amplitude", "tremor_hz")
    }
    table.pop("pushes", None)
    if kind == "freehand":  # its own amplitudes stay, the call's override them
        amplitudes = {**{k: v for k, v in spec.items() if k in _FREEHAND_KEYS}, **amplitudes}
        for key in _FREEHAND_KEYS:
            table.pop(key, None)
    table["type"] = "freehand"
    table.update(amplitudes)
    operator = make_operator(table, start_position=start_position, start_wxyz=start_wxyz, seed=seed)
    assert isinstance(operator, FreehandOperator)
    return operator


# --------------------------------------------------------------------------------------------
# Factory
# --------------------------------------------------------------------------------------------

_COMMON_KEYS = frozenset({"type", "tremor_amplitude", "tremor_hz", "pushes"})
_KEYS = {
    "waypoints": _COMMON_KEYS | {"speed", "angular_speed", "hold", "waypoints"},
    "static": _COMMON_KEYS | {"duration"},
    "freehand": (_COMMON_KEYS - {"pushes"})
    | {"speed", "angular_speed", "hold", "waypoints"}
    | _FREEHAND_KEYS,
}
_WAYPOINT_KEYS = frozenset({"offset", "position", "rotvec", "pause"})
_PUSH_KEYS = frozenset({"start", "duration", "offset"})


def _check_keys(table: Mapping[str, object], allowed: frozenset[str], name: str) -> None:
    """Raise ExerciseError naming the first key of ``table`` not in ``allowed``."""
    for key in table:
        if key not in allowed:
            raise ExerciseError(f"unknown key {name}.{key} (allowed: {', '.join(sorted(allowed))})")


def _table_list(value: object, name: str) -> list[Mapping[str, object]]:
    """Validate an array of tables."""
    if isinstance(value, str | bytes | Mapping) or not isinstance(value, Sequence):
        raise ExerciseError(f"{name} must be an array of tables, got {value!r}")
    for index, item in enumerate(value):
        if not isinstance(item, Mapping):
            raise ExerciseError(f"{name}[{index}] must be a table, got {item!r}")
    return list(value)


def _parse_waypoint(table: Mapping[str, object], name: str) -> Waypoint:
    """Build a Waypoint from a TOML table, with errors naming ``name``."""
    _check_keys(table, _WAYPOINT_KEYS, name)
    if "offset" in table and "position" in table:
        raise ExerciseError(
            f"{name} takes at most one of offset and position, got both "
            f"(offset={table['offset']!r}, position={table['position']!r})"
        )
    vectors = {
        key: _vector3(table[key], f"{name}.{key}")
        for key in ("offset", "position", "rotvec")
        if key in table
    }
    pause = _float(table.get("pause", 0.0), f"{name}.pause", minimum=0.0)
    return Waypoint(
        offset=vectors.get("offset"),
        position=vectors.get("position"),
        rotvec=vectors.get("rotvec"),
        pause=pause,
    )


def _parse_push(table: Mapping[str, object], name: str) -> Push:
    """Build a Push from a TOML table, with errors naming ``name``."""
    _check_keys(table, _PUSH_KEYS, name)
    for key in sorted(_PUSH_KEYS):
        if key not in table:
            raise ExerciseError(f"{name}.{key} is required")
    return Push(
        start=_float(table["start"], f"{name}.start", minimum=0.0),
        duration=_float(table["duration"], f"{name}.duration", minimum=0.0, strict=True),
        offset=_vector3(table["offset"], f"{name}.offset"),
    )


def make_operator(
    spec: Mapping[str, object],
    *,
    start_position: Sequence[float] | np.ndarray,
    start_wxyz: Sequence[float] | np.ndarray,
    seed: int,
) -> Operator:
    """Build an operator from the ``[operator]`` table of an exercise file.

    Keys: ``type`` (``"waypoints"`` | ``"static"`` | ``"freehand"``, required);
    ``tremor_amplitude`` (m), ``tremor_hz`` ([low, high] Hz), ``pushes`` (array of tables
    ``start``, ``duration`` (s), ``offset`` (m)) for both types; for ``"waypoints"``:
    ``speed`` (m/s, required), ``angular_speed`` (rad/s), ``hold`` (s), ``waypoints`` (array
    of tables ``offset`` / ``position`` (m), ``rotvec`` (rad), ``pause`` (s), required); for
    ``"static"``:
    ``duration`` (s). The static operator holds the start pose. ``"freehand"`` takes the
    ``"waypoints"`` keys but no ``pushes``, and ``drift_elevation``, ``drift_axial`` (m),
    ``wander`` (rad), ``drift_hz``, ``wander_hz`` ([low, high] Hz); its tremor defaults to
    :data:`FREEHAND_TREMOR` in :data:`FREEHAND_TREMOR_HZ` (see :class:`FreehandOperator`).

    Args:
        spec: The parsed ``[operator]`` table.
        start_position: (3,) start position, m, world frame (usually the probe's pose at t=0).
        start_wxyz: (4,) start orientation, quaternion wxyz.
        seed: Seed of the operator's random draws (tremor).

    Returns:
        The operator.

    Raises:
        ExerciseError: On a missing/unknown key or an invalid value; the message names the key
            (``operator.<key>``) and the bad value.
        UnknownNameError: On an unknown ``type``; the message lists the valid ones.
        InvalidPoseError: On a malformed start pose.
    """
    if not isinstance(spec, Mapping):
        raise ExerciseError(f"operator must be a table, got {spec!r}")
    if "type" not in spec:
        raise ExerciseError(f"operator.type is required (one of {', '.join(_OPERATOR_TYPES)})")
    kind = spec["type"]
    if not isinstance(kind, str):
        raise ExerciseError(f"operator.type must be a string, got {kind!r}")
    if kind not in _KEYS:
        valid = ", ".join(repr(name) for name in _OPERATOR_TYPES)
        raise UnknownNameError(f"unknown operator.type {kind!r}; valid types: {valid}")
    _check_keys(spec, frozenset(_KEYS[kind]), "operator")
    seed = _seed(seed)

    freehand = kind == "freehand"
    tremor_amplitude = _float(
        spec.get("tremor_amplitude", FREEHAND_TREMOR if freehand else 0.0),
        "operator.tremor_amplitude",
        minimum=0.0,
    )
    tremor_hz = _band(
        spec.get("tremor_hz", FREEHAND_TREMOR_HZ if freehand else (8.0, 12.0)),
        "operator.tremor_hz",
    )
    pushes = [
        _parse_push(table, f"operator.pushes[{index}]")
        for index, table in enumerate(_table_list(spec.get("pushes", []), "operator.pushes"))
    ]

    operator: Operator
    try:
        if kind == "static":
            operator = StaticOperator(
                position=start_position,
                wxyz=start_wxyz,
                duration=_float(spec.get("duration", 1.0), "operator.duration", minimum=0.0),
                tremor_amplitude=tremor_amplitude,
                tremor_hz=tremor_hz,
                pushes=pushes,
                seed=seed,
            )
        else:
            for key in ("speed", "waypoints"):
                if key not in spec:
                    raise ExerciseError(f"operator.{key} is required for type {kind!r}")
            waypoints = [
                _parse_waypoint(table, f"operator.waypoints[{index}]")
                for index, table in enumerate(_table_list(spec["waypoints"], "operator.waypoints"))
            ]
            script = WaypointOperator(
                start_position=start_position,
                start_wxyz=start_wxyz,
                waypoints=waypoints,
                speed=_float(spec["speed"], "operator.speed", minimum=0.0, strict=True),
                angular_speed=_float(
                    spec.get("angular_speed", 0.5),
                    "operator.angular_speed",
                    minimum=0.0,
                    strict=True,
                ),
                hold=_float(spec.get("hold", 0.5), "operator.hold", minimum=0.0),
                tremor_amplitude=0.0 if freehand else tremor_amplitude,
                tremor_hz=tremor_hz,
                pushes=pushes,
                seed=seed,
            )
            operator = script
            if freehand:
                operator = FreehandOperator(
                    script,
                    tremor_amplitude=tremor_amplitude,
                    tremor_hz=tremor_hz,
                    drift_elevation=_float(
                        spec.get("drift_elevation", FREEHAND_DRIFT_ELEVATION),
                        "operator.drift_elevation",
                        minimum=0.0,
                    ),
                    drift_axial=_float(
                        spec.get("drift_axial", FREEHAND_DRIFT_AXIAL),
                        "operator.drift_axial",
                        minimum=0.0,
                    ),
                    drift_hz=_band(spec.get("drift_hz", FREEHAND_DRIFT_HZ), "operator.drift_hz"),
                    wander=_float(
                        spec.get("wander", FREEHAND_WANDER), "operator.wander", minimum=0.0
                    ),
                    wander_hz=_band(
                        spec.get("wander_hz", FREEHAND_WANDER_HZ), "operator.wander_hz"
                    ),
                    seed=seed,
                )
    except ExerciseError as error:
        message = str(error)
        if message.startswith("pushes["):  # raised by the constructor: name the table
            raise ExerciseError(f"operator.{message}") from None
        raise
    return operator
