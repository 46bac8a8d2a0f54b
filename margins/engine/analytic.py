"""The analytic engine: risk and preservation by first-order error propagation.

Each source's linear form e = G(p) theta + sum_c L_c(p) xi_c gives, per voxel, the mean
mu = G E[theta], the shared covariance G Cov(theta) G^T (theta's moments are taken from the rank
stream's draws, so non-Gaussian shared sources enter by their first two moments) and the per-point
covariance sum_c Var(xi_c) L_c L_c^T (normal 1, uniform 1/3, sign 1, unit-vector component 1/3).
The error is then treated as Gaussian with those moments.

Preservation of a shell (growth as in the Monte Carlo engine, docs/method.md):

    P = F_chi2,3(min_v d_w(v)^2)  x  prod_v (1 - p_v)

* the first factor is the whitened-distance bound of Siebold et al.: with d_w(v) the distance, in
  the metric of the voxel's total covariance, from its mean displaced position to the structure
  surface, a shared error inside the chi-square ellipsoid of radius min d_w moves no shell voxel into
  the structure. Exact for a sphere under a shared isotropic Gaussian; a lower bound for other
  shapes under shared errors. It is 1 when the budget has no shared part.
* p_v is the per-point half-space probability Phi(-(sdf(v) - r - n.mu) / sqrt(n^T Sigma_p n)) with n
  the SDF gradient: exact for a flat structure, and the product is the union over independent
  per-point draws.

Where it is conservative: shapes other than a sphere (the chi-square bound), curved surfaces
seen from outside for the half-space term, and mixed budgets where the per-point variance counts
both in d_w and in the product. Where it is not: mixed budgets, whose shared shift is not
subtracted from the per-point distances; surfaces curved towards the voxel (concave pockets); and
non-Gaussian tails (uniform, sign and sphere terms are replaced by Gaussians of equal variance).
The Monte Carlo certification of the final shell stays the arbiter of every plan.

The risk of a voxel (for ranking) is its own failure probability under the same model:
1 - F_chi2,3(d_w(v)^2) (1 - p_v).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import chi2, norm

from errormodels.base import NORMAL, SIGN, SPHERE, UNIFORM

from .montecarlo import BandScorer

FAMILY_VARIANCE = {NORMAL: 1.0, UNIFORM: 1.0 / 3.0, SIGN: 1.0, SPHERE: 1.0 / 3.0}


def surface_points(S: np.ndarray, grid) -> np.ndarray:
    """Physical points of the structure's surface: midpoints between each boundary voxel and its
    face neighbours outside (the zero level of the signed distance)."""
    pts = []
    for axis in range(3):
        for step in (-1, 1):
            nb = np.roll(S, -step, axis=axis)
            edge = np.zeros_like(S)
            sl = [slice(None)] * 3
            sl[axis] = slice(0, -1) if step == 1 else slice(1, None)
            edge[tuple(sl)] = True
            face = S & ~nb & edge
            idx = np.argwhere(face).astype(float)
            idx[:, axis] += 0.5 * step
            pts.append(idx)
    idx = np.vstack(pts)
    return grid.index_to_physical(idx)


class AnalyticScorer(BandScorer):
    """Drop-in for the Monte Carlo scorer (margins.engine.montecarlo; same enter/leave/risk interface;
    certification of the drillable band stays Monte Carlo)."""

    method = "analytic"

    def __init__(self, tm, settings, occupied: np.ndarray, band: np.ndarray):
        super().__init__(tm, settings, occupied, band)
        S, sdf = tm.cells.astype(bool), tm.sd
        model = tm.model
        stream = model.stream("rank", settings.trials)
        theta = stream.theta
        self.theta_mean = theta.mean(0) if theta.shape[1] else np.zeros(0)
        self.theta_cov = np.atleast_2d(np.cov(theta.T)) if theta.shape[1] > 1 else (
            np.var(theta, axis=0).reshape(1, 1) if theta.shape[1] else np.zeros((0, 0)))
        self.shift_mean = float(stream.thresh.mean())      # burr + mean boundary shift
        self.shift_var = float(stream.thresh.var())
        self.var = np.array([FAMILY_VARIANCE[int(f)] for f in model.fam])
        self.has_shared = theta.shape[1] > 0 or self.shift_var > 0
        self.grid = tm.crop.grid
        self.sdf = sdf
        grads = np.gradient(sdf, *self.grid.spacing)
        self.grad = np.stack(grads, axis=-1)                # d sdf / d(index * spacing)
        self.surface = surface_points(S, self.grid)
        self.tree = cKDTree(self.surface)
        # per crop voxel (flat index): chi-square factor, per-point failure probability, in shell
        self.chi = np.ones(S.size)
        self.pp = np.zeros(S.size)
        self.member = np.zeros(S.size, dtype=bool)

    def _voxel_stats(self, rows: np.ndarray):
        pts = self.grid.index_to_physical(rows)
        G, L = self.tm.model.linear_form(pts)
        mu = G @ self.theta_mean if G.shape[2] else np.zeros((len(rows), 3))
        Gt = np.swapaxes(G, 1, 2)
        cov_s = (G @ self.theta_cov) @ Gt if G.shape[2] else np.zeros((len(rows), 3, 3))
        cov_p = (L * self.var) @ np.swapaxes(L, 1, 2) if L.shape[2] else np.zeros((len(rows), 3, 3))
        d = self.grid.direction_matrix
        n = self.grad[tuple(rows.T)] @ d.T                  # physical gradient
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        dist = self.sdf[tuple(rows.T)] - self.shift_mean - np.einsum("pi,pi->p", n, mu)
        sig_p = np.sqrt(np.einsum("pi,pij,pj->p", n, cov_p, n))
        with np.errstate(divide="ignore", invalid="ignore"):
            p_pp = np.where(sig_p > 0, norm.sf(dist / np.where(sig_p > 0, sig_p, 1.0)), (dist <= 0).astype(float))
        if self.has_shared:
            cov = cov_s + cov_p + self.shift_var * np.einsum("pi,pj->pij", n, n)
            dw = self._whitened_distance(pts + mu, cov)
            f_chi = chi2.cdf(dw ** 2, 3)
        else:
            f_chi = np.ones(len(rows))
        return f_chi, p_pp

    def _whitened_distance(self, centres: np.ndarray, cov: np.ndarray, ks=(8, 64, 512)) -> np.ndarray:
        """min over surface points s of sqrt((s - c)^T cov^-1 (s - c)), exactly. A surface point
        that beats the best whitened distance d found so far lies within d sqrt(lambda_max) of c,
        so a search over the k Euclidean-nearest surface points is final when that radius does not
        reach past the k-th; the voxels where it does are searched again with more points (`ks`),
        and the few left after that by a ball query."""
        w, v = np.linalg.eigh(cov)
        w = np.maximum(w, 1e-18)
        scale = np.sqrt(w)
        out = np.full(len(centres), np.inf)
        todo = np.arange(len(centres))
        for kk in ks:
            kk = min(kk, len(self.surface))
            dist, idx = self.tree.query(centres[todo], k=kk, workers=-1)
            dist, idx = dist.reshape(len(todo), kk), idx.reshape(len(todo), kk)
            x = ((self.surface[idx] - centres[todo, None, :]) @ v[todo]) / scale[todo, None, :]
            out[todo] = np.sqrt((x ** 2).sum(-1).min(axis=1))
            radius = out[todo] * scale[todo].max(1) + 1e-9
            todo = todo[(radius > dist[:, -1]) & (kk < len(self.surface))]
            if len(todo) == 0:
                return out
        for i in todo:
            cand = self.surface[self.tree.query_ball_point(centres[i], out[i] * scale[i].max() + 1e-9)]
            xi = (cand - centres[i]) @ v[i] / scale[i]
            out[i] = min(out[i], np.sqrt((xi ** 2).sum(1).min()))
        return out

    def enter(self, rows: np.ndarray, flat: np.ndarray) -> None:
        if len(rows) == 0:
            return
        self.chi[flat], self.pp[flat] = self._voxel_stats(rows)
        self.member[flat] = True

    def leave(self, flat: np.ndarray) -> None:
        self.member[np.asarray(flat, dtype=np.int64)] = False

    def risk(self, flat: np.ndarray) -> np.ndarray:
        flat = np.asarray(flat, dtype=np.int64)
        return 1.0 - self.chi[flat] * (1.0 - self.pp[flat])

    @property
    def preservation(self) -> float:
        shell = np.flatnonzero(self.member)
        if len(shell) == 0:
            return 1.0
        return float(self.chi[shell].min() * np.exp(np.log1p(-np.minimum(self.pp[shell], 1.0 - 1e-300)).sum()))

    def in_sample_rank(self, shell) -> float:
        return self.preservation

    def ready(self, level: float, n_valid: int) -> bool:
        return self.preservation >= level

    @property
    def stop_estimate(self) -> tuple[float, None]:
        """The stopping estimate and its trial count (none: it is computed, not sampled)."""
        return self.preservation, None

    def finish(self) -> None:
        """Nothing is deferred."""
