"""Point-based rigid registration and Fitzpatrick's error theory (H 5-9, D 3.2).

* `rigid_register`: least-squares rotation + translation between paired points (Arun / Umeyama
  SVD, reflections excluded so det R = +1); works on stacks of point sets for Monte Carlo.
* `predict_tre_rms` (H 9), `expected_fre_rms` (Fitzpatrick, West, Maurer 1998: 1 - 2/N in 3-D,
  not the (1 - 1/(2N)) printed as H 7), `tre_covariance` (the full first-order covariance) and
  `simulate_tre_rms` (Monte Carlo of the actual registration).
* `check_fiducials`: input validation with `InputError`s naming the file (point files are read by
  `margins.core.points`).

FLE is always the RMS length of the 3-D localisation error; isotropic FLE means a per-axis
standard deviation of FLE / sqrt(3).
"""

from __future__ import annotations

import math

import numpy as np

from .exceptions import InputError

COLLINEAR_RTOL = 1e-3


# --- registration ---------------------------------------------------------------------------

def rigid_register(moving: np.ndarray, fixed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising sum_i ||R m_i + t - f_i||^2, with det R = +1.

    moving, fixed: (..., N, 3) paired points; leading axes are a batch (one registration each).
    Returns R (..., 3, 3) and t (..., 3)."""
    moving = np.asarray(moving, dtype=float)
    fixed = np.asarray(fixed, dtype=float)
    if moving.shape != fixed.shape or moving.shape[-1] != 3:
        raise ValueError(f"paired point sets must have equal shapes (..., N, 3), got "
                         f"{moving.shape} and {fixed.shape}")
    cm = moving.mean(axis=-2, keepdims=True)
    cf = fixed.mean(axis=-2, keepdims=True)
    h = np.swapaxes(moving - cm, -1, -2) @ (fixed - cf)          # (..., 3, 3) cross-covariance
    u, _, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, -1, -2)
    d = np.sign(np.linalg.det(v @ np.swapaxes(u, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    v = v.copy()
    v[..., :, 2] *= d[..., None]                                   # flip the weakest axis if mirrored
    r = v @ np.swapaxes(u, -1, -2)
    t = cf[..., 0, :] - np.einsum("...ij,...j->...i", r, cm[..., 0, :])
    return r, t


def apply_rigid(r: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """R p + t for points (..., P, 3) and transforms R (..., 3, 3), t (..., 3)."""
    return np.einsum("...ij,...pj->...pi", r, points) + t[..., None, :]


def fre_rms(moving: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """Fiducial registration error (RMS over the points) of the best rigid fit, H 6."""
    r, t = rigid_register(moving, fixed)
    res = apply_rigid(r, t, np.asarray(moving, float)) - np.asarray(fixed, float)
    return np.sqrt((res ** 2).sum(-1).mean(-1))


# --- validation -----------------------------------------------------------------------------

def check_fiducials(points, source: str, rtol: float = COLLINEAR_RTOL) -> np.ndarray:
    """The fiducials as an (N, 3) float array, or InputError(source, ...) if they cannot define a
    rigid registration: not (N, 3), non-finite, fewer than 3, or (near-)collinear, i.e. the second
    singular value of the demeaned set is below `rtol` times the first."""
    try:
        arr = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise InputError(source, "fiducials must be a list of [x, y, z] points") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(source, f"fiducials must be N x 3 (x, y, z), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.where(~np.isfinite(arr).all(axis=1))[0][0]) + 1
        raise InputError(source, f"fiducial {bad} has a non-finite coordinate")
    if len(arr) < 3:
        raise InputError(source, f"a rigid registration needs at least 3 fiducials, got {len(arr)}")
    s = np.linalg.svd(arr - arr.mean(axis=0), compute_uv=False)
    if s[0] == 0 or s[1] <= rtol * s[0]:
        raise InputError(source, "the fiducials are collinear (or coincident): a rigid registration "
                                 "is undefined about their common line; use at least 3 fiducials "
                                 "that span a plane")
    return arr


# --- Fitzpatrick theory ---------------------------------------------------------------------

def principal_axes(fiducials: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (3,) and principal directions (3, 3) of the fiducials: the columns are the right
    singular vectors (V) of the demeaned configuration."""
    f = np.asarray(fiducials, dtype=float)
    c = f.mean(axis=0)
    _, _, vt = np.linalg.svd(f - c)
    return c, vt.T


def _axis_dist2(points: np.ndarray, centre: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Squared distance of each point from each principal axis (a line through `centre`): (P, 3)."""
    x = np.asarray(points, dtype=float) - centre
    along = x @ axes
    return (x ** 2).sum(axis=1, keepdims=True) - along ** 2


def predict_tre_rms(fiducials, fle_rms: float, targets) -> np.ndarray:
    """RMS TRE at each target (M,), H 9: sqrt(FLE^2/N (1 + 1/3 sum_k d_k^2 / f_k^2)).

    d_k: distance of the target from principal axis k of the fiducials (through their centroid);
    f_k: RMS distance of the fiducials from that axis. First order in FLE, isotropic FLE."""
    f = np.asarray(fiducials, dtype=float)
    targets = np.atleast_2d(np.asarray(targets, dtype=float))
    c, axes = principal_axes(f)
    f2 = _axis_dist2(f, c, axes).mean(axis=0)                      # f_k^2
    d2 = _axis_dist2(targets, c, axes)                              # d_k^2
    return np.sqrt(fle_rms ** 2 / len(f) * (1.0 + (d2 / f2).sum(axis=1) / 3.0))


def expected_fre_rms(n: int, fle_rms: float) -> float:
    """Expected RMS FRE of N fiducials: FLE sqrt(1 - 2/N) (3-D rigid, 6 parameters fitted)."""
    if n < 3:
        raise ValueError("expected FRE needs N >= 3 fiducials")
    return float(fle_rms * math.sqrt(1.0 - 2.0 / n))


def fle_from_fre_rms(fre: float, n: int) -> float:
    """Inverse of `expected_fre_rms`: FLE = FRE sqrt(N / (N - 2)) (Fitzpatrick's Eq. 8.25)."""
    if n < 3:
        raise ValueError("FLE from FRE needs N >= 3 points")
    return float(fre * math.sqrt(n / (n - 2.0)))


def _cross(v: np.ndarray) -> np.ndarray:
    """Skew matrices [v]x (..., 3, 3) with [v]x w = v x w."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1),
                     np.stack([-y, x, z], -1)], -2)


def tre_covariance(fiducials, fle_rms: float, targets, fle_covariance=None) -> np.ndarray:
    """First-order covariance (M, 3, 3) of the registration error at each target.

    Linearised registration of perturbed fiducials f_i + eps_i onto f_i: with x_i = f_i - c (c the
    centroid), R = I + [w]x and the error at r, e(r) = delta + w x (r - c), least squares gives
        delta = -mean(eps_i),   K w = sum_i [x_i]x^T eps_i,   K = sum_i (|x_i|^2 I - x_i x_i^T),
    so e(r) = -sum_i (I/N + [d]x W_i) eps_i with d = r - c and W_i = K^-1 [x_i]x^T. For per-fiducial
    covariances C_i:
        Cov = S0/N^2 + ([d]x P + P^T [d]x^T)/N + [d]x Q [d]x^T,
        S0 = sum C_i,  P = sum W_i C_i,  Q = sum W_i C_i W_i^T.
    Isotropic FLE (C_i = s^2 I, s^2 = FLE^2/3): P = 0, Q = s^2 K^-1, and since K's eigenvalues are
    N f_k^2, trace(Cov) = FLE^2/N (1 + 1/3 sum_k d_k^2/f_k^2), i.e. `predict_tre_rms`^2.

    fle_covariance: optional (N, 3, 3) or (3, 3) covariance(s) replacing the isotropic fle_rms."""
    f = np.asarray(fiducials, dtype=float)
    n = len(f)
    if fle_covariance is None:
        cov = np.broadcast_to(np.eye(3) * fle_rms ** 2 / 3.0, (n, 3, 3))
    else:
        cov = np.broadcast_to(np.asarray(fle_covariance, dtype=float), (n, 3, 3))
    x = f - f.mean(axis=0)
    k = (x ** 2).sum() * np.eye(3) - x.T @ x
    w = np.linalg.solve(k, np.swapaxes(_cross(x), -1, -2))         # W_i = K^-1 [x_i]x^T
    s0 = cov.sum(axis=0)
    p = np.einsum("nij,njk->ik", w, cov)
    q = np.einsum("nij,njk,nlk->il", w, cov, w)
    d = _cross(np.atleast_2d(np.asarray(targets, dtype=float)) - f.mean(axis=0))
    dp = d @ p
    return s0 / n ** 2 + (dp + np.swapaxes(dp, -1, -2)) / n + d @ q @ np.swapaxes(d, -1, -2)


def perturb(fiducials, fle_rms: float, n: int, rng: np.random.Generator,
            fle_covariance=None, axes=None) -> np.ndarray:
    """n localised copies (n, N, 3) of the fiducials: isotropic (std FLE/sqrt 3 per axis) or with
    per-fiducial covariances (N, 3, 3) / one shared (3, 3). The draws are along `axes` (columns,
    image space; the CT's direction matrix), the identity when None."""
    f = np.asarray(fiducials, dtype=float)
    z = rng.standard_normal((n, len(f), 3))
    if fle_covariance is None:
        e = z * (fle_rms / math.sqrt(3.0))
    else:
        cov = np.broadcast_to(np.asarray(fle_covariance, dtype=float), (len(f), 3, 3))
        e = np.einsum("nij,tnj->tni", psd_factor(cov), z)
    return f + (e if axes is None else e @ np.asarray(axes, dtype=float).T)


def psd_factor(cov: np.ndarray) -> np.ndarray:
    """L with L L^T = cov for a stack of symmetric PSD matrices: Cholesky, or the symmetric square
    root where Cholesky fails (singular covariances)."""
    cov = np.asarray(cov, dtype=float)
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        lam, vec = np.linalg.eigh(cov)
        return vec * np.sqrt(np.clip(lam, 0.0, None))[..., None, :]


def registration_errors(fiducials, fle_rms: float, n: int, rng: np.random.Generator,
                        fle_covariance=None, axes=None) -> tuple[np.ndarray, np.ndarray]:
    """n simulated mis-registrations (R (n,3,3), t (n,3)): the perturbed fiducials registered onto
    the true ones, so a point p is mapped to R p + t instead of p (FLE along `axes`, `perturb`)."""
    f = np.asarray(fiducials, dtype=float)
    moved = perturb(f, fle_rms, n, rng, fle_covariance, axes)
    return rigid_register(moved, np.broadcast_to(f, moved.shape))


def simulate_tre_rms(fiducials, fle_rms: float, targets, n: int, rng: np.random.Generator,
                     batch: int = 20000) -> np.ndarray:
    """Monte Carlo RMS TRE (M,) over n actual rigid registrations with isotropic FLE."""
    targets = np.atleast_2d(np.asarray(targets, dtype=float))
    acc = np.zeros(len(targets))
    done = 0
    while done < n:
        m = min(batch, n - done)
        r, t = registration_errors(fiducials, fle_rms, m, rng)
        err = apply_rigid(r, t, targets) - targets
        acc += (err ** 2).sum(axis=(0, 2))
        done += m
    return np.sqrt(acc / n)
