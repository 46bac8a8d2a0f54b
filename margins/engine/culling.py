"""Exact culling: the trials in which a voxel cannot fail are left out before the kernel runs.

Targeting voxel v (a cell centre, signed distance D_v to the structure's cells) in trial k moves
the tip by e = G(v) theta_k + L(v) xi. The signed distance is 1-Lipschitz, so the tip can reach
the structure only if |e| >= D_v - t_k, with t_k the trial's threshold (burr radius + boundary
shift; where t_k != 0 the kernel's lower-bound test can lose up to one cell diagonal more). Bound
the parts:

* shared (margins.engine.bounds): tiles of about 3 mm cover the crop; at a tile's anchor a (its centre) the table of
  s_k = |G(a) theta_k| is computed once per stream. For v in the tile,
  |G(v) theta_k| <= s_k + delta_v n_k with delta_v = ||(G(v) - G(a)) diag(w)||_F and
  n_k = ||theta_k / w|| (w: each parameter's RMS over the stream), by Cauchy-Schwarz;
* bounded per-point families: their largest value B_v (uniform, sign: |L_c|; unit vector: ||L||_2);
* normal columns: ||L_N||_2 |z|, and |z| <= r_j for every trial that is not one of the voxel's
  exceedances at its level j (margins.engine.draws); an exceedance's own |z| bound comes from its
  tail draw.

So trial k is a candidate for v when key_k + delta_v n_k >= D_v - B_v - ||L_N|| r - eps, with
key_k = s_k + t_k (+ the cell diagonal where t_k != 0) and r = r_j, or the exceedance's own radius.
Keys are kept sorted per tile, so a voxel's candidates are a prefix found by binary search (with
n_k <= max n), filtered exactly; a voxel with many candidates scans its trials in order instead.
No per-point number is drawn to select (the exceedances are a few gaps per voxel). Every other
pair provably gives False: the fail sets are the unculled ones, bit for bit (tests/engine/test_culling.py).

The level j of a voxel (`levels`) is chosen once per stream from the sorted keys of its tile
(the whole stream's, so every window agrees): the one minimising the expected work, candidates
below the level plus a weight for each exceedance. It is a function of the stream's shared draws
and the voxel's geometry only, never of a per-point draw, so the law of every pair is unchanged.
"""

from __future__ import annotations

import math

import numpy as np

from . import draws
from .bounds import SharedBound, point_parts
from .preservation import ranges

try:
    import numba as nb
except ImportError:  # pragma: no cover
    nb = None  # type: ignore[assignment]

EPS = 1e-9                                                     # mm, as the kernel's


EXC_WEIGHT = 6.0     # work of one exceedance (its gap, tail draws and evaluation) per candidate pair


