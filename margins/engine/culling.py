"""Exact culling: the trials in which a voxel cannot fail are left out before the kernel runs.

Targeting voxel v (a cell centre, signed distance D_v to the structure's cells) in trial k moves
the tip by e = G(v) theta_k + L(v) xi. The signed distance is 1-Lipschitz, so the tip can reach
the structure only if |e| >= D_v - t_k, with t_k the trial's threshold (burr radius + boundary
shift; where t_k != 0 the kernel's lower-bound test can lose up to one cell diagonal more). Bound
both parts:

* shared: tiles of about TILE_MM cover the crop; at a tile's anchor a (its centre) the table of
  s_k = |G(a) theta_k| is computed once per stream. For v in the tile,
  |G(v) theta_k| <= s_k + delta_v n_k with delta_v = ||(G(v) - G(a)) diag(w)||_F and
  n_k = ||theta_k / w|| (w: each parameter's RMS over the stream), by Cauchy-Schwarz;
* per point: B_v = the largest value of every bounded family (uniform, sign: |L_c|; unit vector:
  ||L||_2) plus, for normal columns, R_max sqrt(#normal) ||L_N||_2 with R_max = sqrt(-2 ln 2^-53)
  the largest radius the kernel's Box-Muller can draw.

Trial k is a candidate for v when key_k + delta_v n_k >= D_v - B_v - eps, key_k = s_k + t_k
(+ the cell diagonal where t_k != 0). Keys are kept sorted per tile, so a voxel's candidates are a
prefix found by binary search (with n_k <= max n), filtered exactly; a voxel with many candidates
scans its trials in order instead. Every other pair provably gives False: the fail sets are the
unculled ones, bit for bit (tests/test_culling.py).
"""

from __future__ import annotations

import math

import numpy as np

from errormodels.base import FAMILIES, VECTOR_FAMILIES

from .preservation import ranges

try:
    import numba as nb
except ImportError:  # pragma: no cover
    nb = None

TILE_MM = 3.0
R_MAX = math.sqrt(-2.0 * math.log(2.0 ** -53)) * (1.0 + 1e-9)   # largest |z| of one normal column
EPS = 1e-9                                                     # mm, as the kernel's
_UP = 1.0 + 1e-6                                               # float32 tables rounded upwards


def _spectral(L: np.ndarray) -> np.ndarray:
    """Largest singular value of each (3, k) matrix of L (P, 3, k): the most it stretches a vector."""
    if L.shape[2] == 0:
        return np.zeros(len(L))
    w = np.linalg.eigvalsh(L @ np.swapaxes(L, 1, 2))
    return np.sqrt(np.maximum(w[:, -1], 0.0))


