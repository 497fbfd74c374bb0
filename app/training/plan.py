"""What an attempt is measured against: the exercise's planned path, orientation and time.

The plan is the stretch of the exercise's geometry (its ``[stratus]`` line or its fixtures) that
the scripted hand's nominal route covers, whatever fixture is on (see `scoring`'s docstring).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

if TYPE_CHECKING:
    from ..exercise import Exercise

from .trace import ScoringError

#: Spacing of the resampled plan polyline [m].
PLAN_SPACING_M = 2.5e-4
#: A planned point is covered when a tip sample comes within this distance [m].
COVERAGE_TOLERANCE_M = 1e-3
#: Coverage share at which an attempt counts as complete (for the time term).
COMPLETE_SHARE = 0.95

# ----- the plan ------------------------------------------------------------------------------


def _resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    points = np.asarray(points, dtype=float)
    keep = np.concatenate(([True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-12))
    points = points[keep]
    if len(points) < 2:
        return points
    s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))))
    count = max(int(math.ceil(s[-1] / spacing)), 1) + 1
    su = np.linspace(0.0, s[-1], count)
    # Keep the original corners too, so that resampling never cuts one.
    su = np.union1d(su, s)
    return np.column_stack([np.interp(su, s, points[:, k]) for k in range(3)])


class Plan:
    """The planned path: a polyline in the world frame [m].

    Args:
        points: (K, 3) vertices, K ≥ 1 (a single point plans to stay there).
        kind: How it was derived ("line", "curve", "rcm", "cylinder", "route").
        project: Optional map of positions (N, 3) → (N, 3) applied before they are compared
            with the plan (a cylinder plan projects them radially onto its radius, so that the
            depth the force law chooses is not counted as a path error).
        spacing: Resampling step [m].
    """

    def __init__(
        self,
        points: np.ndarray,
        *,
        kind: str,
        project: Callable[[np.ndarray], np.ndarray] | None = None,
        spacing: float = PLAN_SPACING_M,
    ) -> None:
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise ScoringError(f"plan: expected (K, 3) points, got {points.shape}")
        if not np.all(np.isfinite(points)):
            raise ScoringError("plan: points must be finite")
        self.kind = kind
        self.project = project
        self.vertices = _resample_polyline(points, spacing)
        segments = np.diff(self.vertices, axis=0)
        self._seg_len = np.linalg.norm(segments, axis=1)
        self.length = float(self._seg_len.sum())
        self._tree = cKDTree(self.vertices)

    def _projected(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=float)
        return p if self.project is None else np.asarray(self.project(p), dtype=float)

    def distance(self, p: np.ndarray) -> np.ndarray:
        """(N,) distance [m] of each position p (N, 3) to the polyline."""
        p = self._projected(p)
        v = self.vertices
        if len(v) == 1:
            return np.linalg.norm(p - v[0], axis=1)
        k = min(4, len(v))
        _, nearest = self._tree.query(p, k=k)
        nearest = np.asarray(nearest).reshape(len(p), k)
        # Segments next to the nearest vertices: i−1→i and i→i+1.
        seg = np.clip(np.concatenate((nearest - 1, nearest), axis=1), 0, len(v) - 2)
        a = v[seg]
        ab = v[seg + 1] - a
        ap = p[:, None, :] - a
        denom = np.maximum(np.einsum("nkj,nkj->nk", ab, ab), 1e-300)
        u = np.clip(np.einsum("nkj,nkj->nk", ap, ab) / denom, 0.0, 1.0)
        closest = a + u[..., None] * ab
        return np.asarray(np.linalg.norm(p[:, None, :] - closest, axis=2).min(axis=1))

    def first_visits(self, p: np.ndarray, tolerance: float) -> np.ndarray:
        """(K,) index of the first sample within ``tolerance`` [m] of each vertex.

        A vertex never visited gets len(p).
        """
        p = self._projected(p)
        first = np.full(len(self.vertices), len(p), dtype=np.int64)
        hits = self._tree.query_ball_point(p, r=tolerance, return_sorted=False)
        counts = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
        if counts.sum():
            flat = np.fromiter(itertools.chain.from_iterable(hits), dtype=np.int64)
            np.minimum.at(first, flat, np.repeat(np.arange(len(p)), counts))
        return first

    def coverage_curve(self, p: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
        """Sample indices at which segments are first covered, and the cumulative share then.

        A segment is covered once both its ends have been within ``tolerance``. Returns
        (indices (S,), shares (S,)) sorted by index; the last share is the final coverage.
        """
        first = self.first_visits(p, tolerance)
        if len(self.vertices) == 1:
            seen = first[0] < len(p)
            return (first[:1], np.array([1.0])) if seen else (np.zeros(0, int), np.zeros(0))
        seg_first = np.maximum(first[:-1], first[1:])
        covered = seg_first < len(p)
        order = np.argsort(seg_first[covered], kind="stable")
        when = seg_first[covered][order]
        shares = np.cumsum(self._seg_len[covered][order]) / max(self.length, 1e-300)
        return when, shares

    def coverage(self, p: np.ndarray, tolerance: float = COVERAGE_TOLERANCE_M) -> float:
        """Share of the planned length covered (within ``tolerance`` [m]) by positions p."""
        _, shares = self.coverage_curve(p, tolerance)
        return float(shares[-1]) if len(shares) else 0.0

    def completion_time(
        self, t: np.ndarray, p: np.ndarray, tolerance: float = COVERAGE_TOLERANCE_M
    ) -> float:
        """Time [s] from t[0] until coverage first reaches COMPLETE_SHARE.

        If it never does, the pace is extrapolated: duration × COMPLETE_SHARE / final coverage
        (infinite without any coverage).
        """
        when, shares = self.coverage_curve(p, tolerance)
        final = float(shares[-1]) if len(shares) else 0.0
        if final >= COMPLETE_SHARE - 1e-12:
            index = int(when[int(np.argmax(shares >= COMPLETE_SHARE - 1e-12))])
            return float(t[index] - t[0])
        if final <= 0.0:
            return math.inf
        return float(t[-1] - t[0]) * COMPLETE_SHARE / final


@dataclass(frozen=True)
class ExercisePlan:
    """What an attempt at one exercise is measured against.

    Attributes:
        exercise: Exercise name.
        plan: The planned path.
        R_world_planned: Planned probe orientation (the start orientation), 3×3.
        planned_time: Time [s] the nominal route needs to complete the plan.
        start: Samples before ``t[0] + start`` [s] are not scored (``[stratus].start``).
        contact: Whether the exercise plans contact (it has a ``[force]`` table).
        imaging: Whether the attempt's synthetic aperture is scored too (a ``[stratus]`` table:
            `app.training.images`).
    """

    exercise: str
    plan: Plan
    R_world_planned: np.ndarray
    planned_time: float
    start: float = 0.0
    contact: bool = False
    imaging: bool = False


def _tip_start_pose(exercise: Exercise) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tip position [m], rotation matrix and wxyz at q0 (forward kinematics of the scene)."""
    import mujoco

    from ..model import TIP_SITE, load_model, site_id

    model = load_model(exercise.scene)
    data = mujoco.MjData(model)
    data.qpos[:] = exercise.q0
    mujoco.mj_kinematics(model, data)
    sid = site_id(model, TIP_SITE)
    wxyz = np.zeros(4)
    mujoco.mju_mat2Quat(wxyz, data.site_xmat[sid].copy())
    return data.site_xpos[sid].copy(), data.site_xmat[sid].reshape(3, 3).copy(), wxyz


