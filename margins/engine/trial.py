"""Monte Carlo trials of one structure: which trials fail when a given voxel is targeted.

`TrialModel` binds an `ErrorModel` (margins.engine.errormodel) to one structure's crop: its cells
(the labelled voxels) and their exact signed distance (margins.engine.cells). For a batch of
voxels and a window of one random stream it culls the trials that cannot fail
(margins.engine.culling), runs the kernel on the rest and returns what the caller needs: each
voxel's number of failing trials (ranking), each voxel's failing trials (the stopping union), or
the trials in which any voxel fails (certification). Shared draws of a stream are made once;
per-point draws are a function of (stream, voxel, trial), so a voxel's failing trials never depend
on when or with which other voxels it is evaluated.
"""

from __future__ import annotations

import numpy as np

from . import bounds, cells, culling
from .affine import AffineShared
from .draws import NormalSlots
from .errormodel import ErrorModel, Stream
from .hashing import voxel_keys
from .kernel import COUNTS, PAIRS, UNION, damage_kernel

CHUNK_VOXELS = 2048          # voxels per linear form and candidate selection (lists <= 4 x 2048 x T bytes)
CHUNK_PAIRS = 16_000_000     # candidate pairs per kernel call (~150 MB of scratch)
FORM_CACHE_BYTES = 1 << 30   # per structure: voxels' linear forms kept for a costly budget


