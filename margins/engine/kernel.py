"""The hot loop: does targeting voxel v in trial k put the drill into the structure?

For every candidate pair (voxel v, trial k) (margins.engine.culling leaves out the pairs that
cannot fail) the kernel forms the displacement in the crop's index space

    d = Gi[v] @ theta[k] + sum_c Li[v, :, c] * xi_c(k, v)

draws xi from the counter-based hash (margins.engine.hashing; the normal columns by exceedance
sampling at the voxel's level, margins.engine.draws), adds a 'mount' term's trial compliance
(minv A(r_v)^T S_k A(r_v) F_v u, u the term's unit vector; errormodels.base) and tests the tip
q = idx[v] + d against the structure's voxel cells (docs/method.md, the hit test):

* threshold 0 (point tip, no boundary shift): damage iff the cell containing q (its nearest
  centre) is labelled. A voxel labelled as the structure is the structure: exact.
* a threshold t = burr radius + shift[k] != 0: damage iff sd(i) - |q - c_i| < t, with sd the exact
  signed distance to the union of cells at the centre c_i of q's cell (margins.engine.cells):
  a lower bound of the distance at q, so never less conservative than the exact test.

Points that leave the crop: beyond a face the structure does not touch, a point is in no cell and
is projected onto the crop's box for the distance (the structure lies in the box, so the distance
only grows beyond it); across an image face the structure touches, the structure is taken to
continue straight out of the field of view (the label map extruded across that face): the point
is moved onto the face.

Early decisions (numba kernel, exact): after the shared part, the tip's distance at
q_s = idx + Gi theta is bounded below by sd(c) - |b_s - c| (b_s: q_s on the box) and above by
sd(c) + |q_s - c|, and the per-point part moves it at most by its bounded families' largest values
plus ||L_N|| sqrt(2 S) for the normal columns: S the pair's own sum (drawn plainly at level 0, its
tail draw for an exceedance) or the level's threshold for a pair below it (nothing drawn). Pairs
this decides either way skip the per-point draws; the others are evaluated in full. The decisions
are those of the full evaluation (tests/engine/test_culling.py compares every boolean).

Two implementations
-------------------
The numba kernel (default) works on blocks of candidate trials of one voxel, in loops LLVM turns
into SIMD code (shared part, hashes and draws, the cell test). With ``MARGIN_KERNEL=numpy`` a pure
numpy implementation of the same arithmetic runs instead (no numba on that path, much slower; it
evaluates every candidate in full). Both evaluate every floating-point operation in the same order
with the same elementary functions (margins.engine.hashing), so the damage booleans of the two are
bit-identical (tests/engine/test_kernel_fallback.py).

Keep numba's parallel alias analysis happy: the prange body must not read boolean arrays or unpack
tuples holding booleans, or numba drops the `noalias` flag of the parallel body and LLVM no longer
vectorises the gathers and the draws (about 2x slower); the cells are uint8 for that reason.
"""

from __future__ import annotations

import math
import os

import numpy as np

from errormodels.base import MOUNT, NORMAL, SIGN, SPHERE, UNIFORM

from . import draws
from .draws import NormalSlots
from .hashing import _M1, _ONE, _S63, _mix_np, second_keys, voxel_keys

try:  # numba is a dependency; the numpy path does not need it
    import numba as nb
except ImportError:  # pragma: no cover
    nb = None  # type: ignore[assignment]

# Candidate trials per block of the numba kernel (its scratch is ~16 x block numbers, in L1).
BLOCK = 512
# Slack (mm) of the kernel's early decisions: far above the rounding of crop positions (~1e-13).
_EPS = 1e-9
ENV = "MARGIN_KERNEL"


# --- numpy implementation ------------------------------------------------------------------------
def _cell_test_np(q, thresh, cells, sd, spacing, extrude):
    """The hit test at continuous crop indices q = (q0, q1, q2) (arrays), per-pair thresholds.

    Along an axis the structure is extruded through, a point beyond the crop face is moved onto
    the face's cells; elsewhere a point beyond the crop's box is in no cell, and is projected onto
    the box for the distance (the structure lies inside the box: the projection is never farther
    from it). The containing cell i is the nearest centre. Threshold 0 (a point tip, no boundary
    shift): damage iff the point is in cell i and i is labelled (exact). Otherwise damage iff
    l < threshold with l = sd(i) - |b - c_i| (b the point on the box), or, where l > 0 and q was
    projected, sqrt(l^2 + |q - b|^2): a lower bound of the signed distance at q (never less
    conservative than the exact distance to the cells)."""
    n = sd.shape
    ii, r2, out2, within = [], None, None, None
    for a in range(3):
        w = q[a]
        hi = n[a] - 1.0
        if extrude[a, 0]:
            w = np.where(w < 0.0, 0.0, w)
        if extrude[a, 1]:
            w = np.where(w > hi, hi, w)
        b = np.where(w < -0.5, -0.5, np.where(w > hi + 0.5, hi + 0.5, w))
        c = np.where(b < 0.0, 0.0, np.where(b > hi, hi, b))
        i = np.minimum((c + 0.5).astype(np.int64), n[a] - 1)
        d = (b - i) * spacing[a]
        r2 = d * d if r2 is None else r2 + d * d
        f = (w - i) * spacing[a]
        ok = d == f                                   # not projected: inside the crop's box
        within = ok if within is None else within & ok
        o = f - d
        out2 = o * o if out2 is None else out2 + o * o
        ii.append(i)
    flat = (ii[0] * n[1] + ii[1]) * n[2] + ii[2]
    inside = (cells.ravel()[flat] != 0) & within
    lower = sd.ravel()[flat] - np.sqrt(r2)
    # beyond the box (convex, holding the structure): Pythagoras on the projection
    lower = np.where((lower > 0.0) & ~within, np.sqrt(lower * lower + out2), lower)
    return np.where(thresh == 0.0, inside, lower < thresh)


