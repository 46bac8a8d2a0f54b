"""The hot loop: does targeting voxel v in trial k put the drill into the structure?

For every (voxel, trial) the kernel forms the displacement in the crop's index space

    d = Gi[v] @ theta[k] + sum_c Li[v, :, c] * xi_c(k, v)

draws xi from the counter-based hash (see `margins.streams`), interpolates the structure's signed
distance field trilinearly at idx[v] + d and flags damage when sdf < burr radius + shift[k].

Points that leave the crop: the SDF is bounded below by the 1-Lipschitz bound
sdf(clamped) - |p - clamped| (conservative), except across an image face that the structure
touches: there the structure is taken to continue straight out of the field of view (the label map
extruded across that face), so the SDF is that of the clamped point along that axis.

`point_draws` is the same draw in plain numpy (pilot sampling, the tests' reference).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from errormodels.base import NORMAL, SIGN, SPHERE, UNIFORM

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_G = np.uint64(0x9E3779B97F4A7C15)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_ONE = np.uint64(1)
_INV53 = 1.0 / 9007199254740992.0


@nb.njit(cache=True, inline="always")
def _mix(x):
    x = (x ^ (x >> _S30)) * _M1
    x = (x ^ (x >> _S27)) * _M2
    return x ^ (x >> _S31)


@nb.njit(cache=True, inline="always")
def _unif(h):
    return (np.float64(h >> _S11) + 0.5) * _INV53


@nb.njit(cache=True)
def _phi_inv_tail(p):
    """Standard normal quantile for p < exp(-25) (beyond AS241's middle region): Newton on erfc."""
    z = -math.sqrt(-2.0 * math.log(p))
    for _ in range(60):
        f = 0.5 * math.erfc(-z / math.sqrt(2.0)) - p
        step = f / (math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi))
        z -= step
        if abs(step) < 1e-15 * max(1.0, abs(z)):
            break
    return z


@nb.njit(cache=True, inline="always")
def _phi_inv(p):
    """Standard normal quantile (Wichura's AS241, ~1e-16 relative), p in (0, 1).

    One uniform per normal, and 85 % of draws need only a rational polynomial: several times
    cheaper than Box-Muller's log/sqrt/cos."""
    q = p - 0.5
    if abs(q) <= 0.425:
        r = 0.180625 - q * q
        return q * (((((((2509.0809287301226727 * r + 33430.575583588128105) * r
                         + 67265.770927008700853) * r + 45921.953931549871457) * r
                       + 13731.693765509461125) * r + 1971.5909503065514427) * r
                     + 133.14166789178437745) * r + 3.387132872796366608) / \
            (((((((5226.495278852854561 * r + 28729.085735721942674) * r + 39307.89580009271061) * r
                 + 21213.794301586595867) * r + 5394.1960214247511077) * r + 687.1870074920579083) * r
              + 42.313330701600911252) * r + 1.0)
    r = p if q < 0.0 else 1.0 - p
    s = math.sqrt(-math.log(r))
    if s <= 5.0:
        s -= 1.6
        v = (((((((7.7454501427834140764e-4 * s + 0.0227238449892691845833) * s
                  + 0.24178072517745061177) * s + 1.27045825245236838258) * s
                + 3.64784832476320460504) * s + 5.7694972214606914055) * s
              + 4.6303378461565452959) * s + 1.42343711074968357734) / \
            (((((((1.05075007164441684324e-9 * s + 5.475938084995344946e-4) * s
                  + 0.0151986665636164571966) * s + 0.14810397642748007459) * s
                + 0.68976733498510000455) * s + 1.6763848301838038494) * s
              + 2.05319162663775882187) * s + 1.0)
    else:
        v = -_phi_inv_tail(r)
    return -v if q < 0.0 else v


@nb.njit(cache=True, inline="always")
def _normal(base, key):
    return _phi_inv(_unif(_mix(base ^ key)))


@nb.njit(cache=True)
def _draw_columns(base, fam, colkey, xi):
    """Fill xi[c] for one (voxel, trial) from the hash base."""
    d = fam.shape[0]
    c = 0
    while c < d:
        f = fam[c]
        if f == 0:  # NORMAL
            xi[c] = _normal(base, colkey[c])
            c += 1
        elif f == 1:  # UNIFORM on [-1, 1]
            xi[c] = 2.0 * _unif(_mix(base ^ colkey[c])) - 1.0
            c += 1
        elif f == 2:  # SIGN
            xi[c] = 1.0 if (_mix(base ^ colkey[c]) >> np.uint64(63)) == _ONE else -1.0
            c += 1
        else:  # SPHERE: three columns, a uniformly random unit vector
            a = _normal(base, colkey[c])
            b = _normal(base, colkey[c + 1])
            z = _normal(base, colkey[c + 2])
            n = math.sqrt(a * a + b * b + z * z)
            if n == 0.0:
                a, b, z, n = 1.0, 0.0, 0.0, 1.0
            xi[c] = a / n
            xi[c + 1] = b / n
            xi[c + 2] = z / n
            c += 3


@nb.njit(cache=True, inline="always")
def _base(skey, vid, trial):
    return _mix(_mix(skey + vid * _G) + np.uint64(trial) * _M1)


