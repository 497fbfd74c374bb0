"""daqp's C solver through the compiled kernel (app.qp_direct) gives daqp.solve's bits.

Random QPs of the controller's size (6 variables, a joint box, up to 18 rows, hard or soft),
feasible, contradicting, degenerate or box-only, are solved both ways and must agree to the
bit (hypothesis, derandomised: the same examples every run). Also: the layout check accepts
this installation and rejects wrong layouts, the hot path compiles nothing after `warm_up`,
and the C code writes only into the caller's arrays.
"""

import daqp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

from app import qp_direct

QPS = settings(max_examples=300, derandomize=True, deadline=None)
NV = 6
INF = 1e30  # daqp's infinity, as the row stack's one-sided rows use it
HARD, SOFT = 0, 8
KINDS = ("feasible", "infeasible", "soft_conflict", "box_only", "degenerate")


def _qp(seed: int, kind: str, rows: int) -> tuple[np.ndarray, ...]:
    """(H, f, A, bupper, blower, sense) of one random QP of `kind` with `rows` rows of A."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(NV, NV))
    if kind == "degenerate":  # a rank-2 Hessian, barely regularised
        M[:, 2:] = 0.0
    H = M @ M.T + rng.choice([1e-8, 1e-4, 1.0]) * np.eye(NV)
    f = rng.normal(size=NV) * rng.choice([1e-3, 1.0, 100.0])
    box = rng.uniform(0.01, 1.0, size=NV)
    rows = 0 if kind == "box_only" else rows
    A = rng.normal(size=(rows, NV))
    x0 = rng.uniform(-0.5, 0.5, size=NV) * box  # inside the box
    lower = A @ x0 - rng.uniform(0.0, 0.5, size=rows)
    upper = np.where(rng.random(rows) < 0.5, INF, A @ x0 + rng.uniform(0.0, 0.5, size=rows))
    sense = np.where(rng.random(rows) < 0.5, HARD, SOFT).astype(np.int32)
    if kind == "degenerate" and rows >= 3:
        A[1] = A[0]  # a duplicated row, a zero row with 0 in its bounds, an equality
        lower[1], upper[1] = lower[0], upper[0]
        A[2] = 0.0
        lower[2], upper[2] = -1.0, 1.0
        upper[0] = lower[0]
    if kind in ("infeasible", "soft_conflict") and rows >= 2:
        # Row 1 is row 0 negated: together they ask for 5 <= A0 x <= 4.
        A[1] = -A[0]
        lower[0], upper[0] = 5.0, INF
        lower[1], upper[1] = -4.0, INF
        sense[:2] = HARD if kind == "infeasible" else SOFT
    if kind == "infeasible" and rows == 1:
        lower[0], upper[0] = 1e3 * np.abs(A[0]).sum(), INF  # beyond the box
        sense[0] = HARD
    bupper = np.r_[box, upper]
    blower = np.r_[-box, lower]
    return H, f, A, bupper, blower, np.r_[np.zeros(NV, dtype=np.int32), sense]


def _assert_same(
    got: tuple[np.ndarray, int, int, np.ndarray],
    expected: tuple[np.ndarray, float, int, dict[str, object]],
) -> None:
    x, exitflag, iterations, lam = got
    x_ref, _, exitflag_ref, info = expected
    assert exitflag == exitflag_ref
    assert iterations == info["iterations"]
    np.testing.assert_array_equal(x, x_ref)
    if exitflag_ref > 0:
        # On failure daqp leaves lam as uninitialised memory: its bits differ between two
        # daqp.solve calls of one QP (seen: 6.9e-310, heap addresses), so only x is compared.
        np.testing.assert_array_equal(lam, info["lam"])


qps = st.tuples(
    st.integers(0, 2**32 - 1),
    st.sampled_from(KINDS),
    st.integers(1, 18),  # rows of A (none for box_only)
    st.sampled_from([1e-6, 1e-3, 1e-1, 10.0]),
    st.sampled_from([1e-6, 1e-9, 1e-12]),
)


def test_available_on_this_machine() -> None:
    assert qp_direct.AVAILABLE, qp_direct.UNAVAILABLE_REASON
    assert qp_direct.UNAVAILABLE_REASON == ""
    assert qp_direct.QUADPROG_ADDRESS != 0


@QPS
@given(qps)
def test_solve_is_daqp_solve_to_the_bit(case: tuple[int, str, int, float, float]) -> None:
    seed, kind, rows, rho_soft, primal_tol = case
    H, f, A, bupper, blower, sense = _qp(seed, kind, rows)
    expected = daqp.solve(
        H, f, A, bupper, blower, sense.copy(), rho_soft=rho_soft, primal_tol=primal_tol
    )
    got = qp_direct.solve(
        H, f, A, bupper, blower, sense.copy(), rho_soft=rho_soft, primal_tol=primal_tol
    )
    _assert_same(got, expected)


def test_every_kind_of_qp_occurs() -> None:
    """The generator does make each case the bit-equality test claims to cover."""
    flags: dict[str, set[int]] = {kind: set() for kind in KINDS}
    for seed in range(40):
        for kind in KINDS:
            H, f, A, bupper, blower, sense = _qp(seed, kind, 1 + seed % 18)
            _, _, exitflag, _ = daqp.solve(H, f, A, bupper, blower, sense)
            flags[kind].add(int(exitflag))
    assert flags["infeasible"] & {-1}
    assert flags["soft_conflict"] & {2}
    assert flags["feasible"] & {1}
    assert flags["box_only"] == {1}


def test_defaults_are_daqp_solves() -> None:
    """None settings are daqp.solve's defaults, sense None all hard (the controller's fallback)."""
    H, f, A, bupper, blower, _ = _qp(7, "box_only", 0)
    _assert_same(qp_direct.solve(H, f, A, bupper, blower), daqp.solve(H, f, A, bupper, blower))


@njit
def _solve_per_rho(
    address, problem, settings, result, H, f, A, bupper, blower, sense, rhos, x, lam
):
    """A caller's kernel: one QP per ρ, the settings changed in between; x, lam (len(rhos), ·)."""
    flags = np.zeros((len(rhos), 2), dtype=np.int64)
    for i in range(len(rhos)):
        settings[0].rho_soft = rhos[i]
        exitflag, iterations = qp_direct.quadprog(
            address, problem, settings, result, H, f, A, bupper, blower, sense, x[i], lam[i]
        )
        flags[i, 0], flags[i, 1] = exitflag, iterations
    return flags