# Candidate pairs per numpy step: bounds the fallback's temporaries (~40 arrays of 2 MB).
_NP_PAIRS = 1 << 18




def _mount_np(e, x, y, z, ar, S, minv):
    """e += minv A(r)^T S_k A(r) F u for the pairs' unit vectors u = (x, y, z), arms ar = (r0, r1,
    r2, F) and trial compliances S (pairs, 36): the numba kernel's `_mount` operation for operation."""
    r0, r1, r2, F = ar[:, 0], ar[:, 1], ar[:, 2], ar[:, 3]
    v = (F * x, F * y, F * z, F * (r1 * z - r2 * y), F * (r2 * x - r0 * z), F * (r0 * y - r1 * x))
    w = []
    for i in range(6):
        a = S[:, 6 * i] * v[0]
        for j in range(1, 6):
            a = a + S[:, 6 * i + j] * v[j]
        w.append(a)
    t = (w[0] + (w[4] * r2 - w[5] * r1), w[1] + (w[5] * r0 - w[3] * r2), w[2] + (w[3] * r1 - w[4] * r0))
    for a in range(3):
        e[a] = e[a] + ((minv[a, 0] * t[0] + minv[a, 1] * t[1]) + minv[a, 2] * t[2])



def _damage_numpy(idx, vkey, Gi, theta, Li, fam, colkey, trial0, thresh, cells, sd, spacing, extrude,
                  cand_ptr, cand, kinds, levels, slots, out, mcol, arms, mount, minv):
    """Every candidate pair evaluated in full (the fallback has no shortcut: being exact, the
    numba kernel's early decisions must give the very same booleans)."""
    m = theta.shape[1]
    vox = np.repeat(np.arange(len(idx)), np.diff(cand_ptr))
    for a0 in range(0, len(cand), _NP_PAIRS):
        a1 = min(len(cand), a0 + _NP_PAIRS)
        pv, tc = vox[a0:a1], cand[a0:a1].astype(np.int64)
        th = theta[tc]
        e = []
        for a in range(3):
            if m:
                ea = Gi[pv, a, 0] * th[:, 0]
                for j in range(1, m):
                    ea = ea + Gi[pv, a, j] * th[:, j]
            else:
                ea = np.zeros(a1 - a0)
            e.append(ea)
        if len(fam):
            base = _mix_np(vkey[pv] + (trial0 + tc).astype(np.uint64) * _M1)
            cols = draws.point_columns_np(base, kinds[a0:a1], levels[pv], fam, colkey, slots)
            for c, x in enumerate(cols):
                for a in range(3):
                    L = Li[pv, a, c]
                    if np.any(L != 0.0):   # e + 0 * x == e for finite x: skipping changes nothing
                        e[a] = e[a] + L * x
                if c == mcol + 2:
                    _mount_np(e, cols[mcol], cols[mcol + 1], cols[mcol + 2], arms[pv], mount[tc], minv)
        q = [idx[pv, a] + e[a] for a in range(3)]
        out[a0:a1] = _cell_test_np(q, thresh[tc], cells, sd, spacing, extrude)


