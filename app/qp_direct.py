"""daqp's C solver called straight from compiled (numba) kernels, bit-identical to `daqp.solve`.

The control step's QP is tiny (6 variables, a few dozen rows): daqp solves it in about a
microsecond, but `daqp.solve` spends some three more building Python objects around the call.
daqp's extension module also exports its C API (`daqp_quadprog`, `daqp_default_settings`, ...),
so a numba kernel can fill the C structs itself and call `daqp_quadprog` directly: the same C
code on the same numbers, hence the same bits, for a fraction of the overhead.

daqp does not document its structs, and they changed between versions, so the layouts below
were read off daqp 0.11.0 (the bytes `daqp_default_settings` writes, and the structs
`daqp.solve` itself hands to `daqp_quadprog`) and are verified again at import (`check_layout`):
the default settings are decoded field by field against `daqp.Model().settings` and
`daqp.solve`'s defaults, and a few QPs are solved both ways and must agree to the bit. Only
then is `AVAILABLE` True; otherwise `UNAVAILABLE_REASON` says why, and callers use
`daqp.solve`. A QP through a wrong problem layout could crash the process rather than fail,
so only daqp versions whose layouts were checked by hand are tried at all.

Using it from a kernel: the caller owns the struct buffers (`make_buffers`, once) and the
output arrays, and passes the C function's address (`QUADPROG_ADDRESS`) as an argument::

    problem, settings, result = qp_direct.make_buffers(rho_soft=1e-3, primal_tol=1e-9)

    @njit(cache=True)
    def step(address, problem, settings, result, H, f, A, upper, lower, sense, x, lam):
        settings[0].rho_soft = 1e-3  # settings may change between calls
        exitflag, iterations = qp_direct.quadprog(
            address, problem, settings, result, H, f, A, upper, lower, sense, x, lam
        )
        ...

    step(qp_direct.QUADPROG_ADDRESS, problem, settings, result, H, f, A, ...)

The address is an argument, not a global, because numba freezes globals into its cached
machine code, and the library's address changes with every process.
"""

from __future__ import annotations

import ctypes
import importlib.metadata
import inspect
import os
import threading
from typing import Any, NamedTuple

import daqp
import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core.caching import NullCache
from numba.extending import intrinsic, overload

#: daqp versions whose struct layouts were read off and checked by hand; others are not tried.
VERIFIED_VERSIONS = ("0.11.0",)

_PTR, _INT, _DOUBLE = np.uintp, np.int32, np.float64


def _struct(fields: list[tuple[str, Any, int]], size: int) -> np.dtype[Any]:
    """A C struct as a numpy record: (name, type, byte offset) per field, `size` bytes in all.

    `size` is larger than the C struct's: a newer daqp's extra trailing fields then read as
    zero or NULL and write into our padding instead of past the buffer.
    """
    names, formats, offsets = zip(*fields, strict=True)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": size})


#: DAQPSettings (0x88 bytes in daqp 0.11.0).
SETTINGS_DTYPE = _struct(
    [
        ("primal_tol", _DOUBLE, 0x00),
        ("dual_tol", _DOUBLE, 0x08),
        ("zero_tol", _DOUBLE, 0x10),
        ("pivot_tol", _DOUBLE, 0x18),
        ("progress_tol", _DOUBLE, 0x20),
        ("cycle_tol", _INT, 0x28),
        ("iter_limit", _INT, 0x2C),
        ("fval_bound", _DOUBLE, 0x30),
        ("eps_prox", _DOUBLE, 0x38),
        ("eta_prox", _DOUBLE, 0x40),
        ("rho_soft", _DOUBLE, 0x48),
        ("rel_subopt", _DOUBLE, 0x50),
        ("abs_subopt", _DOUBLE, 0x58),
        ("sing_tol", _DOUBLE, 0x60),
        ("refactor_tol", _DOUBLE, 0x68),
        ("time_limit", _DOUBLE, 0x70),
        ("w_soft", _DOUBLE, 0x78),
        ("eq_reduction", _INT, 0x80),
        ("presolve", _INT, 0x84),
    ],
    256,
)

#: DAQPProblem (0x50 bytes): blower <= [x[:ms]; A x] <= bupper, the first ms rows simple bounds.
PROBLEM_DTYPE = _struct(
    [
        ("n", _INT, 0x00),
        ("m", _INT, 0x04),
        ("ms", _INT, 0x08),
        ("H", _PTR, 0x10),
        ("f", _PTR, 0x18),
        ("A", _PTR, 0x20),
        ("bupper", _PTR, 0x28),
        ("blower", _PTR, 0x30),
        ("sense", _PTR, 0x38),
        ("break_points", _PTR, 0x40),
        ("nh", _INT, 0x48),
        ("problem_type", _INT, 0x4C),
    ],
    128,
)

