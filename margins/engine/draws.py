"""Per-point draws: the normal columns by per-voxel exceedance sampling, and every family's
draws as the kernel makes them (the hash and its transforms: margins.engine.hashing).

Normal columns: exceedance sampling
-----------------------------------
The n normal columns of a budget are drawn in Box-Muller slots of two: slot l carries
``E_l ~ Exp(1)`` and an angle ``phi_l``, and gives ``sqrt(2 E_l) (cos phi_l, sin phi_l)`` (an odd
last column takes the cosine alone), so the columns are independent standard normals and
``|z|^2 <= 2 S`` with ``S = E_1 + ... + E_m ~ Gamma(m)``, ``m = ceil(n / 2)``.

Each voxel has a *level* j (a stream-wide choice, margins.engine.culling; never a function of any
per-point draw): level 0 draws every pair plainly (``E_l = -log u_l``). A level j >= 1 has a
threshold s_j with ``p_j = P(S > s_j)`` (about 2^-j), and splits the voxel's trials into

* **exceedances**, the trials with ``S > s_j``: a Bernoulli(p_j) process over the stream's
  trials, drawn by geometric gaps (``1 + floor(log u / log(1 - p_j))``) from the voxel's own keys,
  block by block of EXC_BLOCK trials (a Bernoulli process restarted at a fixed trial is the same
  process), so the same trials whatever window is asked for, at a cost proportional to the
  window. Their S is drawn from the tail exactly, without rejection: ``S = s_j + X``, X a
  Gamma(i + 1) with probability proportional to ``s_j^(m-1-i) / (m-1-i)!`` (the binomial
  expansion of ``(s_j + x)^(m-1) e^(-x)``), then split
  ``E_l = S Y_l / sum Y`` with Y_l standard exponentials (the split of a Gamma(m) sum into iid
  exponentials is uniform on the simplex and independent of the sum);
* the others, ``S <= s_j``: their normal part is at most ``sqrt(2 s_j) ||L_N||``, so a pair whose
  shared part cannot bring the tip within that of the structure cannot fail and is never drawn.
  Where it is drawn, ``(E_l)`` is drawn conditioned on ``S <= s_j`` by rejection (attempt a uses
  keys ``k ^ mix(a K)``; the acceptance is 1 - p_j >= 3/4, and after 64 attempts - probability
  below 2^-128 - the last attempt is scaled onto ``S = s_j``).

Every pair's normal columns therefore have exactly the law of independent standard normals,
independent across columns, voxels and trials, whatever the level: the level changes which pairs
need any arithmetic, not the law (tests/engine/test_kernel_fallback.py checks moments, KS, tails and
independence at several levels, and the conditional laws). The largest |z| the transforms can
give is about 13 (52-bit uniforms in a tail draw), far beyond any probability that matters.

Both implementations (numba and numpy) round alike (margins.engine.hashing), so their draws are
bit-identical.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from errormodels.base import NORMAL, SIGN, UNIFORM

from .hashing import (
    _G,
    _INV53,
    _M1,
    _M2,
    _MASK,
    _ONE,
    _S11,
    _S63,
    _cos_sin_np,
    _exp1_np,
    _log01_np,
    _mix_int,
    _mix_np,
    _pm1_np,
    _sphere_np,
    _u52_np,
    second_keys,
    trial_bases,
    voxel_keys,
)

try:  # numba is a dependency; the numpy path does not need it
    import numba as nb
except ImportError:  # pragma: no cover
    nb = None  # type: ignore[assignment]

# Salts of the normal slots' keys (any fixed odd constants; they only separate the streams of hashes).
_K_TAIL = 0xD1B54A32D192ED03
_K_MIX = 0x8CB92BA72F3D8DD7
_K_EXC = 0xA0761D6478BD642F
_K_ATTEMPT = np.uint64(0xE7037ED1A0B428DB)
MAX_ATTEMPTS = 64          # rejection attempts of a pair below its level's threshold
EXC_BLOCK = 1024           # trials per block of a voxel's exceedance process
LEVEL_MAX = 40             # exceedance rates down to about 2^-40
LEVEL_MIN = 2              # ... and up to about 1/4 (level 0 draws plainly)


# --- the exceedance ladder -----------------------------------------------------------------------
class Ladder:
    """Per level j: the threshold s_j on S ~ Gamma(m), the radius bound r_j = sqrt(2 s_j) of the
    pairs below it, the exceedance rate p_j = P(S > s_j), log(1 - p_j) for the geometric gaps, and
    the cumulative mixture weights of the tail draw (row j). Level 0: every pair drawn plainly."""

    def __init__(self, m: int):
        from scipy import special
        self.m = int(m)
        L = LEVEL_MAX + 1
        self.s = np.zeros(L)
        self.r = np.full(L, np.inf)
        self.p = np.ones(L)
        self.log1m = np.full(L, -np.inf)
        self.cumw = np.ones((L, max(self.m, 1)))
        if self.m == 0:
            return
        for j in range(1, L):
            s = float(special.gammainccinv(self.m, 2.0 ** -max(j, LEVEL_MIN)))
            self.s[j] = s
            self.r[j] = math.sqrt(2.0 * s)
            self.p[j] = float(special.gammaincc(self.m, s))
            self.log1m[j] = math.log1p(-self.p[j])
            w = np.array([s ** (self.m - 1 - i) / math.factorial(self.m - 1 - i) for i in range(self.m)])
            cw = np.cumsum(w / w.sum())
            cw[-1] = 1.0
            self.cumw[j] = cw


@functools.cache
def ladder(m: int) -> Ladder:
    return Ladder(m)


class NormalSlots:
    """The normal columns of a budget (`fam`, `colkey`) as Box-Muller slots, with their keys."""

    def __init__(self, fam, colkey):
        fam = np.asarray(fam, dtype=np.int64)
        colkey = np.asarray(colkey, dtype=np.uint64)
        self.cols = np.flatnonzero(fam == NORMAL)
        self.n = len(self.cols)
        self.m = (self.n + 1) // 2
        first = [int(colkey[self.cols[2 * sl]]) for sl in range(self.m)]
        self.ky = np.array(first, dtype=np.uint64)
        self.kph = second_keys(self.ky) if self.m else np.zeros(0, np.uint64)
        self.kg = np.array([_mix_int(k ^ _K_TAIL) for k in first], dtype=np.uint64)
        base = first[0] if first else 0
        self.kmix = np.uint64(_mix_int(base ^ _K_MIX))
        self.kexc = np.uint64(_mix_int(base ^ _K_EXC))
        self.ladder = ladder(self.m)

    def args(self):
        """The arrays the numba functions take (fixed order)."""
        lad = self.ladder
        return (np.int64(self.n), np.int64(self.m), self.ky, self.kph, self.kg, self.kmix, self.kexc,
                lad.s, lad.log1m, lad.cumw)


def _attempt_key(k, a: int):
    return np.uint64(int(k) ^ _mix_int(a * int(_K_ATTEMPT)))


def slot_sums_np(base, kind, level, slots: NormalSlots):
    """(S, E): each pair's S and its slots' exponentials (m, N) for kinds 0 (plain), 1
    (exceedance) and 2 (below its level's threshold), as the numba kernel draws them."""
    lad, m = slots.ladder, slots.m
    N = len(base)
    s0 = lad.s[level]
    E = np.stack([_exp1_np(_mix_np(base ^ slots.ky[sl])) for sl in range(m)]) if m else np.zeros((0, N))
    S = np.zeros(N)
    for sl in range(m):
        S = S + E[sl]
    exc = kind == 1
    if exc.any():
        b, s = base[exc], s0[exc]
        u = ((_mix_np(b ^ slots.kmix) >> _S11).astype(np.float64) + 0.5) * _INV53
        cw = lad.cumw[level[exc]]
        comp = np.zeros(len(b), dtype=np.int64)
        for i in range(m - 1):
            comp += (u >= cw[:, i]) & (comp == i)
        x = np.zeros(len(b))
        for i in range(m):
            x = x + np.where(i <= comp, _exp1_np(_mix_np(b ^ slots.kg[i])), 0.0)
        tail = s + x
        if m > 1:
            Y, sy = E[:, exc], S[exc]
            E[:, exc] = tail[None, :] * (Y / sy[None, :])
        else:
            E[:, exc] = tail[None, :]
        S[exc] = tail
    low = np.flatnonzero((kind == 2) & (S > s0))
    for a in range(1, MAX_ATTEMPTS + 1):
        if not len(low):
            break
        if a == MAX_ATTEMPTS:                       # probability < 2^-128: onto the threshold
            E[:, low] = E[:, low] * (s0[low] / S[low])[None, :]
            S[low] = s0[low]
            break
        b = base[low]
        Ea = np.stack([_exp1_np(_mix_np(b ^ _attempt_key(slots.ky[sl], a))) for sl in range(m)])
        Sa = np.zeros(len(b))
        for sl in range(m):
            Sa = Sa + Ea[sl]
        E[:, low], S[low] = Ea, Sa
        low = low[Sa > s0[low]]
    return S, E


def normals_np(base, kind, level, slots: NormalSlots) -> list:
    """The normal columns (list of n arrays) of the pairs (hash bases, kinds, their voxels' levels)."""
    _, E = slot_sums_np(base, kind, level, slots)
    out = []
    for sl in range(slots.m):
        rad = np.sqrt(2.0 * E[sl])
        c, s = _cos_sin_np(_mix_np(base ^ slots.kph[sl]))
        out.append(rad * c)
        if 2 * sl + 1 < slots.n:
            out.append(rad * s)
    return out


def point_columns_np(base, kind, level, fam, colkey, slots: NormalSlots) -> list:
    """xi for an array of hash bases: one array per column of `fam`."""
    cols: list = [None] * len(fam)
    if slots.n:
        for c, z in zip(slots.cols, normals_np(base, kind, level, slots), strict=True):
            cols[c] = z
    d = len(fam)
    c = 0
    while c < d:
        f = fam[c]
        if f == NORMAL:
            c += 1
        elif f == UNIFORM:
            cols[c] = _pm1_np(_mix_np(base ^ colkey[c]))
            c += 1
        elif f == SIGN:
            cols[c] = np.where((_mix_np(base ^ colkey[c]) >> _S63) == _ONE, 1.0, -1.0)
            c += 1
        else:
            cols[c:c + 3] = _sphere_np(base, colkey[c])
            c += 3
    return cols


def exceedance_key(vkey, slots: NormalSlots) -> np.ndarray:
    """Per voxel: the key of its exceedance process."""
    return _mix_np(np.asarray(vkey, dtype=np.uint64) ^ slots.kexc)


def exceedances_np(xkey, levels, limit: int, slots: NormalSlots, lo: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Each voxel's exceedance trials in [lo, limit) (CSR: ptr, trials ascending); none at level 0."""
    lad = slots.ladder
    levels = np.asarray(levels)
    P = len(xkey)
    lists: list[list[int]] = [[] for _ in range(P)]
    act = np.flatnonzero((levels > 0) & (slots.m > 0))
    for blk in range(lo // EXC_BLOCK, -(-limit // EXC_BLOCK)):
        end = min((blk + 1) * EXC_BLOCK, limit)
        bkey = _mix_np(xkey[act] + np.uint64((blk * int(_M2)) & _MASK))
        pos = np.full(len(act), blk * EXC_BLOCK - 1.0)
        live = np.arange(len(act))
        i = 0
        while len(live):
            u = _u52_np(_mix_np(bkey[live] + np.uint64((i * int(_G)) & _MASK)))
            pos[live] = pos[live] + (1.0 + np.floor(_log01_np(u) / lad.log1m[levels[act[live]]]))
            ok = pos[live] < end
            for q in live[ok]:
                if pos[q] >= lo:
                    lists[act[q]].append(int(pos[q]))
            live = live[ok]
            i += 1
    count = np.array([len(x) for x in lists], dtype=np.int64)
    ptr = np.zeros(P + 1, dtype=np.int64)
    np.cumsum(count, out=ptr[1:])
    return ptr, (np.concatenate([np.asarray(x, np.int64) for x in lists]) if P and ptr[-1] else np.zeros(0, np.int64))


def _pair_kinds(levels, ptr, exc, trials):
    """(T, P) kind of each (trial, voxel): 0 plain (level 0), 1 exceedance, 2 below."""
    T, P = len(trials), len(levels)
    kind = np.where(np.asarray(levels)[None, :] > 0, 2, 0).repeat(T, axis=0).astype(np.int64)
    for p in range(P):
        e = exc[ptr[p]:ptr[p + 1]]
        kind[np.isin(trials, e), p] = 1
    return kind


# --- numba implementation ------------------------------------------------------------------------
if nb is not None:
    from .hashing import _exp1, _jit, _log01, _mix, _phase, _pm1, _u52

    @_jit
    def _attempt(k, a):
        return k ^ _mix(np.uint64(a) * _K_ATTEMPT)

    @_jit
    def exceedances_in(xkey, log1m, lo, hi, out, k0):
        """The voxel's exceedances in [lo, hi) (stream trial numbers), block by block, written to
        out[k0:] relative to lo when out has room; their number."""
        k = 0
        for blk in range(lo // EXC_BLOCK, (hi + EXC_BLOCK - 1) // EXC_BLOCK):
            end = min((blk + 1) * EXC_BLOCK, hi)
            bkey = _mix(xkey + np.uint64(blk) * _M2)
            pos = np.float64(blk * EXC_BLOCK) - 1.0
            i = 0
            while True:
                u = _u52(_mix(bkey + np.uint64(i) * _G))
                pos = pos + (1.0 + math.floor(_log01(u) / log1m))
                if pos >= end:
                    break
                if pos >= lo:
                    if out.shape[0] > 0:
                        out[k0 + k] = np.int64(pos) - lo
                    k += 1
                i += 1
        return k

    @_jit
    def slot_sum(base, kind, s0, cumw_row, m, ky, kg, kmix, E, t):
        """S of one pair and, in E[:, t], its slots' exponentials (kind 0 plain, 1 exceedance above
        s0 - the tail draw and its split - 2 below s0, by rejection); see the module docstring."""
        if kind == 1:
            u = (np.float64(_mix(base ^ kmix) >> _S11) + 0.5) * _INV53
            comp = 0
            while comp < m - 1 and u >= cumw_row[comp]:
                comp += 1
            x = 0.0
            for i in range(comp + 1):
                x += _exp1(_mix(base ^ kg[i]))
            tail = s0 + x
            if m > 1:
                sy = 0.0
                for sl in range(m):
                    y = _exp1(_mix(base ^ ky[sl]))
                    E[sl, t] = y
                    sy += y
                for sl in range(m):
                    E[sl, t] = tail * (E[sl, t] / sy)
            else:
                E[0, t] = tail
            return tail
        S = 0.0
        for sl in range(m):
            y = _exp1(_mix(base ^ ky[sl]))
            E[sl, t] = y
            S += y
        if kind == 0 or S <= s0:
            return S
        for a in range(1, MAX_ATTEMPTS + 1):
            if a == MAX_ATTEMPTS:                   # probability < 2^-128: onto the threshold
                for sl in range(m):
                    E[sl, t] = E[sl, t] * (s0 / S)
                return s0
            S = 0.0
            for sl in range(m):
                y = _exp1(_mix(base ^ _attempt(ky[sl], a)))
                E[sl, t] = y
                S += y
            if S <= s0:
                return S
        return S

    @_jit
    def slot_normals(base, E, t, n, m, kph, Z, zt):
        """The n normal columns of a pair into Z[:, zt] from its slots' exponentials E[:, t]."""
        for sl in range(m):
            rad = math.sqrt(2.0 * E[sl, t])
            C, S, sel, sgn_c, sgn_s = _phase(_mix(base ^ kph[sl]))
            Z[2 * sl, zt] = rad * (sgn_c * (S if sel == _ONE else C))
            if 2 * sl + 1 < n:
                Z[2 * sl + 1, zt] = rad * (sgn_s * (C if sel == _ONE else S))

    @nb.njit(cache=True, parallel=True, nogil=True)
    def _exceedances_count(xkey, levels, lo, hi, log1m, out):
        none = np.zeros(0, dtype=np.int64)
        for p in nb.prange(xkey.shape[0]):
            out[p] = exceedances_in(xkey[p], log1m[levels[p]], lo, hi, none, 0) if levels[p] > 0 else 0

    @nb.njit(cache=True, parallel=True, nogil=True)
    def _exceedances_fill(xkey, levels, lo, hi, log1m, ptr, out):
        for p in nb.prange(xkey.shape[0]):
            if levels[p] > 0 and ptr[p + 1] > ptr[p]:
                exceedances_in(xkey[p], log1m[levels[p]], lo, hi, out, ptr[p])
                for i in range(ptr[p], ptr[p + 1]):
                    out[i] += lo

    @nb.njit(cache=True, nogil=True)
    def _point_draws_numba(vkey, trials, kind, levels, fam, colkey, colkey2, n, m, ky, kph, kg, kmix,
                           lad_s, lad_cumw, out):
        d = fam.shape[0]
        E = np.empty((max(m, 1), 1))
        Z = np.empty((max(n, 1), 1))
        for p in range(vkey.shape[0]):
            j = levels[p]
            for t in range(trials.shape[0]):
                base = _mix(vkey[p] + np.uint64(trials[t]) * _M1)
                if n > 0:
                    slot_sum(base, kind[t, p], lad_s[j], lad_cumw[j], m, ky, kg, kmix, E, 0)
                    slot_normals(base, E, 0, n, m, kph, Z, 0)
                c = 0
                cn = 0
                while c < d:
                    f = fam[c]
                    if f == NORMAL:
                        out[t, p, c] = Z[cn, 0]
                        cn += 1
                        c += 1
                    elif f == UNIFORM:
                        out[t, p, c] = _pm1(_mix(base ^ colkey[c]))
                        c += 1
                    elif f == SIGN:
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


def exceedances(vkey, levels, limit: int, slots: NormalSlots, kernel: str = "numba", lo: int = 0):
    """Each voxel's exceedance trials in [lo, limit) (stream trial numbers), as CSR (ptr, trials)."""
    xkey = exceedance_key(vkey, slots)
    levels = np.ascontiguousarray(levels, dtype=np.int64)
    if kernel == "numpy" or nb is None:
        return exceedances_np(xkey, levels, limit, slots, lo)
    if slots.m == 0:
        levels = np.zeros_like(levels)
    count = np.zeros(len(xkey), dtype=np.int64)
    _exceedances_count(xkey, levels, int(lo), int(limit), slots.ladder.log1m, count)
    ptr = np.zeros(len(xkey) + 1, dtype=np.int64)
    np.cumsum(count, out=ptr[1:])
    out = np.empty(ptr[-1], dtype=np.int64)
    _exceedances_fill(xkey, levels, int(lo), int(limit), slots.ladder.log1m, ptr, out)
    return ptr, out


def point_draws(vids, trials, fam, colkey, skey, kernel: str = "numba", levels=None) -> np.ndarray:
    """Per-point draws xi, shape (T, P, d), exactly as the kernel makes them; `levels` (P,) are the
    voxels' exceedance levels (margins.engine.culling.levels; default 0, every pair drawn plainly:
    the same law)."""
    vkey = voxel_keys(np.ascontiguousarray(vids, dtype=np.uint64), skey)
    trials = np.ascontiguousarray(trials, dtype=np.int64)
    fam = np.ascontiguousarray(fam, dtype=np.int64)
    colkey = np.ascontiguousarray(colkey, dtype=np.uint64)
    slots = NormalSlots(fam, colkey)
    levels = np.zeros(len(vkey), np.int64) if levels is None else np.ascontiguousarray(levels, dtype=np.int64)
    if slots.n and len(trials) and (levels > 0).any():
        ptr, exc = exceedances(vkey, levels, int(trials.max()) + 1, slots, kernel)
        kind = _pair_kinds(levels, ptr, exc, trials)
    else:
        kind = np.where(levels[None, :] > 0, 2, 0).repeat(len(trials), axis=0).astype(np.int64)
    out = np.empty((len(trials), len(vkey), len(fam)))
    if not (len(vkey) and len(trials)):
        return out
    if kernel == "numpy" or nb is None:
        base = trial_bases(vkey[None, :], trials[:, None])
        lev = np.broadcast_to(levels[None, :], base.shape)
        cols = point_columns_np(base.ravel(), kind.ravel(), lev.ravel(), fam, colkey, slots)
        for c, x in enumerate(cols):
            out[:, :, c] = x.reshape(base.shape)
        return out
    n, m, ky, kph, kg, kmix, _, lad_s, _, lad_cumw = slots.args()
    _point_draws_numba(vkey, trials, kind, levels, fam, colkey, second_keys(colkey), n, m, ky, kph, kg, kmix,
                       lad_s, lad_cumw, out)
    return out