# --- numba implementation ------------------------------------------------------------------------
if nb is not None:
    from .draws import slot_sum
    from .hashing import _exp1, _jit, _mix, _phase, _pm1

    @_jit
    def _cell(v, hi, h, elo, ehi):
        """One axis of the hit test at crop index v: (containing cell, mm from its centre after the
        point is brought onto the crop's box, mm from its centre before). elo / ehi are 1 where
        the structure is extruded through that crop face (the point is moved onto the face);
        elsewhere a point beyond the box is projected onto it (the structure lies inside the box,
        so the projection is never farther from it). Selects only, so the loops vectorise."""
        w = 0.0 if (v < 0.0 and elo != 0.0) else v
        w = hi if (w > hi and ehi != 0.0) else w
        b = -0.5 if w < -0.5 else (hi + 0.5 if w > hi + 0.5 else w)
        c = 0.0 if b < 0.0 else (hi if b > hi else b)
        i = min(np.float64(np.int64(c + 0.5)), hi)
        return i, (b - i) * h, (w - i) * h

    @_jit
    def _accumulate(e0, e1, e2, x, l0, l1, l2, n):
        """e_a += l_a * x; one pass when every l_a is non-zero, else a pass per non-zero l_a
        (skipping l_a == 0 changes no value: x is finite, and e + 0 * x == e)."""
        if l0 != 0.0 and l1 != 0.0 and l2 != 0.0:
            for t in range(n):
                xt = x[t]
                e0[t] += l0 * xt
                e1[t] += l1 * xt
                e2[t] += l2 * xt
            return
        if l0 != 0.0:
            for t in range(n):
                e0[t] += l0 * x[t]
        if l1 != 0.0:
            for t in range(n):
                e1[t] += l1 * x[t]
        if l2 != 0.0:
            for t in range(n):
                e2[t] += l2 * x[t]

    @_jit
    def _shared_axis(e, thetaT, jl, gl, a, cnt, tr, n):
        """e[:n] = sum_k gl[a, k] * theta[tr[t], jl[a, k]], k in order, four terms per pass."""
        for t in range(n):
            e[t] = 0.0
        k = 0
        while k + 4 <= cnt:
            ja, jb, jc, jd = jl[a, k], jl[a, k + 1], jl[a, k + 2], jl[a, k + 3]
            ga, gb, gc, gd = gl[a, k], gl[a, k + 1], gl[a, k + 2], gl[a, k + 3]
            for t in range(n):
                u = tr[t]
                e[t] = (((e[t] + ga * thetaT[ja, u]) + gb * thetaT[jb, u]) + gc * thetaT[jc, u]) \
                    + gd * thetaT[jd, u]
            k += 4
        while k < cnt:
            j = jl[a, k]
            g = gl[a, k]
            for t in range(n):
                e[t] += g * thetaT[j, tr[t]]
            k += 1

    @_jit
    def _shared_axis_run(e, thetaT, jl, gl, a, cnt, u0, n):
        """_shared_axis for the consecutive trials u0, u0 + 1, ... (contiguous loads)."""
        for t in range(n):
            e[t] = 0.0
        k = 0
        while k + 4 <= cnt:
            ja, jb, jc, jd = jl[a, k], jl[a, k + 1], jl[a, k + 2], jl[a, k + 3]
            ga, gb, gc, gd = gl[a, k], gl[a, k + 1], gl[a, k + 2], gl[a, k + 3]
            for t in range(n):
                u = u0 + t
                e[t] = (((e[t] + ga * thetaT[ja, u]) + gb * thetaT[jb, u]) + gc * thetaT[jc, u]) \
                    + gd * thetaT[jd, u]
            k += 4
        while k < cnt:
            j = jl[a, k]
            g = gl[a, k]
            for t in range(n):
                e[t] += g * thetaT[j, u0 + t]
            k += 1

    @_jit
    def _hits(x0, x1, x2, th, res, n, p0, p1, p2, hi0, hi1, hi2, h0, h1, h2, x0lo, x0hi, x1lo, x1hi,
              x2lo, x2hi, s0, s1, cel, sdf, all_zero):
        """The hit test of n tips p + x: res[t] = 1 for damage (see the module docstring). Selects
        only (no branch in the loops), so they vectorise."""
        if all_zero != 0:
            for t in range(n):
                q0, d0, f0 = _cell(p0 + x0[t], hi0, h0, x0lo, x0hi)
                q1, d1, f1 = _cell(p1 + x1[t], hi1, h1, x1lo, x1hi)
                q2, d2, f2 = _cell(p2 + x2[t], hi2, h2, x2lo, x2hi)
                q = np.int64(q0) * s0 + np.int64(q1) * s1 + np.int64(q2)
                # in a labelled cell (beyond a crop face the structure does not touch: in none)
                within = np.int64(d0 == f0) & np.int64(d1 == f1) & np.int64(d2 == f2)
                res[t] = np.int64(cel[q]) & within
            return
        for t in range(n):
            q0, d0, f0 = _cell(p0 + x0[t], hi0, h0, x0lo, x0hi)
            q1, d1, f1 = _cell(p1 + x1[t], hi1, h1, x1lo, x1hi)
            q2, d2, f2 = _cell(p2 + x2[t], hi2, h2, x2lo, x2hi)
            q = np.int64(q0) * s0 + np.int64(q1) * s1 + np.int64(q2)
            within = np.int64(d0 == f0) & np.int64(d1 == f1) & np.int64(d2 == f2)
            inside = np.int64(cel[q]) & within
            lower = sdf[q] - math.sqrt((d0 * d0 + d1 * d1) + d2 * d2)
            # beyond the box (convex, holding the structure): Pythagoras on the projection
            o0, o1, o2 = f0 - d0, f1 - d1, f2 - d2
            far = math.sqrt(lower * lower + ((o0 * o0 + o1 * o1) + o2 * o2))
            lower = far if (lower > 0.0 and within == 0) else lower
            below = np.int64(lower < th[t])
            res[t] = inside if th[t] == 0.0 else below

    @_jit
    def _emit(res, tr, n, mode, start, job, out, job_count, union):
        """Results of one block: per pair (mode 0), a count for the job (1), the union per trial (2)."""
        if mode == 0:
            for t in range(n):
                out[start + t] = res[t] != 0
        elif mode == 1:
            k = 0
            for t in range(n):
                k += res[t]
            job_count[job] = k
        else:
            for t in range(n):
                if res[t] != 0:
                    union[tr[t]] = 1     # blocks of one trial may race: they all write 1

    @_jit
    def _mount(e0, e1, e2, xs, ys, zs, tr, arms, mount, minv, p, n):
        """e += minv A(r)^T S_k A(r) F u: the unit vectors u of a 'mount' term through each pair's
        trial compliance S_k (mount[tr[t]], 36 row-major), r and F the voxel's arm (arms[p])."""
        r0, r1, r2, F = arms[p, 0], arms[p, 1], arms[p, 2], arms[p, 3]
        for t in range(n):
            x, y, z = xs[t], ys[t], zs[t]
            k = tr[t]
            v0 = F * x
            v1 = F * y
            v2 = F * z
            v3 = F * (r1 * z - r2 * y)
            v4 = F * (r2 * x - r0 * z)
            v5 = F * (r0 * y - r1 * x)
            w0 = ((((mount[k, 0] * v0 + mount[k, 1] * v1) + mount[k, 2] * v2) + mount[k, 3] * v3)
                  + mount[k, 4] * v4) + mount[k, 5] * v5
            w1 = ((((mount[k, 6] * v0 + mount[k, 7] * v1) + mount[k, 8] * v2) + mount[k, 9] * v3)
                  + mount[k, 10] * v4) + mount[k, 11] * v5
            w2 = ((((mount[k, 12] * v0 + mount[k, 13] * v1) + mount[k, 14] * v2) + mount[k, 15] * v3)
                  + mount[k, 16] * v4) + mount[k, 17] * v5
            w3 = ((((mount[k, 18] * v0 + mount[k, 19] * v1) + mount[k, 20] * v2) + mount[k, 21] * v3)
                  + mount[k, 22] * v4) + mount[k, 23] * v5
            w4 = ((((mount[k, 24] * v0 + mount[k, 25] * v1) + mount[k, 26] * v2) + mount[k, 27] * v3)
                  + mount[k, 28] * v4) + mount[k, 29] * v5
            w5 = ((((mount[k, 30] * v0 + mount[k, 31] * v1) + mount[k, 32] * v2) + mount[k, 33] * v3)
                  + mount[k, 34] * v4) + mount[k, 35] * v5
            t0 = w0 + (w4 * r2 - w5 * r1)
            t1 = w1 + (w5 * r0 - w3 * r2)
            t2 = w2 + (w3 * r1 - w4 * r0)
            e0[t] += (minv[0, 0] * t0 + minv[0, 1] * t1) + minv[0, 2] * t2
            e1[t] += (minv[1, 0] * t0 + minv[1, 1] * t1) + minv[1, 2] * t2
            e2[t] += (minv[2, 0] * t0 + minv[2, 1] * t1) + minv[2, 2] * t2


    @_jit
    def _point_part(e0, e1, e2, base, xs, ys, zs, Z, Li, p, fam, colkey, colkey2, n, tr, arms, mount, minv):
        """Add the per-point terms of voxel p to e for the n hash bases (trials tr), column by column;
        the normal columns come from Z (row per normal column, drawn by draws.slot_normals)."""
        d = fam.shape[0]
        c = 0
        cn = 0
        while c < d:
            f = fam[c]
            k = colkey[c]
            if f == NORMAL:
                for t in range(n):
                    xs[t] = Z[cn, t]
                _accumulate(e0, e1, e2, xs, Li[p, 0, c], Li[p, 1, c], Li[p, 2, c], n)
                cn += 1
                c += 1
            elif f == UNIFORM:  # on [-1, 1]
                for t in range(n):
                    xs[t] = _pm1(_mix(base[t] ^ k))
                _accumulate(e0, e1, e2, xs, Li[p, 0, c], Li[p, 1, c], Li[p, 2, c], n)
                c += 1
            elif f == SIGN:
                for t in range(n):
                    xs[t] = 1.0 if (_mix(base[t] ^ k) >> _S63) == _ONE else -1.0
                _accumulate(e0, e1, e2, xs, Li[p, 0, c], Li[p, 1, c], Li[p, 2, c], n)
                c += 1
            else:  # SPHERE, MOUNT: three columns, a uniformly random unit vector
                k2 = colkey2[c]
                for t in range(n):
                    z = _pm1(_mix(base[t] ^ k))
                    rho = math.sqrt((1.0 - z) * (1.0 + z))
                    C, S, sel, sgn_c, sgn_s = _phase(_mix(base[t] ^ k2))
                    xs[t] = rho * (sgn_c * (S if sel == _ONE else C))
                    ys[t] = rho * (sgn_s * (C if sel == _ONE else S))
                    zs[t] = z
                _accumulate(e0, e1, e2, xs, Li[p, 0, c], Li[p, 1, c], Li[p, 2, c], n)
                _accumulate(e0, e1, e2, ys, Li[p, 0, c + 1], Li[p, 1, c + 1], Li[p, 2, c + 1], n)
                _accumulate(e0, e1, e2, zs, Li[p, 0, c + 2], Li[p, 1, c + 2], Li[p, 2, c + 2], n)
                if f == MOUNT:
                    _mount(e0, e1, e2, xs, ys, zs, tr, arms, mount, minv, p, n)
                c += 3

    @_jit
    def _exp_slots(base, ky, m, n, Y, S):
        """Attempt 0 of every pair's slot exponentials (vectorised): Y[sl, t], and their sums S[t]."""
        for t in range(n):
            S[t] = 0.0
        for sl in range(m):
            k = ky[sl]
            for t in range(n):
                y = _exp1(_mix(base[t] ^ k))
                Y[sl, t] = y
                S[t] += y

    @_jit
    def _normal_part(base, kind, s0, cumw_row, n_normal, m, ky, kph, kg, kmix, Eb, Y, S, Z, n, drawn):
        """The normal columns of n pairs into Z (rows per normal column). drawn[t] != 0: Eb[:, t]
        already holds the pair's slot exponentials (drawn for its early decision). The others
        take attempt 0 (vectorised); an exceedance's tail and a rejection redraw them
        (draws.slot_sum, the same numbers). Then the angles (vectorised)."""
        _exp_slots(base, ky, m, n, Y, S)
        for t in range(n):
            if drawn[t] != 0:
                for sl in range(m):
                    Y[sl, t] = Eb[sl, t]
            elif kind[t] == 1 or (kind[t] == 2 and S[t] > s0):
                slot_sum(base[t], kind[t], s0, cumw_row, m, ky, kg, kmix, Y, t)
        for sl in range(m):
            k = kph[sl]
            if 2 * sl + 1 < n_normal:
                for t in range(n):
                    rad = math.sqrt(2.0 * Y[sl, t])
                    C, Sn, sel, sgn_c, sgn_s = _phase(_mix(base[t] ^ k))
                    Z[2 * sl, t] = rad * (sgn_c * (Sn if sel == _ONE else C))
                    Z[2 * sl + 1, t] = rad * (sgn_s * (C if sel == _ONE else Sn))
            else:
                for t in range(n):
                    rad = math.sqrt(2.0 * Y[sl, t])
                    C, Sn, sel, sgn_c, sgn_s = _phase(_mix(base[t] ^ k))
                    Z[2 * sl, t] = rad * (sgn_c * (Sn if sel == _ONE else C))

    @nb.njit(cache=True, parallel=True, nogil=True)
    def _damage_numba(idx, vkey, Gi, thetaT, Li, fam, colkey, colkey2, trial0, thresh, cells, sd,
                      spacing, extrude, cand, cand_off, cflag, level, pair_ptr, job_p, job_k, job_n, block,
                      all_zero, shortcut, bnn_v, normn_v, mode, out, job_count, union, arms, mount, minv,
                      n_normal, m_slots, ky, kph, kg, kmix, lad_s, lad_cumw, job_drawn):
        m = thetaT.shape[0]
        d = fam.shape[0]
        n0, n1, n2 = sd.shape
        s0 = n1 * n2
        s1 = n2
        sdf = sd.ravel()
        cel = cells.ravel()
        h0, h1, h2 = spacing[0], spacing[1], spacing[2]
        hi0, hi1, hi2 = n0 - 1.0, n1 - 1.0, n2 - 1.0
        x0lo = 1.0 if extrude[0, 0] else 0.0
        x0hi = 1.0 if extrude[0, 1] else 0.0
        x1lo = 1.0 if extrude[1, 0] else 0.0
        x1hi = 1.0 if extrude[1, 1] else 0.0
        x2lo = 1.0 if extrude[2, 0] else 0.0
        x2hi = 1.0 if extrude[2, 1] else 0.0
        two_rho = math.sqrt(h0 * h0 + h1 * h1 + h2 * h2)      # twice the cell's half-diagonal
        has_flags = cflag.shape[0] > 0
        jobs = job_p.shape[0]
        ngroups = min(jobs, 1024)
        for grp in nb.prange(ngroups):
            e0 = np.empty(block)
            e1 = np.empty(block)
            e2 = np.empty(block)
            f0 = np.empty(block)
            f1 = np.empty(block)
            f2 = np.empty(block)
            base = np.empty(block, dtype=np.uint64)
            b2 = np.empty(block, dtype=np.uint64)
            tr = np.empty(block, dtype=np.int64)
            tr2 = np.empty(block, dtype=np.int64)
            kd = np.empty(block, dtype=np.int64)
            kd2 = np.empty(block, dtype=np.int64)
            drawn = np.zeros(block, dtype=np.int64)
            drawn2 = np.zeros(block, dtype=np.int64)
            amb = np.empty(block, dtype=np.int64)
            rad = np.empty(block)
            thr = np.empty(block)
            xs = np.empty(block)
            ys = np.empty(block)
            zs = np.empty(block)
            res = np.empty(block, dtype=np.int64)
            res2 = np.empty(block, dtype=np.int64)
            Eb = np.empty((max(m_slots, 1), block))
            Eb2 = np.empty((max(m_slots, 1), block))
            Yb = np.empty((max(m_slots, 1), block))
            Sb = np.empty(block)
            Z = np.empty((max(n_normal, 1), block))
            jl = np.empty((3, max(m, 1)), dtype=np.int64)
            gl = np.empty((3, max(m, 1)))
            last_p = -1
            c0 = c1 = c2 = 0
            bnn = 0.0
            normn = 0.0
            lev = 0
            sthr = 0.0
            for job in range(grp * jobs // ngroups, (grp + 1) * jobs // ngroups):
                p = job_p[job]
                first = job_k[job] * block                  # this block's first pair of voxel p
                start = pair_ptr[p] + first                 # its index among all pairs
                n = job_n[job]
                listed = cand_off[p] >= 0
                vk = vkey[p]
                p0, p1, p2 = idx[p, 0], idx[p, 1], idx[p, 2]
                if p != last_p:
                    # shared sensitivity of this voxel, in the order j = 0, 1, ... as numpy sums
                    # it, skipping Gi == 0 (affine sources are sparse: ~1/3 non-zero)
                    c0 = c1 = c2 = 0
                    for j in range(m):
                        v = Gi[p, 0, j]
                        if v != 0.0:
                            jl[0, c0] = j
                            gl[0, c0] = v
                            c0 += 1
                        v = Gi[p, 1, j]
                        if v != 0.0:
                            jl[1, c1] = j
                            gl[1, c1] = v
                            c1 += 1
                        v = Gi[p, 2, j]
                        if v != 0.0:
                            jl[2, c2] = j
                            gl[2, c2] = v
                            c2 += 1
                    bnn = bnn_v[p]          # the per-point part's bounds (mm), bounds.point_parts
                    normn = normn_v[p]
                    lev = level[p]
                    sthr = lad_s[lev]
                    last_p = p
                lo = cand_off[p] + first
                u0 = cand[lo] if listed else first
                if not listed or cand[lo + n - 1] - u0 == n - 1:     # consecutive trials
                    for t in range(n):
                        tr[t] = u0 + t
                        thr[t] = thresh[u0 + t]
                    _shared_axis_run(e0, thetaT, jl, gl, 0, c0, u0, n)
                    _shared_axis_run(e1, thetaT, jl, gl, 1, c1, u0, n)
                    _shared_axis_run(e2, thetaT, jl, gl, 2, c2, u0, n)
                else:
                    for t in range(n):
                        u = cand[lo + t]
                        tr[t] = u
                        thr[t] = thresh[u]
                    _shared_axis(e0, thetaT, jl, gl, 0, c0, tr, n)
                    _shared_axis(e1, thetaT, jl, gl, 1, c1, tr, n)
                    _shared_axis(e2, thetaT, jl, gl, 2, c2, tr, n)
                if d == 0:
                    _hits(e0, e1, e2, thr, res, n, p0, p1, p2, hi0, hi1, hi2, h0, h1, h2, x0lo, x0hi,
                          x1lo, x1hi, x2lo, x2hi, s0, s1, cel, sdf, all_zero)
                    _emit(res, tr, n, mode, start, job, out, job_count, union)
                    continue
                early = shortcut != 0 and bnn >= 0.0
                plain = n_normal > 0 and lev == 0
                if not early or plain:          # else a pair's hash base only where it is drawn
                    for t in range(n):
                        base[t] = _mix(vk + np.uint64(trial0 + tr[t]) * _M1)
                for t in range(n):
                    drawn[t] = 0
                if n_normal > 0:
                    if lev == 0:
                        for t in range(n):
                            kd[t] = 0
                    elif listed and has_flags:
                        for t in range(n):
                            kd[t] = 1 if cflag[lo + t] != 0 else 2
                    else:
                        for t in range(n):
                            kd[t] = 2
                if early:
                    # exact early decisions: the hit test's distance at the shared-displaced
                    # point, +- the largest the per-point part can move it in this pair
                    if n_normal > 0 and lev == 0:         # plain: the pair's own sum, vectorised
                        _exp_slots(base, ky, m_slots, n, Eb, Sb)
                        for t in range(n):
                            drawn[t] = 1
                            rad[t] = normn * math.sqrt(2.0 * Sb[t])
                    elif n_normal > 0:                      # the level's radius, an exceedance's own
                        rj = normn * math.sqrt(2.0 * sthr)
                        for t in range(n):
                            rad[t] = rj
                        for t in range(n):
                            if kd[t] == 1:
                                base[t] = _mix(vk + np.uint64(trial0 + tr[t]) * _M1)
                                ssum = slot_sum(base[t], 1, sthr, lad_cumw[lev], m_slots, ky, kg, kmix, Eb, t)
                                drawn[t] = 1
                                rad[t] = normn * math.sqrt(2.0 * ssum)
                    else:
                        for t in range(n):
                            rad[t] = 0.0
                    for t in range(n):
                        q0, d0, g0 = _cell(p0 + e0[t], hi0, h0, x0lo, x0hi)
                        q1, d1, g1 = _cell(p1 + e1[t], hi1, h1, x1lo, x1hi)
                        q2, d2, g2 = _cell(p2 + e2[t], hi2, h2, x2lo, x2hi)
                        s = sdf[np.int64(q0) * s0 + np.int64(q1) * s1 + np.int64(q2)]
                        low = s - math.sqrt((d0 * d0 + d1 * d1) + d2 * d2)     # <= sd at the box point
                        up = s + math.sqrt((g0 * g0 + g1 * g1) + g2 * g2)      # >= sd at q_s
                        bp = (bnn + rad[t]) * (1.0 + 1e-9) + _EPS
                        th = thr[t]
                        adj = 0.0 if th == 0.0 else two_rho
                        res[t] = 0 if low - bp - adj > th else (1 if up + bp < th else 2)
                    na = 0
                    for t in range(n):
                        if res[t] == 2:
                            amb[na] = t
                            na += 1
                    for k in range(na):
                        t = amb[k]
                        f0[k] = e0[t]
                        f1[k] = e1[t]
                        f2[k] = e2[t]
                        b2[k] = base[t] if (plain or drawn[t] != 0) else _mix(vk + np.uint64(trial0 + tr[t]) * _M1)
                        rad[k] = thr[t]
                        tr2[k] = tr[t]
                        kd2[k] = kd[t]
                        drawn2[k] = drawn[t]
                        if drawn[t] != 0:
                            for sl in range(m_slots):
                                Eb2[sl, k] = Eb[sl, t]
                    if n_normal > 0:
                        _normal_part(b2, kd2, sthr, lad_cumw[lev], n_normal, m_slots, ky, kph, kg, kmix, Eb2, Yb,
                                     Sb, Z, na, drawn2)
                    _point_part(f0, f1, f2, b2, xs, ys, zs, Z, Li, p, fam, colkey, colkey2, na, tr2, arms,
                                mount, minv)
                    _hits(f0, f1, f2, rad, res2, na, p0, p1, p2, hi0, hi1, hi2, h0, h1, h2, x0lo, x0hi,
                          x1lo, x1hi, x2lo, x2hi, s0, s1, cel, sdf, all_zero)
                    for k in range(na):
                        res[amb[k]] = res2[k]
                    job_drawn[job] = na
                else:
                    job_drawn[job] = n
                    if n_normal > 0:
                        _normal_part(base, kd, sthr, lad_cumw[lev], n_normal, m_slots, ky, kph, kg, kmix, Eb, Yb,
                                     Sb, Z, n, drawn)
                    _point_part(e0, e1, e2, base, xs, ys, zs, Z, Li, p, fam, colkey, colkey2, n, tr, arms, mount,
                                minv)
                    _hits(e0, e1, e2, thr, res, n, p0, p1, p2, hi0, hi1, hi2, h0, h1, h2, x0lo, x0hi,
                          x1lo, x1hi, x2lo, x2hi, s0, s1, cel, sdf, all_zero)
                _emit(res, tr, n, mode, start, job, out, job_count, union)


# --- entry points --------------------------------------------------------------------------------
def backend() -> str:
    """'numba' (default) or 'numpy' (MARGIN_KERNEL=numpy, or numba not importable)."""
    choice = os.environ.get(ENV, "numba").strip().lower() or "numba"
    if choice not in ("numba", "numpy"):
        raise ValueError(f"{ENV} must be 'numba' or 'numpy', not {choice!r}")
    return "numpy" if nb is None else choice


PAIRS, COUNTS, UNION = 0, 1, 2     # what damage_kernel returns


def damage_kernel(idx, vids, Gi, theta, Li, fam, colkey, skey, trial0, thresh, cells, sd, spacing,
                  extrude, cands, mode: int = PAIRS, kernel: str | None = None, bounds=None, mount=None,
                  slots: NormalSlots | None = None, stats=None):
    """Damage of the candidate pairs `cands` (margins.engine.culling.Candidates, with each voxel's
    exceedance level and the exceedances flagged).

    mode PAIRS: a boolean per pair (voxel by voxel, trials ascending); COUNTS: failing trials per
    voxel (int64); UNION: per trial of the window, whether some voxel fails (bool).
    idx (P,3) crop index of the voxels; vids (P,) grid-wide voxel ids (uint64); Gi (P,3,m) shared
    sensitivity in index units; theta (T,m); Li (P,3,d) per-point scales in index units; fam, colkey
    (d,) family codes and column keys (their normal slots: `slots`, built from them when None);
    thresh (T,) burr radius + boundary shift per trial (trial number trial0 + t for the per-point
    draws); cells (crop) uint8, 1 on the structure's cells; sd (crop) signed distance at the cell
    centres (margins.engine.cells). `kernel` overrides MARGIN_KERNEL ('numba' or 'numpy').
    `bounds` = (bounded, normal) per voxel from `bounds.point_parts` (mm) lets the numba kernel
    decide pairs early where the per-point part cannot change the answer (exact; a voxel whose
    bounded part is negative is evaluated in full); None evaluates every pair in full. `mount` =
    (arms (P, 4) mm and N, S (T, 36), the 3 x 3 map from the term's axes to index units: minv @
    mount_axes, ErrorModel.mount_output) for a budget with a 'mount' term (errormodels.base), whose
    columns then add the trial's compliance; the bounds must then cover it
    (ErrorModel.envelope_form). `stats` (int64 array of one), when given, gains the number of
    pairs whose per-point part was drawn (evaluated in full)."""
    P, T = len(idx), len(theta)
    idx = np.ascontiguousarray(idx, dtype=np.float64)
    vkey = voxel_keys(vids, skey)
    Gi = np.ascontiguousarray(Gi, dtype=np.float64)
    theta = np.ascontiguousarray(theta, dtype=np.float64)
    Li = np.ascontiguousarray(Li, dtype=np.float64)
    fam = np.ascontiguousarray(fam, dtype=np.int64)
    colkey = np.ascontiguousarray(colkey, dtype=np.uint64)
    thresh = np.ascontiguousarray(thresh, dtype=np.float64)
    cells = np.ascontiguousarray(cells, dtype=np.uint8)
    sd = np.ascontiguousarray(sd, dtype=np.float64)
    spacing = np.ascontiguousarray(spacing, dtype=np.float64)
    extrude = np.ascontiguousarray(extrude, dtype=np.bool_)
    slots = slots if slots is not None else NormalSlots(fam, colkey)
    level = np.ascontiguousarray(cands.level, dtype=np.int64)
    npairs = cands.pairs
    mcols = np.flatnonzero(fam == MOUNT)
    if len(mcols):
        if mount is None:
            raise ValueError("a 'mount' term needs the mount arms and the trials' compliances")
        arms, mS, minv = (np.ascontiguousarray(a, dtype=np.float64) for a in mount)
        mcol = int(mcols[0])
    else:
        arms, mS, minv, mcol = np.zeros((P, 4)), np.zeros((T, 36)), np.eye(3), -1
    if (kernel or backend()) == "numpy":
        trials = cands.trials()
        pairs = np.zeros(npairs, dtype=np.bool_)
        if npairs:
            _damage_numpy(idx, vkey, Gi, theta, Li, fam, colkey, int(trial0), thresh, cells, sd, spacing,
                          extrude, cands.pair_ptr, trials, cands.kinds(), level, slots, pairs, mcol, arms, mS, minv)
        if stats is not None and len(fam):
            stats[0] += npairs
        return _reduce(pairs, trials, cands, mode, T)
    nblk = (cands.count + BLOCK - 1) // BLOCK
    job_p = np.repeat(np.arange(P, dtype=np.int64), nblk)
    job_k = np.arange(len(job_p), dtype=np.int64) - np.repeat(np.cumsum(nblk) - nblk, nblk)
    job_n = np.minimum(BLOCK, np.repeat(cands.count, nblk) - job_k * BLOCK)
    out = np.zeros(npairs if mode == PAIRS else 0, dtype=np.bool_)
    job_count = np.zeros(len(job_p) if mode == COUNTS else 0, dtype=np.int64)
    union = np.zeros(T if mode == UNION else 0, dtype=np.uint8)
    job_drawn = np.zeros(len(job_p), dtype=np.int64)
    bnn, normn = bounds if bounds is not None else (np.zeros(P), np.zeros(P))
    n_normal, m_slots, ky, kph, kg, kmix, _, lad_s, _, lad_cumw = slots.args()
    if len(job_p):
        _damage_numba(idx, vkey, Gi, np.ascontiguousarray(theta.T), Li, fam, colkey, second_keys(colkey),
                      np.int64(trial0), thresh, cells, sd, spacing, extrude,
                      np.ascontiguousarray(cands.cand, dtype=np.int32), np.ascontiguousarray(cands.off),
                      np.ascontiguousarray(cands.flag, dtype=np.uint8), level,
                      cands.pair_ptr, job_p, job_k, job_n, np.int64(BLOCK),
                      np.int64(bool(np.all(thresh == 0.0))), np.int64(bounds is not None),
                      np.ascontiguousarray(bnn, dtype=np.float64), np.ascontiguousarray(normn, dtype=np.float64),
                      np.int64(mode), out, job_count, union, arms, mS, minv,
                      n_normal, m_slots, ky, kph, kg, kmix, lad_s, lad_cumw, job_drawn)
    if stats is not None:
        stats[0] += int(job_drawn.sum())
    if mode == PAIRS:
        return out
    if mode == COUNTS:
        return np.bincount(job_p, weights=job_count, minlength=P).astype(np.int64)
    return union.astype(bool)


def _reduce(pairs, trials, cands, mode, T):
    """The numpy kernel's per-pair booleans as the requested output."""
    if mode == PAIRS:
        return pairs
    if mode == COUNTS:
        c = np.concatenate([[0], np.cumsum(pairs, dtype=np.int64)])
        return c[cands.pair_ptr[1:]] - c[cands.pair_ptr[:-1]]
    union = np.zeros(T, dtype=bool)
    union[trials[pairs]] = True
    return union




def point_draws(vids, trials, fam, colkey, skey, kernel: str | None = None, levels=None) -> np.ndarray:
    """Per-point draws xi (T, P, d) exactly as the kernel makes them (draws.point_draws), by the
    selected implementation."""
    return draws.point_draws(vids, trials, fam, colkey, skey, kernel or backend(), levels)


__all__ = ["damage_kernel", "point_draws", "backend", "voxel_keys", "BLOCK", "ENV", "PAIRS", "COUNTS", "UNION", "NORMAL",
           "UNIFORM", "SIGN", "SPHERE", "MOUNT"]