#: DAQPResult (0x40 bytes); x and lam point into the caller's arrays.
RESULT_DTYPE = _struct(
    [
        ("x", _PTR, 0x00),
        ("lam", _PTR, 0x08),
        ("fval", _DOUBLE, 0x10),
        ("soft_slack", _DOUBLE, 0x18),
        ("exitflag", _INT, 0x20),
        ("iter", _INT, 0x24),
        ("nodes", _INT, 0x28),
        ("solve_time", _DOUBLE, 0x30),
        ("setup_time", _DOUBLE, 0x38),
    ],
    128,
)


def _fields(dtype: np.dtype[Any]) -> list[tuple[str, np.dtype[Any], int]]:
    """A struct's (name, type, byte offset) per field."""
    return [(name, *dtype.fields[name][:2]) for name in dtype.names or ()]  # type: ignore[index]


def _end(dtype: np.dtype[Any]) -> int:
    """The byte after a struct's last known field (where the padding starts)."""
    return max(offset + field.itemsize for _, field, offset in _fields(dtype))


class Buffers(NamedTuple):
    """The three C structs of one caller (and thread), each a (1,) record array."""

    problem: np.ndarray
    settings: np.ndarray
    result: np.ndarray


@intrinsic
def _call_quadprog(typingctx, address, result, problem, settings):  # type: ignore[no-untyped-def]
    """Call `void daqp_quadprog(DAQPResult*, DAQPProblem*, DAQPSettings*)` at `address`.

    All four arguments are integers (addresses); a call through a pointer made from an integer
    keeps the kernel cacheable, where a ctypes function global would not be.
    """
    if not all(isinstance(arg, types.Integer) for arg in (address, result, problem, settings)):
        return None
    sig = types.void(address, result, problem, settings)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        byte_ptr = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [byte_ptr] * 3)
        fn = builder.inttoptr(args[0], fnty.as_pointer())
        builder.call(fn, [builder.inttoptr(arg, byte_ptr) for arg in args[1:]])
        return context.get_dummy_value()

    return sig, codegen


def _block(array: np.ndarray, dtype: Any) -> bool:
    """Whether `array` is one C-contiguous block of `dtype` elements (in kernels only: the
    overload below decides the dtype when the kernel compiles)."""
    raise NotImplementedError("qp_direct._block is for compiled kernels")


@overload(_block)
def _block_typed(array: Any, dtype: Any) -> Any:  # pragma: no cover - compiled
    # The dtype itself, not its size: int64 bits read as doubles would "solve" to NaN.
    same = isinstance(array, types.Array) and array.dtype == dtype.instance_type

    def impl(array: Any, dtype: Any) -> bool:  # (numba: the same parameters as above)
        return same and array.flags.c_contiguous

    return impl


