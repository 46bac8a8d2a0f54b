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

from . import cells, culling
from .errormodel import ErrorModel, Stream
from .kernel import COUNTS, PAIRS, UNION, damage_kernel, voxel_keys

CHUNK_VOXELS = 2048          # voxels per linear form and candidate selection (lists <= 4 x 2048 x T bytes)
CHUNK_PAIRS = 16_000_000     # candidate pairs per kernel call (~150 MB of scratch)


class TrialModel:
    """The error model bound to one structure's crop: failing trials of voxels, per stream."""

    def __init__(self, model: ErrorModel, crop, structure: np.ndarray, image_grid, cull: bool = True):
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
        self._bounds: dict = {}

    def voxel_ids(self, crop_idx: np.ndarray) -> np.ndarray:
        return self.grid.linear_ids(np.asarray(crop_idx) + self.crop.lo)

    def bound(self, stream: Stream) -> culling.SharedBound:
        key = (stream.name, stream.round, stream.n_trials, stream.key)
        if key not in self._bounds:
            self._bounds[key] = culling.SharedBound(self.model, stream, self.crop.grid, self.sd.shape,
                                                    self.two_rho)
        return self._bounds[key]

    def forget(self, stream: Stream) -> None:
        """Drop the culling tables of a stream that will not be evaluated again."""
        self._bounds.pop((stream.name, stream.round, stream.n_trials, stream.key), None)

    def _run(self, crop_idx: np.ndarray, stream: Stream, windows, mode: int):
        """Yield (first voxel, window index, candidates, result) per chunk of voxels and window:
        the kernel's result in `mode` (margins.engine.kernel: PAIRS, COUNTS or UNION). The linear
        form of a chunk is built once for all its windows."""
        crop_idx = np.asarray(crop_idx, dtype=np.int64).reshape(-1, 3)
        for v0 in range(0, len(crop_idx), CHUNK_VOXELS):
            rows = crop_idx[v0:v0 + CHUNK_VOXELS]
            G, L = self.model.linear_form(self.crop.grid.index_to_physical(rows))
            vids = self.voxel_ids(rows)
            Gi, Li = np.ascontiguousarray(self.minv @ G), np.ascontiguousarray(self.minv @ L)
            bnn, normn, n_normal = culling.point_parts(L, self.model.fam)
            D = self.sd[tuple(rows.T)]
            # early decisions only where they can decide: not next to the structure, where most
            # pairs need the full per-point part anyway (a choice of speed; every answer is exact)
            far = D > bnn + 2.5 * np.sqrt(n_normal) * normn
            bounds = (np.where(far, bnn, -1.0), normn)
            vkey = voxel_keys(vids, np.uint64(stream.key))
            for w, (a, b) in enumerate(windows):
                if self.cull:
                    cands = culling.candidates(self.bound(stream), rows, G, L, self.model.fam, self.model.colkey,
                                               vkey, stream.trial0, D, (a, b))
                else:
                    cands = culling.all_trials(len(rows), (a, b))
                self.culled += len(rows) * (b - a) - cands.pairs
                self.evaluations += cands.pairs
                theta, thresh = stream.theta[a:b], stream.thresh[a:b]
                parts = []
                p0 = 0
                while p0 < len(rows):      # kernel calls of at most CHUNK_PAIRS pairs, whole voxels each
                    p1 = int(np.searchsorted(cands.pair_ptr, cands.pair_ptr[p0] + CHUNK_PAIRS, side="right")) - 1
                    p1 = min(len(rows), max(p1, p0 + 1))
                    parts.append(damage_kernel(rows[p0:p1].astype(np.float64), vids[p0:p1], Gi[p0:p1], theta,
                                               Li[p0:p1], self.model.fam, self.model.colkey, np.uint64(stream.key),
                                               stream.trial0 + a, thresh, self.cells, self.sd, self.spacing,
                                               self.crop.extrude, cands.subset(p0, p1), mode,
                                               bounds=(bounds[0][p0:p1], bounds[1][p0:p1]) if self.cull else None))
                    p0 = p1
                if mode == UNION:
                    yield v0, w, cands, np.logical_or.reduce(parts) if parts else np.zeros(b - a, bool)
                else:
                    yield v0, w, cands, np.concatenate(parts) if parts else np.zeros(0)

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
        for c, p in zip(counts, parts):
            ptr = np.zeros(len(crop_idx) + 1, dtype=np.int64)
            np.cumsum(c, out=ptr[1:])
            out.append((ptr, np.concatenate(p) if p else np.zeros(0, np.int32)))
        return out

    def union_failures(self, crop_idx: np.ndarray, stream: Stream, window=None) -> np.ndarray:
        """Boolean over the window's trials: some voxel of `crop_idx` fails in it (no voxel's set
        is kept)."""
        a, b = window if window is not None else (0, stream.n_trials)
        failed = np.zeros(b - a, dtype=bool)
        for _, _, _, u in self._run(crop_idx, stream, self._windows(stream, window), UNION):
            failed |= u
        return failed