class Candidates:
    """Candidate pairs of a batch of voxels on one window of a stream: voxel p has count[p] pairs,
    numbered from pair_ptr[p]; its trials are cand[off[p]:off[p] + count[p]] (relative to the
    window's start, ascending), or the whole window when off[p] < 0 (no list is kept). level[p] is
    the voxel's exceedance level (margins.engine.draws; a whole-window voxel of a budget with normal
    columns has level 0), and flag[i] = 1 marks a listed pair that is one of its voxel's
    exceedances (flag is empty for a budget without normal columns)."""

    def __init__(self, count, off, cand, level=None, flag=None):
        self.count, self.off, self.cand = count, off, cand
        self.level = np.zeros(len(count), np.int64) if level is None else level
        self.flag = np.zeros(0, np.uint8) if flag is None else flag
        self.pair_ptr = np.zeros(len(count) + 1, dtype=np.int64)
        np.cumsum(count, out=self.pair_ptr[1:])

    @property
    def pairs(self) -> int:
        return int(self.pair_ptr[-1])

    def trials(self) -> np.ndarray:
        """Every pair's trial (relative to the window), voxel by voxel."""
        return self._per_pair(self.cand, lambda sel: ranges(np.zeros(int(sel.sum()), np.int64), self.count[sel]))

    def kinds(self) -> np.ndarray:
        """Every pair's draw kind (draws: 0 plain, 1 exceedance, 2 below its level), voxel by voxel."""
        below = np.repeat(np.where(self.level > 0, 2, 0), self.count)
        if not len(self.flag):
            return below
        flags = self._per_pair(self.flag, lambda sel: np.zeros(int(self.count[sel].sum()), np.uint8))
        return np.where(flags == 1, 1, below)

    def _per_pair(self, listed_values, whole):
        out = np.empty(self.pairs, dtype=np.int64)
        listed = self.off >= 0
        for sel in (listed, ~listed):
            if not sel.any():
                continue
            at = ranges(self.pair_ptr[:-1][sel], self.count[sel])
            out[at] = listed_values[ranges(self.off[sel], self.count[sel])] if sel is listed else whole(sel)
        return out

    def failing(self, hits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(failing trials per voxel, their trials relative to the window) from the pairs' booleans."""
        if nb is None:  # pragma: no cover
            c = np.zeros(self.pairs + 1, dtype=np.int64)
            np.cumsum(hits, out=c[1:])
            return c[self.pair_ptr[1:]] - c[self.pair_ptr[:-1]], self.trials()[hits]
        return _failing_nb(self.count, self.off, self.cand, self.pair_ptr, np.ascontiguousarray(hits, dtype=np.bool_))

    def subset(self, p0: int, p1: int) -> Candidates:
        return Candidates(self.count[p0:p1], self.off[p0:p1], self.cand, self.level[p0:p1], self.flag)


class VoxelTerms:
    """What the selection needs of a batch of voxels on one stream, computed once for all its
    windows: tile positions, `room` (what the shared part and the normal columns must cover,
    D - B_v - eps), ||L_N||, delta, and each voxel's exceedance level."""

    def __init__(self, bound: SharedBound, crop_idx, G_mm, L_mm, fam, D, slots: draws.NormalSlots, point=None,
                 known: np.ndarray | None = None):
        self.bound, self.slots = bound, slots
        self.pos = bound.anchors(bound.tile_ids(crop_idx))
        if len(bound.w):
            diff = (G_mm - bound.anchor_G(self.pos)) * bound.w[None, None, :]
            self.delta = np.sqrt((diff ** 2).sum(axis=(1, 2))) * (1.0 + 1e-9)
        else:
            self.delta = np.zeros(len(crop_idx))
        parts = point if point is not None else point_parts(L_mm, fam)
        bounded, self.normal = parts[0], parts[1]
        self.room = np.asarray(D, dtype=float) - bounded - EPS
        if slots.n == 0 or len(crop_idx) == 0:
            self.level = np.zeros(len(crop_idx), np.int64)
            return
        # `known`: levels found before (-1 where not): a voxel's level is a function of the
        # stream and the voxel alone, so it is found once
        self.level = np.full(len(crop_idx), -1, np.int64) if known is None else np.asarray(known, np.int64).copy()
        miss = np.flatnonzero(self.level < 0)
        if len(miss):
            keys_sorted, _, _ = bound.packed()
            lad = slots.ladder
            self.level[miss] = _levels(self.pos[miss], self.room[miss], self.normal[miss], self.delta[miss],
                                       keys_sorted, bound.T, bound.n_max, lad.r, lad.p, slots.m)


def levels(bound: SharedBound, crop_idx, G_mm, L_mm, fam, D, slots: draws.NormalSlots) -> np.ndarray:
    """Each voxel's exceedance level on this stream (module docstring; 0 without normal columns)."""
    return VoxelTerms(bound, crop_idx, G_mm, L_mm, fam, D, slots).level


def candidates(terms: VoxelTerms, vkey, trial0: int, window: tuple[int, int]) -> Candidates:
    """For each voxel of `terms` its candidate trials in the window [a, b) of the stream, at its
    level. `vkey` are the voxels' hash keys (draws.voxel_keys), `trial0` the stream's first trial
    number."""
    a, b = window
    bound, slots = terms.bound, terms.slots
    keys_sorted, order, keys_trial = bound.packed()
    n, m, ky, _, kg, kmix, _, lad_s, lad_log1m, lad_cumw = slots.args()
    vkey = np.ascontiguousarray(vkey, dtype=np.uint64)
    xkey = draws.exceedance_key(vkey, slots)
    count, off, cand, flag = _select(terms.pos, terms.room, terms.normal, terms.delta, terms.level,
                                     keys_sorted, order, keys_trial, bound.n32, bound.n_max, bound.T, int(a), int(b),
                                     vkey, xkey, int(trial0), n, m, ky, kg, kmix, lad_s, slots.ladder.r, lad_log1m,
                                     lad_cumw)
    return Candidates(count, off, cand, terms.level, flag if n else None)


def all_trials(n_voxels: int, window: tuple[int, int], level=None, slots: draws.NormalSlots | None = None,
               vkey=None, trial0: int = 0) -> Candidates:
    """Every trial of the window for every voxel: no culling (at `level`, the exceedances flagged)."""
    a, b = window
    width = b - a
    if level is None or slots is None or slots.n == 0 or not np.any(level > 0):
        return Candidates(np.full(n_voxels, width, dtype=np.int64), np.full(n_voxels, -1, dtype=np.int64),
                          np.zeros(0, np.int32), None if level is None else np.asarray(level, np.int64))
    level = np.asarray(level, np.int64)
    ptr, exc = draws.exceedances(vkey, level, trial0 + b, slots, lo=trial0 + a)
    cand = np.tile(np.arange(width, dtype=np.int32), n_voxels)
    flag = np.zeros(len(cand), np.uint8)
    owner = np.repeat(np.arange(n_voxels), np.diff(ptr))
    rel = exc - trial0 - a
    inside = (rel >= 0) & (rel < width)
    flag[owner[inside] * width + rel[inside]] = 1
    return Candidates(np.full(n_voxels, width, dtype=np.int64), np.arange(n_voxels, dtype=np.int64) * width, cand,
                      level, flag)


def _select_py(pos, room, normal, delta, level, keys_sorted, order, keys_trial, n32, n_max, T, a, b, vkey, xkey,
               trial0, n, m, ky, kg, kmix, lad_s, lad_r, lad_log1m, lad_cumw):  # pragma: no cover
    """What _select_nb computes, without numba: every trial of the window tested."""
    slots_like = type("S", (), {"m": m, "ky": ky, "kg": kg, "kmix": kmix, "n": n,
                                "ladder": type("L", (), {"s": lad_s, "cumw": lad_cumw, "log1m": lad_log1m})})
    lists, flags = [], []
    for p in range(len(pos)):
        key = keys_trial[pos[p] * T:(pos[p] + 1) * T][a:b].astype(np.float64) + delta[p] * n32[a:b]
        j = int(level[p])
        if n and j == 0:
            t = np.arange(b - a)
            f = np.zeros(len(t), np.uint8)
        else:
            r = lad_r[j] if n else 0.0
            keep = key >= room[p] - normal[p] * r
            f = np.zeros(b - a, np.uint8)
            if n:
                ptr, exc = draws.exceedances_np(np.array([xkey[p]]), np.array([j]), trial0 + b, slots_like)
                rel = exc - trial0 - a
                rel = rel[(rel >= 0) & (rel < b - a)]
                base = draws.trial_bases(np.full(len(rel), vkey[p]), trial0 + a + rel)
                S, _ = draws.slot_sums_np(base, np.ones(len(rel), np.int64), np.full(len(rel), j), slots_like)
                keep[rel] = key[rel] >= room[p] - normal[p] * np.sqrt(2.0 * S) * (1.0 + 1e-9)
                f[rel] = 1
            t = np.flatnonzero(keep)
            f = f[t]
        lists.append(t.astype(np.int32))
        flags.append(f)
    count = np.array([len(x) for x in lists], dtype=np.int64)
    off = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    def cat(xs, dt):
        return np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt)

    return count, off, cat(lists, np.int32), cat(flags, np.uint8)


