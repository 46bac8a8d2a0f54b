"""The hot loop: does targeting voxel v in trial k put the drill into the structure?

For every (voxel, trial) the kernel forms the displacement in the crop's index space

    d = Gi[v] @ theta[k] + sum_c Li[v, :, c] * xi_c(k, v)

draws xi from the counter-based hash (see `margins.streams`), interpolates the structure's signed
distance field trilinearly at idx[v] + d and flags damage when sdf < burr radius + shift[k].

Points that leave the crop: the SDF is bounded below by the 1-Lipschitz bound
sdf(clamped) - |p - clamped| (conservative), except across an image face that the structure
touches: there the structure is taken to continue straight out of the field of view (the label map
extruded across that face), so the SDF is that of the clamped point along that axis.

Per-point draws
---------------
A voxel's per-trial hash is ``base = mix(mix(stream key + voxel id * G) + trial * M1)`` and column
c of it is ``h = mix(base ^ colkey[c])`` (``mix``: the splitmix64 finaliser). The families:

* uniform on [-1, 1]: ``2 u - 1`` with ``u = (h >> 11 + 0.5) / 2^53`` (53 bits, never 0 or 1);
* sign: the top bit of h;
* normal: the Marsaglia-Tsang ziggurat with 256 layers on one hash (bits 0-7 layer, bit 8 sign,
  bits 12-63 a 52-bit uniform, as numpy's own ziggurat). 99 % of draws are accepted at once; the
  others (wedges, the tail beyond r = 3.654) continue deterministically with the further hashes
  ``mix(base ^ (colkey[c] + j * G))``, j = 1, 2, ..., so a draw is still a fixed function of
  (stream, voxel, trial, column). The method is exact: its only approximations are the layer
  tables (each layer's area equals the others' to 4e-14, relative) and the 52-bit uniform;
* sphere (three columns): three such normals, divided by their norm.

Two implementations
-------------------
The numba kernel (default) works on blocks of `BLOCK` trials of one voxel with loops LLVM turns
into AVX-512/AVX2 code: shared part, hashes, the ziggurat's fast path, trilinear SDF and the test;
the rare slow ziggurat draws are finished in a scalar pass. ``MARGIN_KERNEL=numpy`` selects a pure
numpy implementation of the same arithmetic (no numba anywhere on that path). Both evaluate every
floating-point operation in the same order, without fast-math and without fused multiply-add,
and the only transcendental functions they use (exp and log in the ziggurat's slow paths) are the
pure-arithmetic `_exp_poly`/`_log_series` below, shared by both, so their damage booleans and
draws are bit-identical (tests/test_kernel_fallback.py). sqrt is IEEE correctly rounded in both.

`point_draws` gives the same draws as an array (pilot sampling, the tests' reference).
"""

from __future__ import annotations

import math
import os

import numpy as np

from errormodels.base import NORMAL, SIGN, SPHERE, UNIFORM

try:  # numba is a dependency; the numpy path below does not need it
    import numba as nb
except ImportError:  # pragma: no cover
    nb = None

# --- hash constants ------------------------------------------------------------------------------
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_G = np.uint64(0x9E3779B97F4A7C15)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_S12 = np.uint64(12)
_S8 = np.uint64(8)
_S63 = np.uint64(63)
_ONE = np.uint64(1)
_B255 = np.uint64(255)
_INV53 = 1.0 / 9007199254740992.0

# Trials per block of the numba kernel (its scratch, ~7 x BLOCK doubles, stays in L1).
BLOCK = 512
ENV = "MARGIN_KERNEL"

