"""The enabled fixtures' rows, stacked once into preallocated QP arrays and refilled every cycle.

The controller's constraint block is ``A Δq ≥ h`` with ``A = H J`` (each fixture's rows ``H`` on
its frame's 6-D increment, times that frame's Jacobian). Building it fixture by fixture costs a
few small numpy calls each (a copy of ``H``, a product with ``J``, a concatenation), about a
microsecond of call overhead apiece, more than the arithmetic. So the layout (which fixture owns
which rows, their priorities, the daqp senses) is computed only when the fixture set changes
(`Fixture.revision`, ``enabled``), and every cycle then:

- every fixture whose rows are not affine writes them in place, through a kernel bound once to
  its slice (`Fixture.bind_rows`; a compiled one for directions, curves and remote centres);
- one compiled call (`app.row_kernels.fill_stack`) does the rest on the controller's frame:
  ``h = c − H[:, :3] p`` of the rows affine in the frame position (`Fixture.affine_rows`:
  lines, planes, points; their constant ``H`` stays in the stack), ``A = H J`` with the head
  rows in the same loop, the velocity damper and the bounded return;
- rows on another frame get ``A`` from one more compiled call per frame.

Each numpy call costs about a microsecond whatever its size, so a cycle costs a few calls in
all rather than a few per fixture. The numbers are those of `Fixture.rows`
(tests/test_speed_rows.py).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .alarms import alarm_threshold
from .fixtures.base import changes
from .row_kernels import affine_h, fill_stack, product_rows

if TYPE_CHECKING:
    from .fixtures import Fixture

PoseOf = Callable[[str], tuple[np.ndarray, np.ndarray]]
RowKernel = Callable[[np.ndarray, np.ndarray], None]
JacobianOf = Callable[[str], np.ndarray]

#: An unbounded daqp bound.
INF = 1e30
#: daqp constraint senses.
HARD, SOFT = 0, 8


@dataclass(frozen=True)
class Slot:
    """One enabled fixture's place in the stack: rows ``start:stop``.

    Attributes:
        fixture: The fixture.
        start: First row.
        stop: One past the last row.
        safety: Whether its rows are hard (priority "safety").
        alarm: Its violation alarm threshold [m or rad] (`app.alarms.alarm_threshold`).
        affine_main: Its rows are affine and on the controller's frame: ``h`` comes from the
            stack's one product, and nothing is called per cycle.
        affine: ``(H[:, :3], c)`` of an affine fixture on another frame, else None.
    """

    fixture: Fixture
    start: int
    stop: int
    safety: bool
    alarm: float
    affine_main: bool
    affine: tuple[np.ndarray, np.ndarray] | None


class RowStack:
    """Preallocated daqp arrays for nv simple bounds and the fixtures' rows.

    Args:
        nv: Number of joints.
        frame: The controller's frame (its rows share one product).
        head: Rows of the caller's own multiplied with the frame's Jacobian in the same product.

    Attributes:
        slots: The enabled fixtures in row order.
        m: Number of rows.
        bounds: ``(2, nv + m)``: row 0 the upper bounds, row 1 the lower bounds (``bupper``,
            ``blower``: the joint box, then ``INF`` and ``h`` for the rows).
        sense: daqp senses, ``(nv + m,)``: 0 for the box, HARD or SOFT per row.
        H: ``(m, 6)`` the rows on the frames' increments.
        h: ``(m,)``, a view of the lower bounds of the rows.
        A: ``(m, nv)`` the rows on Δq.
        head: ``(head, 6)`` rows of the caller's, on the controller's frame, stacked above H
            (reallocated with the stack: write them after `sync`, before `fill`).
        head_product: ``(head, nv)``, head times the frame's Jacobian, computed by `fill`.
        safety: ``(m,)`` boolean mask of the safety rows.
    """

    def __init__(self, nv: int, frame: str, *, head: int = 0) -> None:
        self.nv = nv
        self.frame = frame
        self.head_rows = head
        self._signature: list[tuple[Fixture, bool, int, str]] = []
        # The fixture list and `fixtures.base.changes()` the layout was last checked against.
        self._checked: list[Fixture] = []
        self._checked_changes = -1
        # Rows already computed by a rebuild this cycle (slot index → (H, h)): a fixture's
        # rows() may keep state (a closest-point search), so it is never called twice a cycle.
        self._fresh: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._allocate([], ())

    def _allocate(
        self, slots: list[Slot], constants: Sequence[tuple[np.ndarray, np.ndarray] | None]
    ) -> None:
        nv = self.nv
        m = slots[-1].stop if slots else 0
        self.slots = slots
        self.m = m
        #: (fixture name, start, stop, is safety) of each slot, for the step's report.
        self.owners = [(s.fixture.name, s.start, s.stop, s.safety) for s in slots]
        self.bounds = np.zeros((2, nv + m))
        self.bounds[0, nv:] = INF
        self.upper, self.lower = self.bounds[0], self.bounds[1]
        self.box = self.bounds[:, :nv]  # (2, nv): upper, lower of the joint box
        self.box_upper, self.box_lower = self.box[0], self.box[1]
        self.h = self.bounds[1, nv:]
        # The caller's `head` rows sit on top of the fixtures' rows, so that one product with
        # the frame's Jacobian gives both (the controller's weighted, rotated objective rows).
        self._L = np.zeros((self.head_rows + m, 6))
        self.head, self.H = self._L[: self.head_rows], self._L[self.head_rows :]
        self._products = np.zeros((self.head_rows + m, nv))
        self.head_product, self.A = (
            self._products[: self.head_rows],
            self._products[self.head_rows :],
        )
        self.c = np.zeros(m)
        self.safety = np.zeros(m, dtype=bool)
        self.sense = np.zeros(nv + m, dtype=np.int32)
        for slot, constant in zip(slots, constants, strict=True):
            rows = slice(slot.start, slot.stop)
            self.safety[rows] = slot.safety
            if constant is not None:  # affine rows: H stays, h = c − H[:, :3] p
                self.H[rows], self.c[rows] = constant
        self.sense[nv:] = np.where(self.safety, HARD, SOFT)
        self.any_safety = bool(self.safety.any())
        # The index arrays of the compiled fill (`row_kernels.fill_stack`): the affine rows on
        # the controller's frame (h from c), the rows of _L multiplied with its Jacobian (the
        # head's and its fixtures'), each other frame's rows, and the slots' boundaries.
        self.affine_on_frame = any(slot.affine_main for slot in slots)
        self._affine_main = _indices(s for s in slots if s.affine_main)
        head = self.head_rows
        self._main_rows = np.concatenate(
            (np.arange(head), head + _indices(s for s in slots if s.fixture.frame == self.frame))
        ).astype(np.int64)
        self.frames = sorted({slot.fixture.frame for slot in slots} - {self.frame})
        self._frame_rows = [
            (other, head + _indices(s for s in slots if s.fixture.frame == other))
            for other in self.frames
        ]
        self._slot_bounds = np.array([0] + [s.stop for s in slots], dtype=np.int64)
        self._no_point = np.zeros(3)
        self.short = np.empty(m)  # the caller's workspace for h − A Δq
        # Each slot's error on the measured configuration (`app.error_kernels`): the compiled
        # kinds of the fixtures on the controller's frame, and the others' Python `error`.
        self.names = [slot.fixture.name for slot in slots]
        self.error_kinds = np.zeros(len(slots), dtype=np.int64)
        self.error_params = np.zeros((len(slots), 6))
        self.tolerances = np.array([float(slot.fixture.tolerance) for slot in slots])
        self.alarms = np.array([slot.alarm for slot in slots])
        self.errors, self.violations = np.zeros(len(slots)), np.zeros(len(slots))
        self.python_errors: list[tuple[int, Fixture]] = []
        for index, slot in enumerate(slots):
            compiled = slot.fixture.error_kernel() if slot.fixture.frame == self.frame else None
            if compiled is None:
                self.python_errors.append((index, slot.fixture))
            else:
                self.error_kinds[index], self.error_params[index] = compiled
        # Every cycle's work per slot, bound once to its rows (views made here, not per cycle).
        self._kernels: list[tuple[str, RowKernel]] = []
        for slot in slots:
            rows = slice(slot.start, slot.stop)
            kernel: RowKernel
            if slot.affine is not None:
                kernel = _AffineKernel(*slot.affine, self.h[rows])
            elif not slot.affine_main:
                kernel = slot.fixture.bind_rows(self.H[rows], self.h[rows])
            else:
                continue
            self._kernels.append((slot.fixture.frame, kernel))

    def sync(self, fixtures: Sequence[Fixture], pose: PoseOf) -> None:
        """Recompute the layout if a fixture was added, removed, toggled or re-parameterised.

        Args:
            fixtures: Every fixture, enabled or not, in order.
            pose: (position [m], rotation matrix) of a frame where the step linearises: a
                fixture that is not affine tells its row count by its rows there.
        """
        # The common case in one comparison: the same fixtures (a list compares its items by
        # identity first) and no fixture anywhere changed since the last check.
        count = changes()
        if count == self._checked_changes and fixtures == self._checked:
            return
        signature = self._signature
        if len(signature) != len(fixtures) or any(
            fixture is not known
            or fixture.enabled != enabled
            or fixture.revision != revision
            or fixture.frame != frame
            for fixture, (known, enabled, revision, frame) in zip(fixtures, signature, strict=True)
        ):
            self._rebuild(fixtures, pose)
        self._checked, self._checked_changes = list(fixtures), count

    def _rebuild(self, fixtures: Sequence[Fixture], pose: PoseOf) -> None:
        slots: list[Slot] = []
        constants: list[tuple[np.ndarray, np.ndarray] | None] = []
        fresh: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        start = 0
        for fixture in fixtures:
            if not fixture.enabled:
                continue
            affine = fixture.affine_rows()
            if affine is None:
                rows = fresh[len(slots)] = fixture.rows(*pose(fixture.frame))
                count = len(rows[1])
            else:
                count = len(affine[0])
            stop = start + count
            on_frame = affine is not None and fixture.frame == self.frame
            slots.append(
                Slot(
                    fixture=fixture,
                    start=start,
                    stop=stop,
                    safety=fixture.priority == "safety",
                    alarm=alarm_threshold(fixture.type_name),
                    affine_main=on_frame,
                    affine=(affine[0][:, :3], affine[1])
                    if affine is not None and not on_frame
                    else None,
                )
            )
            constants.append(affine)
            start = stop
        self._allocate(slots, constants)
        self._fresh = fresh
        self._signature = [(f, f.enabled, f.revision, f.frame) for f in fixtures]

    def fill(self, pose: PoseOf, jacobian: JacobianOf, *, approach: float, recovery: float) -> None:
        """Refill ``H``, ``h`` and ``A`` where the step linearises (after `sync`).

        Args:
            pose: (position [m], rotation matrix) of a frame where the step linearises.
            jacobian: The world-frame 6×nv Jacobian of a frame there.
            approach: The velocity damper's fraction (`ControllerParams.approach_fraction`).
            recovery: The largest closing per cycle of a violated fixture [m or rad].
        """
        H, h = self.H, self.h
        if self._fresh:  # the rows the rebuild computed this cycle: not computed again
            for index, (H_rows, h_rows) in self._fresh.items():
                slot = self.slots[index]
                H[slot.start : slot.stop], h[slot.start : slot.stop] = H_rows, h_rows
            for frame, kernel in self._kernels:  # the affine ones on other frames
                if isinstance(kernel, _AffineKernel):
                    kernel(*pose(frame))
            self._fresh = {}
        else:
            for frame, kernel in self._kernels:
                kernel(*pose(frame))
        # In one compiled call: the affine rows' h = c − H[:, :3] p, the head and the rows on
        # the controller's frame times its Jacobian, the velocity damper and the bounded return.
        # Velocity damper: a row with room to spare (h < 0) may use only the fraction
        # `approach` of it per cycle: the command nears a wall geometrically, and the servo,
        # which cannot stop dead within a cycle, does not carry the arm past it.
        # Bounded return: when violated by more than one recovery step, relax the whole fixture
        # uniformly (a larger ε) so that its worst row asks for exactly one step.
        fill_stack(
            self._L,
            jacobian(self.frame),
            self._products,
            self._main_rows,
            pose(self.frame)[0] if self.affine_on_frame else self._no_point,
            self.c,
            self._affine_main,
            h,
            self._slot_bounds,
            approach,
            recovery,
        )
        for frame, rows in self._frame_rows:  # rows on other frames: their own Jacobian
            product_rows(self._L, jacobian(frame), self._products, rows)


def _indices(slots: Iterable[Slot]) -> np.ndarray:
    """The rows of these slots, as int64 indices into ``h``."""
    return np.array([i for s in slots for i in range(s.start, s.stop)], dtype=np.int64)


class _AffineKernel:
    """``h = c − H[:, :3] p`` of one affine fixture into its rows (on a frame of its own)."""

    def __init__(self, H3: np.ndarray, c: np.ndarray, h_out: np.ndarray) -> None:
        # Own writable copies: a fixture's constants are read-only arrays, which numba types
        # apart (a new compilation in the middle of a run).
        self._H3, self._c, self._h = np.array(H3, dtype=float), np.array(c, dtype=float), h_out

    def __call__(self, p_world_frame: np.ndarray, R_world_frame: np.ndarray) -> None:
        affine_h(self._H3, self._c, p_world_frame, self._h)
