"""The shared part of a budget collapsed to one affine map per trial, where it is one.

Every shared source moves a point by G(p) theta_k. Rigid and scanner errors are affine in p by
construction, and so is a prismatic robot's kinematic sensitivity at a fixed tilt: then
G(p) theta_k = c_k + A_k p for every p, twelve numbers per trial, and the kernel's shared part
costs twelve multiply-adds per pair instead of about 3 m (m = 62 for the bone-attached preset).

`AffineShared.fit` fits G(p) = G0 + sum_a p_a G_a by least squares at probe points of the crop (its
corners and points inside it that the budget can evaluate) and keeps the fit only where it
reproduces G to rounding (TOL of G's largest entry). A voxel then takes the collapsed form only
where its own G agrees with the fit to that tolerance (`voxel_form`), so a voxel's arithmetic
depends on the voxel alone, never on the batch it is evaluated in (its failing trials are the
same in every call). The two forms are the same linear form of the budget up to rounding
(tests/engine/test_affine.py compares their displacements on every voxel of a crop): the same law, other
arithmetic.

In the crop's index units (p = o + M i, the kernel's frame) trial k's collapsed parameters are
B_k = M^-1 A_k M (three columns) and d_k = M^-1 (c_k + A_k o), and G'(i) = [i_0 I, i_1 I, i_2 I, I]:
the kernel's shared part G'(i) theta'_k = B_k i + d_k. The kernel receives theta'_k followed by
the original theta_k, and per voxel either [G'(i), 0] or [0, M^-1 G(p)] (it skips zero entries).
"""

from __future__ import annotations

import numpy as np

TOL = 1e-9               # relative: the fit reproduces G to rounding, far below any error that matters
MIN_SHARED = 13          # fewer shared parameters than the 12 of the collapsed form: nothing to gain
PROBES = 56              # interior probe points, besides the crop's corners


class AffineShared:
    """G(p) = G0 + sum_a p_a Ga on a crop (physical mm), and the collapsed streams."""

    def __init__(self, G0: np.ndarray, Ga: np.ndarray, scale: float, crop_grid):
        self.G0, self.Ga, self.scale = G0, Ga, scale           # (3, m), (3, 3, m): Ga[a] for p_a
        self.grid = crop_grid
        self.M = crop_grid.index_to_physical_matrix
        self.minv = np.linalg.inv(self.M)
        self.o = np.asarray(crop_grid.origin, dtype=float)
        self._theta: dict = {}

    @classmethod
    def fit(cls, model, crop_grid) -> AffineShared | None:
        """The affine fit of the budget's shared form over the crop, or None (too few shared
        parameters to gain from it, too few evaluable probes, or a form that is not affine)."""
        m = model.shared_dim
        if m < MIN_SHARED:
            return None
        n = np.asarray(crop_grid.size, dtype=float)
        corners = np.array([[a, b, c] for a in (0, n[0] - 1) for b in (0, n[1] - 1) for c in (0, n[2] - 1)])
        inside = np.random.default_rng(0).random((PROBES, 3)) * (n - 1)
        pts = crop_grid.index_to_physical(np.vstack([corners, inside]))
        pts = pts[np.asarray(model.evaluable(pts), dtype=bool)]
        if len(pts) < 16:
            return None
        G = model.shared_form(pts)                                         # (P, 3, m)
        X = np.hstack([np.ones((len(pts), 1)), pts])
        coef, *_ = np.linalg.lstsq(X, G.reshape(len(pts), 3 * m), rcond=None)
        scale = float(np.abs(G).max())
        if scale == 0 or np.abs(X @ coef - G.reshape(len(pts), -1)).max() > TOL * scale:
            return None
        coef = coef.reshape(4, 3, m)
        return cls(coef[0], coef[1:], scale, crop_grid)

    def at(self, points: np.ndarray) -> np.ndarray:
        """The fitted G (P, 3, m) at physical points."""
        return self.G0[None] + np.einsum("pa,aim->pim", points, self.Ga)

    def voxel_form(self, rows: np.ndarray, G: np.ndarray, Gi: np.ndarray) -> np.ndarray:
        """The kernel's shared sensitivity (P, 3, 12 + m) of crop voxels `rows` with their own G (mm)
        and Gi = M^-1 G: the collapsed [G'(i), 0] where G agrees with the fit, else [0, Gi]."""
        P, m = len(rows), G.shape[2]
        ok = np.abs(self.at(self.grid.index_to_physical(rows)) - G).reshape(P, -1).max(axis=1) <= TOL * self.scale
        out = np.zeros((P, 3, 12 + m))
        eye = np.eye(3)
        r = rows[ok].astype(float)
        for a in range(3):
            out[ok, :, 3 * a:3 * a + 3] = r[:, a, None, None] * eye[None]
        out[ok, :, 9:12] = eye[None]
        out[~ok, :, 12:] = Gi[~ok]
        return out

    def forget(self, stream) -> None:
        self._theta.pop((stream.name, stream.round, stream.n_trials, stream.key, stream.trial0), None)

    def theta(self, stream) -> np.ndarray:
        """(T, 12 + m): trial k's B_k columns and d_k in index units, then its theta_k."""
        key = (stream.name, stream.round, stream.n_trials, stream.key, stream.trial0)
        if key not in self._theta:
            th = np.asarray(stream.theta, dtype=float)
            c = th @ self.G0.T                                              # (T, 3)
            A = np.stack([th @ self.Ga[a].T for a in range(3)], axis=2)     # (T, 3, 3): A[:, :, a]
            B = self.minv[None] @ A @ self.M[None]
            d = (c + A @ self.o) @ self.minv.T
            self._theta[key] = np.ascontiguousarray(np.hstack([B[:, :, 0], B[:, :, 1], B[:, :, 2], d, th]))
        return self._theta[key]