# --- elementary functions in plain arithmetic ----------------------------------------------------
# Written once and used by both implementations (numba compiles these very functions; numpy runs
# them on arrays), so both round alike. Accurate to 1 ulp on the ranges used.
_LN2HI = 6.93147180369123816490e-01    # fdlibm's split of log(2)
_LN2LO = 1.90821492927058770002e-10
_INVLN2 = 1.44269504088896338700e+00
_SQRTH = 0.70710678118654752440
_E2, _E3, _E4, _E5, _E6, _E7, _E8 = 1 / 2, 1 / 6, 1 / 24, 1 / 120, 1 / 720, 1 / 5040, 1 / 40320
_E9, _E10, _E11, _E12, _E13 = 1 / 362880, 1 / 3628800, 1 / 39916800, 1 / 479001600, 1 / 6227020800
_L3, _L5, _L7, _L9, _L11, _L13 = 2 / 3, 2 / 5, 2 / 7, 2 / 9, 2 / 11, 2 / 13
_L15, _L17, _L19, _L21, _L23 = 2 / 15, 2 / 17, 2 / 19, 2 / 21, 2 / 23


def _exp_poly(r):
    """e^r for |r| <= log(2)/2 (Taylor to degree 13, error < 1e-17)."""
    return 1.0 + r * (1.0 + r * (_E2 + r * (_E3 + r * (_E4 + r * (_E5 + r * (_E6 + r * (
        _E7 + r * (_E8 + r * (_E9 + r * (_E10 + r * (_E11 + r * (_E12 + r * _E13))))))))))))


def _exp_reduce(z, k):
    """z - k log 2 (Cody-Waite), k integral."""
    return (z - k * _LN2HI) - k * _LN2LO


def _log_series(m, e):
    """log(m 2^e) for m in [sqrt(1/2), sqrt(2)): 2 atanh((m-1)/(m+1)), 12 terms."""
    s = (m - 1.0) / (m + 1.0)
    s2 = s * s
    q = _L3 + s2 * (_L5 + s2 * (_L7 + s2 * (_L9 + s2 * (_L11 + s2 * (_L13 + s2 * (
        _L15 + s2 * (_L17 + s2 * (_L19 + s2 * (_L21 + s2 * _L23)))))))))
    return e * _LN2HI + (e * _LN2LO + (s + s + s * s2 * q))


def _exp_scalar(z):
    k = math.floor(z * _INVLN2 + 0.5)
    return math.ldexp(_exp_poly(_exp_reduce(z, float(k))), int(k))


def _log_scalar(u):
    m, e = math.frexp(u)
    if m < _SQRTH:
        m = m + m
        e -= 1
    return _log_series(m, float(e))


def _exp_np(z):
    k = np.floor(z * _INVLN2 + 0.5)
    return np.ldexp(_exp_poly(_exp_reduce(z, k)), k.astype(np.int64))


def _log_np(u):
    m, e = np.frexp(u)
    low = m < _SQRTH
    m = np.where(low, m + m, m)
    e = np.where(low, e - 1, e).astype(np.float64)
    return _log_series(m, e)


# --- ziggurat tables -----------------------------------------------------------------------------
ZIG_R = 3.654152885361009          # start of the tail, 256 layers (solved to 40 digits)
ZIG_V = 0.004928673233974655       # area of every layer: r f(r) + int_r^inf f, f(x) = exp(-x^2/2)


def _ziggurat_tables():
    """W (layer width / 2^52), K (quick-accept threshold on the 52-bit integer), FLO, FD (f at the
    layer's lower edge, and the layer's height). Layer 0: the base strip [0, v/f(r)] x [0, f(r)]
    with the tail; layer i >= 1: [0, x_i] x [f(x_i), f(x_{i+1})], x_1 = r, x_256 = 0. Computed with
    the functions above only, so the tables are the same bits on every IEEE-754 machine."""
    x = [0.0] * 257
    x[1] = ZIG_R
    for i in range(1, 255):
        x[i + 1] = math.sqrt(-2.0 * _log_scalar(ZIG_V / x[i] + _exp_scalar(-0.5 * x[i] * x[i])))
    f = [1.0] + [_exp_scalar(-0.5 * x[i] * x[i]) for i in range(1, 256)] + [1.0]
    two52 = 4503599627370496.0
    W = np.empty(256)
    K = np.empty(256, dtype=np.uint64)
    FLO = np.zeros(256)
    FD = np.zeros(256)
    W[0] = ZIG_V / f[1] / two52
    K[0] = int(math.floor(two52 * (ZIG_R * f[1] / ZIG_V)))
    for i in range(1, 256):
        W[i] = x[i] / two52
        K[i] = int(math.floor(two52 * (x[i + 1] / x[i])))
        FLO[i] = f[i]
        FD[i] = f[i + 1] - f[i]
    return W, K, FLO, FD


