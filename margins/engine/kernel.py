"""The hot loop: does targeting voxel v in trial k put the drill into the structure?

For every (voxel, trial) the kernel forms the displacement in the crop's index space

    d = Gi[v] @ theta[k] + sum_c Li[v, :, c] * xi_c(k, v)

draws xi from the counter-based hash (see `margins.engine.streams`), interpolates the structure's signed
distance field trilinearly at idx[v] + d and flags damage when sdf < burr radius + shift[k].

Points that leave the crop: the SDF is bounded below by the 1-Lipschitz bound
sdf(clamped) - |p - clamped| (conservative), except across an image face that the structure
touches: there the structure is taken to continue straight out of the field of view (the label map
extruded across that face), so the SDF is that of the clamped point along that axis.

Per-point draws
---------------
A voxel's hash base in one trial is ``base = mix(mix(stream key + voxel id * G) + trial * M1)``
(``mix``: the splitmix64 finaliser, G the golden-ratio constant). Column c with key k uses
``h = mix(base ^ k)`` and, where it needs a second number, ``h' = mix(base ^ (k + G))``:

* uniform on [-1, 1]: ``(2 n + 1 - 2^53) / 2^53`` with ``n = h >> 11`` (53 bits): the odd
  multiples of 2^-53 in (-1, 1), all equally likely, exactly symmetric;
* sign: the top bit of h, +1 or -1;
* normal: Box-Muller, ``sqrt(-2 log u) cos(2 pi w)`` with ``u = (n + 1/2) / 2^52`` from the top
  52 bits of h (never 0 or 1; the largest |z| is 8.6, P(|Z| > 8.6) ~ 1e-17) and w from 53 bits of
  h' (2 bits of quadrant, 51 of fraction, reduced exactly in integers);
* sphere (three columns, a uniformly random unit vector): Archimedes, ``z`` uniform on [-1, 1]
  from h, the azimuth from h', ``(sqrt(1 - z^2) cos phi, sqrt(1 - z^2) sin phi, z)``.

Every transform is an exact method, so the families are exactly standard normal, uniform on
[-1, 1], +-1 with equal odds and uniform on the sphere up to the 52/53-bit resolution of the
uniforms and the <= 1 ulp error of log, sin and cos (tests/test_kernel_fallback.py checks moments,
KS, tail frequencies and independence on 1.2e7 draws). Box-Muller needs no rejection and no table,
so the whole draw vectorises (a 256-layer ziggurat was tried: its table lookups become gathers and
its ~1.5 % slow draws need a scalar pass, and it was no faster here).

Two implementations
-------------------
The numba kernel (default) works on blocks of trials of one voxel, in loops LLVM turns
into AVX-512/AVX2 code (shared part, hashes and draws, trilinear SDF and the test). With
``MARGIN_KERNEL=numpy`` a pure numpy implementation of the same arithmetic runs instead (no numba
on that path, some 20 times slower). Both evaluate every floating-point operation in the same
order, with no fast-math and no fused multiply-add (numba contracts nothing without fastmath), and
the only transcendental functions, log, sin and cos, are fdlibm's kernels written once below in
plain arithmetic (`_log_kernel`, `_sin_kernel`, `_cos_kernel`) and run by both; sqrt is correctly
rounded in both. So the draws and the damage booleans of the two are bit-identical
(tests/test_kernel_fallback.py).

Keep numba's parallel alias analysis happy: the prange body must not read boolean arrays or unpack
tuples holding booleans, or numba drops the `noalias` flag of the parallel body and LLVM no longer
vectorises the trilinear gathers and the draws (about 2x slower).

`point_draws` gives the same draws as an array (pilot sampling, the tests' reference).
"""

from __future__ import annotations

import math
import os

import numpy as np

from errormodels.base import NORMAL, SIGN, SPHERE, UNIFORM

try:  # numba is a dependency; the numpy path does not need it
    import numba as nb
    from llvmlite import ir as _llir
    from numba.core import types as _nbt
    from numba.extending import intrinsic as _intrinsic