@njit(cache=True)
def quadprog(
    address: int,
    problem: np.ndarray,
    settings: np.ndarray,
    result: np.ndarray,
    H: np.ndarray,
    f: np.ndarray,
    A: np.ndarray,
    bupper: np.ndarray,
    blower: np.ndarray,
    sense: np.ndarray,
    x: np.ndarray,
    lam: np.ndarray,
) -> tuple[int, int]:  # pragma: no cover - compiled
    """daqp_quadprog on one QP: min ½x'Hx + f'x s.t. blower <= [x[:ms]; A x] <= bupper.

    H (n, n), f (n,), A (mA, n) (mA may be 0), bupper/blower/sense (m,) with the first
    ms = m - mA entries simple bounds on x[:ms]; float64 C-contiguous, sense int32 (0 hard,
    8 soft, ...). Writes x (n,) and lam (m,); on exitflag < 0, x is daqp's last iterate and lam
    whatever daqp left there (uninitialised memory, as in daqp.solve).
    Returns (exitflag, iterations); fval and the rest stay in `result[0]`. The shapes are
    checked here, since the C code trusts them with the caller's memory.
    """
    n = H.shape[0]
    mA = A.shape[0]
    m = bupper.shape[0]
    if address == 0:
        raise ValueError("daqp_quadprog is not available (see qp_direct.UNAVAILABLE_REASON)")
    if H.shape[1] != n or f.shape[0] != n or A.shape[1] != n or x.shape[0] != n:
        raise ValueError("H must be (n, n), and f, A's rows and x of length n")
    if blower.shape[0] != m or sense.shape[0] != m or lam.shape[0] != m:
        raise ValueError("bupper, blower, sense and lam must have one length m")
    if m < mA or m - mA > n:
        raise ValueError("m - A.shape[0] simple bounds must be between 0 and n")
    # The C code walks each array as one block of doubles (of ints for sense).
    if not (
        _block(H, np.float64) and _block(f, np.float64) and _block(A, np.float64)
        and _block(bupper, np.float64) and _block(blower, np.float64)
        and _block(x, np.float64) and _block(lam, np.float64) and _block(sense, np.int32)
    ):  # fmt: skip
        raise ValueError("the arrays must be C-contiguous, float64 (sense int32)")
    p = problem[0]
    p.n = n
    p.m = m
    p.ms = m - mA
    # NULL for empty arrays, as daqp.solve passes them (if/else: numba would unify the
    # unsigned address and a signed 0 as a float).
    p.H = H.ctypes.data
    p.f = f.ctypes.data
    p.A = 0
    p.bupper = p.blower = p.sense = 0
    if mA > 0:
        p.A = A.ctypes.data
    if m > 0:
        p.bupper = bupper.ctypes.data
        p.blower = blower.ctypes.data
        p.sense = sense.ctypes.data
    p.break_points = 0
    p.nh = 0
    p.problem_type = 0
    r = result[0]
    r.x = x.ctypes.data
    r.lam = 0
    if m > 0:
        r.lam = lam.ctypes.data
    r.fval = 0.0
    r.soft_slack = 0.0
    r.exitflag = 0
    r.iter = 0
    r.nodes = 0
    r.solve_time = 0.0
    r.setup_time = 0.0
    _call_quadprog(  # type: ignore[call-arg]  # (numba supplies typingctx)
        address, result.ctypes.data, problem.ctypes.data, settings.ctypes.data
    )
    return r.exitflag, r.iter


def cache_follows_this_module(kernel: Any) -> None:
    """Make numba's on-disk cache of a kernel that calls `quadprog` from another module go
    stale whenever this file changes, not only when the kernel's own file does.

    numba checks a cached kernel against its own source file's (mtime, size) alone, yet
    `quadprog` is compiled into every kernel that calls it: after an edit here, a caller's
    cached machine code would go on filling the C structs the old way. This reaches into
    numba's cache internals; where they are not found (another numba), the kernel is simply
    not cached (compiled once per process instead).
    """
    stat = os.stat(__file__)
    try:
        cache_file = kernel._cache._cache_file
        cache_file._source_stamp = (cache_file._source_stamp, (stat.st_mtime, stat.st_size))
    except AttributeError:
        kernel._cache = NullCache()


def _copy(struct: np.ndarray) -> np.ndarray:
    """A byte-for-byte copy of a struct buffer (numpy's copy skips the padding between fields)."""
    copy = np.zeros_like(struct)
    copy.view(np.uint8)[:] = struct.view(np.uint8)
    return copy


def set_settings(settings: np.ndarray, rho_soft: float | None, primal_tol: float | None) -> None:
    """Set the two settings the controller uses (None leaves daqp's default / current value).

    From a kernel, write the fields directly: `settings[0].rho_soft = value`.
    """
    if rho_soft is not None:
        settings[0]["rho_soft"] = rho_soft
    if primal_tol is not None:
        settings[0]["primal_tol"] = primal_tol


def _symbols() -> tuple[ctypes.CDLL, int]:
    """daqp's extension module as a C library, and daqp_quadprog's address."""
    lib = ctypes.CDLL(daqp.__file__)
    return lib, ctypes.cast(lib.daqp_quadprog, ctypes.c_void_p).value or 0


def _default_settings(settings_dtype: np.dtype[Any]) -> tuple[np.ndarray, str]:
    """daqp_default_settings decoded through `settings_dtype`, and what does not match ('')."""
    lib, _ = _symbols()
    # Written into a far larger zeroed buffer, so a larger struct cannot write past it.
    scratch = np.zeros(4096, dtype=np.uint8)
    lib.daqp_default_settings(ctypes.c_void_p(scratch.ctypes.data))
    settings = np.zeros(1, settings_dtype)
    settings.view(np.uint8)[:] = scratch[: settings_dtype.itemsize]
    covered = np.zeros(scratch.size, dtype=bool)
    for _, field, offset in _fields(settings_dtype):
        covered[offset : offset + field.itemsize] = True
    if np.any(scratch[~covered]):
        return settings, "daqp_default_settings writes bytes outside the known fields"
    expected = daqp.Model().settings
    if sorted(expected) != sorted(settings_dtype.names or ()):
        return settings, f"the settings are {list(expected)}, not {settings_dtype.names}"
    wrapper = inspect.signature(daqp.solve).parameters
    for name, value in expected.items():
        decoded = settings[0][name].item()
        if decoded != value:
            return settings, f"settings.{name} decodes as {decoded!r}, daqp says {value!r}"
        # daqp.solve builds its own settings from its defaults: they must be the C ones.
        if name in wrapper and wrapper[name].default != value:
            return settings, f"daqp.solve's default {name}={wrapper[name].default!r}, C {value!r}"
    return settings, ""