ZIG_W, ZIG_K, ZIG_FLO, ZIG_FD = _ziggurat_tables()
_INV_R = 1.0 / ZIG_R


# --- numpy implementation ------------------------------------------------------------------------
def _mix_np(x):
    x = (x ^ (x >> _S30)) * _M1
    x = (x ^ (x >> _S27)) * _M2
    return x ^ (x >> _S31)


def _unif_np(h):
    return ((h >> _S11).astype(np.float64) + 0.5) * _INV53


def voxel_keys(vids, skey) -> np.ndarray:
    """Per-voxel part of the hash: mix(stream key + voxel id * G)."""
    with np.errstate(over="ignore"):
        return _mix_np(np.uint64(skey) + np.asarray(vids, dtype=np.uint64) * _G)


def _trial_bases_np(vkey, trials):
    """(P, T) hash base of every (voxel, trial)."""
    return _mix_np(vkey[:, None] + trials.astype(np.uint64)[None, :] * _M1)


def _normal_np(base, key):
    """Standard normals for an array of hash bases and one column key (same draws as numba)."""
    h = _mix_np(base ^ key)
    i = (h & _B255).astype(np.intp)
    neg = ((h >> _S8) & _ONE) == _ONE
    rabs = h >> _S12
    x = rabs.astype(np.float64) * ZIG_W[i]
    bad = rabs >= ZIG_K[i]
    if bad.any():
        pos = np.flatnonzero(bad.ravel())
        x.ravel()[pos] = _normal_slow_np(base.ravel()[pos], key, h.ravel()[pos])
        neg.ravel()[pos] = False
    return np.where(neg, -x, x)


def _normal_slow_np(base, key, h):
    """The ziggurat's slow path for the draws whose first try was not accepted at once: exactly
    the sequence of `_normal_slow` (numba), one step for all pending draws at a time."""
    out = np.empty(len(base))
    pend = np.arange(len(base))
    j = np.ones(len(base), dtype=np.uint64)            # next sub-counter of each draw
    first = True
    while pend.size:
        i = (h & _B255).astype(np.intp)
        neg = ((h >> _S8) & _ONE) == _ONE
        rabs = h >> _S12
        x = rabs.astype(np.float64) * ZIG_W[i]
        acc = np.zeros(pend.size, dtype=bool) if first else rabs < ZIG_K[i]
        first = False
        res = np.where(neg, -x, x)
        wedge = ~acc & (i != 0)
        tail = ~acc & (i == 0)
        if wedge.any():
            w = np.flatnonzero(wedge)
            u = _unif_np(_mix_np(base[w] ^ (key + j[w] * _G)))
            j[w] += _ONE
            y = ZIG_FLO[i[w]] + u * ZIG_FD[i[w]]
            xw = x[w]
            acc[w] = y < _exp_np(-0.5 * xw * xw)
        if tail.any():
            tl = np.flatnonzero(tail)
            bt, jt = base[tl], j[tl]
            val = np.empty(tl.size)
            todo = np.arange(tl.size)
            while todo.size:
                u1 = _unif_np(_mix_np(bt[todo] ^ (key + jt[todo] * _G)))
                u2 = _unif_np(_mix_np(bt[todo] ^ (key + (jt[todo] + _ONE) * _G)))
                jt[todo] += np.uint64(2)
                xx = -_log_np(u1) * _INV_R
                yy = -_log_np(u2)
                ok = yy + yy > xx * xx
                val[todo[ok]] = ZIG_R + xx[ok]
                todo = todo[~ok]
            res[tl] = np.where(neg[tl], -val, val)
            acc[tl] = True
        out[pend[acc]] = res[acc]
        keep = ~acc
        pend, base, j = pend[keep], base[keep], j[keep]
        h = _mix_np(base ^ (key + j * _G))
        j += _ONE
    return out


