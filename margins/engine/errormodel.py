"""A budget's error sources joined into one linear form, and the random streams that drive it.

The engine sees every source only through its linear form e = G(p) theta_k + sum_c L_c(p) xi_c
(errormodels.base), plus at most one 'mount' term: a force along the per-point unit vector through a
per-trial mount compliance S_k. `ErrorModel.stream` draws a stream's shared parameters theta and
boundary shifts once (common random numbers) and solves S_k for each of its trials; per-point draws
xi are made by the kernel from the stream's key.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from functools import partial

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
    mount: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    # (T, 36) each trial's mount compliance S_k, row-major; (T, 0) none

    def __post_init__(self):
        if self.mount.size == 0:
            self.mount = np.zeros((self.n_trials, 0))


class DrawMemo:
    """Each source's draws of a stream (shared parameters, mount compliances, boundary shift),
    kept for the next request of the same stream: every structure of a plan asks for the same
    streams, and so does every variant of a sensitivity study that keeps the source. A source's
    draws are a function of (source, seed, stream, source id, round, trials) alone, so a kept
    answer is the answer (tests/engine/test_errormodel_memo.py compares streams bit for bit). The least
    recently used are dropped beyond `cap_bytes`; callers get copies."""

    CAP_BYTES = 512 << 20

    def __init__(self, cap_bytes: int = CAP_BYTES):
        self.cap = int(cap_bytes)
        self._items: OrderedDict = OrderedDict()
        self._bytes = 0
        self.hits = 0

    def get(self, src: ErrorSource, key: tuple, make) -> tuple:
        """The arrays `make()` returns for `src`'s draws under `key` (made once while kept)."""
        k = (id(src),) + key
        hit = self._items.get(k)
        if hit is not None and hit[0] is src:          # the source itself: an id is never reused while kept
            self._items.move_to_end(k)
            self.hits += 1
            return tuple(a.copy() for a in hit[1])
        value = tuple(np.asarray(a) for a in make())
        size = sum(a.nbytes for a in value)
        if size <= self.cap:
            self._items[k] = (src, value)
            self._bytes += size
            while self._bytes > self.cap:
                _, (_, old) = self._items.popitem(last=False)
                self._bytes -= sum(a.nbytes for a in old)
        return tuple(a.copy() for a in value)


class ErrorModel:
    """A budget's sources joined into the kernel's linear form (independent of any structure).

    `source_ids` are the sources' indices in the budget: the keys of their random numbers, so
    removing one source does not change the draws of the others. `draws` keeps the sources' stream
    draws (`DrawMemo`; a study passes one to all its models, which then share what they draw)."""

    def __init__(self, sources: list[ErrorSource], seed: int, burr_radius: float = 0.0,
                 source_ids: list[int] | None = None, draws: DrawMemo | None = None):
        self.sources = list(sources)
        self.draws = draws if draws is not None else DrawMemo()
        self.source_ids = list(source_ids) if source_ids is not None else list(range(len(sources)))
        self.seed = int(seed)
        self.burr = float(burr_radius)
        fam: list[int] = []
        keys: list[int] = []
        self.mount_col, self.mount_source = -1, None     # the mount term's first column, its source
        for sid, src in zip(self.source_ids, self.sources, strict=True):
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

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["draws"] = DrawMemo(self.draws.cap)       # a pool worker draws for itself
        return state

    def _shared_draws(self, src: ErrorSource, sid: int, name: str, n_trials: int, round_: int) -> tuple:
        th = np.asarray(src.draw_shared(streams.shared_rng(self.seed, name, sid, round_), n_trials),
                        dtype=float).reshape(n_trials, src.shared_dim)
        if src is not self.mount_source:
            return (th,)
        return th, np.ascontiguousarray(src.mount_compliances(th).reshape(n_trials, 36))

    def _shift_draws(self, src, sid: int, name: str, n_trials: int, round_: int) -> tuple:
        return (src.draw_boundary_shift(streams.shared_rng(self.seed, name, 10_000 + sid, round_), n_trials),)

    def stream(self, name: str, n_trials: int, round_: int = 0) -> Stream:
        thetas, shift, mount = [], np.zeros(n_trials), np.zeros((n_trials, 0))
        for sid, src in zip(self.source_ids, self.sources, strict=True):
            if src.shared_dim:
                mounted = src is self.mount_source
                drawn = self.draws.get(src, ("shared", self.seed, name, sid, round_, n_trials, mounted),
                                       partial(self._shared_draws, src, sid, name, n_trials, round_))
                thetas.append(drawn[0])
                if mounted:
                    mount = drawn[1]
            if src.has_boundary_shift:
                drawn_shift = self.draws.get(src, ("shift", self.seed, name, sid, round_, n_trials),
                                             partial(self._shift_draws, src, sid, name, n_trials, round_))
                shift = shift + drawn_shift[0]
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