def _known_qps() -> list[tuple[np.ndarray, ...]]:
    """A few 6-variable QPs like the controller's: hard and soft rows, contradicting, box only."""
    rng = np.random.default_rng(20260101)
    n = 6
    M = rng.normal(size=(n, n))
    H = M @ M.T + np.eye(n)
    f = rng.normal(size=n)
    A = rng.normal(size=(4, n))
    box_upper, box_lower = np.ones(n), -np.ones(n)
    rows = np.array([0.5, 0.2, -0.1, 0.3])
    sense = np.zeros(n + 4, dtype=np.int32)
    contradicting = np.zeros(n + 4, dtype=np.int32)
    sense[n + 2 :] = 8
    contradicting[n:] = 8
    return [
        (H, f, A, np.r_[box_upper, rows], np.r_[box_lower, rows - 1.0], sense),
        # the same two soft rows asked into [5, 9] and into [-9, -5]: relaxed (exitflag 2)
        (H, f, np.r_[A[:2], A[:2]], np.r_[box_upper, 9, 9, -5, -5], np.r_[box_lower, 5, 5, -9, -9],
         contradicting),
        (H, f, np.zeros((0, n)), box_upper, box_lower, np.zeros(n, dtype=np.int32)),
    ]  # fmt: skip


def _solve_known_qps(
    defaults: np.ndarray, problem_dtype: np.dtype[Any], result_dtype: np.dtype[Any]
) -> str:
    """The known QPs through the kernel against daqp.solve: what differs ('' when nothing)."""
    _, address = _symbols()
    for rho_soft, primal_tol in ((1e-3, 1e-9), (1e-6, 1e-6)):
        for H, f, A, bupper, blower, sense in _known_qps():
            x_ref, fval, exitflag_ref, info = daqp.solve(
                H, f, A, bupper, blower, sense.copy(), rho_soft=rho_soft, primal_tol=primal_tol
            )
            if exitflag_ref <= 0:
                return f"a known QP failed in daqp.solve (exitflag {exitflag_ref})"
            problem, result = np.zeros(1, problem_dtype), np.zeros(1, result_dtype)
            settings = _copy(defaults)
            set_settings(settings, rho_soft, primal_tol)
            x, lam = np.zeros(len(f)), np.zeros(len(bupper))
            exitflag, iterations = quadprog(
                address, problem, settings, result, H, f, A, bupper, blower, sense.copy(), x, lam
            )
            got = (exitflag, iterations, int(result[0]["nodes"]), float(result[0]["fval"]))
            wanted = (exitflag_ref, info["iterations"], info["nodes"], fval)
            if got != wanted:
                return f"a known QP gives (exitflag, iter, nodes, fval) {got}, daqp.solve {wanted}"
            if not (np.array_equal(x, x_ref) and np.array_equal(lam, info["lam"])):
                return "a known QP gives another x or lam than daqp.solve"
            if np.any(result.view(np.uint8)[_end(result_dtype) :]):
                return "daqp_quadprog writes past the known result fields"
    return ""


def check_layout(
    settings_dtype: np.dtype[Any] = SETTINGS_DTYPE,
    problem_dtype: np.dtype[Any] = PROBLEM_DTYPE,
    result_dtype: np.dtype[Any] = RESULT_DTYPE,
) -> str:
    """Why the installed daqp's structs do not match these layouts; '' when they verifiably do.

    The settings are decoded without calling the solver; only if they match are the known QPs
    solved through the kernel (with these layouts) and compared with daqp.solve to the bit.
    """
    try:
        version = importlib.metadata.version("daqp")
        if version not in VERIFIED_VERSIONS:
            return f"daqp {version}: struct layouts verified only for {VERIFIED_VERSIONS}"
        defaults, reason = _default_settings(settings_dtype)
        return reason or _solve_known_qps(defaults, problem_dtype, result_dtype)
    except Exception as error:  # any failure at all means: use daqp.solve
        return f"layout check failed: {error!r}"