def _point_columns_np(base, fam, colkey):
    """xi for an array of hash bases: list over columns of arrays shaped like base."""
    cols = []
    d = len(fam)
    c = 0
    while c < d:
        f = fam[c]
        if f == NORMAL:
            cols.append(_normal_np(base, colkey[c]))
            c += 1
        elif f == UNIFORM:
            cols.append(2.0 * _unif_np(_mix_np(base ^ colkey[c])) - 1.0)
            c += 1
        elif f == SIGN:
            cols.append(np.where((_mix_np(base ^ colkey[c]) >> _S63) == _ONE, 1.0, -1.0))
            c += 1
        else:
            a = _normal_np(base, colkey[c])
            b = _normal_np(base, colkey[c + 1])
            z = _normal_np(base, colkey[c + 2])
            n = np.sqrt(a * a + b * b + z * z)
            zero = n == 0.0
            if zero.any():
                a, b, z, n = (np.where(zero, 1.0, a), np.where(zero, 0.0, b), np.where(zero, 0.0, z),
                              np.where(zero, 1.0, n))
            cols.extend([a / n, b / n, z / n])
            c += 3
    return cols


def _sdf_np(sdf, q, spacing, extrude):
    """Trilinear SDF at continuous crop indices q = (q0, q1, q2) (arrays), out-of-crop rules."""
    n = sdf.shape
    cs, ii, out2 = [], [], None
    for a in range(3):
        v = q[a]
        hi = n[a] - 1.0
        c = np.where(v < 0.0, 0.0, np.where(v > hi, hi, v))
        dlo = 0.0 if extrude[a, 0] else 1.0
        dhi = 0.0 if extrude[a, 1] else 1.0
        dist = np.where(v < 0.0, (v * spacing[a]) * dlo, np.where(v > hi, ((v - hi) * spacing[a]) * dhi, 0.0))
        o = dist * dist
        out2 = o if out2 is None else out2 + o
        i = np.minimum(c.astype(np.int64), n[a] - 2)
        cs.append(c - i)
        ii.append(i)
    f0, f1, f2 = cs
    i0, i1, i2 = ii
    g0 = 1.0 - f0
    a00 = sdf[i0, i1, i2] * g0 + sdf[i0 + 1, i1, i2] * f0
    a10 = sdf[i0, i1 + 1, i2] * g0 + sdf[i0 + 1, i1 + 1, i2] * f0
    a01 = sdf[i0, i1, i2 + 1] * g0 + sdf[i0 + 1, i1, i2 + 1] * f0
    a11 = sdf[i0, i1 + 1, i2 + 1] * g0 + sdf[i0 + 1, i1 + 1, i2 + 1] * f0
    b0 = a00 + (a10 - a00) * f1
    b1 = a01 + (a11 - a01) * f1
    val = b0 + (b1 - b0) * f2
    return val - np.sqrt(out2)


# Voxel-trial pairs per numpy step (bounds the fallback's temporaries to ~100 MB).
_NP_PAIRS = 1 << 20