def _levels_py(pos, room, normal, delta, keys_sorted, T, n_max, lad_r, lad_p, m):  # pragma: no cover
    out = np.zeros(len(pos), np.int64)
    for p in range(len(pos)):
        ks = keys_sorted[pos[p] * T:(pos[p] + 1) * T].astype(np.float64)
        best, cost_best = 0, T * (1.0 + 0.5 * m)
        for j in range(draws.LEVEL_MAX, draws.LEVEL_MIN - 1, -1):
            c = int((ks >= room[p] - normal[p] * lad_r[j] - delta[p] * n_max).sum())
            if j == draws.LEVEL_MAX and c == 0:
                best = j
                break
            cost = c * (1.0 - lad_p[j]) + EXC_WEIGHT * T * lad_p[j]
            if cost < cost_best:
                best, cost_best = j, cost
        out[p] = best
    return out


if nb is not None:
    from .draws import exceedances_in, slot_sum
    from .hashing import _M1, _mix

    SEL_BLOCK = 256
    _LMAX = draws.LEVEL_MAX
    _LMIN = draws.LEVEL_MIN

    @nb.njit(cache=True, nogil=True)
    def _count_prefix(ks, base, T, lo):
        """Number of sorted (descending) keys of table `base` that are >= lo (compared in float64)."""
        left, right = 0, T
        while left < right:
            mid = (left + right) // 2
            if np.float64(ks[base + mid]) >= lo:
                left = mid + 1
            else:
                right = mid
        return left

    @nb.njit(cache=True, parallel=True, nogil=True)
    def _levels_nb(pos, room, normal, delta, keys_sorted, T, n_max, lad_r, lad_p, m):
        P = pos.shape[0]
        out = np.zeros(P, dtype=np.int64)
        for p in nb.prange(P):
            base = pos[p] * T
            dn = delta[p] * n_max
            if _count_prefix(keys_sorted, base, T, room[p] - normal[p] * lad_r[_LMAX] - dn) == 0:
                out[p] = _LMAX            # nothing but its rare exceedances can reach the structure
                continue
            best = 0
            cost_best = T * (1.0 + 0.5 * m)       # level 0: every pair, with its radius drawn
            for j in range(_LMAX, _LMIN - 1, -1):
                c = _count_prefix(keys_sorted, base, T, room[p] - normal[p] * lad_r[j] - dn)
                cost = c * (1.0 - lad_p[j]) + EXC_WEIGHT * T * lad_p[j]
                if cost < cost_best:
                    best = j
                    cost_best = cost
            out[p] = best
        return out

    @nb.njit(cache=True, inline="always")
    def _exc_reach(vk, trial, s0, cumw_row, m, ky, kg, kmix, E):
        """sqrt(2 S) of an exceedance pair (its tail draw), padded upwards."""
        base = _mix(vk + np.uint64(trial) * _M1)
        S = slot_sum(base, 1, s0, cumw_row, m, ky, kg, kmix, E, 0)
        return math.sqrt(2.0 * S) * (1.0 + 1e-9)

    @nb.njit(cache=True, nogil=True)
    def _scan_block(keys, n32, dp, loose, keep, n):
        """keep[t] = 1 where key + delta n_t >= loose (vectorised: no aliasing, scalars in registers)."""
        for t in range(n):
            keep[t] = 1 if np.float64(keys[t]) + dp * np.float64(n32[t]) >= loose else 0

    @nb.njit(cache=True, nogil=True)
    def _voxel_candidates(p, pos, room, normal, delta, j, keys_sorted, order, keys_trial, n32, n_max, T, a, b,
                          vk, trial0, n, m, ky, kg, kmix, lad_s, lad_r, lad_cumw, L, exc, e0, ne, dest, dflag):
        """Candidates of voxel p (level j > 0 or no normal columns) into dest / dflag; their number.
        exc[e0:e0 + ne]: its exceedances in the window, relative to a, ascending."""
        base = pos[p] * T
        width = b - a
        r = lad_r[j] if n > 0 else 0.0
        loose = room[p] - normal[p] * r
        E = np.empty((max(m, 1), 1))
        k = 0
        if L > width // 8:                   # scan the window in trial order, a block at a time
            keep = np.empty(SEL_BLOCK, dtype=np.uint8)
            e = 0
            dp = delta[p]
            for t0 in range(a, b, SEL_BLOCK):
                nb_ = min(SEL_BLOCK, b - t0)
                _scan_block(keys_trial[base + t0:base + t0 + nb_], n32[t0:t0 + nb_], dp, loose, keep, nb_)
                while e < ne and exc[e0 + e] < t0 + nb_ - a:      # an exceedance: its own radius
                    t = exc[e0 + e] + a - t0
                    s = np.float64(keys_trial[base + t0 + t]) + delta[p] * np.float64(n32[t0 + t])
                    r = _exc_reach(vk, trial0 + t0 + t, lad_s[j], lad_cumw[j], m, ky, kg, kmix, E)
                    keep[t] = 2 if s >= room[p] - normal[p] * r else 0
                    e += 1
                for t in range(nb_):
                    if keep[t] != 0:
                        dest[k] = t0 + t - a
                        dflag[k] = keep[t] - 1
                        k += 1
            return k
        for jj in range(L):                  # the prefix of the sorted keys, less the exceedances
            t = order[base + jj]
            if t >= a and t < b:
                if np.float64(keys_sorted[base + jj]) + delta[p] * np.float64(n32[t]) >= loose:
                    lo, hi = 0, ne
                    while lo < hi:
                        mid = (lo + hi) // 2
                        if exc[e0 + mid] < t - a:
                            lo = mid + 1
                        else:
                            hi = mid
                    if lo == ne or exc[e0 + lo] != t - a:
                        dest[k] = 2 * (t - a)
                        k += 1
        for e in range(ne):
            t = a + exc[e0 + e]
            s = np.float64(keys_trial[base + t]) + delta[p] * np.float64(n32[t])
            if s >= room[p] - normal[p] * _exc_reach(vk, trial0 + t, lad_s[j], lad_cumw[j], m, ky, kg, kmix, E):
                dest[k] = 2 * (t - a) + 1
                k += 1
        dest[:k] = np.sort(dest[:k])
        for i in range(k):
            dflag[i] = dest[i] & 1
            dest[i] = dest[i] >> 1
        return k

    @nb.njit(cache=True, parallel=True, nogil=True)
    def _bound_nb(pos, room, normal, delta, level, keys_sorted, T, a, b, xkey, trial0, n, n_max, lad_r, lad_log1m):
        """Pass 1: each voxel's candidates bounded (the window, or its sorted prefix plus its
        exceedances): count (the whole window where no list is kept), prefix (-1 then), at most
        `most` candidates, and its number of exceedances in the window."""
        P = pos.shape[0]
        width = b - a
        count = np.zeros(P, dtype=np.int64)
        prefix = np.zeros(P, dtype=np.int64)
        most = np.zeros(P, dtype=np.int64)
        nexc = np.zeros(P, dtype=np.int64)
        none = np.zeros(0, dtype=np.int64)
        for p in nb.prange(P):
            j = level[p]
            base = pos[p] * T
            if n > 0 and j == 0:             # every trial of the window, drawn plainly
                count[p] = width
                prefix[p] = -1
                continue
            r = lad_r[j] if n > 0 else 0.0
            L = _count_prefix(keys_sorted, base, T, room[p] - normal[p] * r - delta[p] * n_max)
            ne = exceedances_in(xkey[p], lad_log1m[j], trial0 + a, trial0 + b, none, 0) if n > 0 else 0
            nexc[p] = ne
            if n == 0 and 4 * L > 3 * T and room[p] - delta[p] * n_max <= np.float64(keys_sorted[base + T - 1]):
                count[p] = width               # every trial of the window (whatever its draws)
                prefix[p] = -1
            else:
                prefix[p] = L
                most[p] = width if L > width // 8 else min(L + ne, width)
        return count, prefix, most, nexc

    @nb.njit(cache=True, parallel=True, nogil=True)
    def _write_nb(pos, room, normal, delta, level, keys_sorted, order, keys_trial, n32, n_max, T, a, b, vkey, xkey,
                  trial0, n, m, ky, kg, kmix, lad_s, lad_r, lad_log1m, lad_cumw, count, prefix, most, nexc,
                  start, tmp, tflag):
        """Pass 2: each listed voxel's candidates written at its bound (tmp[start[p]:]), then packed."""
        P = pos.shape[0]
        eptr = np.zeros(P + 1, dtype=np.int64)
        for p in range(P):
            eptr[p + 1] = eptr[p] + nexc[p]
        exc = np.empty(eptr[P], dtype=np.int64)
        for p in nb.prange(P):
            if nexc[p] > 0:
                exceedances_in(xkey[p], lad_log1m[level[p]], trial0 + a, trial0 + b, exc, eptr[p])
        for p in nb.prange(P):
            if most[p] == 0:
                continue
            count[p] = _voxel_candidates(p, pos, room, normal, delta, level[p], keys_sorted, order, keys_trial, n32,
                                         n_max, T, a, b, vkey[p], trial0, n, m, ky, kg, kmix, lad_s, lad_r,
                                         lad_cumw, prefix[p], exc, eptr[p], nexc[p], tmp[start[p]:start[p + 1]],
                                         tflag[start[p]:start[p + 1]])
        off = np.full(P, -1, dtype=np.int64)
        total = 0
        for p in range(P):
            if prefix[p] >= 0:
                off[p] = total
                total += count[p]
        cand = np.empty(total, dtype=np.int32)
        flag = np.empty(total if n > 0 else 0, dtype=np.uint8)
        for p in nb.prange(P):
            if off[p] >= 0:
                for i in range(count[p]):
                    cand[off[p] + i] = tmp[start[p] + i]
                if n > 0:
                    for i in range(count[p]):
                        flag[off[p] + i] = tflag[start[p] + i]
        return count, off, cand, flag

    _SCRATCH = [np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.uint8)]

    def _select_nb(pos, room, normal, delta, level, keys_sorted, order, keys_trial, n32, n_max, T, a, b, vkey, xkey,
                   trial0, n, m, ky, kg, kmix, lad_s, lad_r, lad_log1m, lad_cumw):
        """Candidates of a batch of voxels: pass 1 bounds them, pass 2 writes them into a scratch
        kept between calls (no fresh pages to fault in for every batch), then packs them."""
        count, prefix, most, nexc = _bound_nb(pos, room, normal, delta, level, keys_sorted, T, a, b, xkey, trial0, n,
                                              n_max, lad_r, lad_log1m)
        start = np.zeros(len(pos) + 1, dtype=np.int64)
        np.cumsum(most, out=start[1:])
        if len(_SCRATCH[0]) < start[-1]:
            size = int(start[-1] * 1.25) + 1024
            _SCRATCH[0], _SCRATCH[1] = np.empty(size, dtype=np.int32), np.empty(size, dtype=np.uint8)
        return _write_nb(pos, room, normal, delta, level, keys_sorted, order, keys_trial, n32, n_max, T, a, b, vkey,
                         xkey, trial0, n, m, ky, kg, kmix, lad_s, lad_r, lad_log1m, lad_cumw, count, prefix, most,
                         nexc, start, _SCRATCH[0], _SCRATCH[1])

    @nb.njit(cache=True, parallel=True, nogil=True)
    def _failing_nb(count, off, cand, pair_ptr, hits):
        P = count.shape[0]
        n = np.zeros(P, dtype=np.int64)
        for p in nb.prange(P):
            k = 0
            for j in range(pair_ptr[p], pair_ptr[p + 1]):
                if hits[j]:
                    k += 1
            n[p] = k
        ptr = np.zeros(P + 1, dtype=np.int64)
        for p in range(P):
            ptr[p + 1] = ptr[p] + n[p]
        out = np.empty(ptr[P], dtype=np.int64)
        for p in nb.prange(P):
            k = ptr[p]
            for j in range(count[p]):
                if hits[pair_ptr[p] + j]:
                    out[k] = cand[off[p] + j] if off[p] >= 0 else j
                    k += 1
        return n, out

    def _select(*args):
        return _select_nb(*args)

    def _levels(*args):
        return _levels_nb(*args)
else:  # pragma: no cover
    _select = _select_py
    _levels = _levels_py
