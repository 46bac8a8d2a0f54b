"""Bounds of a pair's displacement that culling compares with the voxel's distance to the structure.

* `SharedBound`: the shared part |G(v) theta_k| on one stream, per tile of about TILE_MM: at the
  tile's anchor a the table s_k = |G(a) theta_k| (computed once per stream, kept sorted), and for v
  in the tile |G(v) theta_k| <= s_k + delta_v n_k, delta_v = ||(G(v) - G(a)) diag(w)||_F,
  n_k = ||theta_k / w|| (w each parameter's RMS over the stream; Cauchy-Schwarz). Float32 tables
  are rounded upwards, so a bound is never below the true value.
* `point_parts`: the per-point part's largest bounded displacement per voxel and ||L_N||_2 of its
  normal columns (margins.engine.culling: how they meet the voxel's exceedance level).
"""

from __future__ import annotations

import numpy as np

from errormodels.base import FAMILIES, VECTOR_FAMILIES

TILE_MM = 3.0
_UP = 1.0 + 1e-6                                               # float32 tables rounded upwards


def _spectral(L: np.ndarray) -> np.ndarray:
    """Largest singular value of each (3, k) matrix of L (P, 3, k): the most it stretches a vector
    (computed once where every voxel has the same L, as a budget of constant per-point terms does)."""
    if L.shape[2] == 0 or len(L) == 0:
        return np.zeros(len(L))
    if np.array_equal(L, np.broadcast_to(L[:1], L.shape)):
        return np.repeat(_spectral(L[:1].copy()) if len(L) > 1 else _eig_top(L), len(L))
    return _eig_top(L)


def _eig_top(L: np.ndarray) -> np.ndarray:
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
        self._where = np.full(int(np.prod(self.ntiles)), -1, dtype=np.int64)   # tile id -> table (-1: none yet)
        self._count = 0
        self._sorted = np.zeros(0, np.float32)     # per table: T keys sorted descending
        self._order = np.zeros(0, np.int32)        # their trials
        self._trial = np.zeros(0, np.float32)      # the keys in trial order
        self._G: list[np.ndarray] = []

    def tile_ids(self, crop_idx: np.ndarray) -> np.ndarray:
        t = np.asarray(crop_idx, dtype=np.int64) // self.tile
        return (t[:, 0] * self.ntiles[1] + t[:, 1]) * self.ntiles[2] + t[:, 2]

    def anchors(self, tiles: np.ndarray) -> np.ndarray:
        """Tables for `tiles` (built on first use); their positions and anchors' G (mm)."""
        uniq = np.unique(tiles)
        new = [int(t) for t in uniq[self._where[uniq] < 0]]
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
            for tid, g in zip(new, G, strict=True):
                self._where[tid] = self._count
                s = np.sqrt(((self.theta @ g.T) ** 2).sum(axis=1)) if g.shape[1] else np.zeros(self.T)
                key = ((s + self.extra) * _UP + 1e-9).astype(np.float32)   # never below the true key
                order = np.argsort(-key, kind="stable").astype(np.int32)
                at = slice(self._count * self.T, (self._count + 1) * self.T)
                self._sorted[at], self._order[at], self._trial[at] = key[order], order, key
                self._count += 1
                self._G.append(g)
        return self._where[tiles]

    def packed(self):
        n = self._count * self.T
        return self._sorted[:n], self._order[:n], self._trial[:n]

    def anchor_G(self, pos: np.ndarray) -> np.ndarray:
        if len(self._G) != len(getattr(self, "_G_arr", ())):
            self._G_arr = np.stack(self._G) if self._G else np.zeros((0, 3, len(self.w)))
        return self._G_arr[np.asarray(pos, dtype=np.int64)]