except ImportError:  # pragma: no cover
    nb = None

# --- constants -----------------------------------------------------------------------------------
_MASK = (1 << 64) - 1
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_G = np.uint64(0x9E3779B97F4A7C15)
_S11 = np.uint64(11)
_S12 = np.uint64(12)
_S27 = np.uint64(27)
_S30 = np.uint64(30)
_S31 = np.uint64(31)
_S50 = np.uint64(50)
_S52 = np.uint64(52)
_S62 = np.uint64(62)
_S63 = np.uint64(63)
_ZERO = np.uint64(0)
_ONE = np.uint64(1)
_TWO = np.uint64(2)
_M51 = np.uint64((1 << 51) - 1)
_MANT = np.uint64((1 << 52) - 1)
_TWO53 = np.int64(1 << 53)
_I1023 = np.int64(1023)
_INV51 = 2.0 ** -51
_INV52 = 2.0 ** -52
_INV53 = 2.0 ** -53
_HALFPI = 1.5707963267948966

# Trials per block of the numba kernel (its scratch is 7 x block numbers). While a stream's theta
# fits in cache, a voxel's blocks run in turn (voxel-major, 512 trials: scratch in L1, the SDF
# around the voxel hot). A larger theta (the robot preset: 62 parameters x 20 000 trials, 10 MB)
# would stream from L3 for every voxel; then a block of it (m x 1024 numbers, 0.5 MB) stays in L2
# and is evaluated for many voxels in turn (block-major). Measured on the reference machine
# (benchmarks/README.md); the order changes no result.
BLOCK = 512
BLOCK_WIDE = 1024
WIDE_THETA_BYTES = 4 << 20
ENV = "MARGIN_KERNEL"

# --- elementary functions in plain arithmetic ----------------------------------------------------
# fdlibm's (musl's) log kernel and sin/cos kernels on |a| <= pi/4, written once and used by both
# implementations (numba compiles these very functions, numpy runs them on arrays), so both round
# alike. Each is within 1 ulp (tests/test_kernel_fallback.py checks them against libm).
_LN2HI = 6.93147180369123816490e-01
_LN2LO = 1.90821492927058770002e-10
_LG1, _LG2, _LG3 = 6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01
_LG4, _LG5 = 2.222219843214978396e-01, 1.818357216161805012e-01
_LG6, _LG7 = 1.531383769920937332e-01, 1.479819860511658591e-01
_SN1, _SN2 = -1.66666666666666324348e-01, 8.33333333332248946124e-03
_SN3, _SN4 = -1.98412698298579493134e-04, 2.75573137070700676789e-06
_SN5, _SN6 = -2.50507602534068634195e-08, 1.58969099521155010221e-10
_CS1, _CS2 = 4.16666666666666019037e-02, -1.38888888888741095749e-03
_CS3, _CS4 = 2.48015872894767294178e-05, -2.75573143513906633035e-07
_CS5, _CS6 = 2.08757232129817482790e-09, -1.13596475577881948265e-11
# log's reduction in integers: the mantissa moves into [sqrt(2)/2, sqrt(2)), the exponent follows
_LOG_ADJ = np.uint64((0x3FF00000 - 0x3FE6A09E) << 32)
_LOG_BASE = np.uint64(0x3FE6A09E << 32)


def _log_kernel(x, dk):
    """log(x 2^dk) for x in [sqrt(2)/2, sqrt(2)), dk integral (fdlibm)."""
    f = x - 1.0
    hfsq = 0.5 * f * f
    s = f / (2.0 + f)
    z = s * s
    w = z * z
    t1 = w * (_LG2 + w * (_LG4 + w * _LG6))
    t2 = z * (_LG1 + w * (_LG3 + w * (_LG5 + w * _LG7)))
    return s * (hfsq + (t2 + t1)) + dk * _LN2LO - hfsq + f + dk * _LN2HI