def _tip_fixture(exercise: Exercise, kind: str, **match: Any) -> dict[str, Any] | None:
    for spec in exercise.fixtures:
        on_tip = spec.get("type") == kind and spec.get("frame", "probe_tip") == "probe_tip"
        if on_tip and all(spec.get(k, v) == v for k, v in match.items()):
            return spec
    return None


def _line_plan(point: Any, direction: Any, route: np.ndarray) -> np.ndarray:
    p0 = np.asarray(point, dtype=float)
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    s = (route - p0) @ d
    return np.vstack((p0 + s.min() * d, p0 + s.max() * d))


def plan_from_route(
    exercise: Exercise, route: np.ndarray, route_wxyz: np.ndarray, p_start: np.ndarray
) -> Plan:
    """The planned path of an exercise, given the nominal route of its hand.

    Args:
        exercise: The exercise.
        route: (M, 3) nominal hand positions [m].
        route_wxyz: (M, 4) nominal hand orientations, wxyz.
        p_start: Tip position at q0 [m].
    """
    from ..fixtures import make_fixture
    from ..fixtures.curve import CurveFixture

    if exercise.stratus:
        spec = exercise.stratus
        return Plan(_line_plan(spec["point"], spec["direction"], route), kind="line")
    line = _tip_fixture(exercise, "line")
    if line is not None:
        return Plan(_line_plan(line["point"], line["direction"], route), kind="line")
    curve_spec = _tip_fixture(exercise, "curve")
    if curve_spec is not None:
        curve = make_fixture(curve_spec)
        assert isinstance(curve, CurveFixture)
        params = [curve.closest(p)[0] for p in route]
        lo, hi = min(params), max(params)
        count = max(int(math.ceil((hi - lo) / PLAN_SPACING_M)), 1) + 1
        points = np.asarray(curve.spline(np.linspace(lo, hi, count)), dtype=float)
        return Plan(points, kind="curve")
    rcm = _tip_fixture(exercise, "rcm")
    if rcm is not None:
        # The tip on the probe axis through the RCM point, at the start distance from it, for
        # each nominal orientation of the hand (the hand's drift is what the fixture rejects).
        axis_index = "xyz".index(str(rcm.get("axis", "z")))
        centre = np.asarray(rcm["point"], dtype=float)
        axes = Rotation.from_quat(route_wxyz, scalar_first=True).as_matrix()[:, :, axis_index]
        reach = float((p_start - centre) @ axes[0])
        return Plan(centre + reach * axes, kind="rcm")
    surface = _tip_fixture(exercise, "surface", shape="cylinder")
    if surface is not None:
        axis_point = np.asarray(surface["point"], dtype=float)
        axis = np.asarray(surface["direction"], dtype=float)
        axis = axis / np.linalg.norm(axis)

        def radial(p: np.ndarray) -> np.ndarray:
            rel = p - axis_point
            return np.asarray(rel - np.outer(rel @ axis, axis))

        radius = float(np.linalg.norm(radial(p_start[None, :])[0]))

        def onto_cylinder(p: np.ndarray) -> np.ndarray:
            r = radial(p)
            norms = np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12)
            return np.asarray(p - r + r / norms * radius)

        return Plan(onto_cylinder(route), kind="cylinder", project=onto_cylinder)
    points = route.copy()
    for spec in exercise.fixtures:
        if spec.get("type") == "plane" and spec.get("mode", "above") == "above":
            n = np.asarray(spec["normal"], dtype=float)
            n = n / np.linalg.norm(n)
            below = np.minimum((points - np.asarray(spec["point"], dtype=float)) @ n, 0.0)
            points = points - np.outer(below, n)
    return Plan(points, kind="route")