@settings(max_examples=60, derandomize=True, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(KINDS), st.integers(1, 18))
def test_from_a_callers_kernel_with_changing_rho(seed: int, kind: str, rows: int) -> None:
    H, f, A, bupper, blower, sense = _qp(seed, kind, rows)
    rhos = np.array([1e-6, 1e-2, 1e-4])
    buffers = qp_direct.make_buffers(rho_soft=1.0, primal_tol=1e-9)
    x, lam = np.zeros((3, NV)), np.zeros((3, len(bupper)))
    flags = _solve_per_rho(
        qp_direct.QUADPROG_ADDRESS, *buffers, H, f, A, bupper, blower, sense, rhos, x, lam
    )
    for i, rho in enumerate(rhos):
        expected = daqp.solve(H, f, A, bupper, blower, sense.copy(), rho_soft=rho, primal_tol=1e-9)
        _assert_same((x[i], int(flags[i, 0]), int(flags[i, 1]), lam[i]), expected)
    assert buffers.result[0]["fval"] == expected[1]  # the last solve's


def test_nothing_compiles_after_warm_up() -> None:
    qp_direct.warm_up()
    kernels = (qp_direct.quadprog, qp_direct._solve_with)
    compiled = [len(kernel.signatures) for kernel in kernels]
    for kind, rows in (("box_only", 0), ("feasible", 18), ("soft_conflict", 3)):
        H, f, A, bupper, blower, sense = _qp(3, kind, rows)
        qp_direct.solve(H, f, A, bupper, blower, sense, rho_soft=1e-3, primal_tol=1e-9)
        # Views into the row stack's arrays, as the controller passes them.
        stack = np.zeros((2, len(bupper) + 4))
        stack[0, : len(bupper)], stack[1, : len(bupper)] = bupper, blower
        qp_direct.solve(H, f, A, stack[0, : len(bupper)], stack[1, : len(bupper)], sense)
        buffers = qp_direct.make_buffers(rho_soft=1e-6)
        x, lam = np.zeros(NV), np.zeros(len(bupper))
        qp_direct.quadprog(
            qp_direct.QUADPROG_ADDRESS, *buffers, H, f, A, bupper, blower, sense, x, lam
        )
    assert [len(kernel.signatures) for kernel in kernels] == compiled


