r"""Compiled kernels (numba) of the control step's rows: a handful of loops over small arrays.

Each numpy call costs about a microsecond whatever its size, and a cycle's rows are a few dozen
numbers: the per-cycle work of `app.row_stack.RowStack.fill` and of the fixtures' bound row
kernels (`Fixture.bind_rows`) is therefore written here as plain loops, one compiled call each
(about half a microsecond to enter). They compute the same formulas as the numpy code they
replace, in IEEE double precision without fast-math (the results differ from numpy's at most by
the rounding of a reordered sum; tests/test_speed_rows.py compares them to 1e-15).

Every kernel is compiled once (cached on disk by numba) and called once at import
(`warm_up`), so that the 500 Hz loop never waits for a compilation. Arrays are float64 unless
named otherwise (int64 index arrays); none is allocated per call.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: Below this a row's norm is taken as zero (the row is left unscaled).
TINY = 1e-9
#: Samples per block of a curve's table (`sample_blocks`).
BLOCK = 32


def sample_blocks(samples: np.ndarray) -> np.ndarray:
    """``(ceil(N / BLOCK), 4)``: per block of BLOCK consecutive samples (``(N, 3)`` [m]) the
    centre of its bounding box and the radius [m] of a ball about it holding them all."""
    blocks = []
    for start in range(0, len(samples), BLOCK):
        chunk = samples[start : start + BLOCK]
        centre = 0.5 * (chunk.min(axis=0) + chunk.max(axis=0))
        radius = float(np.sqrt(((chunk - centre) ** 2).sum(axis=1)).max())
        blocks.append((*centre.tolist(), radius * (1.0 + 1e-12) + 1e-15))
    return np.array(blocks, dtype=float).reshape(-1, 4)


@njit(cache=True, error_model="numpy")
def product_rows(L: np.ndarray, J: np.ndarray, P: np.ndarray, rows: np.ndarray) -> None:
    """``P[r] = L[r] @ J`` for the rows ``r`` listed.

    Args:
        L: ``(r, 6)`` rows on a frame's 6-D increment ``[Δp; Δα]`` ([1] or [1/m]).
        J: ``(6, nv)`` that frame's world-frame Jacobian ([m/rad] over [rad/rad]).
        P: ``(r, nv)`` output, written at the listed rows only.
        rows: int64 indices into L and P.
    """
    nv = J.shape[1]
    for r in rows:
        for j in range(nv):
            total = 0.0
            for k in range(6):
                total += L[r, k] * J[k, j]
            P[r, j] = total


@njit(cache=True, error_model="numpy")
def affine_h(H3: np.ndarray, c: np.ndarray, p: np.ndarray, h: np.ndarray) -> None:
    """``h = c − H3 p`` of affine rows (`Fixture.affine_rows`).

    Args:
        H3: ``(m, 3)`` the rows' Δp part.
        c: ``(m,)`` their constants [m].
        p: ``(3,)`` the frame's position [m].
        h: ``(m,)`` output [m].
    """
    for i in range(h.shape[0]):
        h[i] = c[i] - (H3[i, 0] * p[0] + H3[i, 1] * p[1] + H3[i, 2] * p[2])


@njit(cache=True, error_model="numpy")
def fill_stack(
    L: np.ndarray,
    J: np.ndarray,
    P: np.ndarray,
    main_rows: np.ndarray,
    p: np.ndarray,
    c: np.ndarray,
    affine: np.ndarray,
    h: np.ndarray,
    bounds: np.ndarray,
    approach: float,
    recovery: float,
) -> None:
    """The generic part of `RowStack.fill`, once every fixture has written its own rows.

    1. ``h[i] = c[i] − H[i, :3] p`` for the affine rows on the controller's frame;
    2. ``P[r] = L[r] J`` for the head rows and the rows on the controller's frame;
    3. the velocity damper ``h = max(h, approach·h)`` (skipped when approach is 1);
    4. the bounded return: a slot whose largest ``h`` exceeds ``recovery`` is lowered by the
       excess, all its rows alike (the largest as Python's ``max``: the first, then any greater).

    Args:
        L: ``(head + m, 6)`` the caller's head rows, then the fixtures' rows H.
        J: ``(6, nv)`` the controller's frame's Jacobian.
        P: ``(head + m, nv)`` output: head product, then A.
        main_rows: int64 rows of L (head ones included) on the controller's frame.
        p: ``(3,)`` the controller's frame position [m] (unread without affine rows).
        c: ``(m,)`` constants of the affine rows [m].
        affine: int64 indices into h of the affine rows on the controller's frame.
        h: ``(m,)`` the rows' lower bounds [m or rad], refined in place.
        bounds: int64 ``(slots + 1,)``: slot i owns rows ``bounds[i]:bounds[i + 1]``.
        approach: The damper's fraction, in (0, 1].
        recovery: The largest closing per cycle [m or rad].
    """
    head = L.shape[0] - h.shape[0]
    for i in affine:
        r = head + i
        h[i] = c[i] - (L[r, 0] * p[0] + L[r, 1] * p[1] + L[r, 2] * p[2])
    product_rows(L, J, P, main_rows)
    if approach != 1.0:
        for i in range(h.shape[0]):
            damped = h[i] * approach
            if damped > h[i]:
                h[i] = damped
    for s in range(bounds.shape[0] - 1):
        start, stop = bounds[s], bounds[s + 1]
        worst = h[start] if stop > start else 0.0
        for i in range(start + 1, stop):
            if h[i] > worst:
                worst = h[i]
        if worst > recovery:
            excess = worst - recovery
            for i in range(start, stop):
                h[i] -= excess


@njit(cache=True, error_model="numpy")
def direction_rows(
    linear: np.ndarray,
    R: np.ndarray,
    col: int,
    sin_eps: float,
    H_out: np.ndarray,
    h_out: np.ndarray,
) -> None:
    """The direction fixture's ``n + 1`` rows (`app.fixtures.direction`), on Δα only.

    With ``ℓ = R[:, col]`` and ``v = linear ℓ``: row i is ``v[4i:4i+3]`` and its bound
    ``v[4i+3] − sin ε``, both divided by ``‖u_i × ℓ‖ = sqrt(1 − min((u_i·ℓ)², 1))``
    (``u_i·ℓ = v[4n+i]``; unscaled below `TINY`); the last row is ``v[5n:5n+3]`` (ℓ × ℓ^d),
    bound ``−v[5n+3]`` (−ℓ^d·ℓ), divided by its norm when above TINY.

    Args:
        linear: ``(5n + 4, 3)`` the fixture's stacked linear maps of ℓ.
        R: ``(3, 3)`` the frame's rotation matrix.
        col: The frame axis ℓ (0, 1, 2).
        sin_eps: sin ε.
        H_out: ``(n + 1, 6)`` output; only columns 3: are written.
        h_out: ``(n + 1,)`` output (sines, ≈ [rad]).
    """
    n = h_out.shape[0] - 1
    lx, ly, lz = R[0, col], R[1, col], R[2, col]
    for i in range(n):
        k = 4 * i
        d = 4 * n + i
        dot = linear[d, 0] * lx + linear[d, 1] * ly + linear[d, 2] * lz
        square = dot * dot
        if square > 1.0:
            square = 1.0
        norm = math.sqrt(1.0 - square)
        if norm <= TINY:  # rare: ℓ along u_i
            norm = 1.0
        for j in range(3):
            v = linear[k + j, 0] * lx + linear[k + j, 1] * ly + linear[k + j, 2] * lz
            H_out[i, 3 + j] = v / norm
        v = linear[k + 3, 0] * lx + linear[k + 3, 1] * ly + linear[k + 3, 2] * lz
        h_out[i] = (v - sin_eps) / norm
    k = 5 * n
    cx = linear[k, 0] * lx + linear[k, 1] * ly + linear[k, 2] * lz
    cy = linear[k + 1, 0] * lx + linear[k + 1, 1] * ly + linear[k + 1, 2] * lz
    cz = linear[k + 2, 0] * lx + linear[k + 2, 1] * ly + linear[k + 2, 2] * lz
    along = linear[k + 3, 0] * lx + linear[k + 3, 1] * ly + linear[k + 3, 2] * lz
    cn = math.sqrt(cx * cx + cy * cy + cz * cz)
    scale = cn if cn > TINY else 1.0
    H_out[n, 3] = cx / scale
    H_out[n, 4] = cy / scale
    H_out[n, 5] = cz / scale
    h_out[n] = -along / scale


@njit(cache=True, error_model="numpy")
def _piece(s: float, breaks: np.ndarray, E: np.ndarray, out: np.ndarray) -> None:
    """``out = [γ(s), γ'(s), γ''(s)]`` (3, 3) from the polynomial piece containing s."""
    lo, hi = 0, breaks.shape[0]
    while lo < hi:  # bisect.bisect_right
        mid = (lo + hi) // 2
        if s < breaks[mid]:
            hi = mid
        else:
            lo = mid + 1
    i = min(max(lo - 1, 0), breaks.shape[0] - 2)
    ds = s - breaks[i]
    out[...] = 0.0
    for q in range(E.shape[2]):  # each sum in the order of q, as ``ds ** q @ E[i]``
        power = ds ** float(q)
        for order in range(3):
            for axis in range(3):
                out[order, axis] += power * E[i, order, q, axis]


@njit(cache=True, error_model="numpy")
def _sample_value(p: np.ndarray, samples: np.ndarray, samples_sq: np.ndarray, j: int) -> float:
    """``‖γ_j‖² − 2 γ_j·p``: the squared distance to sample j, less ‖p‖²."""
    return samples_sq[j] - 2.0 * (
        samples[j, 0] * p[0] + samples[j, 1] * p[1] + samples[j, 2] * p[2]
    )


@njit(cache=True, error_model="numpy")
def closest_sample(
    p: np.ndarray, samples: np.ndarray, samples_sq: np.ndarray, blocks: np.ndarray
) -> int:
    """``np.argmin(samples_sq − 2 samples @ p)``: the first of the smallest, or the first NaN.

    Blocks whose ball (`sample_blocks`) lies farther from p than the best sample so far, by
    more than the rounding of the values, cannot hold the minimum or a tie with it, and are
    skipped: the block nearest p is searched first, then the others in order. A point that is
    not finite, or so large that the values could overflow, is searched sample by sample.

    Args:
        p: ``(3,)`` query point [m].
        samples: ``(N, 3)`` the table [m]; samples_sq ``(N,)`` its squared norms [m²].
        blocks: ``(ceil(N / BLOCK), 4)`` the blocks' balls, `sample_blocks`.
    """
    n = samples.shape[0]
    p_sq = p[0] * p[0] + p[1] * p[1] + p[2] * p[2]
    if not p_sq < 1e200:  # NaN, inf or huge: numpy's argmin, the first NaN included
        j, best = 0, _sample_value(p, samples, samples_sq, 0)
        for index in range(n):
            value = _sample_value(p, samples, samples_sq, index)
            if value != value:
                return index
            if value < best:
                best, j = value, index
        return j
    count = blocks.shape[0]
    bound = np.empty(count)  # a lower bound of each block's values
    first, reach = 0, 0.0
    for b in range(count):
        cx, cy, cz, radius = blocks[b, 0], blocks[b, 1], blocks[b, 2], blocks[b, 3]
        dx, dy, dz = cx - p[0], cy - p[1], cz - p[2]
        gap = max(math.sqrt(dx * dx + dy * dy + dz * dz) - radius, 0.0)
        bound[b] = gap * gap - p_sq
        if bound[b] < bound[first]:
            first = b
        reach = max(reach, math.sqrt(cx * cx + cy * cy + cz * cz) + radius)  # ≥ every ‖γ_j‖
    margin = 1e-10 * (1.0 + p_sq + reach * reach)  # far above the values' rounding
    j = first * BLOCK
    best = _sample_value(p, samples, samples_sq, j)
    for index in range(j + 1, min(j + BLOCK, n)):
        value = _sample_value(p, samples, samples_sq, index)
        if value < best:
            best, j = value, index
    for b in range(count):
        if b == first or bound[b] > best + margin:
            continue
        for index in range(b * BLOCK, min(b * BLOCK + BLOCK, n)):
            value = _sample_value(p, samples, samples_sq, index)
            if value < best or (value == best and index < j):
                best, j = value, index
    return j


@njit(cache=True, error_model="numpy")
def curve_closest(
    p: np.ndarray,
    samples: np.ndarray,
    samples_sq: np.ndarray,
    blocks: np.ndarray,
    grid: np.ndarray,
    breaks: np.ndarray,
    E: np.ndarray,
    length: float,
    found: np.ndarray,
) -> None:
    """The curve fixture's closest point (`CurveFixture.closest`), into ``found``.

    Global search over the sampled table (smallest ``‖γ_j‖² − 2 γ_j·p``, the first if tied:
    `closest_sample`), then safeguarded Newton (rtsafe, at most 40 steps) on ``½‖γ(s) − p‖²``
    in the bracket of the best sample, stopping when a step is below ``1e-13 (1 + length)``.

    Args:
        p: ``(3,)`` query point [m].
        samples: ``(N, 3)`` the curve at ``grid`` [m]; samples_sq ``(N,)`` their squared norms.
        blocks: The table's blocks (`sample_blocks`).
        grid: ``(N,)`` the sampled parameters [m].
        breaks: ``(pieces + 1,)`` the polynomial pieces' breakpoints [m].
        E: ``(pieces, 3, degree + 1, 3)`` the pieces' coefficients (`CurveFixture._rebuild`).
        length: The parameter range [m].
        found: ``(10,)`` output: p, then u [m], γ(u) [m] and the unit tangent γ'/‖γ'‖.
    """
    px, py, pz = p[0], p[1], p[2]
    j = closest_sample(p, samples, samples_sq, blocks)
    last = grid.shape[0] - 1
    a, b, s = grid[max(j - 1, 0)], grid[min(j + 1, last)], grid[j]
    tol = 1e-13 * (1.0 + length)
    local = np.empty((3, 3))
    for _ in range(40):
        _piece(s, breaks, E, local)
        ex, ey, ez = local[0, 0] - px, local[0, 1] - py, local[0, 2] - pz
        g1 = ex * local[1, 0] + ey * local[1, 1] + ez * local[1, 2]
        g2 = local[1, 0] * local[1, 0] + local[1, 1] * local[1, 1] + local[1, 2] * local[1, 2]
        g2 += ex * local[2, 0] + ey * local[2, 1] + ez * local[2, 2]
        if g1 > 0.0:
            b = s
        else:
            a = s
        s_new = s - g1 / g2 if g2 > 0.0 else np.nan
        if not (a <= s_new and s_new <= b):
            s_new = 0.5 * (a + b)
        if abs(s_new - s) <= tol:
            break  # keep s, whose γ, γ' are at hand
        s = s_new
    found[0], found[1], found[2] = px, py, pz
    found[3] = s
    for axis in range(3):
        found[4 + axis] = local[0, axis]
    dx, dy, dz = local[1, 0], local[1, 1], local[1, 2]
    norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    if not norm > 1e-12:  # stationary point of the parametrisation: the sampled chord
        hi, lo = min(j + 1, last), max(j - 1, 0)
        dx = samples[hi, 0] - samples[lo, 0]
        dy = samples[hi, 1] - samples[lo, 1]
        dz = samples[hi, 2] - samples[lo, 2]
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
    found[7], found[8], found[9] = dx / norm, dy / norm, dz / norm


@njit(cache=True, error_model="numpy")
def _basis(x: float, y: float, z: float) -> tuple[float, float, float, float, float, float]:
    """`app.fixtures.polygon.basis_floats` of the unit axis (x, y, z): v1 then v2."""
    ax, ay, az = abs(x), abs(y), abs(z)
    if ax <= ay and ax <= az:  # Gram–Schmidt of the world axis least aligned with the axis
        a, b, c = 1.0 - x * x, -x * y, -x * z
    elif ay <= az:
        a, b, c = -y * x, 1.0 - y * y, -y * z
    else:
        a, b, c = -z * x, -z * y, 1.0 - z * z
    inv = 1.0 / math.sqrt(a * a + b * b + c * c)
    a, b, c = a * inv, b * inv, c * inv
    return a, b, c, y * c - z * b, z * a - x * c, x * b - y * a


@njit(cache=True, error_model="numpy")
def tangent_rows(
    t: np.ndarray,
    w: np.ndarray,
    eps: float,
    cs: np.ndarray,
    H_out: np.ndarray,
    h_out: np.ndarray,
) -> None:
    """Line rows about the unit axis t (`app.fixtures.polygon.tangent_line_rows`), in place.

    ``u_i = c_i v1 + s_i v2`` (``v1, v2`` of `basis_floats`): ``H = [−U, 0]``,
    ``h = U w − ε``.

    Args:
        t: ``(3,)`` unit axis of the line.
        w: ``(3,)`` offset of the frame from a point of the line [m].
        eps: Radius ε [m].
        cs: ``(n, 2)`` the polygon's ``[cos α_i, sin α_i]``.
        H_out: ``(n, 6)`` output.
        h_out: ``(n,)`` output [m].
    """
    a, b, c, e, f, g = _basis(t[0], t[1], t[2])
    d1 = a * w[0] + b * w[1] + c * w[2]
    d2 = e * w[0] + f * w[1] + g * w[2]
    for i in range(h_out.shape[0]):
        ci, si = cs[i, 0], cs[i, 1]
        H_out[i, 0] = ci * -a + si * -e
        H_out[i, 1] = ci * -b + si * -f
        H_out[i, 2] = ci * -c + si * -g
        H_out[i, 3] = 0.0
        H_out[i, 4] = 0.0
        H_out[i, 5] = 0.0
        h_out[i] = ci * d1 + si * d2 - eps


@njit(cache=True, error_model="numpy")
def curve_rows(
    p: np.ndarray,
    samples: np.ndarray,
    samples_sq: np.ndarray,
    blocks: np.ndarray,
    grid: np.ndarray,
    breaks: np.ndarray,
    E: np.ndarray,
    length: float,
    eps: float,
    eps_table: np.ndarray,
    cs: np.ndarray,
    H_out: np.ndarray,
    h_out: np.ndarray,
    found: np.ndarray,
) -> None:
    """The curve fixture's rows: `curve_closest`, then `tangent_rows` at the closest point.

    The radius is ``eps``, or with a non-empty ``eps_table`` (``(N,)`` [m], on ``grid``) its
    linear interpolation at u (``np.interp``). Other arguments as in those two kernels.
    """
    curve_closest(p, samples, samples_sq, blocks, grid, breaks, E, length, found)
    radius = eps if eps_table.shape[0] == 0 else np.interp(found[3], grid, eps_table)
    w = np.empty(3)
    for axis in range(3):
        w[axis] = p[axis] - found[4 + axis]
    tangent_rows(found[7:10], w, radius, cs, H_out, h_out)


@njit(cache=True, error_model="numpy")
def rcm_rows(
    p: np.ndarray,
    R: np.ndarray,
    col: int,
    point: np.ndarray,
    eps: float,
    cs: np.ndarray,
    H_out: np.ndarray,
    h_out: np.ndarray,
) -> None:
    """The remote centre of motion's rows (`app.fixtures.rcm.RcmFixture.rows`), in place.

    With the tool axis ``a = R[:, col]``, ``w = p − P``, ``t = a·w`` and ``v1, v2`` of
    `_basis` (a): ``H = [c s] [[−v1, t v2], [−v2, −t v1]]``, ``h = [c s] [v1·w; v2·w] − ε``.

    Args:
        p: ``(3,)`` the frame's position [m].
        R: ``(3, 3)`` its rotation matrix.
        col: The tool axis (0, 1, 2).
        point: ``(3,)`` the centre P [m].
        eps: Radius ε [m].
        cs: ``(n, 2)`` the polygon's ``[cos α_i, sin α_i]``.
        H_out: ``(n, 6)`` output.
        h_out: ``(n,)`` output [m].
    """
    ax, ay, az = R[0, col], R[1, col], R[2, col]
    wx, wy, wz = p[0] - point[0], p[1] - point[1], p[2] - point[2]
    t = ax * wx + ay * wy + az * wz
    a, b, c, e, f, g = _basis(ax, ay, az)
    d1 = a * wx + b * wy + c * wz
    d2 = e * wx + f * wy + g * wz
    for i in range(h_out.shape[0]):
        ci, si = cs[i, 0], cs[i, 1]
        H_out[i, 0] = ci * -a + si * -e
        H_out[i, 1] = ci * -b + si * -f
        H_out[i, 2] = ci * -c + si * -g
        H_out[i, 3] = ci * (t * e) + si * (-t * a)
        H_out[i, 4] = ci * (t * f) + si * (-t * b)
        H_out[i, 5] = ci * (t * g) + si * (-t * c)
        h_out[i] = ci * d1 + si * d2 - eps


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel for the arrays the step passes."""
    L, J, P = np.zeros((7, 6)), np.zeros((6, 6)), np.zeros((7, 6))
    rows, none = np.arange(7, dtype=np.int64), np.zeros(0, dtype=np.int64)
    h, p = np.zeros(1), np.zeros(3)
    product_rows(L, J, P, rows)
    fill_stack(L, J, P, rows, p, h, none, h, np.array([0, 1]), 0.5, 1e-4)
    affine_h(L[:1, :3], h, p, h)
    direction_rows(np.zeros((9, 3)), np.eye(3), 2, 0.0, L[:2], L[0, :2])
    N = 4
    grid = np.linspace(0.0, 1.0, N)
    samples = np.column_stack((grid, grid, grid))
    E = np.zeros((1, 3, 2, 3))
    found, cs = np.zeros(10), np.ones((2, 2))
    rcm_rows(p, np.eye(3), 2, p, 1.0, cs, L[:2], h[:1])
    blocks, breaks = sample_blocks(samples), np.array([0.0, 1.0])
    closest_sample(p, samples, grid, blocks)
    curve_closest(p, samples, grid, blocks, grid, breaks, E, 1.0, found)
    for table in (np.zeros(0), grid):
        curve_rows(
            p, samples, grid, blocks, grid, breaks, E, 1.0, 1.0, table, cs, L[:2], h[:1], found
        )


warm_up()
