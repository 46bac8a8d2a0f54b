"""Monte Carlo trials of one structure: which trials fail when a given voxel is targeted.

`TrialModel` binds an `ErrorModel` (margins.engine.errormodel) to one structure's crop and
evaluates, for a batch of voxels and one random stream, the set of failing trials of every voxel.
Shared draws of a stream are made once and reused (common random numbers); per-point draws are a
function of (stream, voxel, trial), so a voxel's failing trials never depend on when it is evaluated.
"""

from __future__ import annotations

import numpy as np

from .errormodel import ErrorModel, Stream
from .kernel import damage_kernel
from .preservation import FailSet

# Voxel-trial pairs per kernel call; bounds the boolean scratch array (~32 MB).
CHUNK_PAIRS = 32_000_000


class TrialModel:
    """The error model bound to one structure's crop: failing trials of voxels, per stream."""

    def __init__(self, model: ErrorModel, crop, sdf: np.ndarray, image_grid):
        self.model = model
        self.crop = crop
        self.grid = image_grid
        self.sdf = np.ascontiguousarray(sdf, dtype=np.float64)
        self.minv = np.linalg.inv(crop.grid.index_to_physical_matrix)
        self.spacing = np.asarray(crop.grid.spacing, dtype=np.float64)

    def voxel_ids(self, crop_idx: np.ndarray) -> np.ndarray:
        return self.grid.linear_ids(np.asarray(crop_idx) + self.crop.lo)

    def index_form(self, crop_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The voxels' linear form (Gi, Li) in crop index units."""
        G, L = self.model.linear_form(self.crop.grid.index_to_physical(crop_idx))
        return np.ascontiguousarray(self.minv @ G), np.ascontiguousarray(self.minv @ L)

    def damage_matrix(self, crop_idx: np.ndarray, stream: Stream, form=None) -> np.ndarray:
        """Boolean (P, T): voxel p targeted in trial t damages the structure."""
        crop_idx = np.asarray(crop_idx, dtype=np.int64).reshape(-1, 3)
        P, T = len(crop_idx), stream.n_trials
        out = np.empty((P, T), dtype=np.bool_)      # the kernel writes every element
        if P == 0:
            return out
        Gi, Li = form if form is not None else self.index_form(crop_idx)
        damage_kernel(np.ascontiguousarray(crop_idx, dtype=np.float64), self.voxel_ids(crop_idx), Gi,
                      stream.theta, Li, self.model.fam, self.model.colkey, np.uint64(stream.key),
                      stream.trial0,
                      np.ascontiguousarray(stream.thresh), self.sdf, self.spacing,
                      np.ascontiguousarray(self.crop.extrude), out)
        return out

    def fail_sets(self, crop_idx: np.ndarray, *streams: Stream):
        """Failing trials of each voxel on each stream (a list per stream; the list itself when one
        stream is given), in chunks that bound memory; the linear form is built once per chunk."""
        crop_idx = np.asarray(crop_idx).reshape(-1, 3)
        per = max(1, CHUNK_PAIRS // max(1, max(s.n_trials for s in streams)))
        result: list[list[FailSet]] = [[] for _ in streams]
        for a in range(0, len(crop_idx), per):
            rows = crop_idx[a:a + per]
            form = self.index_form(rows)
            for out, stream in zip(result, streams):
                out.extend(FailSet.from_row(row, stream.trial0)
                           for row in self.damage_matrix(rows, stream, form))
        return result[0] if len(streams) == 1 else result

    def union_failures(self, crop_idx: np.ndarray, stream: Stream) -> np.ndarray:
        """Boolean (T,): the trials of `stream` in which some voxel of `crop_idx` fails (the shell's
        union, without keeping any voxel's set)."""
        crop_idx = np.asarray(crop_idx).reshape(-1, 3)
        failed = np.zeros(stream.n_trials, dtype=bool)
        per = max(1, CHUNK_PAIRS // max(1, stream.n_trials))
        for a in range(0, len(crop_idx), per):
            failed |= self.damage_matrix(crop_idx[a:a + per], stream).any(axis=0)
        return failed