@QPS
@given(qps)
def test_writes_only_the_callers_arrays(case: tuple[int, str, int, float, float]) -> None:
    """x and lam inside guard bands of sentinels; the structs' padding stays zero."""
    seed, kind, rows, rho_soft, primal_tol = case
    H, f, A, bupper, blower, sense = _qp(seed, kind, rows)
    m, guard, sentinel = len(bupper), 8, -1234.5
    x_band, lam_band = np.full(NV + 2 * guard, sentinel), np.full(m + 2 * guard, sentinel)
    x, lam = x_band[guard:-guard], lam_band[guard:-guard]
    problem, solver_settings, result = qp_direct.make_buffers(rho_soft, primal_tol)
    before = solver_settings.view(np.uint8).copy()  # (numpy's copy of a record skips padding)
    inputs = [a.copy() for a in (H, f, A, bupper, blower, sense)]
    qp_direct.quadprog(
        qp_direct.QUADPROG_ADDRESS, problem, solver_settings, result, H, f, A, bupper, blower,
        sense, x, lam,
    )  # fmt: skip
    assert np.all(x_band[:guard] == sentinel) and np.all(x_band[-guard:] == sentinel)
    assert np.all(lam_band[:guard] == sentinel) and np.all(lam_band[-guard:] == sentinel)
    assert not np.any(x == sentinel)
    for array, copy in zip((H, f, A, bupper, blower, sense), inputs, strict=True):
        np.testing.assert_array_equal(array, copy)  # the QP's data is only read
    np.testing.assert_array_equal(solver_settings.view(np.uint8), before)  # only read, too
    for buffer, end in ((problem, 0x50), (solver_settings, 0x88), (result, 0x40)):
        assert not np.any(buffer.view(np.uint8)[end:])


def test_wrong_shapes_raise_instead_of_writing() -> None:
    H, f, A, bupper, blower, sense = _qp(5, "feasible", 4)
    buffers = qp_direct.make_buffers()
    address = qp_direct.QUADPROG_ADDRESS
    for x, lam in ((np.zeros(NV - 1), np.zeros(len(bupper))), (np.zeros(NV), np.zeros(3))):
        with pytest.raises(ValueError):
            qp_direct.quadprog(address, *buffers, H, f, A, bupper, blower, sense, x, lam)
    with pytest.raises(ValueError):  # more simple bounds than variables
        qp_direct.quadprog(
            address, *buffers, H, f, A[:0], bupper, blower, sense, np.zeros(NV), np.zeros(10)
        )
    strided = np.full(2 * NV, -1.0)
    with pytest.raises(ValueError):  # a strided x: the C code would write every element
        qp_direct.quadprog(
            address, *buffers, H, f, A, bupper, blower, sense, strided[::2], np.zeros(10)
        )
    assert np.all(strided == -1.0)
    with pytest.raises(ValueError):  # int64 senses: the C code reads int32
        qp_direct.quadprog(
            address, *buffers, H, f, A, bupper, blower, sense.astype(np.int64), np.zeros(NV),
            np.zeros(10),
        )  # fmt: skip
    # Same-sized elements of another type: their bits would be read as doubles (or int32s).
    wrong_types = {
        "int64 H": (H.astype(np.int64), sense, np.zeros(NV)),
        "float32 sense": (H, sense.astype(np.float32), np.zeros(NV)),
        "int64 x": (H, sense, np.zeros(NV, dtype=np.int64)),
    }
    for label, (H_case, sense_case, x_case) in wrong_types.items():
        with pytest.raises(ValueError, match="float64"):
            qp_direct.quadprog(
                address, *buffers, H_case, f, A, bupper, blower, sense_case, x_case, np.zeros(10)
            )
        assert label and not np.any(x_case)  # nothing written
    with pytest.raises(ValueError):  # no address: unavailable
        qp_direct.quadprog(0, *buffers, H, f, A, bupper, blower, sense, np.zeros(NV), np.zeros(10))


def _moved(dtype: np.dtype, offsets: dict[str, int]) -> np.dtype:
    """`dtype` with some fields at other offsets (or dropped, offset -1)."""
    fields = [
        (name, field, offsets.get(name, offset))
        for name, field, offset in qp_direct._fields(dtype)
        if offsets.get(name, 0) >= 0
    ]
    return qp_direct._struct(fields, dtype.itemsize)


def test_layout_check_rejects_wrong_layouts() -> None:
    assert qp_direct.check_layout() == ""
    settings_dtype, result_dtype = qp_direct.SETTINGS_DTYPE, qp_direct.RESULT_DTYPE
    swapped = qp_direct.check_layout(
        settings_dtype=_moved(settings_dtype, {"dual_tol": 0x10, "zero_tol": 0x08})
    )
    assert "dual_tol" in swapped
    assert "outside the known fields" in qp_direct.check_layout(
        settings_dtype=_moved(settings_dtype, {"rho_soft": -1})
    )
    # The result struct is only written by daqp: a wrong one shows in the known QPs' answers.
    assert "known QP" in qp_direct.check_layout(
        result_dtype=_moved(result_dtype, {"exitflag": 0x24, "iter": 0x20})
    )


def test_layout_check_refuses_unverified_versions(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(qp_direct, "VERIFIED_VERSIONS", ("0.0.1",))
    assert "verified only for" in qp_direct.check_layout()


def test_layout_check_reports_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken() -> None:
        raise OSError("no library")

    monkeypatch.setattr(qp_direct, "_symbols", broken)
    assert "no library" in qp_direct.check_layout()