@nb.njit(cache=True, inline="always")
def _clamp_axis(v, n, h, lo_extrude, hi_extrude):
    """Clamp a continuous index to [0, n-1]; returns (clamped, squared mm outside, counted)."""
    hi = n - 1.0
    if v < 0.0:
        return 0.0, (0.0 if lo_extrude else (v * h) ** 2)
    if v > hi:
        return hi, (0.0 if hi_extrude else ((v - hi) * h) ** 2)
    return v, 0.0


@nb.njit(cache=True, inline="always")
def _sdf_at(sdf, q0, q1, q2, spacing, extrude):
    """Trilinear SDF at continuous crop index (q0, q1, q2) with the out-of-crop rules.

    extrude[a, s] (s=0 low face, 1 high face): that crop face is an image face the structure
    touches; leaving through it adds no distance (the structure continues outside the image)."""
    n0, n1, n2 = sdf.shape
    c0, o0 = _clamp_axis(q0, n0, spacing[0], extrude[0, 0], extrude[0, 1])
    c1, o1 = _clamp_axis(q1, n1, spacing[1], extrude[1, 0], extrude[1, 1])
    c2, o2 = _clamp_axis(q2, n2, spacing[2], extrude[2, 0], extrude[2, 1])
    i0 = min(int(c0), n0 - 2)
    i1 = min(int(c1), n1 - 2)
    i2 = min(int(c2), n2 - 2)
    f0 = c0 - i0
    f1 = c1 - i1
    f2 = c2 - i2
    g0 = 1.0 - f0
    a00 = sdf[i0, i1, i2] * g0 + sdf[i0 + 1, i1, i2] * f0
    a10 = sdf[i0, i1 + 1, i2] * g0 + sdf[i0 + 1, i1 + 1, i2] * f0
    a01 = sdf[i0, i1, i2 + 1] * g0 + sdf[i0 + 1, i1, i2 + 1] * f0
    a11 = sdf[i0, i1 + 1, i2 + 1] * g0 + sdf[i0 + 1, i1 + 1, i2 + 1] * f0
    b0 = a00 + (a10 - a00) * f1
    b1 = a01 + (a11 - a01) * f1
    val = b0 + (b1 - b0) * f2
    out2 = o0 + o1 + o2
    if out2 > 0.0:
        val -= math.sqrt(out2)
    return val


@nb.njit(cache=True, parallel=True)
def damage_kernel(idx, vids, Gi, theta, Li, fam, colkey, skey, trial0, thresh, sdf, spacing,
                  extrude, out):
    """out[p, t] = True when targeting voxel p in trial trial0 + t damages the structure.

    idx (P,3) crop index of the voxels; vids (P,) grid-wide voxel ids (uint64); Gi (P,3,m) shared
    sensitivity in index units; theta (T,m); Li (P,3,d) per-point scales in index units; fam, colkey
    (d,) family codes and column keys; thresh (T,) burr radius + boundary shift per trial."""
    P = idx.shape[0]
    T = theta.shape[0]
    m = theta.shape[1]
    d = fam.shape[0]
    for p in nb.prange(P):
        xi = np.empty(d)
        vid = vids[p]
        for t in range(T):
            e0 = 0.0
            e1 = 0.0
            e2 = 0.0
            for j in range(m):
                th = theta[t, j]
                e0 += Gi[p, 0, j] * th
                e1 += Gi[p, 1, j] * th
                e2 += Gi[p, 2, j] * th
            if d > 0:
                _draw_columns(_base(skey, vid, trial0 + t), fam, colkey, xi)
                for c in range(d):
                    x = xi[c]
                    e0 += Li[p, 0, c] * x
                    e1 += Li[p, 1, c] * x
                    e2 += Li[p, 2, c] * x
            val = _sdf_at(sdf, idx[p, 0] + e0, idx[p, 1] + e1, idx[p, 2] + e2, spacing, extrude)
            out[p, t] = val < thresh[t]


@nb.njit(cache=True)
def _draws_serial(vids, trials, fam, colkey, skey, out):
    d = fam.shape[0]
    xi = np.empty(d)
    for p in range(vids.shape[0]):
        for t in range(trials.shape[0]):
            _draw_columns(_base(skey, vids[p], trials[t]), fam, colkey, xi)
            for c in range(d):
                out[t, p, c] = xi[c]


def point_draws(vids, trials, fam, colkey, skey) -> np.ndarray:
    """Per-point draws xi, shape (T, P, d), exactly as the kernel makes them."""
    vids = np.ascontiguousarray(vids, dtype=np.uint64)
    trials = np.ascontiguousarray(trials, dtype=np.int64)
    fam = np.ascontiguousarray(fam, dtype=np.int64)
    colkey = np.ascontiguousarray(colkey, dtype=np.uint64)
    out = np.empty((len(trials), len(vids), len(fam)))
    _draws_serial(vids, trials, fam, colkey, np.uint64(skey), out)
    return out


__all__ = ["damage_kernel", "point_draws", "NORMAL", "UNIFORM", "SIGN", "SPHERE"]