def _sin_kernel(a):
    """sin(a), |a| <= pi/4 (fdlibm)."""
    z = a * a
    w = z * z
    r = _SN2 + z * (_SN3 + z * _SN4) + z * w * (_SN5 + z * _SN6)
    return a + (z * a) * (_SN1 + z * r)


def _cos_kernel(a):
    """cos(a), |a| <= pi/4 (fdlibm)."""
    z = a * a
    w = z * z
    r = z * (_CS1 + z * (_CS2 + z * _CS3)) + w * w * (_CS4 + z * (_CS5 + z * _CS6))
    hz = 0.5 * z
    v = 1.0 - hz
    return v + (((1.0 - v) - hz) + z * r)


def _second_key(key):
    """Key of a column's second hash: key + G (mod 2^64)."""
    return np.uint64((int(key) + int(_G)) & _MASK)


# --- numpy implementation ------------------------------------------------------------------------
def _mix_np(x):
    x = (x ^ (x >> _S30)) * _M1
    x = (x ^ (x >> _S27)) * _M2
    return x ^ (x >> _S31)


def voxel_keys(vids, skey) -> np.ndarray:
    """Per-voxel part of the hash: mix(stream key + voxel id * G)."""
    return _mix_np(np.uint64(skey) + np.asarray(vids, dtype=np.uint64) * _G)


def _trial_bases_np(vkey, trials):
    """(P, T) hash base of every (voxel, trial)."""
    return _mix_np(vkey[:, None] + trials.astype(np.uint64)[None, :] * _M1)


def _pm1_np(h):
    """Uniform on [-1, 1] from hash h (see the module docstring)."""
    return ((((h >> _S11) << _ONE) | _ONE).astype(np.int64) - _TWO53).astype(np.float64) * _INV53


def _log01_np(u):
    b = u.view(np.uint64) + _LOG_ADJ
    dk = ((b >> _S52).astype(np.int64) - _I1023).astype(np.float64)
    return _log_kernel(((b & _MANT) + _LOG_BASE).view(np.float64), dk)


def _cos_sin_np(h):
    """cos and sin of 2 pi w, w = (quadrant + fraction) / 4 uniform in (0, 1) from 53 bits of h;
    the fraction is reflected into (0, 1/2) in integers, so the polynomials see |a| < pi/4."""
    q = h >> _S62
    g = (h >> _S11) & _M51
    hb = (g >> _S50) & _ONE
    r = (np.where(hb == _ONE, _M51 - g, g).astype(np.float64) + 0.5) * _INV51
    a = r * _HALFPI
    C = _cos_kernel(a)
    S = _sin_kernel(a)
    sel = ((q & _ONE) ^ hb) == _ONE
    sgn_c = 1.0 - 2.0 * ((q ^ (q >> _ONE)) & _ONE).astype(np.float64)
    sgn_s = 1.0 - 2.0 * (q >> _ONE).astype(np.float64)
    return sgn_c * np.where(sel, S, C), sgn_s * np.where(sel, C, S)


def _normal_np(base, key):
    u = ((_mix_np(base ^ key) >> _S12).astype(np.float64) + 0.5) * _INV52
    rad = np.sqrt(-2.0 * _log01_np(u))
    return rad * _cos_sin_np(_mix_np(base ^ _second_key(key)))[0]


def _sphere_np(base, key):
    z = _pm1_np(_mix_np(base ^ key))
    rho = np.sqrt((1.0 - z) * (1.0 + z))
    c, s = _cos_sin_np(_mix_np(base ^ _second_key(key)))
    return rho * c, rho * s, z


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
            cols.append(_pm1_np(_mix_np(base ^ colkey[c])))
            c += 1
        elif f == SIGN:
            cols.append(np.where((_mix_np(base ^ colkey[c]) >> _S63) == _ONE, 1.0, -1.0))
            c += 1
        else:
            cols.extend(_sphere_np(base, colkey[c]))
            c += 3
    return cols


