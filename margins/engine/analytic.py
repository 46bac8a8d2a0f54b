"""The analytic engine: risk and preservation by first-order error propagation.

Each source's linear form e = G(p) theta + sum_c L_c(p) xi_c gives, per voxel v, the mean
mu = G E[theta], the shared covariance G Cov(theta) G^T (theta's moments are taken from the rank
stream's draws, so non-Gaussian shared sources enter by their first two moments) and the per-point
covariance sum_c Var(xi_c) L_c L_c^T (normal 1, uniform 1/3, sign 1, unit-vector component 1/3; a
mount term at its envelope compliance, errormodels.base).
The error is then treated as Gaussian with those moments. Along the unit SDF gradient n_v:

    d_v = sdf(v) + n.mu - E[r + b]      the mean clearance (burr radius r, boundary shift b)
    tau_v = sqrt(n^T Sigma_s n + Var b)   the shared part's spread along n
    sigma_v = sqrt(n^T Sigma_p n)        the per-point part's spread along n

Preservation of the drillable band (every voxel of the band outside S u M, as the certification
counts it; docs/method.md):

    P = max over 0 <= rho <= rho_max of  F_chi2,3(rho^2) x prod_v Phi((d_v - rho tau_v) / sigma_v)

* F_chi2,3(rho^2) is the probability that the shared error lies within rho of its mean in its
  own metric (Siebold et al.'s whitened-distance bound). With rho_max = min over the shell of the
  whitened distance from the voxel's mean displaced position to the structure's cells (boxes, as
  the hit test counts them; exact, margins.engine.whitened; less (r + E[b]) / sigma_min with a burr radius
  or a mean boundary shift, by the triangle inequality), a shared error inside that ellipsoid moves no
  shell voxel into the structure (exact for a sphere under a shared isotropic Gaussian, a lower
  bound for other shapes).
* Inside it, the shared error moves voxel v at most rho tau_v towards the structure, so each
  per-point draw fails with at most Phi(-(d_v - rho tau_v) / sigma_v) (the half-space probability,
  exact for a flat structure), independently of the other voxels: the product is the union of
  the band's per-point failures *with the shared shift they all share* - many voxels at a few
  sigma of per-point error fail together as soon as the shared part has used up part of their
  clearance, which the product at the mean shift (rho = 0) misses on fine grids.

The bound holds for every rho; the engine takes the best (the log of both factors is concave in
rho: a safeguarded Newton search, `best_rho`). Without shared terms rho = 0 and P is the plain product; without
per-point terms P = F_chi2,3(rho_max^2).

Not conservative: concave pockets (the half-space term), non-Gaussian tails (uniform, sign and
sphere terms enter by their variance) and non-linear sources beyond their linearisation. The
Monte Carlo certification of the drillable band stays the arbiter of every plan; as in the Monte
Carlo engine, it is consulted only when a sample of its size at the analytic rate would certify.

The risk of a voxel (for ranking) is its own failure probability under the same model:
1 - F_chi2,3(d_w(v)^2) Phi(d_v / sigma_v).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree
from scipy.special import log_ndtr
from scipy.stats import chi2

from errormodels.base import MOUNT, NORMAL, SIGN, SPHERE, UNIFORM

from .montecarlo import SURE_FACTOR, BandScorer
from .whitened import box_distance2, nearest_cell_scan

FAMILY_VARIANCE = {NORMAL: 1.0, UNIFORM: 1.0 / 3.0, SIGN: 1.0, SPHERE: 1.0 / 3.0, MOUNT: 1.0 / 3.0}
CHUNK = 200_000          # voxels per linear-form evaluation
Z_NEGLIGIBLE = 9.0       # log Phi(9) = -1.1e-19: voxels this many sigma clear add nothing
RHO_CAP = 40.0           # F_chi2,3(40^2) = 1 in float64: no wider shared ellipsoid is needed


def boundary_cells(S: np.ndarray) -> np.ndarray:
    """Crop indices (K, 3) of the structure's cells that the nearest point of the structure can
    lie in, seen from outside: cells with a face on a non-structure cell or on the crop's edge."""
    return np.argwhere(S & ~ndimage.binary_erosion(S, border_value=0))