def point_parts(L_mm: np.ndarray, fam: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(bounded, normal, n_normal) per voxel: the largest displacement (mm) of the bounded families
    (uniform, sign: sum |L_c|; unit vector: ||L||_2 per group) and ||L_N||_2 of the normal
    columns, whose displacement is at most ||L_N||_2 |z| (|z| over the pair's normal draws)."""
    bounded = np.zeros(len(L_mm))
    normal = []
    c, d = 0, len(fam)
    while c < d:
        w = 3 if fam[c] in VECTOR_FAMILIES else 1
        if fam[c] == FAMILIES["normal"]:
            normal.append(c)
        elif w == 3:
            bounded += _spectral(L_mm[:, :, c:c + 3])
        else:
            bounded += np.sqrt((L_mm[:, :, c] ** 2).sum(axis=1))
        c += w
    pad = 1.0 + 1e-9
    return bounded * pad, _spectral(L_mm[:, :, normal]) * pad, len(normal)


def point_bounds(L_mm: np.ndarray, fam: np.ndarray) -> np.ndarray:
    """B_v (P,): the largest |sum_c L_c xi_c| (mm) the per-point terms can give at each voxel."""
    bounded, normal, n_normal = point_parts(L_mm, fam)
    return bounded + R_MAX * math.sqrt(n_normal) * normal


class SharedBound:
    """Per-tile tables of the shared displacement bound on one stream (see the module docstring)."""

    def __init__(self, model, stream, crop_grid, shape, two_rho: float):
        theta = np.asarray(stream.theta, dtype=float)
        self.T = theta.shape[0]
        self.model, self.grid = model, crop_grid
        rms = np.sqrt((theta ** 2).mean(axis=0)) if theta.shape[1] else np.zeros(0)
        self.w = np.where(rms > 0, rms, 1.0)
        n = np.sqrt(((theta / self.w) ** 2).sum(axis=1)) if theta.shape[1] else np.zeros(self.T)
        self.n32 = (n * _UP).astype(np.float32)
        self.n_max = float(self.n32.max()) if self.T else 0.0
        t = np.asarray(stream.thresh, dtype=float)
        self.extra = t + np.where(t != 0.0, two_rho, 0.0)
        self.theta = theta
        spacing = np.asarray(crop_grid.spacing, dtype=float)
        self.tile = np.maximum(1, np.round(TILE_MM / spacing)).astype(np.int64)
        self.ntiles = -(-np.asarray(shape, dtype=np.int64) // self.tile)
        self._index = {}              # tile id -> position in the tables
        self._count = 0
        self._sorted = np.zeros(0, np.float32)     # per table: T keys sorted descending
        self._order = np.zeros(0, np.int32)        # their trials
        self._trial = np.zeros(0, np.float32)      # the keys in trial order
        self._G = []

    def tile_ids(self, crop_idx: np.ndarray) -> np.ndarray:
        t = np.asarray(crop_idx, dtype=np.int64) // self.tile
        return (t[:, 0] * self.ntiles[1] + t[:, 1]) * self.ntiles[2] + t[:, 2]

    def anchors(self, tiles: np.ndarray) -> np.ndarray:
        """Tables for `tiles` (built on first use); their positions and anchors' G (mm)."""
        new = [int(t) for t in np.unique(tiles) if int(t) not in self._index]
        if new:
            t = np.asarray(new, dtype=np.int64)
            k = np.stack([t // (self.ntiles[1] * self.ntiles[2]), (t // self.ntiles[2]) % self.ntiles[1],
                          t % self.ntiles[2]], axis=1)
            centre = (k * self.tile + (self.tile - 1) / 2.0).astype(float)
            G = self.model.shared_form(self.grid.index_to_physical(centre))
            need = (self._count + len(new)) * self.T
            if need > len(self._trial):                   # grow the tables (amortised doubling)
                cap = max(need, 2 * len(self._trial))
                for name, dt in (("_sorted", np.float32), ("_order", np.int32), ("_trial", np.float32)):
                    grown = np.empty(cap, dtype=dt)
                    old = getattr(self, name)
                    grown[:len(old)] = old
                    setattr(self, name, grown)
            for tid, g in zip(new, G):
                s = np.sqrt(((self.theta @ g.T) ** 2).sum(axis=1)) if g.shape[1] else np.zeros(self.T)
                key = ((s + self.extra) * _UP + 1e-9).astype(np.float32)   # never below the true key
                order = np.argsort(-key, kind="stable").astype(np.int32)
                at = slice(self._count * self.T, (self._count + 1) * self.T)
                self._sorted[at], self._order[at], self._trial[at] = key[order], order, key
                self._index[tid] = self._count
                self._count += 1
                self._G.append(g)
        return np.fromiter((self._index[int(t)] for t in tiles), dtype=np.int64, count=len(tiles))

    def packed(self):
        n = self._count * self.T
        return self._sorted[:n], self._order[:n], self._trial[:n]

    def anchor_G(self, pos: np.ndarray) -> np.ndarray:
        if len(self._G) != len(getattr(self, "_G_arr", ())):
            self._G_arr = np.stack(self._G) if self._G else np.zeros((0, 3, len(self.w)))
        return self._G_arr[np.asarray(pos, dtype=np.int64)]


class Candidates:
    """Candidate pairs of a batch of voxels on one window of a stream: voxel p has count[p] pairs,
    numbered from pair_ptr[p]; its trials are cand[off[p]:off[p] + count[p]] (relative to the
    window's start, ascending), or the whole window when off[p] < 0 (no list is kept)."""

    def __init__(self, count, off, cand):
        self.count, self.off, self.cand = count, off, cand
        self.pair_ptr = np.zeros(len(count) + 1, dtype=np.int64)
        np.cumsum(count, out=self.pair_ptr[1:])

    @property
    def pairs(self) -> int:
        return int(self.pair_ptr[-1])

    def trials(self) -> np.ndarray:
        """Every pair's trial (relative to the window), voxel by voxel."""
        out = np.empty(self.pairs, dtype=np.int64)
        listed = self.off >= 0
        for sel in (listed, ~listed):
            if not sel.any():
                continue
            at = ranges(self.pair_ptr[:-1][sel], self.count[sel])
            out[at] = (self.cand[ranges(self.off[sel], self.count[sel])] if sel is listed
                       else ranges(np.zeros(int(sel.sum()), np.int64), self.count[sel]))
        return out

    def failing(self, hits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(failing trials per voxel, their trials relative to the window) from the pairs' booleans."""
        if nb is None:  # pragma: no cover
            c = np.zeros(self.pairs + 1, dtype=np.int64)
            np.cumsum(hits, out=c[1:])
            return c[self.pair_ptr[1:]] - c[self.pair_ptr[:-1]], self.trials()[hits]
        return _failing_nb(self.count, self.off, self.cand, self.pair_ptr, np.ascontiguousarray(hits, dtype=np.bool_))

    def subset(self, p0: int, p1: int) -> "Candidates":
        return Candidates(self.count[p0:p1], self.off[p0:p1], self.cand)


def candidates(bound: SharedBound, crop_idx, G_mm, L_mm, fam, colkey, vkey, trial0: int, D,
               window: tuple[int, int]) -> Candidates:
    """For each voxel its candidate trials in the window [a, b) of the stream. `vkey` are the
    voxels' hash keys (kernel.voxel_keys), `trial0` the stream's first trial number: where the
    per-point part has normal columns, each remaining pair's own radius is drawn from its hashes
    (kernel.py's Box-Muller: |z| <= sqrt(-2 log prod u_c)), so only pairs that can reach the
    structure are kept."""
    a, b = window
    pos = bound.anchors(bound.tile_ids(crop_idx))
    if len(bound.w):
        diff = (G_mm - bound.anchor_G(pos)) * bound.w[None, None, :]
        delta = np.sqrt((diff ** 2).sum(axis=(1, 2))) * (1.0 + 1e-9)
    else:
        delta = np.zeros(len(crop_idx))
    bounded, normal, n_normal = point_parts(L_mm, fam)
    room = np.asarray(D, dtype=float) - bounded - EPS        # what the shared part and normals must cover
    loose = room - R_MAX * math.sqrt(n_normal) * normal       # ... with every normal at its largest
    nkeys = np.asarray([k for k, f in zip(colkey, fam) if f == FAMILIES["normal"]], dtype=np.uint64)
    keys_sorted, order, keys_trial = bound.packed()
    return Candidates(*_select(pos, room, loose, normal, delta, keys_sorted, order, keys_trial, bound.n32,
                               bound.n_max, bound.T, int(a), int(b), np.ascontiguousarray(vkey, dtype=np.uint64),
                               nkeys, int(trial0)))


def all_trials(n_voxels: int, window: tuple[int, int]) -> Candidates:
    """Every trial of the window for every voxel: no culling."""
    a, b = window
    return Candidates(np.full(n_voxels, b - a, dtype=np.int64), np.full(n_voxels, -1, dtype=np.int64),
                      np.zeros(0, np.int32))


def _select_py(pos, room, loose, normal, delta, keys_sorted, order, keys_trial, n32, n_max, T, a, b,
                vkey, nkeys, trial0):
    """What _select_nb computes, with every normal column at its largest (superset)."""
    lists = []
    for p in range(len(pos)):
        key = keys_trial[pos[p] * T:(pos[p] + 1) * T][a:b].astype(np.float64)
        lists.append(np.flatnonzero(key + delta[p] * n32[a:b] >= loose[p]))
    count = np.array([len(x) for x in lists], dtype=np.int64)
    off = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    return count, off, (np.concatenate(lists) if lists else np.zeros(0)).astype(np.int32)


if nb is not None:
    @nb.njit(cache=True)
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

    from .kernel import _INV52, _M1, _MANT, _S12, _S52, _bits, _float, _mix

    _ONE_BITS = np.uint64(1023 << 52)
    _LN2 = math.log(2.0)
    SEL_BLOCK = 256

    @nb.njit(cache=True, inline="always")
    def _neg_log_up(u):
        """An upper bound of -ln u (u in (0, 1]): with u = m 2^E, m in [1, 2), -ln u = -E ln 2 - ln m
        and ln m >= (m - 1) ln 2 on [1, 2] (the chord of a concave function): within 0.087."""
        b = _bits(u)
        E = np.float64(np.int64(b >> _S52) - 1023)
        m = _float((b & _MANT) | _ONE_BITS)
        return -(E + (m - 1.0)) * _LN2

    @nb.njit(cache=True, inline="always")
    def _keep_block(key, dn, tnum, n, room, loose, normal, vk, nkeys, keep, r2, base):
        """keep[t] = 1 when pair t may reach the structure: key + dn bounds its shared part, `room`
        is what that and the normal columns must cover, and the normals' radius is bounded from
        this pair's own hashes (r2 >= -2 ln prod u_c >= |z|^2). Vectorisable: no early exits."""
        nn = nkeys.shape[0]
        for t in range(n):
            r2[t] = 0.0
        if nn > 0:
            for t in range(n):
                base[t] = _mix(vk + np.uint64(tnum[t]) * _M1)
        for c in range(nn):
            kc = nkeys[c]
            for t in range(n):
                u = (np.float64(_mix(base[t] ^ kc) >> _S12) + 0.5) * _INV52
                r2[t] += 2.0 * _neg_log_up(u)
        for t in range(n):
            s = key[t] + dn[t]
            g = room - s
            reach = (normal * normal) * r2[t] * (1.0 + 1e-9) + 1e-24
            keep[t] = 1 if (g <= 0.0 or (nn > 0 and s >= loose and reach >= g * g)) else 0

    @nb.njit(cache=True)
    def _voxel_candidates(p, pos, room, loose, normal, delta, keys_sorted, order, keys_trial, n32, n_max, T,
                          a, b, vkey, nkeys, trial0, L, dest, key, dn, tnum, keep, r2, hb):
        """Candidates of voxel p written into dest (room for the most it can have); their number."""
        base = pos[p] * T
        width = b - a
        k = 0
        if L > width // 8:                   # scan the window in trial order
            for t0 in range(a, b, SEL_BLOCK):
                n = min(SEL_BLOCK, b - t0)
                for t in range(n):
                    key[t] = np.float64(keys_trial[base + t0 + t])
                    dn[t] = delta[p] * np.float64(n32[t0 + t])
                    tnum[t] = trial0 + t0 + t
                _keep_block(key, dn, tnum, n, room[p], loose[p], normal[p], vkey[p], nkeys, keep, r2, hb)
                for t in range(n):
                    if keep[t] != 0:
                        dest[k] = t0 + t - a
                        k += 1
        else:                                # the prefix of the sorted keys
            for j0 in range(0, L, SEL_BLOCK):
                n = 0
                for j in range(j0, min(L, j0 + SEL_BLOCK)):
                    t = order[base + j]
                    if t >= a and t < b:
                        key[n] = np.float64(keys_sorted[base + j])
                        dn[n] = delta[p] * np.float64(n32[t])
                        tnum[n] = trial0 + t
                        n += 1
                _keep_block(key, dn, tnum, n, room[p], loose[p], normal[p], vkey[p], nkeys, keep, r2, hb)
                for t in range(n):
                    if keep[t] != 0:
                        dest[k] = tnum[t] - trial0 - a
                        k += 1
            dest[:k] = np.sort(dest[:k])
        return k

    @nb.njit(cache=True, parallel=True)
    def _select_nb(pos, room, loose, normal, delta, keys_sorted, order, keys_trial, n32, n_max, T, a, b,
                   vkey, nkeys, trial0):
        """One pass over each voxel's pairs: candidates written at an upper bound of their number
        (the window, or the sorted prefix), then packed."""
        P = pos.shape[0]
        width = b - a
        count = np.zeros(P, dtype=np.int64)
        prefix = np.zeros(P, dtype=np.int64)
        most = np.zeros(P, dtype=np.int64)          # at most this many candidates per voxel
        for p in nb.prange(P):
            base = pos[p] * T
            L = _count_prefix(keys_sorted, base, T, loose[p] - delta[p] * n_max)
            if 4 * L > 3 * T and room[p] - delta[p] * n_max <= np.float64(keys_sorted[base + T - 1]):
                count[p] = width               # every trial of the window (whatever its draws)
                prefix[p] = -1
            else:
                prefix[p] = L
                most[p] = width if L > width // 8 else min(L, width)
        start = np.zeros(P + 1, dtype=np.int64)
        for p in range(P):
            start[p + 1] = start[p] + most[p]
        tmp = np.empty(start[P], dtype=np.int32)
        for p in nb.prange(P):
            if most[p] == 0:
                continue
            key = np.empty(SEL_BLOCK)
            dn = np.empty(SEL_BLOCK)
            tnum = np.empty(SEL_BLOCK, dtype=np.int64)
            keep = np.empty(SEL_BLOCK, dtype=np.int64)
            r2 = np.empty(SEL_BLOCK)
            hb = np.empty(SEL_BLOCK, dtype=np.uint64)
            count[p] = _voxel_candidates(p, pos, room, loose, normal, delta, keys_sorted, order, keys_trial,
                                         n32, n_max, T, a, b, vkey, nkeys, trial0, prefix[p],
                                         tmp[start[p]:start[p + 1]], key, dn, tnum, keep, r2, hb)
        off = np.full(P, -1, dtype=np.int64)
        n = 0
        for p in range(P):
            if prefix[p] >= 0:
                off[p] = n
                n += count[p]
        cand = np.empty(n, dtype=np.int32)
        for p in nb.prange(P):
            if off[p] >= 0:
                for j in range(count[p]):
                    cand[off[p] + j] = tmp[start[p] + j]
        return count, off, cand

    @nb.njit(cache=True, parallel=True)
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
else:  # pragma: no cover
    _select = _select_py