def _sdf_np(sdf, q, spacing, extrude):
    """Trilinear SDF at continuous crop indices q = (q0, q1, q2) (arrays), out-of-crop rules."""
    n = sdf.shape
    fs, ii, out2 = [], [], None
    for a in range(3):
        v = q[a]
        hi = n[a] - 1.0
        c = np.where(v < 0.0, 0.0, np.where(v > hi, hi, v))
        flo = 0.0 if extrude[a, 0] else 1.0
        fhi = 0.0 if extrude[a, 1] else 1.0
        dist = np.where(v < 0.0, (v * spacing[a]) * flo,
                        np.where(v > hi, ((v - hi) * spacing[a]) * fhi, 0.0))
        o = dist * dist
        out2 = o if out2 is None else out2 + o
        i = np.minimum(c.astype(np.int64), n[a] - 2)
        fs.append(c - i)
        ii.append(i)
    f0, f1, f2 = fs
    i0, i1, i2 = ii
    w0 = 1.0 - f0
    a00 = sdf[i0, i1, i2] * w0 + sdf[i0 + 1, i1, i2] * f0
    a10 = sdf[i0, i1 + 1, i2] * w0 + sdf[i0 + 1, i1 + 1, i2] * f0
    a01 = sdf[i0, i1, i2 + 1] * w0 + sdf[i0 + 1, i1, i2 + 1] * f0
    a11 = sdf[i0, i1 + 1, i2 + 1] * w0 + sdf[i0 + 1, i1 + 1, i2 + 1] * f0
    b0 = a00 + (a10 - a00) * f1
    b1 = a01 + (a11 - a01) * f1
    return (b0 + (b1 - b0) * f2) - np.sqrt(out2)


# Voxel-trial pairs per numpy step: bounds the fallback's temporaries (~40 arrays of 2 MB).
_NP_PAIRS = 1 << 18


def _damage_numpy(idx, vkey, Gi, theta, Li, fam, colkey, trial0, thresh, sdf, spacing, extrude, out):
    P, T = out.shape
    m = theta.shape[1]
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
            if len(fam):
                base = _trial_bases_np(vkey[a0:a1], np.arange(trial0 + t0, trial0 + t1, dtype=np.int64))
                for c, x in enumerate(_point_columns_np(base, fam, colkey)):
                    for a in range(3):
                        L = Li[a0:a1, a, c, None]
                        if np.any(L != 0.0):   # e + 0 * x == e for finite x: skipping changes nothing
                            e[a] = e[a] + L * x
            q = [idx[a0:a1, a, None] + e[a] for a in range(3)]
            out[a0:a1, t0:t1] = _sdf_np(sdf, q, spacing, extrude) < thresh[None, t0:t1]


def _point_draws_np(vkey, trials, fam, colkey):
    out = np.empty((len(trials), len(vkey), len(fam)))
    if len(vkey) and len(trials):
        for c, x in enumerate(_point_columns_np(_trial_bases_np(vkey, trials), fam, colkey)):
            out[:, :, c] = x.T
    return out


