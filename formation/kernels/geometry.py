"""Robot-box clearance to obstacle boxes in compiled code: the Minkowski-polygon signed distance of
formation.geometry.World, pair by pair, with the same arithmetic as its numpy form had (tested
against FCL and the numpy oracle).

A world reaches the kernels as three arrays (World.kernel_arrays):
  obs (OBS_COLS, K): a row per quantity, a column per obstacle (so that a loop over the obstacles
      reads one row in order): [axis-aligned?, centre x, y, Minkowski half-size x, y, bounding box
      lo x, y, hi x, y, vertical gap dz, dz^2, polygon vertex count];
  poly (K, 8, POLY_COLS): per polygon vertex [vertex x, y, edge x, y, 1/|edge|^2, outward normal x,
      y, normal . vertex], padded to 8 vertices (padding: the first vertex, a zero edge, offset inf);
  box (4,): the box of allowed robot centres [x lo, y lo, x hi, y hi].
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import cast

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

OBS_COLS = 12
POLY_COLS = 8
INF = math.inf
PW_BLOCK = 128  # numpy's pairwise summation block


@intrinsic
def _fma(typingctx, a, b, c):  # type: ignore[no-untyped-def]
    """a * b + c rounded once (LLVM's fma): how numpy's matrix products accumulate here (OpenBLAS),
    so a kernel that accumulates so sums as they did."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        d = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(fn, args)

    return sig, codegen


fma = cast(Callable[[float, float, float], float], _fma)


@njit(cache=True, nogil=True)
def _block_sum(a: np.ndarray, start: int, n: int) -> float:
    """numpy's pairwise summation of up to PW_BLOCK values: sequential below 8, else eight
    accumulators combined pairwise, then the rest."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[start + i]
        return res
    r0, r1, r2, r3 = a[start], a[start + 1], a[start + 2], a[start + 3]
    r4, r5, r6, r7 = a[start + 4], a[start + 5], a[start + 6], a[start + 7]
    i = 8
    while i < n - (n % 8):
        j = start + i
        r0 += a[j]
        r1 += a[j + 1]
        r2 += a[j + 2]
        r3 += a[j + 3]
        r4 += a[j + 4]
        r5 += a[j + 5]
        r6 += a[j + 6]
        r7 += a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[start + i]
        i += 1
    return res


@njit(cache=True, nogil=True)
def pairwise_sum(a: np.ndarray, start: int, n: int) -> float:
    """sum(a[start:start + n]) in numpy's order (pairwise summation: blocks of PW_BLOCK, halves
    above), so a sum here equals numpy's bit for bit. Iterative: numba's cache cannot keep a
    recursive function (numba issue 6061)."""
    if n <= PW_BLOCK:
        return _block_sum(a, start, n)
    stack = np.empty((64, 3), dtype=np.int64)  # (start, n, combine?)
    vals = np.empty(64)
    top, vtop = 1, 0
    stack[0, 0], stack[0, 1], stack[0, 2] = start, n, 0
    while top:
        top -= 1
        s, m, combine = stack[top, 0], stack[top, 1], stack[top, 2]
        if combine:
            vals[vtop - 2] = vals[vtop - 2] + vals[vtop - 1]
            vtop -= 1
        elif m <= PW_BLOCK:
            vals[vtop] = _block_sum(a, s, m)
            vtop += 1
        else:
            m2 = m // 2
            m2 -= m2 % 8
            stack[top, 0], stack[top, 1], stack[top, 2] = s, m, 1
            stack[top + 1, 0], stack[top + 1, 1], stack[top + 1, 2] = s + m2, m - m2, 0
            stack[top + 2, 0], stack[top + 2, 1], stack[top + 2, 2] = s, m2, 0
            top += 3
    return vals[0]


@njit(cache=True, nogil=True)
def in_box(px: float, py: float, box: np.ndarray) -> bool:
    """Is a robot centred at (px, py) with its whole footprint inside the bounds?"""
    return px >= box[0] and py >= box[1] and px <= box[2] and py <= box[3]


@njit(cache=True, nogil=True)
def gap2(px: float, py: float, k: int, obs: np.ndarray) -> float:
    """Squared distance from (px, py) to obstacle k's Minkowski bounding box, with the vertical gap:
    a lower bound of the clearance squared."""
    gx = max(max(obs[5, k] - px, px - obs[7, k]), 0.0)
    gy = max(max(obs[6, k] - py, py - obs[8, k]), 0.0)
    return gx * gx + gy * gy + obs[10, k]


@njit(cache=True, nogil=True)
def obstacles_near(obs: np.ndarray, lox: float, loy: float, hix: float, hiy: float, cap: float, out: np.ndarray) -> int:
    """The obstacles whose Minkowski bounding box (with the vertical gap) comes within cap of the
    box [lox, hix] x [loy, hiy] of robot centres: their indices in out[:count]; returns count. No
    other obstacle comes within cap of a robot centred in that box (`gap2` bounds the clearance)."""
    count = 0
    for k in range(obs.shape[1]):
        gx = max(max(obs[5, k] - hix, lox - obs[7, k]), 0.0)
        gy = max(max(obs[6, k] - hiy, loy - obs[8, k]), 0.0)
        if gx * gx + gy * gy + obs[10, k] < cap * cap:
            out[count] = k
            count += 1
    return count


@njit(cache=True, nogil=True)
def pair(px: float, py: float, k: int, obs: np.ndarray, poly: np.ndarray) -> tuple[float, float, float]:
    """Clearance of a robot at (px, py) to obstacle k (< 0: penetration depth in the plane) and its
    gradient, the unit direction that increases it fastest."""
    if obs[0, k] > 0.5:  # axis-aligned: the Minkowski sum is a box
        rx, ry = px - obs[1, k], py - obs[2, k]
        qx, qy = abs(rx) - obs[3, k], abs(ry) - obs[4, k]
        qpx, qpy = max(qx, 0.0), max(qy, 0.0)
        out = math.sqrt(qpx * qpx + qpy * qpy)
        d = out + min(max(qx, qy), 0.0)
        sx = 1.0 if rx >= 0 else -1.0
        sy = 1.0 if ry >= 0 else -1.0
        if out > 0:
            gx, gy = sx * qpx / out, sy * qpy / out
        elif qx >= qy:
            gx, gy = sx * 1.0, sy * 0.0
        else:
            gx, gy = sx * 0.0, sy * 1.0
    else:
        best2 = INF
        dbx, dby = 0.0, 0.0
        sd_max, eb = -INF, 0
        for j in range(8):
            relx, rely = px - poly[k, j, 0], py - poly[k, j, 1]
            ex, ey = poly[k, j, 2], poly[k, j, 3]
            t = min(max((relx * ex + rely * ey) * poly[k, j, 4], 0.0), 1.0)
            dx, dy = relx - t * ex, rely - t * ey
            dist2 = dx * dx + dy * dy
            if dist2 < best2:
                best2, dbx, dby = dist2, dx, dy
            sd = (poly[k, j, 5] * px + poly[k, j, 6] * py) - poly[k, j, 7]
            if sd > sd_max:
                sd_max, eb = sd, j
        d_out = math.sqrt(best2)
        if sd_max <= 0.0:
            d, gx, gy = sd_max, poly[k, eb, 5], poly[k, eb, 6]
        else:
            div = d_out if d_out > 0 else 1.0
            d, gx, gy = d_out, dbx / div, dby / div
    dz = obs[9, k]
    if dz > 0:
        dp = max(d, 0.0)
        d3 = math.sqrt(dp * dp + dz * dz)
        scale = dp / d3 if d3 > 0 else 0.0
        gx, gy, d = gx * scale, gy * scale, d3
    return d, gx, gy


@njit(cache=True, nogil=True)
def clearance_near(px: float, py: float, obs: np.ndarray, poly: np.ndarray, cap: float, first: int) -> tuple[float, int]:
    """min(clearance of a robot at (px, py) over every obstacle, cap), exact below cap (inf without
    obstacles and cap = inf), and the obstacle that gives it (-1: none below cap). Obstacle `first`
    (say, the nearest to a robot beside this one) is measured first; then only the obstacles whose
    bounding box is nearer than the cap (as the numpy form measured them) and than the least
    clearance found so far (+ 1e-9 m, so that a rounding of a box's distance never leaves out an
    obstacle that ties). The order changes which are measured, not the least."""
    best, kbest = INF, -1
    cap2 = cap * cap
    k_count = obs.shape[1]
    if 0 <= first < k_count and gap2(px, py, first, obs) < cap2:
        best, kbest = pair(px, py, first, obs, poly)[0], first
    for k in range(k_count):
        if k == first:
            continue
        g2 = gap2(px, py, k, obs)
        if not g2 < cap2:
            continue
        if best > 0.0:
            lim = best + 1e-9
            if g2 >= lim * lim:
                continue
        elif g2 > 0.0:
            continue  # a penetration is below anything an obstacle box away can give
        d = pair(px, py, k, obs, poly)[0]
        if d < best:
            best, kbest = d, k
    return min(best, cap), kbest


@njit(cache=True, nogil=True)
def clearance(px: float, py: float, obs: np.ndarray, poly: np.ndarray, cap: float) -> float:
    """min(clearance of a robot at (px, py) over every obstacle, cap): exact below cap (inf without
    obstacles and cap = inf); see `clearance_near`."""
    return clearance_near(px, py, obs, poly, cap, -1)[0]


@njit(cache=True, nogil=True)
def clearances(p: np.ndarray, obs: np.ndarray, poly: np.ndarray, cap: float) -> np.ndarray:
    """`clearance` of robots at points p (M, 2) -> (M,); each point's search starts at the obstacle
    nearest the point before it (points in a batch lie near each other)."""
    out = np.empty(p.shape[0])
    k = -1
    for i in range(p.shape[0]):
        out[i], found = clearance_near(p[i, 0], p[i, 1], obs, poly, cap, k)
        if found >= 0:
            k = found
    return out


@njit(cache=True, nogil=True)
def clearance_matrix(p: np.ndarray, obs: np.ndarray, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-obstacle clearance (M, K) of robots at points p (M, 2) and its gradient (M, K, 2)."""
    m, k = p.shape[0], obs.shape[1]
    d = np.empty((m, k))
    g = np.empty((m, k, 2))
    for i in range(m):
        for j in range(k):
            d[i, j], g[i, j, 0], g[i, j, 1] = pair(p[i, 0], p[i, 1], j, obs, poly)
    return d, g