class FormCache:
    """Each crop voxel's linear form (G, L) in mm, computed once for a budget whose form is
    costly (the robot's inverse kinematics per point): a voxel is evaluated on stream A, on B's
    growing prefix and on every certification round, with the same form. Up to `cap_bytes`;
    beyond, forms are computed each time. A point's form does not depend on the other points
    of its batch, so the answer is the same with or without the cache (tests/engine/test_culling.py)."""

    def __init__(self, model: ErrorModel, crop_grid, shape, cap_bytes: int = FORM_CACHE_BYTES):
        self.model, self.grid = model, crop_grid
        self.m, self.d = model.shared_dim, len(model.fam)
        self.on = model.costly_form and cap_bytes > 0
        self.slot = np.full(int(np.prod(shape)) if self.on else 0, -1, dtype=np.int32)
        self.cap = cap_bytes // (24 * (self.m + self.d) + 4) if self.on else 0
        self.G = np.empty((0, 3, self.m))
        self.L = np.empty((0, 3, self.d))
        self.n = 0

    def __call__(self, rows: np.ndarray, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not self.on:
            return self.model.linear_form(self.grid.index_to_physical(rows))
        slot = self.slot[flat]
        miss = np.flatnonzero(slot < 0)
        G = np.empty((len(rows), 3, self.m))
        L = np.empty((len(rows), 3, self.d))
        hit = slot >= 0
        G[hit], L[hit] = self.G[slot[hit]], self.L[slot[hit]]
        if len(miss):
            Gm, Lm = self.model.linear_form(self.grid.index_to_physical(rows[miss]))
            G[miss], L[miss] = Gm, Lm
            room = min(len(miss), self.cap - self.n)
            if room > 0:
                self._store(flat[miss[:room]], Gm[:room], Lm[:room])
        return G, L

    def _store(self, flat: np.ndarray, G: np.ndarray, L: np.ndarray) -> None:
        need = self.n + len(flat)
        if need > len(self.G):                      # grow by doubling, up to the cap
            size = min(self.cap, max(need, 2 * len(self.G), 1024))
            self.G = np.concatenate([self.G[:self.n], np.empty((size - self.n, 3, self.m))])
            self.L = np.concatenate([self.L[:self.n], np.empty((size - self.n, 3, self.d))])
        self.G[self.n:need], self.L[self.n:need] = G, L
        self.slot[flat] = np.arange(self.n, need, dtype=np.int32)
        self.n = need


class TrialModel:
    """The error model bound to one structure's crop: failing trials of voxels, per stream."""

    def __init__(self, model: ErrorModel, crop, structure: np.ndarray, image_grid, cull: bool = True,
                 form_cache_bytes: int | None = None):
        self.model = model
        self.crop = crop
        self.grid = image_grid
        self.cells = np.ascontiguousarray(structure, dtype=np.uint8)
        self.spacing = np.asarray(crop.grid.spacing, dtype=np.float64)
        self.sd = np.ascontiguousarray(cells.signed_distance(structure, self.spacing))
        self.two_rho = 2.0 * cells.half_diagonal(self.spacing)
        self.M = crop.grid.index_to_physical_matrix
        self.minv = np.linalg.inv(self.M)
        self.cull = cull
        self.evaluations = 0          # candidate pairs run through the kernel
        self.culled = 0               # pairs left out as provably safe
        self._drawn = np.zeros(1, dtype=np.int64)    # pairs whose per-point part was drawn
        self._bounds: dict = {}
        self._levels: dict = {}       # per stream: each voxel's exceedance level once found
        self.form = FormCache(model, crop.grid, structure.shape,
                              FORM_CACHE_BYTES if form_cache_bytes is None else form_cache_bytes)
        self.slots = NormalSlots(model.fam, model.colkey)
        self.affine = AffineShared.fit(model, crop.grid)

    @property
    def drawn(self) -> int:
        """Pairs whose per-point part was drawn (evaluated in full; the rest decided early)."""
        return int(self._drawn[0])

    def voxel_ids(self, crop_idx: np.ndarray) -> np.ndarray:
        return self.grid.linear_ids(np.asarray(crop_idx) + self.crop.lo)

    def bound(self, stream: Stream) -> bounds.SharedBound:
        key = (stream.name, stream.round, stream.n_trials, stream.key)
        if key not in self._bounds:
            self._bounds[key] = bounds.SharedBound(self.model, stream, self.crop.grid, self.sd.shape,
                                                    self.two_rho)
        return self._bounds[key]

    def _known_levels(self, stream: Stream) -> np.ndarray | None:
        """The voxels' exceedance levels on `stream` found so far (crop-shaped, -1: not yet)."""
        if self.slots.n == 0:
            return None
        key = (stream.name, stream.round, stream.n_trials, stream.key)
        if key not in self._levels:
            self._levels[key] = np.full(self.sd.size, -1, dtype=np.int8)
        return self._levels[key]

    def forget(self, stream: Stream) -> None:
        """Drop the culling tables of a stream that will not be evaluated again."""
        self._bounds.pop((stream.name, stream.round, stream.n_trials, stream.key), None)
        self._levels.pop((stream.name, stream.round, stream.n_trials, stream.key), None)
        if self.affine is not None:
            self.affine.forget(stream)

    def _run(self, crop_idx: np.ndarray, stream: Stream, windows, mode: int):
        """Yield (first voxel, window index, candidates, result) per chunk of voxels and window:
        the kernel's result in `mode` (margins.engine.kernel: PAIRS, COUNTS or UNION). The linear
        form of a chunk and its voxels' exceedance levels are built once for all its windows."""
        crop_idx = np.asarray(crop_idx, dtype=np.int64).reshape(-1, 3)
        slots = self.slots
        stheta = stream.theta if self.affine is None else self.affine.theta(stream)
        for v0 in range(0, len(crop_idx), CHUNK_VOXELS):
            rows = crop_idx[v0:v0 + CHUNK_VOXELS]
            G, L, arms, Lenv, D = self._chunk_form(rows)
            vids = self.voxel_ids(rows)
            Gi, Li = np.ascontiguousarray(self.minv @ G), np.ascontiguousarray(self.minv @ L)
            if self.affine is not None:
                Gi = self.affine.voxel_form(rows, G, Gi)
            point = bounds.point_parts(Lenv, self.model.fam)
            bnn, normn, n_normal = point
            # early decisions only where they can decide: not next to the structure, where most
            # pairs need the full per-point part anyway (a choice of speed; every answer is exact)
            far = D > bnn + 2.5 * np.sqrt(n_normal) * normn
            early = (np.where(far, bnn, -1.0), normn)
            vkey = voxel_keys(vids, np.uint64(stream.key))
            flat = np.ravel_multi_index(tuple(rows.T), self.sd.shape)
            known = self._known_levels(stream)
            terms = culling.VoxelTerms(self.bound(stream), rows, G, Lenv, self.model.fam, D, slots, point,
                                       None if known is None else known[flat])
            if known is not None:
                known[flat] = terms.level
            for w, (a, b) in enumerate(windows):
                if self.cull:
                    cands = culling.candidates(terms, vkey, stream.trial0, (a, b))
                else:
                    cands = culling.all_trials(len(rows), (a, b), terms.level, slots, vkey, stream.trial0)
                self.culled += len(rows) * (b - a) - cands.pairs
                self.evaluations += cands.pairs
                theta, thresh = stheta[a:b], stream.thresh[a:b]
                parts = []
                p0 = 0
                while p0 < len(rows):      # kernel calls of at most CHUNK_PAIRS pairs, whole voxels each
                    p1 = int(np.searchsorted(cands.pair_ptr, cands.pair_ptr[p0] + CHUNK_PAIRS, side="right")) - 1
                    p1 = min(len(rows), max(p1, p0 + 1))
                    parts.append(damage_kernel(rows[p0:p1].astype(np.float64), vids[p0:p1], Gi[p0:p1], theta,
                                               Li[p0:p1], self.model.fam, self.model.colkey, np.uint64(stream.key),
                                               stream.trial0 + a, thresh, self.cells, self.sd, self.spacing,
                                               self.crop.extrude, cands.subset(p0, p1), mode,
                                               bounds=(early[0][p0:p1], early[1][p0:p1]) if self.cull else None,
                                               mount=(arms[p0:p1], stream.mount[a:b], self.model.mount_output(self.minv)),
                                               slots=slots, stats=self._drawn))
                    p0 = p1
                if mode == UNION:
                    yield v0, w, cands, np.logical_or.reduce(parts) if parts else np.zeros(b - a, bool)
                else:
                    yield v0, w, cands, np.concatenate(parts) if parts else np.zeros(0)

    def _chunk_form(self, rows: np.ndarray):
        """(G, L, mount arms, L at the mount's envelope, signed distance) of a chunk of voxels (mm)."""
        G, L = self.form(rows, np.ravel_multi_index(tuple(rows.T), self.sd.shape))
        arms = self.model.mount_arms(self.crop.grid.index_to_physical(rows))   # rows: crop indices
        return G, L, arms, self.model.envelope_form(L, arms), self.sd[tuple(rows.T)]

    def levels(self, crop_idx: np.ndarray, stream: Stream) -> np.ndarray:
        """Each voxel's exceedance level on this stream (margins.engine.draws): what the per-point
        normal draws of its pairs depend on besides (stream, voxel, trial); for references that
        re-draw them (draws.point_draws)."""
        crop_idx = np.asarray(crop_idx, dtype=np.int64).reshape(-1, 3)
        out = np.zeros(len(crop_idx), np.int64)
        for v0 in range(0, len(crop_idx), CHUNK_VOXELS):
            rows = crop_idx[v0:v0 + CHUNK_VOXELS]
            G, _, _, Lenv, D = self._chunk_form(rows)
            out[v0:v0 + len(rows)] = culling.levels(self.bound(stream), rows, G, Lenv, self.model.fam, D, self.slots)
        return out

    @staticmethod
    def _windows(stream: Stream, window) -> list[tuple[int, int]]:
        return [window if window is not None else (0, stream.n_trials)]

    def counts(self, crop_idx: np.ndarray, stream: Stream, window=None) -> np.ndarray:
        """Failing trials of each voxel in the window (int64, one per voxel): the risk."""
        crop_idx = np.asarray(crop_idx).reshape(-1, 3)
        out = np.zeros(len(crop_idx), dtype=np.int64)
        for v0, _, _, c in self._run(crop_idx, stream, self._windows(stream, window), COUNTS):
            out[v0:v0 + len(c)] = c
        return out

    def failing(self, crop_idx: np.ndarray, stream: Stream, window=None) -> tuple[np.ndarray, np.ndarray]:
        """Each voxel's failing trials in the window, as CSR (ptr (P+1,), trials): trial numbers of
        the stream, ascending per voxel."""
        return self.failing_windows(crop_idx, stream, self._windows(stream, window))[0]

    def failing_windows(self, crop_idx: np.ndarray, stream: Stream, windows) -> list[tuple[np.ndarray, np.ndarray]]:
        """`failing` for several windows at once (one linear form per chunk of voxels)."""
        crop_idx = np.asarray(crop_idx).reshape(-1, 3)
        counts = [np.zeros(len(crop_idx), dtype=np.int64) for _ in windows]
        parts: list[list] = [[] for _ in windows]
        for v0, w, cands, hits in self._run(crop_idx, stream, windows, PAIRS):
            n, trials = cands.failing(hits.astype(bool))
            counts[w][v0:v0 + len(n)] = n
            parts[w].append((trials + windows[w][0]).astype(np.int32))
        out = []
        for c, p in zip(counts, parts, strict=True):
            ptr = np.zeros(len(crop_idx) + 1, dtype=np.int64)
            np.cumsum(c, out=ptr[1:])
            out.append((ptr, np.concatenate(p) if p else np.zeros(0, np.int32)))
        return out

    def worst(self, crop_idx: np.ndarray, stream: Stream, values: np.ndarray, window=None) -> np.ndarray:
        """Per trial of the window: the largest of `values` (one per voxel, > 0) over the voxels
        that fail in it, 0 where none does."""
        a, b = window if window is not None else (0, stream.n_trials)
        out = np.zeros(b - a, dtype=np.asarray(values).dtype)
        for v0, _, cands, hits in self._run(crop_idx, stream, self._windows(stream, window), PAIRS):
            n, trials = cands.failing(hits.astype(bool))
            if len(trials):
                np.maximum.at(out, trials, np.repeat(values[v0:v0 + len(n)], n))
        return out

    def union_failures(self, crop_idx: np.ndarray, stream: Stream, window=None) -> np.ndarray:
        """Boolean over the window's trials: some voxel of `crop_idx` fails in it (no voxel's set
        is kept)."""
        a, b = window if window is not None else (0, stream.n_trials)
        failed = np.zeros(b - a, dtype=bool)
        for _, _, _, u in self._run(crop_idx, stream, self._windows(stream, window), UNION):
            failed |= u
        return failed