# --- numba implementation ------------------------------------------------------------------------
if nb is not None:
    @_intrinsic
    def _bits(typingctx, x):
        """The IEEE bits of a float64, as uint64 (a no-op bitcast)."""
        if not (isinstance(x, _nbt.Float) and x.bitwidth == 64):
            return None

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], _llir.IntType(64))
        return _nbt.uint64(x), codegen

    @_intrinsic
    def _float(typingctx, x):
        """The float64 with IEEE bits x (uint64)."""
        if not (isinstance(x, _nbt.Integer) and x.bitwidth == 64):
            return None

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], _llir.DoubleType())
        return _nbt.float64(x), codegen

    _jit = nb.njit(cache=True, inline="always")
    _log_kernel_nb = _jit(_log_kernel)
    _sin_kernel_nb = _jit(_sin_kernel)
    _cos_kernel_nb = _jit(_cos_kernel)

    @_jit
    def _mix(x):
        x = (x ^ (x >> _S30)) * _M1
        x = (x ^ (x >> _S27)) * _M2
        return x ^ (x >> _S31)

    @_jit
    def _pm1(h):
        return np.float64(np.int64(((h >> _S11) << _ONE) | _ONE) - _TWO53) * _INV53

    @_jit
    def _log01(u):
        b = _bits(u) + _LOG_ADJ
        dk = np.float64(np.int64(b >> _S52) - _I1023)
        return _log_kernel_nb(_float((b & _MANT) + _LOG_BASE), dk)

    @_jit
    def _phase(h):
        """(C, S, sel_cos, sgn_cos, sgn_sin): cos 2 pi w = sgn_cos * (S if sel_cos else C) and
        sin 2 pi w = sgn_sin * (C if sel_cos else S); w = (quadrant + fraction) / 4 from h."""
        q = h >> _S62
        g = (h >> _S11) & _M51
        hb = (g >> _S50) & _ONE
        r = (np.float64(_M51 - g if hb == _ONE else g) + 0.5) * _INV51
        a = r * _HALFPI
        sel = (q & _ONE) ^ hb
        sgn_c = 1.0 - 2.0 * np.float64((q ^ (q >> _ONE)) & _ONE)
        sgn_s = 1.0 - 2.0 * np.float64(q >> _ONE)
        return _cos_kernel_nb(a), _sin_kernel_nb(a), sel, sgn_c, sgn_s

    @_jit
    def _cos2pi(h):
        C, S, sel, sgn_c, sgn_s = _phase(h)
        return sgn_c * (S if sel == _ONE else C)

    @_jit
    def _normal(base, key, key2):
        u = (np.float64(_mix(base ^ key) >> _S12) + 0.5) * _INV52
        return math.sqrt(-2.0 * _log01(u)) * _cos2pi(_mix(base ^ key2))

    @_jit
    def _axis(v, hi, h, flo, fhi):
        """(clamped index, squared mm outside the crop along this axis); flo, fhi are 0 across a
        face the structure is extruded through, else 1. Selects only, so the loop vectorises."""
        c = 0.0 if v < 0.0 else (hi if v > hi else v)
        dist = (v * h) * flo if v < 0.0 else (((v - hi) * h) * fhi if v > hi else 0.0)
        return c, dist * dist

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
    def _shared_axis(e, thetaT, jl, gl, a, cnt, t0, n):
        """e[:n] = sum_k gl[a, k] * theta[t0 + t, jl[a, k]], k in order, four terms per pass."""
        for t in range(n):
            e[t] = 0.0
        k = 0
        while k + 4 <= cnt:
            ja, jb, jc, jd = jl[a, k], jl[a, k + 1], jl[a, k + 2], jl[a, k + 3]
            ga, gb, gc, gd = gl[a, k], gl[a, k + 1], gl[a, k + 2], gl[a, k + 3]
            for t in range(n):
                u = np.uint64(t0 + t)
                e[t] = (((e[t] + ga * thetaT[ja, u]) + gb * thetaT[jb, u]) + gc * thetaT[jc, u]) \
                    + gd * thetaT[jd, u]
            k += 4
        while k < cnt:
            j = jl[a, k]
            g = gl[a, k]
            for t in range(n):
                e[t] += g * thetaT[j, np.uint64(t0 + t)]
            k += 1

    @nb.njit(cache=True, parallel=True)
    def _damage_numba(idx, vkey, Gi, thetaT, Li, fam, colkey, colkey2, trial0, thresh, sdf,
                      spacing, extrude, out, block, block_major):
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
        nblk = (T + block - 1) // block
        jobs = P * nblk                       # (voxel, block of trials) pairs, in groups per task
        ngroups = min(jobs, 1024)
        for grp in nb.prange(ngroups):
            e0 = np.empty(block)
            e1 = np.empty(block)
            e2 = np.empty(block)
            base = np.empty(block, dtype=np.uint64)
            xs = np.empty(block)
            ys = np.empty(block)
            zs = np.empty(block)
            jl = np.empty((3, max(m, 1)), dtype=np.int64)
            gl = np.empty((3, max(m, 1)))
            for job in range(grp * jobs // ngroups, (grp + 1) * jobs // ngroups):
                if block_major != 0:  # consecutive jobs share a block of trials (and its theta)
                    b = job // P
                    p = job - b * P
                else:                 # consecutive jobs are one voxel's blocks
                    p = job // nblk
                    b = job - p * nblk
                t0 = b * block
                vk = vkey[p]
                p0, p1, p2 = idx[p, 0], idx[p, 1], idx[p, 2]
                n = min(block, T - t0)
                # shared part e_a = sum_j Gi[p, a, j] theta[t, j], in the order j = 0, 1, ... as
                # numpy sums it, skipping Gi == 0 (affine sources are sparse: ~1/3 non-zero)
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
                _shared_axis(e0, thetaT, jl, gl, 0, c0, t0, n)
                _shared_axis(e1, thetaT, jl, gl, 1, c1, t0, n)
                _shared_axis(e2, thetaT, jl, gl, 2, c2, t0, n)
                # per-point part, column by column
                if d > 0:
                    tr = np.uint64(trial0 + t0)
                    for t in range(n):
                        base[t] = _mix(vk + (tr + np.uint64(t)) * _M1)
                    c = 0
                    while c < d:
                        f = fam[c]
                        k = colkey[c]
                        if f == 0:  # NORMAL: radius, then angle (two short loops spill less)
                            k2 = colkey2[c]
                            for t in range(n):
                                u = (np.float64(_mix(base[t] ^ k) >> _S12) + 0.5) * _INV52
                                xs[t] = math.sqrt(-2.0 * _log01(u))
                            for t in range(n):
                                xs[t] = xs[t] * _cos2pi(_mix(base[t] ^ k2))
                            _accumulate(e0, e1, e2, xs, Li[p, 0, c], Li[p, 1, c], Li[p, 2, c], n)
                            c += 1
                        elif f == 1:  # UNIFORM on [-1, 1]
                            for t in range(n):
                                xs[t] = _pm1(_mix(base[t] ^ k))
                            _accumulate(e0, e1, e2, xs, Li[p, 0, c], Li[p, 1, c], Li[p, 2, c], n)
                            c += 1
                        elif f == 2:  # SIGN
                            for t in range(n):
                                xs[t] = 1.0 if (_mix(base[t] ^ k) >> _S63) == _ONE else -1.0
                            _accumulate(e0, e1, e2, xs, Li[p, 0, c], Li[p, 1, c], Li[p, 2, c], n)
                            c += 1
                        else:  # SPHERE: three columns, a uniformly random unit vector
                            k2 = colkey2[c]
                            for t in range(n):
                                z = _pm1(_mix(base[t] ^ k))
                                rho = math.sqrt((1.0 - z) * (1.0 + z))
                                C, S, sel, sgn_c, sgn_s = _phase(_mix(base[t] ^ k2))
                                xs[t] = rho * (sgn_c * (S if sel == _ONE else C))
                                ys[t] = rho * (sgn_s * (C if sel == _ONE else S))
                                zs[t] = z
                            _accumulate(e0, e1, e2, xs, Li[p, 0, c], Li[p, 1, c], Li[p, 2, c], n)
                            _accumulate(e0, e1, e2, ys, Li[p, 0, c + 1], Li[p, 1, c + 1],
                                        Li[p, 2, c + 1], n)
                            _accumulate(e0, e1, e2, zs, Li[p, 0, c + 2], Li[p, 1, c + 2],
                                        Li[p, 2, c + 2], n)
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
    def _point_draws_numba(vkey, trials, fam, colkey, colkey2, out):
        d = fam.shape[0]
        for p in range(vkey.shape[0]):
            for t in range(trials.shape[0]):
                base = _mix(vkey[p] + np.uint64(trials[t]) * _M1)
                c = 0
                while c < d:
                    f = fam[c]
                    if f == 0:
                        out[t, p, c] = _normal(base, colkey[c], colkey2[c])
                        c += 1
                    elif f == 1:
                        out[t, p, c] = _pm1(_mix(base ^ colkey[c]))
                        c += 1
                    elif f == 2:
                        out[t, p, c] = 1.0 if (_mix(base ^ colkey[c]) >> _S63) == _ONE else -1.0
                        c += 1
                    else:
                        z = _pm1(_mix(base ^ colkey[c]))
                        rho = math.sqrt((1.0 - z) * (1.0 + z))
                        C, S, sel, sgn_c, sgn_s = _phase(_mix(base ^ colkey2[c]))
                        out[t, p, c] = rho * (sgn_c * (S if sel == _ONE else C))
                        out[t, p, c + 1] = rho * (sgn_s * (C if sel == _ONE else S))
                        out[t, p, c + 2] = z
                        c += 3


# --- entry points --------------------------------------------------------------------------------
def backend() -> str:
    """'numba' (default) or 'numpy' (MARGIN_KERNEL=numpy, or numba not importable)."""
    choice = os.environ.get(ENV, "numba").strip().lower() or "numba"
    if choice not in ("numba", "numpy"):
        raise ValueError(f"{ENV} must be 'numba' or 'numpy', not {choice!r}")
    return "numpy" if nb is None else choice


def _second_keys(colkey):
    return np.array([_second_key(k) for k in colkey], dtype=np.uint64)


def damage_kernel(idx, vids, Gi, theta, Li, fam, colkey, skey, trial0, thresh, sdf, spacing,
                  extrude, out, kernel: str | None = None):
    """out[p, t] = True when targeting voxel p in trial trial0 + t damages the structure.

    idx (P,3) crop index of the voxels; vids (P,) grid-wide voxel ids (uint64); Gi (P,3,m) shared
    sensitivity in index units; theta (T,m); Li (P,3,d) per-point scales in index units; fam, colkey
    (d,) family codes and column keys; thresh (T,) burr radius + boundary shift per trial; out (P,T)
    boolean, C-contiguous. `kernel` overrides MARGIN_KERNEL ('numba' or 'numpy')."""
    P, T = out.shape
    if P == 0 or T == 0:
        return
    if not (out.flags.c_contiguous and out.dtype == np.bool_):
        raise ValueError("out must be a C-contiguous boolean array")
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
    wide = theta.nbytes > WIDE_THETA_BYTES
    _damage_numba(idx, vkey, Gi, np.ascontiguousarray(theta.T), Li, fam, colkey, _second_keys(colkey),
                  np.int64(trial0), thresh, sdf, spacing, extrude, out,
                  np.int64(BLOCK_WIDE if wide else BLOCK), np.int64(wide))


def point_draws(vids, trials, fam, colkey, skey, kernel: str | None = None) -> np.ndarray:
    """Per-point draws xi, shape (T, P, d), exactly as the kernel makes them."""
    vkey = voxel_keys(np.ascontiguousarray(vids, dtype=np.uint64), skey)
    trials = np.ascontiguousarray(trials, dtype=np.int64)
    fam = np.ascontiguousarray(fam, dtype=np.int64)
    colkey = np.ascontiguousarray(colkey, dtype=np.uint64)
    if (kernel or backend()) == "numpy":
        return _point_draws_np(vkey, trials, fam, colkey)
    out = np.empty((len(trials), len(vkey), len(fam)))
    _point_draws_numba(vkey, trials, fam, colkey, _second_keys(colkey), out)
    return out


__all__ = ["damage_kernel", "point_draws", "backend", "voxel_keys", "BLOCK", "ENV", "NORMAL",
           "UNIFORM", "SIGN", "SPHERE"]