UNAVAILABLE_REASON: str = check_layout()
#: True when the kernel path verifiably gives daqp.solve's results on this installation.
AVAILABLE: bool = not UNAVAILABLE_REASON
#: daqp_quadprog's address in this process (0 when not AVAILABLE); pass it to `quadprog`.
QUADPROG_ADDRESS: int = _symbols()[1] if AVAILABLE else 0
_DEFAULT_SETTINGS: np.ndarray = _default_settings(SETTINGS_DTYPE)[0] if AVAILABLE else np.zeros(0)
_DEFAULT_RHO_SOFT = float(_DEFAULT_SETTINGS[0]["rho_soft"]) if AVAILABLE else 0.0
_DEFAULT_PRIMAL_TOL = float(_DEFAULT_SETTINGS[0]["primal_tol"]) if AVAILABLE else 0.0


def make_buffers(rho_soft: float | None = None, primal_tol: float | None = None) -> Buffers:
    """Fresh problem/settings/result structs for `quadprog`; settings start at daqp's defaults."""
    if not AVAILABLE:
        raise RuntimeError(f"qp_direct is unavailable: {UNAVAILABLE_REASON}")
    settings = _copy(_DEFAULT_SETTINGS)
    set_settings(settings, rho_soft, primal_tol)
    return Buffers(np.zeros(1, PROBLEM_DTYPE), settings, np.zeros(1, RESULT_DTYPE))


@njit(cache=True)
def _solve_with(
    address: int,
    problem: np.ndarray,
    settings: np.ndarray,
    result: np.ndarray,
    rho_soft: float,
    primal_tol: float,
    H: np.ndarray,
    f: np.ndarray,
    A: np.ndarray,
    bupper: np.ndarray,
    blower: np.ndarray,
    sense: np.ndarray,
    x: np.ndarray,
    lam: np.ndarray,
) -> tuple[int, int]:  # pragma: no cover - compiled
    """`quadprog` with the two settings `solve` takes: one dispatch from Python, not three."""
    settings[0].rho_soft = rho_soft
    settings[0].primal_tol = primal_tol
    return quadprog(address, problem, settings, result, H, f, A, bupper, blower, sense, x, lam)


_thread = threading.local()  # `solve`'s struct buffers, one set per thread


def solve(
    H: np.ndarray,
    f: np.ndarray,
    A: np.ndarray,
    bupper: np.ndarray,
    blower: np.ndarray,
    sense: np.ndarray | None = None,
    *,
    rho_soft: float | None = None,
    primal_tol: float | None = None,
) -> tuple[np.ndarray, int, int, np.ndarray]:
    """`daqp.solve`'s (x (n,), exitflag, iterations, lam (m,)) through the kernel.

    Shapes as `quadprog`'s; sense None means all hard. None settings are daqp's defaults.
    Falls back to daqp.solve itself when not AVAILABLE (the same numbers, only slower).
    """
    if sense is None:
        sense = np.zeros(len(bupper), dtype=np.int32)
    if not AVAILABLE:
        options = {"rho_soft": rho_soft, "primal_tol": primal_tol}
        kwargs = {key: value for key, value in options.items() if value is not None}
        x, _, exitflag, info = daqp.solve(H, f, A, bupper, blower, sense, **kwargs)
        return x, int(exitflag), int(info["iterations"]), info["lam"]
    buffers = getattr(_thread, "buffers", None)
    if buffers is None:
        buffers = _thread.buffers = make_buffers()
    H = np.ascontiguousarray(H, dtype=np.float64)
    bupper = np.ascontiguousarray(bupper, dtype=np.float64)
    x, lam = np.zeros(H.shape[0]), np.zeros(bupper.shape[0])
    exitflag, iterations = _solve_with(
        QUADPROG_ADDRESS,
        buffers.problem,
        buffers.settings,
        buffers.result,
        _DEFAULT_RHO_SOFT if rho_soft is None else rho_soft,
        _DEFAULT_PRIMAL_TOL if primal_tol is None else primal_tol,
        H,
        np.ascontiguousarray(f, dtype=np.float64),
        np.ascontiguousarray(A, dtype=np.float64),
        bupper,
        np.ascontiguousarray(blower, dtype=np.float64),
        np.ascontiguousarray(sense, dtype=np.int32),
        x,
        lam,
    )
    return x, exitflag, iterations, lam


def warm_up() -> None:
    """Compile (or load from the cache) the signatures `solve` uses (the tests' entry; the
    controller calls `quadprog` inside `step_kernels.solve_and_report`, warmed up there)."""
    if not AVAILABLE:
        return
    n = 6
    H, f, box = np.eye(n), np.zeros(n), np.ones(n)
    for rows in (0, 2):  # a (0, n) A is C-contiguous too: one signature, checked both ways
        solve(H, f, np.ones((rows, n)), np.r_[box, np.ones(rows)], -np.r_[box, np.ones(rows)])
