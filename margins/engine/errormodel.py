"""A budget's error sources joined into one linear form, and the random streams that drive it.

The engine sees every source only through its linear form e = G(p) theta_k + sum_c L_c(p) xi_c
(errormodels.base), plus at most one 'mount' term: a force along the per-point unit vector through a
per-trial mount compliance S_k. `ErrorModel.stream` draws a stream's shared parameters theta and
boundary shifts once (common random numbers) and solves S_k for each of its trials; per-point draws
xi are made by the kernel from the stream's key.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from errormodels.base import FAMILIES, ErrorSource, mount_transfer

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
    trial0: int = 0         # the trial number of its first trial (0: a whole stream)
    mount: np.ndarray | None = None    # (T, 36) each trial's mount compliance S_k, row-major; (T, 0) none

    def __post_init__(self):
        if self.mount is None:
            self.mount = np.zeros((self.n_trials, 0))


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
        self.mount_col, self.mount_source = -1, None     # the mount term's first column, its source
        for sid, src in zip(self.source_ids, self.sources):
            for j, (family, width) in enumerate(src.point_layout()):
                if family == "mount":
                    if self.mount_source is not None:
                        raise ValueError("only one source of a budget may carry a mount term (an attached robot)")
                    self.mount_col, self.mount_source = len(fam), src
                for c in range(width):
                    fam.append(FAMILIES[family])
                    keys.append(streams.column_key(sid, j, c))
        self.fam = np.asarray(fam, dtype=np.int64)
        self.colkey = np.asarray(keys, dtype=np.uint64)

    def stream(self, name: str, n_trials: int, round_: int = 0) -> Stream:
        thetas, shift, mount = [], np.zeros(n_trials), np.zeros((n_trials, 0))
        for sid, src in zip(self.source_ids, self.sources):
            if src.shared_dim:
                th = np.asarray(src.draw_shared(streams.shared_rng(self.seed, name, sid, round_), n_trials),
                                dtype=float)
                thetas.append(th.reshape(n_trials, src.shared_dim))
                if src is self.mount_source:
                    mount = np.ascontiguousarray(src.mount_compliances(thetas[-1]).reshape(n_trials, 36))
            if src.has_boundary_shift:
                rng = streams.shared_rng(self.seed, name, 10_000 + sid, round_)
                shift = shift + src.draw_boundary_shift(rng, n_trials)
        theta = np.concatenate(thetas, axis=1) if thetas else np.zeros((n_trials, 0))
        return Stream(name, round_, n_trials, np.ascontiguousarray(theta), self.burr + shift,
                      streams.stream_key(self.seed, name, round_), 0, mount)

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

    def evaluable(self, points: np.ndarray) -> np.ndarray:
        """Bool (P,): every source's model exists at the point (a robot reaches it)."""
        ok = np.ones(len(points), dtype=bool)
        for s in self.sources:
            ok &= np.asarray(s.evaluable(points), dtype=bool)
        return ok

    # --- the mount term -------------------------------------------------------------------
    def mount_arms(self, points: np.ndarray) -> np.ndarray:
        """(P, 4) the mount term's arm r (mm) and force F (N) per point; (P, 0) without one."""
        if self.mount_source is None:
            return np.zeros((len(points), 0))
        return np.ascontiguousarray(self.mount_source.mount_arms(points), dtype=np.float64)

    def envelope_form(self, L: np.ndarray, arms: np.ndarray) -> np.ndarray:
        """L with the mount columns' scale raised to L + F D A^T S_env A: no trial's per-point part
        reaches farther. Sound because the mount term's own L is D-turned symmetric PSD (the
        robot's F C_robot D) and so is A^T S_k A <= A^T S_env A: the largest stretch of a sum of
        PSD parts grows with each part (checked here; bounds, culling and the analytic preview
        use it)."""
        if self.mount_source is None:
            return L
        r, F = arms[:, :3], arms[:, 3]
        A = mount_transfer(r)
        out = L.copy()
        c = self.mount_col
        own = L[:, :, c:c + 3] if self.mount_axes is None else np.swapaxes(self.mount_axes, 0, 1) @ L[:, :, c:c + 3]
        scale = np.abs(own).max() if own.size else 0.0
        if scale > 0 and (np.abs(own - np.swapaxes(own, 1, 2)).max() > 1e-9 * scale or not _psd(own, 1e-9 * scale)):
            raise ValueError("a mount term's own scale must be D C with C symmetric positive semidefinite "
                             "(a compliance): the envelope bound needs it")
        part = F[:, None, None] * (np.swapaxes(A, 1, 2) @ self.mount_source.envelope() @ A)
        out[:, :, c:c + 3] += part if self.mount_axes is None else self.mount_axes @ part
        return out

    @property
    def mount_axes(self) -> np.ndarray | None:
        """The mount term's axes (ErrorSource.mount_axes): the kernel's and the displacements'
        result is turned by them into image space."""
        return None if self.mount_source is None else self.mount_source.mount_axes

    def mount_output(self, minv: np.ndarray) -> np.ndarray:
        """The 3 x 3 map from the mount term's axes to the kernel's index units."""
        return minv if self.mount_axes is None else minv @ self.mount_axes

    def displacements(self, points: np.ndarray, stream: Stream, vids: np.ndarray) -> np.ndarray:
        """Total displacement (T, P, 3) mm at physical points, in the kernel's form."""
        G, L = self.linear_form(points)
        e = np.einsum("pim,tm->tpi", G, stream.theta)
        if L.shape[2]:
            xi = point_draws(vids, stream.trial0 + np.arange(stream.n_trials), self.fam, self.colkey,
                             stream.key)
            e = e + np.einsum("pid,tpd->tpi", L, xi)
            if self.mount_source is not None:
                c = self.mount_col
                e = e + self._turn(mount_displacements(self.mount_arms(points), stream.mount, xi[:, :, c:c + 3]))
        return e

    def _turn(self, e: np.ndarray) -> np.ndarray:
        return e if self.mount_axes is None else e @ self.mount_axes.T

    def component_displacements(self, points: np.ndarray, stream: Stream, vids: np.ndarray, columns,
                                 mount: bool) -> np.ndarray:
        """The displacement (T, P, 3) of a named part of a source (ErrorSource.components): its
        shared columns and, if it owns it, the mount term's trial compliance (not the term's L)."""
        cols = np.asarray(columns, dtype=np.int64)
        e = np.einsum("pim,tm->tpi", self.shared_form(points)[:, :, cols], stream.theta[:, cols])
        if mount and self.mount_source is not None:
            c = self.mount_col
            xi = point_draws(vids, stream.trial0 + np.arange(stream.n_trials), self.fam[c:c + 3],
                             self.colkey[c:c + 3], stream.key)
            e = e + self._turn(mount_displacements(self.mount_arms(points), stream.mount, xi))
        return e

    def reach_mm(self, points: np.ndarray, n_trials: int = 4000) -> float:
        """Largest plausible error reach near `points`: 1.5 x the largest pilot displacement plus
        the largest boundary shift and the burr radius (the crop's padding)."""
        stream = self.stream("pilot", n_trials)
        vids = np.arange(len(points), dtype=np.uint64)
        e = self.displacements(np.asarray(points, dtype=float), stream, vids)
        return float(1.5 * np.sqrt((e ** 2).sum(-1)).max() + np.abs(stream.thresh).max())


def mount_displacements(arms: np.ndarray, mount: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A(r)^T S_k A(r) F u (T, P, 3) for arms (P, 4), S_k (T, 36) and unit vectors u (T, P, 3)."""
    A = mount_transfer(arms[:, :3])
    S = mount.reshape(-1, 6, 6)
    return np.einsum("pki,tkl,plj,tpj->tpi", A, S, A, u * arms[None, :, 3:4], optimize=True)


def _psd(M: np.ndarray, tol: float) -> bool:
    """Every symmetric part of M (P, 3, 3) has its least eigenvalue >= -tol. A Cholesky factor of
    the part shifted by tol (it exists iff every eigenvalue > -tol) settles the common case fast;
    only where one fails are the eigenvalues computed, and theirs is the decision."""
    sym = 0.5 * (M + np.swapaxes(M, 1, 2))
    try:
        np.linalg.cholesky(sym + tol * np.eye(M.shape[-1]))
        return True
    except np.linalg.LinAlgError:
        return bool(np.linalg.eigvalsh(sym).min() >= -tol)
