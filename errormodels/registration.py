"""Point-based registration error (D 3.2, H 5-9): fiducials + FLE -> a shared mis-registration.

Budget block (positions in mm, CT physical frame):

    - type: registration
      fiducials: fiducials.csv          # CSV (x, y, z[, name]) relative to the budget's folder,
                                        # or inline: [[x, y, z], ...] (at least 3, not collinear)
      fle_rms_mm: 0.25                  # isotropic RMS FLE (per-axis std = FLE / sqrt 3), or
      # fle_sigma_mm: [0.1, 0.1, 0.2]   #   per-axis std (along the CT's axes, as the covariances), or
      # fle_covariance: [[[..3x3..]], ...]   #   one 3x3 covariance (mm^2) per fiducial
      method: simulate                  # or tre_gaussian

method `simulate` (default): each trial perturbs the fiducials by FLE, registers the perturbed set
onto the true one (SVD, det R = +1) and moves every point by that error transform,
e_k(p) = (R_k - I) p + t_k: one shared draw per trial. It is affine in p, so it is exactly the
base-class form G(p) theta_k with (see `affine_sensitivity`)

    G(p) = [p~1 I, p~2 I, p~3 I, I]  (3 x 12),  p~ = p - c,
    theta_k = [vec(R_k - I) (columns), t_k + (R_k - I) c],

c the fiducial centroid (centring only keeps the numbers small; G theta = (R_k - I) p + t_k).

method `tre_gaussian`: the seed's shortcut: a fresh Gaussian per point with the first-order TRE
covariance at that point (`margins.core.pointreg.tre_covariance`). Right per point, but it ignores
that one registration moves all points together.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import field_validator, model_validator

from margins.core.exceptions import InputError
from margins.core.pointreg import check_fiducials, psd_factor, registration_errors, tre_covariance
from margins.core.points import read_points

from .base import ErrorSource, PointTerm, SourceConfig, register

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


# --- helpers shared with the distortion source -----------------------------------------------

def check_matrix(value, key: str, *, symmetric: bool = False, nonneg: bool = False,
                 positive_definite: bool = False) -> np.ndarray:
    """A validated 3x3 matrix; ValueError naming `key` otherwise."""
    m = np.asarray(value, dtype=float)
    if m.shape != (3, 3):
        raise ValueError(f"{key} must be a 3x3 matrix (3 rows of 3 numbers), got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{key} must be finite")
    if nonneg and np.any(m < 0):
        raise ValueError(f"{key} must be >= 0 (standard deviations)")
    if symmetric and not np.allclose(m, m.T, rtol=1e-6, atol=1e-9):
        raise ValueError(f"{key} must be symmetric")
    if positive_definite and np.linalg.eigvalsh((m + m.T) / 2).min() <= 0:
        raise ValueError(f"{key} must be positive definite")
    return m


def resolve_points(value, base_dir: Path) -> tuple[np.ndarray, str | None]:
    """Points given inline, or a point file (CSV, 3D Slicer .mrk.json or .fcsv) relative to the budget's
    folder: (array, its path or None)."""
    if isinstance(value, str):
        path = Path(base_dir) / value
        return read_points(path)[1], str(path)
    return np.asarray(value, dtype=float), None


def source_fiducials(value, context) -> tuple[np.ndarray, str | None, bool]:
    """(points, their file or None, whether they are the case's) for a source's `fiducials:`:
    its own (inline or a point file), else the case's placement.fiducials. Both at once is
    refused: a preset holds no patient coordinates, and two fiducial sets for one system are a
    mistake, not a choice."""
    case = getattr(context, "fiducials", None)
    if value is not None and case is not None:
        raise ValueError(f"fiducials are given twice: here and in the case's placement.fiducials "
                         f"({context.fiducials_from}); keep the case's")
    if value is None:
        if case is None:
            raise ValueError("no fiducials: give them in the case file's placement.fiducials (or here)")
        return np.asarray(case, dtype=float), context.fiducials_from, True
    pts, path = resolve_points(value, context.base_dir)
    return pts, path, False


def affine_sensitivity(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """G(p) = [p~1 I, p~2 I, p~3 I, I] (P, 3, 12) with p~ = p - centre: G theta = M p~ + u for
    theta = [vec(M) by columns, u]."""
    pt = np.asarray(points, dtype=float) - centre
    g = np.zeros((len(pt), 3, 12))
    eye = np.eye(3)
    for j in range(3):
        g[:, :, 3 * j:3 * j + 3] = pt[:, j, None, None] * eye
    g[:, :, 9:] = eye
    return g


def affine_theta(m: np.ndarray, u: np.ndarray) -> np.ndarray:
    """theta (T, 12) of the affine displacements e(p) = M p~ + u, M (T, 3, 3), u (T, 3)."""
    return np.concatenate([np.swapaxes(m, -1, -2).reshape(len(m), 9), u], axis=1)


# --- config ------------------------------------------------------------------------------------

class RegistrationConfig(SourceConfig):
    type: Literal["registration"]
    fiducials: str | list[Vec3] | None = None     # None: the case's placement.fiducials
    fle_rms_mm: float | None = None
    fle_sigma_mm: float | Vec3 | None = None
    fle_covariance: list[Mat3] | None = None
    method: Literal["simulate", "tre_gaussian"] = "simulate"

    @field_validator("fiducials")
    @classmethod
    def _fiducials(cls, v):
        if v is None:
            return v
        if isinstance(v, str):
            if not v.strip():
                raise ValueError("fiducials: give a CSV path or a list of [x, y, z]")
            return v
        try:
            check_fiducials(v, "fiducials")
        except InputError as exc:
            raise ValueError(exc.text) from None
        return v

    @field_validator("fle_rms_mm")
    @classmethod
    def _fle(cls, v):
        if v is not None and (not np.isfinite(v) or v < 0):
            raise ValueError("fle_rms_mm must be finite and >= 0")
        return v

    @field_validator("fle_sigma_mm")
    @classmethod
    def _sigma(cls, v):
        if v is not None:
            a = np.asarray(v, dtype=float)
            if not np.all(np.isfinite(a)) or np.any(a < 0):
                raise ValueError("fle_sigma_mm must be finite and >= 0")
        return v

    @field_validator("fle_covariance")
    @classmethod
    def _cov(cls, v):
        if v is not None:
            for i, c in enumerate(v):
                m = check_matrix(c, f"fle_covariance[{i}]", symmetric=True)
                if np.linalg.eigvalsh(m).min() < -1e-12 * max(1.0, np.abs(m).max()):
                    raise ValueError(f"fle_covariance[{i}] must be positive semidefinite")
        return v

    @model_validator(mode="after")
    def _one_fle(self):
        given = [k for k in ("fle_rms_mm", "fle_sigma_mm", "fle_covariance") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of fle_rms_mm, fle_sigma_mm, fle_covariance"
                             + (f" (got {', '.join(given)})" if given else ""))
        if self.fle_covariance is not None and isinstance(self.fiducials, list) \
                and len(self.fle_covariance) != len(self.fiducials):
            raise ValueError(f"fle_covariance has {len(self.fle_covariance)} matrices, "
                             f"fiducials has {len(self.fiducials)} points: give one per fiducial")
        return self


# --- source ------------------------------------------------------------------------------------

@register
class Registration(ErrorSource):
    """Rigid mis-registration from fiducial localisation error (shared, or per point for
    `tre_gaussian`)."""

    type_name = "registration"
    Config = RegistrationConfig

    def __init__(self, config: RegistrationConfig, context):
        super().__init__(config, context)
        pts, csv_path, from_case = source_fiducials(config.fiducials, context)
        if csv_path is not None:
            pts = check_fiducials(pts, csv_path)
            if not from_case:
                self.input_files.append(Path(csv_path))
        self.fiducials = pts
        self.centre = pts.mean(axis=0)
        n = len(pts)
        self.fle_rms = config.fle_rms_mm
        if config.fle_covariance is not None:
            if len(config.fle_covariance) != n:
                raise InputError(csv_path or "fiducials", f"has {n} fiducials but fle_covariance has "
                                 f"{len(config.fle_covariance)} matrices: give one per fiducial")
            self.fle_cov = np.asarray(config.fle_covariance, dtype=float)
        elif config.fle_sigma_mm is not None:
            s = np.broadcast_to(np.asarray(config.fle_sigma_mm, dtype=float), (3,))
            self.fle_cov = np.broadcast_to(np.diag(s ** 2), (n, 3, 3)).copy()
        else:
            self.fle_cov = None                                    # isotropic fle_rms_mm
        simulate = config.method == "simulate"
        self.shared_dim = 12 if simulate else 0
        self.has_point_terms = not simulate

    @property
    def fle_rms_mm(self) -> float:
        """RMS length of the FLE (averaged over fiducials for non-isotropic FLE)."""
        if self.fle_cov is None:
            return float(self.fle_rms)
        return float(np.sqrt(np.trace(self.fle_cov, axis1=1, axis2=2).mean()))

    # --- shared (simulate) ---
    def draw_transforms(self, rng: np.random.Generator, n_trials: int) -> tuple[np.ndarray, np.ndarray]:
        """n_trials mis-registrations (R (T,3,3), t (T,3)): a point p goes to R p + t."""
        return registration_errors(self.fiducials, self.fle_rms, n_trials, rng, self.fle_cov, self.ct_axes)

    def draw_shared(self, rng, n_trials):
        if not self.shared_dim:
            return np.zeros((n_trials, 0))
        r, t = self.draw_transforms(rng, n_trials)
        m = r - np.eye(3)
        return affine_theta(m, t + m @ self.centre)

    def shared_sensitivity(self, points):
        if not self.shared_dim:
            return np.zeros((len(points), 3, 0))
        return affine_sensitivity(points, self.centre)

    # --- per point (tre_gaussian) ---
    def covariance(self, points) -> np.ndarray:
        """First-order TRE covariance (P, 3, 3) at the points."""
        cov, d = self.fle_cov, self.ct_axes
        if cov is not None and d is not None:
            cov = d @ cov @ d.T                     # given along the CT's axes
        return tre_covariance(self.fiducials, self.fle_rms, points, fle_covariance=cov)

    def point_terms(self, points):
        if not self.has_point_terms:
            return []
        return [PointTerm("normal", psd_factor(self.covariance(points)))]

    def describe(self):
        return (f"registration: {len(self.fiducials)} fiducials, FLE {self.fle_rms_mm:.3g} mm RMS, "
                f"{self.config.method}")
