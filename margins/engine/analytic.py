"""The analytic engine: risk and preservation by first-order error propagation.

Each source's linear form e = G(p) theta + sum_c L_c(p) xi_c gives, per voxel v, the mean
mu = G E[theta], the shared covariance G Cov(theta) G^T (theta's moments are taken from the rank
stream's draws, so non-Gaussian shared sources enter by their first two moments) and the per-point
covariance sum_c Var(xi_c) L_c L_c^T (normal 1, uniform 1/3, sign 1, unit-vector component 1/3).
The error is then treated as Gaussian with those moments. Along the unit SDF gradient n_v:

    d_v = sdf(v) - E[r + b] - n.mu      the mean clearance (burr radius r, boundary shift b)
    tau_v = sqrt(n^T Sigma_s n + Var b)   the shared part's spread along n
    sigma_v = sqrt(n^T Sigma_p n)        the per-point part's spread along n

Preservation of the drillable band (every voxel of the band outside S u M, as the certification
counts it; docs/method.md):

    P = max over 0 <= rho <= rho_max of  F_chi2,3(rho^2) x prod_v Phi((d_v - rho tau_v) / sigma_v)

* F_chi2,3(rho^2) is the probability that the shared error lies within rho of its mean in its
  own metric (Siebold et al.'s whitened-distance bound). With rho_max = min over the shell of the
  whitened distance from the voxel's mean displaced position to the structure's cells (boxes, as
  the hit test counts them; exact, `box_distance2`), a shared error inside that ellipsoid moves no
  shell voxel into the structure (exact for a sphere under a shared isotropic Gaussian, a lower
  bound for other shapes).
* Inside it, the shared error moves voxel v at most rho tau_v towards the structure, so each
  per-point draw fails with at most Phi(-(d_v - rho tau_v) / sigma_v) (the half-space probability,
  exact for a flat structure), independently of the other voxels: the product is the union of
  the band's per-point failures *with the shared shift they all share* - many voxels at a few
  sigma of per-point error fail together as soon as the shared part has used up part of their
  clearance, which the product at the mean shift (rho = 0) misses on fine grids.

The bound holds for every rho; the engine takes the best (the log of both factors is concave in
rho, so a ternary search finds it). Without shared terms rho = 0 and P is the plain product; without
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

from errormodels.base import NORMAL, SIGN, SPHERE, UNIFORM

from .montecarlo import BandScorer

FAMILY_VARIANCE = {NORMAL: 1.0, UNIFORM: 1.0 / 3.0, SIGN: 1.0, SPHERE: 1.0 / 3.0}
CHUNK = 200_000          # voxels per linear-form evaluation
Z_NEGLIGIBLE = 9.0       # log Phi(9) = -1.1e-19: voxels this many sigma clear add nothing
RHO_CAP = 40.0           # F_chi2,3(40^2) = 1 in float64: no wider shared ellipsoid is needed


def boundary_cells(S: np.ndarray) -> np.ndarray:
    """Crop indices (K, 3) of the structure's cells that the nearest point of the structure can
    lie in, seen from outside: cells with a face on a non-structure cell or on the crop's edge."""
    return np.argwhere(S & ~ndimage.binary_erosion(S, border_value=0))


