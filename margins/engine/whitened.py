"""The whitened (Mahalanobis) distance from a point to a voxel cell, exactly, and the search for
the nearest cell of a structure under a per-voxel metric: the analytic engine's shared bound
(margins.engine.analytic) measures to the cells the hit test counts, not to face midpoints.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


def box_distance2(c: np.ndarray, A: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """min over y in the unit cell around each candidate centre (K, k, 3) of (y - c)^T A (y - c),
    with c (K, 3) and A (K, 3, 3) positive definite, all in index units: the squared whitened
    distance to each cell, exactly. The minimiser of a convex quadratic over a box is the
    unconstrained minimiser of the quadratic restricted to one face pattern (each coordinate free,
    at its lower or at its upper bound: 27 patterns, interior to vertices) that lies in the box;
    every such feasible point is a point of the box, so the least of their values is the minimum."""
    out = np.empty(centres.shape[:2])
    _box_distance2_nb(np.ascontiguousarray(c, dtype=np.float64), np.ascontiguousarray(A, dtype=np.float64),
                      np.ascontiguousarray(centres, dtype=np.float64), out)
    return out


@nb.njit(cache=True, inline="always")
def _solve_free(A, r, free, nf):
    """Set r[free] to the minimiser of r^T A r with the other coordinates of r fixed
    (A_FF r_F = -A_FB r_B, Cramer's rule for 1-3 unknowns)."""
    b0 = b1 = b2 = 0.0
    for q in range(nf):
        i = free[q]
        acc = 0.0
        for j in range(3):
            fixed = True
            for t in range(nf):
                if free[t] == j:
                    fixed = False
            if fixed:
                acc -= A[i, j] * r[j]
        if q == 0:
            b0 = acc
        elif q == 1:
            b1 = acc
        else:
            b2 = acc
    if nf == 1:
        r[free[0]] = b0 / A[free[0], free[0]]
    elif nf == 2:
        i, j = free[0], free[1]
        det = A[i, i] * A[j, j] - A[i, j] * A[j, i]
        r[i] = (b0 * A[j, j] - A[i, j] * b1) / det
        r[j] = (A[i, i] * b1 - A[j, i] * b0) / det
    else:
        a00, a01, a02 = A[0, 0], A[0, 1], A[0, 2]
        a10, a11, a12 = A[1, 0], A[1, 1], A[1, 2]
        a20, a21, a22 = A[2, 0], A[2, 1], A[2, 2]
        det = a00 * (a11 * a22 - a12 * a21) - a01 * (a10 * a22 - a12 * a20) + a02 * (a10 * a21 - a11 * a20)
        r[0] = (b0 * (a11 * a22 - a12 * a21) - a01 * (b1 * a22 - a12 * b2) + a02 * (b1 * a21 - a11 * b2)) / det
        r[1] = (a00 * (b1 * a22 - a12 * b2) - b0 * (a10 * a22 - a12 * a20) + a02 * (a10 * b2 - b1 * a20)) / det
        r[2] = (a00 * (a11 * b2 - b1 * a21) - a01 * (a10 * b2 - b1 * a20) + b0 * (a10 * a21 - a11 * a20)) / det


@nb.njit(cache=True, nogil=True)
def _cell_d2(c, A, x, y, z, r, lo, hi, free):
    """min of (p - c)^T A (p - c) over the unit cell around (x, y, z) (module: `box_distance2`)."""
    lo[0], lo[1], lo[2] = x - 0.5 - c[0], y - 0.5 - c[1], z - 0.5 - c[2]
    hi[0], hi[1], hi[2] = lo[0] + 1.0, lo[1] + 1.0, lo[2] + 1.0
    best = np.inf
    for p in range(27):
        nf = 0
        code = p
        for i in range(3):
            side = code % 3
            code //= 3
            if side == 0:
                free[nf] = i
                nf += 1
                r[i] = 0.0
            elif side == 1:
                r[i] = lo[i]
            else:
                r[i] = hi[i]
        if nf > 0:
            _solve_free(A, r, free, nf)
            inside = True
            for q in range(nf):
                i = free[q]
                if r[i] < lo[i] - 1e-12 or r[i] > hi[i] + 1e-12:
                    inside = False
            if not inside:
                continue
        val = 0.0
        for i in range(3):
            for t in range(3):
                val += r[i] * A[i, t] * r[t]
        if val < best:
            best = val
    return best


@nb.njit(cache=True, parallel=True, nogil=True)
def _box_distance2_nb(c, A, centres, out):
    K, m = centres.shape[0], centres.shape[1]
    for k in nb.prange(K):
        r, lo, hi = np.empty(3), np.empty(3), np.empty(3)
        free = np.empty(3, dtype=np.int64)
        for j in range(m):
            out[k, j] = _cell_d2(c[k], A[k], centres[k, j, 0], centres[k, j, 1], centres[k, j, 2], r, lo, hi, free)


@nb.njit(cache=True, parallel=True, nogil=True)
def nearest_cell_scan(c, A, spread, start2, boundary, out):
    """out[k] = min over boundary cells of the squared A-distance from c[k] (index units), given
    start2[k] >= that minimum (the distance to one boundary cell). Every cell that meets the
    ellipsoid (p - c)^T A (p - c) <= start2 has its centre within sqrt(start2) spread_i + 1/2 of c
    along axis i (spread_i = sqrt((A^-1)_ii): the ellipsoid's bounding box), so the scan of that box
    is exhaustive. A cell whose centre is farther than the best so far plus the cell's own A-radius
    (triangle inequality) is skipped without solving."""
    K = c.shape[0]
    nx, ny, nz = boundary.shape
    for k in nb.prange(K):
        Ak = A[k]
        r, lo, hi = np.empty(3), np.empty(3), np.empty(3)
        free = np.empty(3, dtype=np.int64)
        rad = 0.0                                   # the cell's A-radius: its largest corner offset
        for code in range(8):
            d0, d1, d2 = 0.5 - (code & 1), 0.5 - ((code >> 1) & 1), 0.5 - ((code >> 2) & 1)
            q = (d0 * (Ak[0, 0] * d0 + Ak[0, 1] * d1 + Ak[0, 2] * d2) + d1 * (Ak[1, 0] * d0 + Ak[1, 1] * d1 + Ak[1, 2] * d2)
                 + d2 * (Ak[2, 0] * d0 + Ak[2, 1] * d1 + Ak[2, 2] * d2))
            rad = max(rad, math.sqrt(max(q, 0.0)))
        best = start2[k]
        reach = math.sqrt(best)
        lo0 = max(0, int(math.ceil(c[k, 0] - reach * spread[k, 0] - 0.5)))
        hi0 = min(nx - 1, int(math.floor(c[k, 0] + reach * spread[k, 0] + 0.5)))
        lo1 = max(0, int(math.ceil(c[k, 1] - reach * spread[k, 1] - 0.5)))
        hi1 = min(ny - 1, int(math.floor(c[k, 1] + reach * spread[k, 1] + 0.5)))
        lo2 = max(0, int(math.ceil(c[k, 2] - reach * spread[k, 2] - 0.5)))
        hi2 = min(nz - 1, int(math.floor(c[k, 2] + reach * spread[k, 2] + 0.5)))
        for x in range(lo0, hi0 + 1):
            for y in range(lo1, hi1 + 1):
                for z in range(lo2, hi2 + 1):
                    if not boundary[x, y, z]:
                        continue
                    e0, e1, e2 = x - c[k, 0], y - c[k, 1], z - c[k, 2]
                    cd = (e0 * (Ak[0, 0] * e0 + Ak[0, 1] * e1 + Ak[0, 2] * e2)
                          + e1 * (Ak[1, 0] * e0 + Ak[1, 1] * e1 + Ak[1, 2] * e2)
                          + e2 * (Ak[2, 0] * e0 + Ak[2, 1] * e1 + Ak[2, 2] * e2))
                    gap = math.sqrt(max(cd, 0.0)) - rad
                    if gap > 0.0 and gap * gap >= best:
                        continue
                    v = _cell_d2(c[k], Ak, x, y, z, r, lo, hi, free)
                    if v < best:
                        best = v
        out[k] = best
