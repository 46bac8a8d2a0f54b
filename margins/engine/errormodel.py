"""A budget's error sources joined into one linear form, and the random streams that drive it.

The engine sees every source only through its linear form e = G(p) theta_k + sum_c L_c(p) xi_c
(errormodels.base). `ErrorModel.stream` draws a stream's shared parameters theta and boundary
shifts once (common random numbers); per-point draws xi are made by the kernel from the stream's key.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from errormodels.base import FAMILIES, ErrorSource

from . import streams
from .kernel import point_draws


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

    @property
    def shared_dim(self) -> int:
        return sum(s.shared_dim for s in self.sources)

    @property
    def costly_form(self) -> bool:
        """Some source's linear form costs real work per point (errormodels.base.ErrorSource)."""
        return any(s.costly_form for s in self.sources)

    def shared_form(self, points: np.ndarray) -> np.ndarray:
        """G (P,3,m) in physical mm: the shared sensitivity of every source, concatenated."""
        gs = [s.shared_sensitivity(points) for s in self.sources if s.shared_dim]
        return np.concatenate(gs, axis=2) if gs else np.zeros((len(points), 3, 0))

    def linear_form(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G, L) in physical mm: (P,3,m) and (P,3,d)."""
        ls = [t.L for s in self.sources for t in s.point_terms(points)]
        L = np.concatenate(ls, axis=2) if ls else np.zeros((len(points), 3, 0))
        return self.shared_form(points), L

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