def box_distance2(c: np.ndarray, A: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """min over y in the unit cell around each candidate centre (K, k, 3) of (y - c)^T A (y - c),
    with c (K, 3) and A (K, 3, 3) positive definite, all in index units: the squared whitened
    distance to each cell, exactly. The minimiser of a convex quadratic over a box is the
    unconstrained minimiser of the quadratic restricted to one face pattern (each coordinate free,
    at its lower or at its upper bound: 27 patterns, interior to vertices) that lies in the box;
    every such feasible point is a point of the box, so the least of their values is the minimum."""
    out = np.empty(centres.shape[:2])
    _box_distance2_nb(np.ascontiguousarray(c, dtype=np.float64), np.ascontiguousarray(A, dtype=np.float64),
                      np.ascontiguousarray(centres, dtype=np.float64), out)
    return out


@nb.njit(cache=True, inline="always")
def _solve_free(A, r, free, nf):
    """Set r[free] to the minimiser of r^T A r with the other coordinates of r fixed
    (A_FF r_F = -A_FB r_B, Cramer's rule for 1-3 unknowns)."""
    b0 = b1 = b2 = 0.0
    for q in range(nf):
        i = free[q]
        acc = 0.0
        for j in range(3):
            fixed = True
            for t in range(nf):
                if free[t] == j:
                    fixed = False
            if fixed:
                acc -= A[i, j] * r[j]
        if q == 0:
            b0 = acc
        elif q == 1:
            b1 = acc
        else:
            b2 = acc
    if nf == 1:
        r[free[0]] = b0 / A[free[0], free[0]]
    elif nf == 2:
        i, j = free[0], free[1]
        det = A[i, i] * A[j, j] - A[i, j] * A[j, i]
        r[i] = (b0 * A[j, j] - A[i, j] * b1) / det
        r[j] = (A[i, i] * b1 - A[j, i] * b0) / det
    else:
        a00, a01, a02 = A[0, 0], A[0, 1], A[0, 2]
        a10, a11, a12 = A[1, 0], A[1, 1], A[1, 2]
        a20, a21, a22 = A[2, 0], A[2, 1], A[2, 2]
        det = a00 * (a11 * a22 - a12 * a21) - a01 * (a10 * a22 - a12 * a20) + a02 * (a10 * a21 - a11 * a20)
        r[0] = (b0 * (a11 * a22 - a12 * a21) - a01 * (b1 * a22 - a12 * b2) + a02 * (b1 * a21 - a11 * b2)) / det
        r[1] = (a00 * (b1 * a22 - a12 * b2) - b0 * (a10 * a22 - a12 * a20) + a02 * (a10 * b2 - b1 * a20)) / det
        r[2] = (a00 * (a11 * b2 - b1 * a21) - a01 * (a10 * b2 - b1 * a20) + b0 * (a10 * a21 - a11 * a20)) / det


@nb.njit(cache=True)
def _cell_d2(c, A, x, y, z, r, lo, hi, free):
    """min of (p - c)^T A (p - c) over the unit cell around (x, y, z) (module: `box_distance2`)."""
    lo[0], lo[1], lo[2] = x - 0.5 - c[0], y - 0.5 - c[1], z - 0.5 - c[2]
    hi[0], hi[1], hi[2] = lo[0] + 1.0, lo[1] + 1.0, lo[2] + 1.0
    best = np.inf
    for p in range(27):
        nf = 0
        code = p
        for i in range(3):
            side = code % 3
            code //= 3
            if side == 0:
                free[nf] = i
                nf += 1
                r[i] = 0.0
            elif side == 1:
                r[i] = lo[i]
            else:
                r[i] = hi[i]
        if nf > 0:
            _solve_free(A, r, free, nf)
            inside = True
            for q in range(nf):
                i = free[q]
                if r[i] < lo[i] - 1e-12 or r[i] > hi[i] + 1e-12:
                    inside = False
            if not inside:
                continue
        val = 0.0
        for i in range(3):
            for t in range(3):
                val += r[i] * A[i, t] * r[t]
        if val < best:
            best = val
    return best


@nb.njit(cache=True, parallel=True)
def _box_distance2_nb(c, A, centres, out):
    K, m = centres.shape[0], centres.shape[1]
    for k in nb.prange(K):
        r, lo, hi = np.empty(3), np.empty(3), np.empty(3)
        free = np.empty(3, dtype=np.int64)
        for j in range(m):
            out[k, j] = _cell_d2(c[k], A[k], centres[k, j, 0], centres[k, j, 1], centres[k, j, 2], r, lo, hi, free)


@nb.njit(cache=True, parallel=True)
def _whitened_scan_nb(c, A, spread, start2, boundary, out):
    """out[k] = min over boundary cells of the squared A-distance from c[k] (index units), given
    start2[k] >= that minimum (the distance to one boundary cell). Every cell that meets the
    ellipsoid (p - c)^T A (p - c) <= start2 has its centre within sqrt(start2) spread_i + 1/2 of c
    along axis i (spread_i = sqrt((A^-1)_ii): the ellipsoid's bounding box), so the scan of that box
    is exhaustive. A cell whose centre is farther than the best so far plus the cell's own A-radius
    (triangle inequality) is skipped without solving."""
    K = c.shape[0]
    nx, ny, nz = boundary.shape
    for k in nb.prange(K):
        Ak = A[k]
        r, lo, hi = np.empty(3), np.empty(3), np.empty(3)
        free = np.empty(3, dtype=np.int64)
        rad = 0.0                                   # the cell's A-radius: its largest corner offset
        for code in range(8):
            d0, d1, d2 = 0.5 - (code & 1), 0.5 - ((code >> 1) & 1), 0.5 - ((code >> 2) & 1)
            q = (d0 * (Ak[0, 0] * d0 + Ak[0, 1] * d1 + Ak[0, 2] * d2) + d1 * (Ak[1, 0] * d0 + Ak[1, 1] * d1 + Ak[1, 2] * d2)
                 + d2 * (Ak[2, 0] * d0 + Ak[2, 1] * d1 + Ak[2, 2] * d2))
            rad = max(rad, math.sqrt(max(q, 0.0)))
        best = start2[k]
        reach = math.sqrt(best)
        lo0 = max(0, int(math.ceil(c[k, 0] - reach * spread[k, 0] - 0.5)))
        hi0 = min(nx - 1, int(math.floor(c[k, 0] + reach * spread[k, 0] + 0.5)))
        lo1 = max(0, int(math.ceil(c[k, 1] - reach * spread[k, 1] - 0.5)))
        hi1 = min(ny - 1, int(math.floor(c[k, 1] + reach * spread[k, 1] + 0.5)))
        lo2 = max(0, int(math.ceil(c[k, 2] - reach * spread[k, 2] - 0.5)))
        hi2 = min(nz - 1, int(math.floor(c[k, 2] + reach * spread[k, 2] + 0.5)))
        for x in range(lo0, hi0 + 1):
            for y in range(lo1, hi1 + 1):
                for z in range(lo2, hi2 + 1):
                    if not boundary[x, y, z]:
                        continue
                    e0, e1, e2 = x - c[k, 0], y - c[k, 1], z - c[k, 2]
                    cd = (e0 * (Ak[0, 0] * e0 + Ak[0, 1] * e1 + Ak[0, 2] * e2) + e1 * (Ak[1, 0] * e0 + Ak[1, 1] * e1 + Ak[1, 2] * e2)
                          + e2 * (Ak[2, 0] * e0 + Ak[2, 1] * e1 + Ak[2, 2] * e2))
                    gap = math.sqrt(max(cd, 0.0)) - rad
                    if gap > 0.0 and gap * gap >= best:
                        continue
                    v = _cell_d2(c[k], Ak, x, y, z, r, lo, hi, free)
                    if v < best:
                        best = v
        out[k] = best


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


@nb.njit(cache=True, parallel=True)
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
        self.shift_mean = float(stream.thresh.mean())      # burr + mean boundary shift
        self.shift_var = float(stream.thresh.var())
        self.var = np.array([FAMILY_VARIANCE[int(f)] for f in model.fam])
        self.has_shared = theta.shape[1] > 0 or self.shift_var > 0
        self.grid = tm.crop.grid
        self.sdf = sdf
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
        self._value = None
        self.rho = None                                   # the last best rho (Newton's start)
        self._add(np.flatnonzero((band & ~occupied).ravel()))

    # --- per-voxel moments ------------------------------------------------------------------------
    def _moments(self, rows: np.ndarray):
        """(d, tau, sigma, mean displaced position, shared covariance) of voxel rows (K, 3)."""
        pts = self.grid.index_to_physical(rows)
        G, L = self.tm.model.linear_form(pts)
        mu = G @ self.theta_mean if G.shape[2] else np.zeros((len(rows), 3))
        cov_s = (G @ self.theta_cov) @ np.swapaxes(G, 1, 2) if G.shape[2] else np.zeros((len(rows), 3, 3))
        cov_p = (L * self.var) @ np.swapaxes(L, 1, 2) if L.shape[2] else np.zeros((len(rows), 3, 3))
        n = gradient_at(self.sdf, rows, self.grid.spacing) @ self.grid.direction_matrix.T
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        d = self.sdf[tuple(rows.T)] - self.shift_mean - np.einsum("pi,pi->p", n, mu)
        tau = np.sqrt(np.maximum(np.einsum("pi,pij,pj->p", n, cov_s, n) + self.shift_var, 0.0))
        sigma = np.sqrt(np.maximum(np.einsum("pi,pij,pj->p", n, cov_p, n), 0.0))
        cov = cov_s + self.shift_var * np.einsum("pi,pj->pij", n, n)
        return d, tau, sigma, pts + mu, cov

    def _add(self, flat: np.ndarray) -> None:
        """Moments of band voxels not seen yet (chunked: the band of a large surface is millions)."""
        flat = np.asarray(flat, dtype=np.int64)
        flat = flat[self.slot[flat] < 0]
        if len(flat) == 0:
            return
        parts = []
        for a in range(0, len(flat), CHUNK):
            rows = np.stack(np.unravel_index(flat[a:a + CHUNK], self.sdf.shape), axis=1)
            parts.append(self._moments(rows)[:3])
        d, tau, sigma = (np.concatenate([p[i] for p in parts]) for i in range(3))
        self.slot[flat] = len(self.d) + np.arange(len(flat))
        self.d, self.tau, self.sigma = (np.concatenate([self.d, d]), np.concatenate([self.tau, tau]),
                                        np.concatenate([self.sigma, sigma]))
        self.alive = np.concatenate([self.alive, np.ones(len(flat), dtype=bool)])

    def _whitened_distance(self, rows: np.ndarray, centres: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """min over the structure's cells of the whitened distance sqrt((y - c)^T cov^-1 (y - c))
        from each mean displaced position c (physical) to the cell (a box; the hit test's
        structure), exactly. In index units the metric is A = M^T cov^-1 M (M = direction x
        spacing). The distance to the boundary cell with the nearest centre bounds the minimum;
        the boundary cells in the bounding box of that ellipsoid are then searched exhaustively
        (`_whitened_scan_nb`)."""
        Minv = np.linalg.inv(self.grid.index_to_physical_matrix)
        cidx = np.ascontiguousarray(self.grid.physical_to_index(centres))
        cov_i = Minv[None] @ cov @ Minv.T[None]                           # covariance in index units
        w, v = np.linalg.eigh(cov_i)
        w = np.maximum(w, 1e-12 * np.maximum(w[:, -1:], 1e-30))
        A = np.ascontiguousarray((v / w[:, None, :]) @ np.swapaxes(v, 1, 2))
        spread = np.ascontiguousarray(np.sqrt(np.einsum("kij,kj,kij->ki", v, w, v)))   # sqrt((A^-1)_ii)
        _, idx = self.tree.query(cidx, k=1, workers=-1)
        start = box_distance2(cidx, A, self.cells_idx[idx][:, None, :].astype(float))[:, 0] * (1.0 + 1e-12)
        out = np.empty(len(cidx))
        _whitened_scan_nb(cidx, A, spread, start, self.boundary, out)
        return np.sqrt(np.maximum(out, 0.0))

    # --- the scorer interface ---------------------------------------------------------------------
    def enter(self, rows: np.ndarray, flat: np.ndarray) -> None:
        if len(rows) == 0:
            return
        flat = np.asarray(flat, dtype=np.int64)
        self._add(flat)
        d, tau, sigma, centres, cov = self._moments(rows)
        dw = self._whitened_distance(rows, centres, cov) if self.has_shared else np.full(len(rows), np.inf)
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

    def ready(self, level: float, n_valid: int) -> bool:
        return self.passes(self.preservation, level, n_valid)

    @property
    def stop_estimate(self) -> tuple[float, None]:
        """The stopping estimate and its trial count (none: it is computed, not sampled)."""
        return self.preservation, None

    def finish(self) -> None:
        """Nothing is deferred."""