@njit(cache=True, nogil=True)
def closer_than(p: np.ndarray, obs: np.ndarray, poly: np.ndarray, c: float) -> np.ndarray:
    """Where a robot at p (M, 2) has a clearance below c (c < 0: penetrates deeper than -c)."""
    out = np.zeros(p.shape[0], dtype=np.bool_)
    for i in range(p.shape[0]):
        for k in range(obs.shape[1]):
            if obs[9, k] > 0 and obs[9, k] >= c:
                continue  # above or below the robots: clearance >= the vertical gap >= c
            px, py = p[i, 0], p[i, 1]
            if not (obs[5, k] - c < px < obs[7, k] + c and obs[6, k] - c < py < obs[8, k] + c):
                continue
            if pair(px, py, k, obs, poly)[0] < c:
                out[i] = True
                break
    return out


@njit(cache=True, nogil=True)
def boxes_clear(lo: np.ndarray, hi: np.ndarray, obs: np.ndarray, margin: float) -> np.ndarray:
    """For axis-aligned regions [lo, hi] (M, 2) of robot centres: True where every robot in the
    region is certainly more than `margin` from every obstacle (the region's distance to each
    obstacle's bounding box, with the vertical gap, bounds the clearance from below)."""
    out = np.ones(lo.shape[0], dtype=np.bool_)
    m2 = margin * margin
    for i in range(lo.shape[0]):
        for k in range(obs.shape[1]):
            gx = max(max(obs[5, k] - hi[i, 0], lo[i, 0] - obs[7, k]), 0.0)
            gy = max(max(obs[6, k] - hi[i, 1], lo[i, 1] - obs[8, k]), 0.0)
            if not gx * gx + gy * gy + obs[10, k] > m2:
                out[i] = False
                break
    return out


@njit(cache=True, nogil=True)
def formation_fits(px: float, py: float, offsets: np.ndarray, obs: np.ndarray, poly: np.ndarray, box: np.ndarray, c_s: float) -> bool:
    """Do all robots of a formation (offsets (N, 2)) with the leader at (px, py) stand inside the
    bounds with a clearance of at least c_s?"""
    n = offsets.shape[0]
    for i in range(n):
        if not in_box(px + offsets[i, 0], py + offsets[i, 1], box):
            return False
    if obs.shape[1]:
        for i in range(n):
            if not clearance(px + offsets[i, 0], py + offsets[i, 1], obs, poly, c_s) >= c_s:
                return False
    return True
