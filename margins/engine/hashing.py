"""The counter-based hash of the per-point draws and its exact transforms, in numba and numpy.

The hash
--------
A voxel's key in one stream is ``vkey = mix(stream key + voxel id * G)`` and its hash base in one
trial ``base = mix(vkey + trial * M1)`` (``mix``: the splitmix64 finaliser, G the golden-ratio
constant; trials are numbered from 0 over the whole stream). A draw with key k uses
``h = mix(base ^ k)``, a second number ``mix(base ^ (k + G))``. Transforms (all exact):

* uniform on [-1, 1]: ``(2 n + 1 - 2^53) / 2^53`` with ``n = h >> 11`` (53 bits);
* sign: the top bit of h;
* unit vector (families sphere and mount): Archimedes, ``z`` uniform on [-1, 1] from h, the
  azimuth from the second number;
* a standard exponential: ``-log u`` with ``u = (n + 1/2) / 2^52`` from the top 52 bits (never
  0 or 1), and an angle ``2 pi w`` from 53 bits (2 of quadrant, 51 of fraction, reduced exactly
  in integers).

Two implementations
-------------------
numba (the kernel's) and numpy (the fallback, MARGIN_KERNEL=numpy) evaluate every
floating-point operation in the same order with no fast-math and no fused multiply-add, and the only
transcendental functions, log, sin and cos, are fdlibm's kernels written once below in plain
arithmetic and run by both; sqrt is correctly rounded in both. So the draws of the two are
bit-identical.
"""

from __future__ import annotations

import numpy as np

try:  # numba is a dependency; the numpy path does not need it
    import numba as nb
    from llvmlite import ir as _llir
    from numba.core import types as _nbt
    from numba.extending import intrinsic as _intrinsic
except ImportError:  # pragma: no cover
    nb = None  # type: ignore[assignment]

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

# --- elementary functions in plain arithmetic ----------------------------------------------------
# fdlibm's (musl's) log kernel and sin/cos kernels on |a| <= pi/4, written once and used by both
# implementations (numba compiles these very functions, numpy runs them on arrays), so both round
# alike. Each is within 1 ulp (tests/engine/test_kernel_fallback.py checks them against libm).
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


def second_key(key) -> np.uint64:
    """Key of a draw's second hash: key + G (mod 2^64)."""
    return np.uint64((int(key) + int(_G)) & _MASK)


def second_keys(colkey) -> np.ndarray:
    return np.array([second_key(k) for k in colkey], dtype=np.uint64)


def _mix_int(x: int) -> int:
    x &= _MASK
    x = ((x ^ (x >> 30)) * int(_M1)) & _MASK
    x = ((x ^ (x >> 27)) * int(_M2)) & _MASK
    return x ^ (x >> 31)


# --- numpy implementation ------------------------------------------------------------------------
def _mix_np(x):
    x = (x ^ (x >> _S30)) * _M1
    x = (x ^ (x >> _S27)) * _M2
    return x ^ (x >> _S31)


def voxel_keys(vids, skey) -> np.ndarray:
    """Per-voxel part of the hash: mix(stream key + voxel id * G)."""
    return _mix_np(np.uint64(skey) + np.asarray(vids, dtype=np.uint64) * _G)


def trial_bases(vkey, trials) -> np.ndarray:
    """Hash base of each (voxel, trial) pair (arrays of equal shape, or broadcastable)."""
    return _mix_np(np.asarray(vkey, dtype=np.uint64) + np.asarray(trials).astype(np.uint64) * _M1)


def _pm1_np(h):
    """Uniform on [-1, 1] from hash h (see the module docstring)."""
    return ((((h >> _S11) << _ONE) | _ONE).astype(np.int64) - _TWO53).astype(np.float64) * _INV53


def _u52_np(h):
    return ((h >> _S12).astype(np.float64) + 0.5) * _INV52


def _log01_np(u):
    b = u.view(np.uint64) + _LOG_ADJ
    dk = ((b >> _S52).astype(np.int64) - _I1023).astype(np.float64)
    return _log_kernel(((b & _MANT) + _LOG_BASE).view(np.float64), dk)


def _exp1_np(h):
    """A standard exponential from hash h."""
    return -_log01_np(_u52_np(h))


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


def _sphere_np(base, key):
    z = _pm1_np(_mix_np(base ^ key))
    rho = np.sqrt((1.0 - z) * (1.0 + z))
    c, s = _cos_sin_np(_mix_np(base ^ second_key(key)))
    return rho * c, rho * s, z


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
    def _u52(h):
        return (np.float64(h >> _S12) + 0.5) * _INV52

    @_jit
    def _log01(u):
        b = _bits(u) + _LOG_ADJ
        dk = np.float64(np.int64(b >> _S52) - _I1023)
        return _log_kernel_nb(_float((b & _MANT) + _LOG_BASE), dk)

    @_jit
    def _exp1(h):
        return -_log01(_u52(h))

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