def _damage_numpy(idx, vkey, Gi, theta, Li, fam, colkey, trial0, thresh, sdf, spacing, extrude, out):
    P, T = out.shape
    m = theta.shape[1]
    d = len(fam)
    if P == 0 or T == 0:
        return
    tb = max(1, min(T, _NP_PAIRS))
    pb = max(1, _NP_PAIRS // tb)
    for a0 in range(0, P, pb):
        a1 = min(P, a0 + pb)
        for t0 in range(0, T, tb):
            t1 = min(T, t0 + tb)
            th = theta[t0:t1]
            e = []
            for a in range(3):
                if m:
                    ea = Gi[a0:a1, a, 0, None] * th[None, :, 0]
                    for j in range(1, m):
                        ea = ea + Gi[a0:a1, a, j, None] * th[None, :, j]
                else:
                    ea = np.zeros((a1 - a0, t1 - t0))
                e.append(ea)
            if d:
                base = _trial_bases_np(vkey[a0:a1], np.arange(trial0 + t0, trial0 + t1, dtype=np.int64))
                for c, x in enumerate(_point_columns_np(base, fam, colkey)):
                    for a in range(3):
                        L = Li[a0:a1, a, c, None]
                        if np.any(L != 0.0):       # adding 0 * x changes no bit that matters
                            e[a] = e[a] + L * x
            q = [idx[a0:a1, a, None] + e[a] for a in range(3)]
            val = _sdf_np(sdf, q, spacing, extrude)
            out[a0:a1, t0:t1] = val < thresh[None, t0:t1]


def _point_draws_np(vkey, trials, fam, colkey):
    base = _trial_bases_np(vkey, trials)              # (P, T)
    cols = _point_columns_np(base, fam, colkey)
    out = np.empty((len(trials), len(vkey), len(fam)))
    for c, x in enumerate(cols):
        out[:, :, c] = x.T
    return out


# --- numba implementation ------------------------------------------------------------------------
if nb is not None:
    _jit = nb.njit(cache=True, inline="always")
    _exp_poly_nb = _jit(_exp_poly)
    _exp_reduce_nb = _jit(_exp_reduce)
    _log_series_nb = _jit(_log_series)

    @_jit
    def _mix(x):
        x = (x ^ (x >> _S30)) * _M1
        x = (x ^ (x >> _S27)) * _M2
        return x ^ (x >> _S31)

    @_jit
    def _unif(h):
        return (np.float64(h >> _S11) + 0.5) * _INV53

    @_jit
    def _exp_nb(z):
        k = math.floor(z * _INVLN2 + 0.5)
        return math.ldexp(_exp_poly_nb(_exp_reduce_nb(z, float(k))), int(k))

    @_jit
    def _log_nb(u):
        m, e = math.frexp(u)
        if m < _SQRTH:
            m = m + m
            e -= 1
        return _log_series_nb(m, float(e))

    @nb.njit(cache=True)
    def _normal_slow(base, key, h, W, K, FLO, FD):
        """Finish a ziggurat draw whose first try (hash h) was not accepted at once."""
        j = _ONE
        first = True
        while True:
            i = h & _B255
            neg = ((h >> _S8) & _ONE) == _ONE
            rabs = h >> _S12
            x = np.float64(rabs) * W[i]
            if not first and rabs < K[i]:
                return -x if neg else x
            first = False
            if i == 0:
                while True:
                    u1 = _unif(_mix(base ^ (key + j * _G)))
                    u2 = _unif(_mix(base ^ (key + (j + _ONE) * _G)))
                    j += np.uint64(2)
                    xx = -_log_nb(u1) * _INV_R
                    yy = -_log_nb(u2)
                    if yy + yy > xx * xx:
                        v = ZIG_R + xx
                        return -v if neg else v
            u = _unif(_mix(base ^ (key + j * _G)))
            j += _ONE
            y = FLO[i] + u * FD[i]
            if y < _exp_nb(-0.5 * x * x):
                return -x if neg else x
            h = _mix(base ^ (key + j * _G))
            j += _ONE

    @_jit
    def _normal_first(h, W):
        """The ziggurat's first try on hash h: accepted at once iff (h >> 12) < K[h & 255]."""
        x = np.float64(h >> _S12) * W[h & _B255]
        return -x if (h >> _S8) & _ONE else x

    @nb.njit(cache=True)
    def _normal_scalar(base, key, W, K, FLO, FD):
        h = _mix(base ^ key)
        if (h >> _S12) < K[h & _B255]:
            return _normal_first(h, W)
        return _normal_slow(base, key, h, W, K, FLO, FD)

    @_jit
    def _normal_block(base, n, key, W, K, FLO, FD, xb, bad):
        """xb[:n] = normals of column `key` for the hash bases base[:n]: a vector loop for the
        fast path, then a scalar pass over the ~1 % of draws it did not accept."""
        nbad = 0
        for t in range(n):
            h = _mix(base[t] ^ key)
            xb[t] = _normal_first(h, W)
            b = (h >> _S12) >= K[h & _B255]
            bad[t] = b
            nbad += 1 if b else 0
        if nbad:
            for t in range(n):
                if bad[t]:
                    h = _mix(base[t] ^ key)
                    xb[t] = _normal_slow(base[t], key, h, W, K, FLO, FD)

    @_jit
    def _axis(v, hi, h, flo, fhi):
        """(clamped index, squared mm outside the crop along this axis); flo, fhi are 0 across a
        face the structure is extruded through, else 1. Selects only, so the loop vectorises."""
        c = 0.0 if v < 0.0 else (hi if v > hi else v)
        dist = (v * h) * flo if v < 0.0 else (((v - hi) * h) * fhi if v > hi else 0.0)
        return c, dist * dist

    @nb.njit(cache=True, parallel=True)
    def _damage_numba(idx, vkey, Gi, thetaT, Li, fam, colkey, trial0, thresh, sdf, spacing, extrude,
                      W, K, FLO, FD, out):
        P = idx.shape[0]
        m = thetaT.shape[0]
        T = thetaT.shape[1]
        d = fam.shape[0]
        n0, n1, n2 = sdf.shape
        s0 = n1 * n2
        s1 = n2
        flat = sdf.ravel()
        h0, h1, h2 = spacing[0], spacing[1], spacing[2]
        hi0, hi1, hi2 = n0 - 1.0, n1 - 1.0, n2 - 1.0
        x0lo = 0.0 if extrude[0, 0] else 1.0
        x0hi = 0.0 if extrude[0, 1] else 1.0
        x1lo = 0.0 if extrude[1, 0] else 1.0
        x1hi = 0.0 if extrude[1, 1] else 1.0
        x2lo = 0.0 if extrude[2, 0] else 1.0
        x2hi = 0.0 if extrude[2, 1] else 1.0
        ngroups = min(P, 512)
        for g in nb.prange(ngroups):
            e0 = np.empty(BLOCK)
            e1 = np.empty(BLOCK)
            e2 = np.empty(BLOCK)
            base = np.empty(BLOCK, dtype=np.uint64)
            xa = np.empty(BLOCK)
            xb = np.empty(BLOCK)
            xc = np.empty(BLOCK)
            bad = np.empty(BLOCK, dtype=np.bool_)
            for p in range(g * P // ngroups, (g + 1) * P // ngroups):
                vk = vkey[p]
                p0, p1, p2 = idx[p, 0], idx[p, 1], idx[p, 2]
                for t0 in range(0, T, BLOCK):
                    n = min(BLOCK, T - t0)
                    # shared part
                    if m > 0:
                        g0, g1, g2 = Gi[p, 0, 0], Gi[p, 1, 0], Gi[p, 2, 0]
                        for t in range(n):
                            th = thetaT[0, np.uint64(t0 + t)]
                            e0[t] = g0 * th
                            e1[t] = g1 * th
                            e2[t] = g2 * th
                        for j in range(1, m):
                            g0, g1, g2 = Gi[p, 0, j], Gi[p, 1, j], Gi[p, 2, j]
                            for t in range(n):
                                th = thetaT[j, np.uint64(t0 + t)]
                                e0[t] += g0 * th
                                e1[t] += g1 * th
                                e2[t] += g2 * th
                    else:
                        for t in range(n):
                            e0[t] = 0.0
                            e1[t] = 0.0
                            e2[t] = 0.0
                    # per-point part
                    if d > 0:
                        tr = np.uint64(trial0 + t0)
                        for t in range(n):
                            base[t] = _mix(vk + (tr + np.uint64(t)) * _M1)
                        c = 0
                        while c < d:
                            f = fam[c]
                            k = colkey[c]
                            l0, l1, l2 = Li[p, 0, c], Li[p, 1, c], Li[p, 2, c]
                            if f == 0:  # NORMAL
                                _normal_block(base, n, k, W, K, FLO, FD, xa, bad)
                                if l0 != 0.0:
                                    for t in range(n):
                                        e0[t] += l0 * xa[t]
                                if l1 != 0.0:
                                    for t in range(n):
                                        e1[t] += l1 * xa[t]
                                if l2 != 0.0:
                                    for t in range(n):
                                        e2[t] += l2 * xa[t]
                                c += 1
                            elif f == 1:  # UNIFORM on [-1, 1]
                                for t in range(n):
                                    x = 2.0 * _unif(_mix(base[t] ^ k)) - 1.0
                                    e0[t] += l0 * x
                                    e1[t] += l1 * x
                                    e2[t] += l2 * x
                                c += 1
                            elif f == 2:  # SIGN
                                for t in range(n):
                                    x = 1.0 if (_mix(base[t] ^ k) >> _S63) == _ONE else -1.0
                                    e0[t] += l0 * x
                                    e1[t] += l1 * x
                                    e2[t] += l2 * x
                                c += 1
                            else:  # SPHERE: three columns, a uniformly random unit vector
                                _normal_block(base, n, k, W, K, FLO, FD, xa, bad)
                                _normal_block(base, n, colkey[c + 1], W, K, FLO, FD, xb, bad)
                                _normal_block(base, n, colkey[c + 2], W, K, FLO, FD, xc, bad)
                                m0, m1, m2 = Li[p, 0, c + 1], Li[p, 1, c + 1], Li[p, 2, c + 1]
                                r0, r1, r2 = Li[p, 0, c + 2], Li[p, 1, c + 2], Li[p, 2, c + 2]
                                for t in range(n):
                                    a = xa[t]
                                    b = xb[t]
                                    z = xc[t]
                                    nn = math.sqrt(a * a + b * b + z * z)
                                    zero = nn == 0.0
                                    a = 1.0 if zero else a / nn
                                    b = 0.0 if zero else b / nn
                                    z = 0.0 if zero else z / nn
                                    e0[t] = ((e0[t] + l0 * a) + m0 * b) + r0 * z
                                    e1[t] = ((e1[t] + l1 * a) + m1 * b) + r1 * z
                                    e2[t] = ((e2[t] + l2 * a) + m2 * b) + r2 * z
                                c += 3
                    # trilinear SDF and the test
                    for t in range(n):
                        c0, o0 = _axis(p0 + e0[t], hi0, h0, x0lo, x0hi)
                        c1, o1 = _axis(p1 + e1[t], hi1, h1, x1lo, x1hi)
                        c2, o2 = _axis(p2 + e2[t], hi2, h2, x2lo, x2hi)
                        i0 = min(int(c0), n0 - 2)
                        i1 = min(int(c1), n1 - 2)
                        i2 = min(int(c2), n2 - 2)
                        f0 = c0 - i0
                        f1 = c1 - i1
                        f2 = c2 - i2
                        w0 = 1.0 - f0
                        q = i0 * s0 + i1 * s1 + i2
                        a00 = flat[q] * w0 + flat[q + s0] * f0
                        a10 = flat[q + s1] * w0 + flat[q + s0 + s1] * f0
                        a01 = flat[q + 1] * w0 + flat[q + s0 + 1] * f0
                        a11 = flat[q + s1 + 1] * w0 + flat[q + s0 + s1 + 1] * f0
                        b0 = a00 + (a10 - a00) * f1
                        b1 = a01 + (a11 - a01) * f1
                        val = (b0 + (b1 - b0) * f2) - math.sqrt((o0 + o1) + o2)
                        u = np.uint64(t0 + t)
                        out[p, u] = val < thresh[u]

    @nb.njit(cache=True)
    def _point_draws_numba(vkey, trials, fam, colkey, W, K, FLO, FD, out):
        d = fam.shape[0]
        for p in range(vkey.shape[0]):
            for t in range(trials.shape[0]):
                base = _mix(vkey[p] + np.uint64(trials[t]) * _M1)
                c = 0
                while c < d:
                    f = fam[c]
                    if f == 0:
                        out[t, p, c] = _normal_scalar(base, colkey[c], W, K, FLO, FD)
                        c += 1
                    elif f == 1:
                        out[t, p, c] = 2.0 * _unif(_mix(base ^ colkey[c])) - 1.0
                        c += 1
                    elif f == 2:
                        out[t, p, c] = 1.0 if (_mix(base ^ colkey[c]) >> _S63) == _ONE else -1.0
                        c += 1
                    else:
                        a = _normal_scalar(base, colkey[c], W, K, FLO, FD)
                        b = _normal_scalar(base, colkey[c + 1], W, K, FLO, FD)
                        z = _normal_scalar(base, colkey[c + 2], W, K, FLO, FD)
                        nn = math.sqrt(a * a + b * b + z * z)
                        if nn == 0.0:
                            a, b, z, nn = 1.0, 0.0, 0.0, 1.0
                        out[t, p, c] = a / nn
                        out[t, p, c + 1] = b / nn
                        out[t, p, c + 2] = z / nn
                        c += 3


# --- entry points --------------------------------------------------------------------------------
def backend() -> str:
    """'numba' (default) or 'numpy' (MARGIN_KERNEL=numpy, or numba not importable)."""
    choice = os.environ.get(ENV, "numba").strip().lower() or "numba"
    if choice not in ("numba", "numpy"):
        raise ValueError(f"{ENV} must be 'numba' or 'numpy', not {choice!r}")
    return "numpy" if nb is None else choice


def damage_kernel(idx, vids, Gi, theta, Li, fam, colkey, skey, trial0, thresh, sdf, spacing,
                  extrude, out, kernel: str | None = None):
    """out[p, t] = True when targeting voxel p in trial trial0 + t damages the structure.

    idx (P,3) crop index of the voxels; vids (P,) grid-wide voxel ids (uint64); Gi (P,3,m) shared
    sensitivity in index units; theta (T,m); Li (P,3,d) per-point scales in index units; fam, colkey
    (d,) family codes and column keys; thresh (T,) burr radius + boundary shift per trial.
    `kernel` overrides the MARGIN_KERNEL choice ('numba' or 'numpy')."""
    P, T = out.shape
    if P == 0 or T == 0:
        return
    idx = np.ascontiguousarray(idx, dtype=np.float64)
    vkey = voxel_keys(vids, skey)
    Gi = np.ascontiguousarray(Gi, dtype=np.float64)
    theta = np.ascontiguousarray(theta, dtype=np.float64)
    Li = np.ascontiguousarray(Li, dtype=np.float64)
    fam = np.ascontiguousarray(fam, dtype=np.int64)
    colkey = np.ascontiguousarray(colkey, dtype=np.uint64)
    thresh = np.ascontiguousarray(thresh, dtype=np.float64)
    sdf = np.ascontiguousarray(sdf, dtype=np.float64)
    spacing = np.ascontiguousarray(spacing, dtype=np.float64)
    extrude = np.ascontiguousarray(extrude, dtype=np.bool_)
    if (kernel or backend()) == "numpy":
        _damage_numpy(idx, vkey, Gi, theta, Li, fam, colkey, int(trial0), thresh, sdf, spacing,
                      extrude, out)
        return
    if not (out.flags.c_contiguous and out.dtype == np.bool_):
        raise ValueError("out must be a C-contiguous boolean array")
    _damage_numba(idx, vkey, Gi, np.ascontiguousarray(theta.T), Li, fam, colkey, np.int64(trial0),
                  thresh, sdf, spacing, extrude, ZIG_W, ZIG_K, ZIG_FLO, ZIG_FD, out)


def point_draws(vids, trials, fam, colkey, skey, kernel: str | None = None) -> np.ndarray:
    """Per-point draws xi, shape (T, P, d), exactly as the kernel makes them."""
    vkey = voxel_keys(np.ascontiguousarray(vids, dtype=np.uint64), skey)
    trials = np.ascontiguousarray(trials, dtype=np.int64)
    fam = np.ascontiguousarray(fam, dtype=np.int64)
    colkey = np.ascontiguousarray(colkey, dtype=np.uint64)
    if (kernel or backend()) == "numpy":
        return _point_draws_np(vkey, trials, fam, colkey)
    out = np.empty((len(trials), len(vkey), len(fam)))
    _point_draws_numba(vkey, trials, fam, colkey, ZIG_W, ZIG_K, ZIG_FLO, ZIG_FD, out)
    return out


__all__ = ["damage_kernel", "point_draws", "backend", "voxel_keys", "NORMAL", "UNIFORM", "SIGN",
           "SPHERE"]