def gradient_at(field: np.ndarray, rows: np.ndarray, spacing) -> np.ndarray:
    """d field / d(index x spacing) at voxel rows (K, 3), as np.gradient computes it (central
    differences inside, one-sided at the faces) without the whole-volume arrays."""
    out = np.empty((len(rows), 3))
    for a in range(3):
        n = field.shape[a]
        lo, hi = rows.copy(), rows.copy()
        lo[:, a] = np.maximum(rows[:, a] - 1, 0)
        hi[:, a] = np.minimum(rows[:, a] + 1, n - 1)
        steps = (hi[:, a] - lo[:, a]) * spacing[a]
        out[:, a] = (field[tuple(hi.T)] - field[tuple(lo.T)]) / np.where(steps > 0, steps, 1.0)
    return out


SUM_BLOCK = 4096         # terms per partial sum: the total is the same whatever the threads


@nb.njit(cache=True, inline="always")
def _log_ndtr(z):
    """log Phi(z), accurate in both tails (log1p above 0, erfc down to -20, the asymptotic series
    of Mills' ratio below, where erfc would underflow)."""
    if z > 0.0:
        return math.log1p(-0.5 * math.erfc(z / math.sqrt(2.0)))
    if z > -20.0:
        return math.log(0.5 * math.erfc(-z / math.sqrt(2.0)))
    if z == -np.inf:
        return -np.inf
    w = 1.0 / (z * z)
    return -0.5 * z * z - math.log(-z * math.sqrt(2.0 * math.pi)) + math.log1p(w * (-1.0 + w * (3.0 - 15.0 * w)))


@nb.njit(cache=True, inline="always")
def _mills(z):
    """lambda(z) = phi(z) / Phi(z) (the inverse Mills ratio), with the asymptotic series below -20."""
    if z > -20.0:
        return math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi) / (0.5 * math.erfc(-z / math.sqrt(2.0)))
    w = 1.0 / (z * z)
    return -z / (1.0 + w * (-1.0 + w * (3.0 - 15.0 * w)))


@nb.njit(cache=True, parallel=True, nogil=True)
def _log_phi_sum(d, tau, sigma, rho):
    """(S, S', S'') at rho of S(rho) = sum_v log Phi(z_v), z_v = (d_v - rho tau_v) / sigma_v, in
    fixed blocks summed in order (the same figure whatever the threads)."""
    n = d.shape[0]
    nblocks = (n + SUM_BLOCK - 1) // SUM_BLOCK
    part = np.zeros((nblocks, 3))
    for b in nb.prange(nblocks):
        s0 = s1 = s2 = 0.0
        for i in range(b * SUM_BLOCK, min(n, (b + 1) * SUM_BLOCK)):
            a = tau[i] / sigma[i]
            z = (d[i] - rho * tau[i]) / sigma[i]
            s0 += _log_ndtr(z)
            lam = _mills(z)
            s1 -= a * lam
            s2 -= a * a * lam * (z + lam)
        part[b, 0], part[b, 1], part[b, 2] = s0, s1, s2
    out = np.zeros(3)
    for b in range(nblocks):
        for j in range(3):
            out[j] += part[b, j]
    return out


def _log_chi3(rho: float) -> tuple[float, float, float]:
    """log F(rho) for the chi distribution with 3 degrees of freedom (F_chi2,3(rho^2)), and its
    first two derivatives in rho."""
    if rho <= 0.0:
        return -np.inf, np.inf, -np.inf
    if rho < 1e-4:                    # F = sqrt(2/pi) rho^3 / 3 (1 - 3 rho^2 / 10 + ...): no underflow
        return math.log(math.sqrt(2.0 / math.pi) / 3.0) + 3.0 * math.log(rho), 3.0 / rho, -3.0 / (rho * rho)
    f = float(chi2.cdf(rho * rho, 3))
    logf = float(chi2.logcdf(rho * rho, 3))
    pdf = math.sqrt(2.0 / math.pi) * rho * rho * math.exp(-0.5 * rho * rho)
    g1 = pdf / f
    return logf, g1, g1 * (2.0 / rho - rho) - g1 * g1