def exercise_plan(exercise: Exercise, *, route_rate: float = 100.0) -> ExercisePlan:
    """The plan, planned orientation and planned time of an exercise (see the module docstring)."""
    from ..operators import make_operator

    p_start, R_start, wxyz_start = _tip_start_pose(exercise)
    operator = make_operator(
        exercise.operator,
        start_position=p_start,
        start_wxyz=wxyz_start,
        seed=exercise.seed,
    )
    duration = exercise.duration if exercise.duration is not None else operator.duration
    t = np.append(np.arange(0.0, duration, 1.0 / route_rate), duration)
    nominal = getattr(operator, "nominal_pose", operator.handle_pose)
    poses = [nominal(float(ti)) for ti in t]
    route = np.array([pose.position for pose in poses])
    route_wxyz = np.array([pose.wxyz for pose in poses])
    plan = plan_from_route(exercise, route, route_wxyz, p_start)
    planned_time = plan.completion_time(t, route)
    if not (math.isfinite(planned_time) and planned_time > 0):
        planned_time = float(duration)
    return ExercisePlan(
        exercise=exercise.name,
        plan=plan,
        R_world_planned=R_start,
        planned_time=max(planned_time, 1.0 / route_rate),
        start=float(exercise.stratus.get("start", 0.0)),
        contact=bool(exercise.force),
        imaging=bool(exercise.stratus),
    )
