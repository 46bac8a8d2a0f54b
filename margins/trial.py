"""Monte Carlo trials of one structure: which trials fail when a given voxel is targeted.

`TrialModel` joins the error sources of a budget into the kernel's linear form and evaluates,
for a batch of voxels and one random stream, the set of failing trials of every voxel. Shared
draws of a stream are made once and reused (common random numbers); per-point draws are a function
of (stream, voxel, trial), so a voxel's failing trials never depend on when it is evaluated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from errormodels.base import FAMILIES, ErrorSource

from . import streams
from .kernel import damage_kernel, point_draws
from .preservation import FailSet

# Voxel-trial pairs per kernel call; bounds the boolean scratch array (~32 MB).
CHUNK_PAIRS = 32_000_000


@dataclass
class Stream:
    name: str
    round: int
    n_trials: int
    theta: np.ndarray       # (T, m) shared parameters of every source, concatenated
    thresh: np.ndarray      # (T,) burr radius + boundary shift
    key: int                # per-point stream key
    trial0: int = 0         # index of the first trial (a window of a longer stream)

    def window(self, a: int, b: int) -> "Stream":
        """Trials [a, b) of this stream, with the very draws they have in the whole stream."""
        if not 0 <= a <= b <= self.n_trials:
            raise ValueError(f"window [{a}, {b}) outside the stream's {self.n_trials} trials")
        return Stream(self.name, self.round, b - a, self.theta[a:b], self.thresh[a:b], self.key,
                      self.trial0 + a)


class ErrorModel:
    """A budget's sources joined into the kernel's linear form (independent of any structure).

    `source_ids` are the sources' indices in the budget: the keys of their random numbers, so
    removing one source does not change the draws of the others."""

    def __init__(self, sources: list[ErrorSource], seed: int, burr_radius: float = 0.0,
                 source_ids: list[int] | None = None):
        self.sources = list(sources)
        self.source_ids = list(source_ids) if source_ids is not None else list(range(len(sources)))
        self.seed = int(seed)
        self.burr = float(burr_radius)
        fam, keys = [], []
        for sid, src in zip(self.source_ids, self.sources):
            for j, term in enumerate(src.point_terms(np.zeros((1, 3)))):
                for c in range(term.L.shape[2]):
                    fam.append(FAMILIES[term.family])
                    keys.append(streams.column_key(sid, j, c))
        self.fam = np.asarray(fam, dtype=np.int64)
        self.colkey = np.asarray(keys, dtype=np.uint64)

    def stream(self, name: str, n_trials: int, round_: int = 0) -> Stream:
        thetas, shift = [], np.zeros(n_trials)
        for sid, src in zip(self.source_ids, self.sources):
            if src.shared_dim:
                th = np.asarray(src.draw_shared(streams.shared_rng(self.seed, name, sid, round_), n_trials),
                                dtype=float)
                thetas.append(th.reshape(n_trials, src.shared_dim))
            if src.has_boundary_shift:
                rng = streams.shared_rng(self.seed, name, 10_000 + sid, round_)
                shift = shift + src.draw_boundary_shift(rng, n_trials)
        theta = np.concatenate(thetas, axis=1) if thetas else np.zeros((n_trials, 0))
        return Stream(name, round_, n_trials, np.ascontiguousarray(theta), self.burr + shift,
                      streams.stream_key(self.seed, name, round_))

    def linear_form(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G, L) in physical mm: (P,3,m) and (P,3,d)."""
        P = len(points)
        gs = [s.shared_sensitivity(points) for s in self.sources if s.shared_dim]
        G = np.concatenate(gs, axis=2) if gs else np.zeros((P, 3, 0))
        ls = [t.L for s in self.sources for t in s.point_terms(points)]
        L = np.concatenate(ls, axis=2) if ls else np.zeros((P, 3, 0))
        return G, L

    def displacements(self, points: np.ndarray, stream: Stream, vids: np.ndarray) -> np.ndarray:
        """Total displacement (T, P, 3) mm at physical points, in the kernel's linear form."""
        G, L = self.linear_form(points)
        e = np.einsum("pim,tm->tpi", G, stream.theta)
        if L.shape[2]:
            xi = point_draws(vids, stream.trial0 + np.arange(stream.n_trials), self.fam, self.colkey,
                             stream.key)
            e = e + np.einsum("pid,tpd->tpi", L, xi)
        return e

    def reach_mm(self, points: np.ndarray, n_trials: int = 4000) -> float:
        """Largest plausible error reach near `points`: 1.5 x the largest pilot displacement plus
        the largest boundary shift and the burr radius (the crop's padding)."""
        stream = self.stream("pilot", n_trials)
        vids = np.arange(len(points), dtype=np.uint64)
        e = self.displacements(np.asarray(points, dtype=float), stream, vids)
        return float(1.5 * np.sqrt((e ** 2).sum(-1)).max() + np.abs(stream.thresh).max())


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