def best_rho(rho_max: float, d: np.ndarray, tau: np.ndarray, sigma: np.ndarray, start: float | None = None,
             iterations: int = 40) -> tuple[float, float]:
    """(rho, g(rho)) with g(rho) = log F_chi2,3(rho^2) + sum log Phi((d - rho tau) / sigma) as large
    as a safeguarded Newton search on [0, rho_max] finds it (from `start`, e.g. the last call's
    rho). g is concave (both terms are), so g' brackets the maximum and Newton converges fast;
    every rho gives a valid bound, so stopping at 1e-7 of rho_max gives away nothing that matters."""
    def g(rho):
        lc = _log_chi3(rho)
        s0, s1, s2 = _log_phi_sum(d, tau, sigma, rho)
        return lc[0] + s0, lc[1] + s1, lc[2] + s2
    if rho_max <= 0.0:                               # a shell voxel's mean position is in the structure
        return 0.0, -np.inf
    v, g1, g2 = g(rho_max)
    if g1 >= 0.0:
        return rho_max, v
    a, b = 0.0, rho_max                              # g'(a) > 0 > g'(b)
    rho = min(max(start if start is not None else 0.5 * rho_max, 1e-6 * rho_max), rho_max)
    best = (rho_max, v)
    for _ in range(iterations):
        v, g1, g2 = g(rho)
        if v > best[1]:
            best = (rho, v)
        if g1 > 0.0:
            a = rho
        else:
            b = rho
        step = -g1 / g2 if g2 < 0.0 else np.inf
        nxt = rho + step
        if not (a < nxt < b):
            nxt = 0.5 * (a + b)
        if abs(nxt - rho) <= 1e-7 * rho_max:
            break
        rho = nxt
    return best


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
        # burr + mean boundary shift; where the threshold is not 0 the kernel's test is a lower bound
        # of the distance to the cells that counts up to one cell diagonal more damage (2 rho,
        # margins.engine.cells): the analytic figure takes that whole diagonal, never less
        slack = tm.two_rho if np.any(stream.thresh != 0.0) else 0.0
        self.shift_mean = float(stream.thresh.mean()) + slack
        self.shift_var = float(stream.thresh.var())
        self.var = np.array([FAMILY_VARIANCE[int(f)] for f in model.fam])
        self.has_shared = theta.shape[1] > 0 or self.shift_var > 0
        self.grid = tm.crop.grid
        self.sdf = sdf
        self.cells = S
        self.cells_idx = boundary_cells(S)
        self.boundary = np.zeros(S.shape, dtype=np.bool_)
        self.boundary[tuple(self.cells_idx.T)] = True
        self.tree = cKDTree(self.cells_idx)
        # per voxel of the band (slot[flat] >= 0): clearance, spreads, whether still drillable
        self.slot = np.full(S.size, -1, dtype=np.int64)
        self.d = np.zeros(0)
        self.tau = np.zeros(0)
        self.sigma = np.zeros(0)
        self.alive = np.zeros(0, dtype=bool)
        # per shell voxel (crop flat index): whitened shared distance, ranking risk
        self.dw = np.full(S.size, np.inf)
        self.risk_v = np.zeros(S.size)
        self.member = np.zeros(S.size, dtype=bool)
        self._value: float | None = None
        self.rho: float | None = None                     # the last best rho (Newton's start)
        self._add(np.flatnonzero((band & ~occupied).ravel()))

    # --- per-voxel moments ------------------------------------------------------------------------
    def _moments(self, rows: np.ndarray, flat: np.ndarray):
        """(d, tau, sigma, mean displaced position, shared covariance) of voxel rows (K, 3) with
        crop flat indices `flat`; the linear form through the trial model's cache, so a costly
        budget's forms serve the certification's rounds too."""
        pts = self.grid.index_to_physical(rows)
        G, L = self.tm.form(rows, flat)
        # a mount term at its envelope compliance (every screw at its weakest): a preview's stand-in
        L = self.tm.model.envelope_form(L, self.tm.model.mount_arms(pts))
        mu = G @ self.theta_mean if G.shape[2] else np.zeros((len(rows), 3))
        cov_s = (G @ self.theta_cov) @ np.swapaxes(G, 1, 2) if G.shape[2] else np.zeros((len(rows), 3, 3))
        cov_p = (L * self.var) @ np.swapaxes(L, 1, 2) if L.shape[2] else np.zeros((len(rows), 3, 3))
        n = gradient_at(self.sdf, rows, self.grid.spacing) @ self.grid.direction_matrix.T
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        d = self.sdf[tuple(rows.T)] + np.einsum("pi,pi->p", n, mu) - self.shift_mean   # sdf(p + mu) - E[r + b]
        tau = np.sqrt(np.maximum(np.einsum("pi,pij,pj->p", n, cov_s, n) + self.shift_var, 0.0))
        sigma = np.sqrt(np.maximum(np.einsum("pi,pij,pj->p", n, cov_p, n), 0.0))
        cov = cov_s + self.shift_var * np.einsum("pi,pj->pij", n, n)
        return d, tau, sigma, pts + mu, cov

    def _add(self, flat: np.ndarray) -> None:
        """Moments of the band's voxels (chunked: the band of a large surface is millions)."""
        flat = np.asarray(flat, dtype=np.int64)
        parts = []
        for a in range(0, len(flat), CHUNK):
            f = flat[a:a + CHUNK]
            parts.append(self._moments(np.stack(np.unravel_index(f, self.sdf.shape), axis=1), f)[:3])
        if parts:
            self._store(flat, *(np.concatenate([p[i] for p in parts]) for i in range(3)))

    def _store(self, flat: np.ndarray, d: np.ndarray, tau: np.ndarray, sigma: np.ndarray) -> None:
        """Keep the clearance and spreads of the voxels of `flat` not kept yet (drillable from now)."""
        new = self.slot[flat] < 0
        if not new.any():
            return
        flat = flat[new]
        self.slot[flat] = len(self.d) + np.arange(len(flat))
        self.d, self.tau, self.sigma = (np.concatenate([self.d, d[new]]), np.concatenate([self.tau, tau[new]]),
                                        np.concatenate([self.sigma, sigma[new]]))
        self.alive = np.concatenate([self.alive, np.ones(len(flat), dtype=bool)])

    def _whitened_distance(self, rows: np.ndarray, centres: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """min over the structure's cells of the whitened distance sqrt((y - c)^T cov^-1 (y - c))
        from each mean displaced position c (physical) to the cell (a box; the hit test's
        structure), exactly. In index units the metric is A = M^T cov^-1 M (M = direction x
        spacing). The distance to the boundary cell with the nearest centre bounds the minimum;
        the boundary cells in the bounding box of that ellipsoid are then searched exhaustively
        (`nearest_cell_scan`)."""
        Minv = np.linalg.inv(self.grid.index_to_physical_matrix)
        cidx = np.ascontiguousarray(self.grid.physical_to_index(centres))
        cov_i = Minv[None] @ cov @ Minv.T[None]                           # covariance in index units
        w, v = np.linalg.eigh(cov_i)
        w = np.maximum(w, 1e-12 * np.maximum(w[:, -1:], 1e-30))
        A = np.ascontiguousarray((v / w[:, None, :]) @ np.swapaxes(v, 1, 2))
        spread = np.ascontiguousarray(np.sqrt(np.einsum("kij,kj,kij->ki", v, w, v)))   # sqrt((A^-1)_ii)
        near = np.rint(cidx).astype(np.int64)
        inside = np.all((near >= 0) & (near < np.asarray(self.sdf.shape)), axis=1)
        inside[inside] = self.cells[tuple(near[inside].T)]
        _, idx = self.tree.query(cidx, k=1, workers=-1)
        start = box_distance2(cidx, A, self.cells_idx[idx][:, None, :].astype(float))[:, 0] * (1.0 + 1e-12)
        out = np.empty(len(cidx))
        nearest_cell_scan(cidx, A, spread, start, self.boundary, out)
        out[inside] = 0.0                        # the mean position is in the structure itself
        return np.sqrt(np.maximum(out, 0.0))

    # --- the scorer interface ---------------------------------------------------------------------
    def enter(self, rows: np.ndarray, flat: np.ndarray) -> None:
        if len(rows) == 0:
            return
        flat = np.asarray(flat, dtype=np.int64)
        d, tau, sigma, centres, cov = self._moments(rows, flat)
        self._store(flat, d, tau, sigma)            # shell voxels beyond the first band join it
        if self.has_shared:
            dw = self._whitened_distance(rows, centres, cov)
            if self.shift_mean > 0:
                # the drill must stay r + E[b] clear of the cells: a point within that Euclidean
                # distance of them is within (r + E[b]) / sigma_min of them in the whitened metric
                w = np.linalg.eigvalsh(cov)
                sig_min = np.sqrt(np.maximum(w[:, 0], (1e-3 ** 2) * w[:, -1]))
                dw = np.maximum(dw - self.shift_mean / np.maximum(sig_min, 1e-300), 0.0)
        else:
            dw = np.full(len(rows), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            keep = np.where(sigma > 0, np.exp(log_ndtr(d / np.where(sigma > 0, sigma, 1.0))), (d > 0).astype(float))
        self.dw[flat] = dw
        self.risk_v[flat] = 1.0 - chi2.cdf(np.minimum(dw, 1e150) ** 2, 3) * keep
        self.member[flat] = True
        self._value = None

    def leave(self, flat: np.ndarray) -> None:
        flat = np.asarray(flat, dtype=np.int64)
        self.member[flat] = False
        s = self.slot[flat]
        self.alive[s[s >= 0]] = False
        self._value = None

    def risk(self, flat: np.ndarray) -> np.ndarray:
        return self.risk_v[np.asarray(flat, dtype=np.int64)]

    @property
    def preservation(self) -> float:
        """The analytic preservation of the drillable band now (module docstring)."""
        if self._value is None:
            self._value = self._band_preservation()
        return self._value

    def _band_preservation(self) -> float:
        live = self.alive & (self.sigma > 0)      # voxels without per-point spread fail only by
        d, tau, sigma = self.d[live], self.tau[live], self.sigma[live]     # the shared part
        if not self.has_shared:
            return float(np.exp(_log_phi_sum(d, tau, sigma, 0.0)[0]))
        shell = np.flatnonzero(self.member)
        rho_max = min(float(self.dw[shell].min()) if len(shell) else RHO_CAP, RHO_CAP)
        near = (d - rho_max * tau) / sigma < Z_NEGLIGIBLE
        d, tau, sigma = (np.ascontiguousarray(x[near]) for x in (d, tau, sigma))
        self.rho, logp = best_rho(rho_max, d, tau, sigma, self.rho)
        return float(np.exp(logp))

    def in_sample_rank(self, shell) -> float:
        return self.preservation

    rank_trials = None            # it ranks on no trials

    def sure(self, flat: np.ndarray, level: float) -> np.ndarray:
        """Shell voxels whose own risk exceeds SURE_FACTOR (1 - P*): the band's preservation is
        at most 1 - risk of any shell voxel (rho <= its whitened distance, the product <= its own
        factor), so such a voxel joins the margin in the plain algorithm too."""
        return self.risk_v[np.asarray(flat, dtype=np.int64)] > SURE_FACTOR * (1.0 - level)

    def ready(self, level: float, n_valid: int) -> bool:
        return self.passes(self.preservation, level, n_valid)

    @property
    def stop_estimate(self) -> tuple[float, None]:
        """The stopping estimate and its trial count (none: it is computed, not sampled)."""
        return self.preservation, None

    def finish(self) -> None:
        """Nothing is deferred."""
