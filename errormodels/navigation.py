"""The `navigation_chain` source: the tool tip of an optically tracked system as a chain of noisy
homogeneous transforms (H 1, 2, 22; H 4.4 for the principal axes).

Budget block (mm, deg; image space = the CT's physical frame):

    - type: navigation_chain
      moving: camera_to_tool              # the transform that follows the tool (default: the
                                          # second to last)
      transforms:                         # frame 0 = image; T_i maps frame i into frame i-1
        - name: image_to_patient          # registration
          rotation_deg: [0, 0, 0]         # nominal rotation vector (deg)
          translation_mm: [0, 0, 0]       # nominal translation (mm)
          rotation_std_deg: 0.05          # per-axis std of the rotation noise (scalar or 3)
          translation_std_mm: 0.15        # per-axis std of the translation noise (scalar or 3)
          coupling: shared                # one draw per trial (registration) | per_point
        - name: patient_to_reference ...
        - name: reference_to_camera
          inverse: true                   # rotation/translation/noise describe the camera's
                                          # measurement of the reference (camera <- reference);
                                          # the chain uses its inverse
          ...
        - name: camera_to_tool ...        # measured per point (tracking jitter)
        - name: tool_to_tip ...           # pivot calibration (shared)

Convention. The chain maps the tool tip into image space: T = T_1 T_2 ... T_n, the tip is the
origin of frame n, tip_image = T [0 0 0 1]^T. The nominal chain places the tip at the target p: the
translation of the `moving` transform T_k (the tool's pose) is solved per point,
t_k(p) = A^T (p - a) - R_k y_k with (A, a) = T_1..T_(k-1) and y_k = T_(k+1)..T_n 0, so that
T(p) 0 = p (its configured translation is ignored); all rotations are fixed. Noise:
T~_i = T_i Exp(w_i, d_i), a small rotation w_i (about frame i's origin, in frame i's axes) and
translation d_i, both Gaussian with the configured per-axis std; for `inverse: true`
T~_i = (M_i Exp(w_i, d_i))^-1 with M_i the configured (measured) transform, i.e. the noise lives in
the frame of the measured body. e(p) = T~ 0 - p.

Base form (first order in the noise): with y_i = P_i^-1 p the tip in frame i (P_i = T_1..T_i) and
R_Pi the rotation of P_i, a transform contributes R_Pi (w_i x y_i + d_i); an inverse one
-R_P(i-1) (w_i x z_i + d_i), z_i = T_i y_i the tip in frame i-1 (see `_sensitivity`).
Shared transforms give G columns (theta = std * N(0, 1)), per-point ones a 'normal' PointTerm
L = sensitivity * std. `exact_displacement` composes the exact noisy matrices.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator, model_validator

from .base import ErrorSource, PointTerm, SourceConfig, register
from .rotations import rotvec_to_matrix, skew

Vec3 = tuple[float, float, float]
ScalarOrVec3 = float | Vec3
DEG = np.pi / 180.0


def _vec3(v) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, dtype=float), (3,)).copy()


class TransformConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    rotation_deg: Vec3 = (0.0, 0.0, 0.0)
    translation_mm: Vec3 = (0.0, 0.0, 0.0)
    rotation_std_deg: ScalarOrVec3 = 0.0
    translation_std_mm: ScalarOrVec3 = 0.0
    coupling: Literal["shared", "per_point"] = "shared"
    inverse: bool = False

    @field_validator("rotation_std_deg", "translation_std_mm")
    @classmethod
    def _nn(cls, v, info):
        a = _vec3(v)
        if not np.all(np.isfinite(a)) or np.any(a < 0):
            raise ValueError(f"{info.field_name} must be finite and >= 0")
        return v


class NavigationConfig(SourceConfig):
    type: Literal["navigation_chain"]
    transforms: list[TransformConfig]
    moving: str | None = None

    @model_validator(mode="after")
    def _check(self):
        if len(self.transforms) < 2:
            raise ValueError("transforms: at least two (the tool pose and the tip offset) are needed")
        names = [t.name for t in self.transforms]
        if len(set(names)) != len(names):
            raise ValueError("transform names must be unique")
        if self.moving is not None and self.moving not in names:
            raise ValueError(f"moving: no transform named {self.moving!r} (have {names})")
        k = names.index(self.moving) if self.moving is not None else len(names) - 2
        if self.transforms[k].inverse:
            raise ValueError("the moving transform cannot be `inverse: true`")
        return self


def principal_axes(displacements: np.ndarray, return_axes: bool = False):
    """Principal standard deviations (descending, (3,)) of displacement samples (N, 3) and the share
    of the variance carried by the first two components (H 4.4). With `return_axes`, also the unit
    principal directions as columns (3, 3)."""
    d = np.asarray(displacements, dtype=float)
    if d.ndim != 2 or d.shape[1] != 3 or len(d) < 2:
        raise ValueError("displacements must have shape (N, 3) with N >= 2")
    cov = np.cov(d, rowvar=False)
    w, v = np.linalg.eigh(cov)
    order = np.argsort(w)[::-1]
    w, v = np.clip(w[order], 0.0, None), v[:, order]
    total = w.sum()
    share = float((w[0] + w[1]) / total) if total > 0 else 1.0
    std = np.sqrt(w)
    return (std, share, v) if return_axes else (std, share)


@register
class NavigationChain(ErrorSource):
    type_name = "navigation_chain"
    costly_form = True
    Config = NavigationConfig

    def __init__(self, config: NavigationConfig, context):
        super().__init__(config, context)
        tr = config.transforms
        self.n = len(tr)
        names = [t.name for t in tr]
        self.k = names.index(config.moving) if config.moving is not None else self.n - 2
        self.inverse = np.array([t.inverse for t in tr])
        # configured (measured) matrices M_i; chain matrices T_i = M_i or M_i^-1
        self.M_R = np.stack([rotvec_to_matrix(np.asarray(t.rotation_deg, float) * DEG) for t in tr])
        self.M_t = np.stack([np.asarray(t.translation_mm, float) for t in tr])
        self.std = np.stack([np.concatenate([_vec3(t.rotation_std_deg) * DEG, _vec3(t.translation_std_mm)])
                             for t in tr])  # (n, 6): [w, d]
        self.shared = np.array([t.coupling == "shared" for t in tr])
        # noise components present
        self.shared_cols = [(i, c) for i in range(self.n) for c in range(6) if self.shared[i] and self.std[i, c] > 0]
        self.point_cols = [(i, c) for i in range(self.n) for c in range(6) if not self.shared[i] and self.std[i, c] > 0]
        self.shared_dim = len(self.shared_cols)
        self.has_point_terms = bool(self.point_cols)

    # --- nominal chain ------------------------------------------------------------------------
    def _chain_matrices(self):
        """Rotations (n, 3, 3) and translations (n, 3) of T_i (the moving translation set to 0)."""
        R = self.M_R.copy()
        t = self.M_t.copy()
        for i in np.flatnonzero(self.inverse):
            R[i] = self.M_R[i].T
            t[i] = -self.M_R[i].T @ self.M_t[i]
        t[self.k] = 0.0
        return R, t

    def nominal(self, points: np.ndarray):
        """Per-point chain: rotations (n,3,3), translations (P,n,3) with t_k(p) solved so the tip
        lands on p; also the cumulative rotations RP (n,3,3) of P_i = T_1..T_i."""
        points = np.atleast_2d(np.asarray(points, dtype=float))
        R, t = self._chain_matrices()
        P = len(points)
        # tip in frame k: y_k = T_{k+1}..T_n 0  (fixed)
        y = np.zeros(3)
        for i in range(self.n - 1, self.k, -1):
            y = R[i] @ y + t[i]
        # P_{k-1} = T_1..T_{k-1}: rotation A, translation a
        A, a = np.eye(3), np.zeros(3)
        for i in range(self.k):
            a = a + A @ t[i]
            A = A @ R[i]
        # p = A (R_k y + t_k) + a  ->  t_k = A^T (p - a) - R_k y
        tt = np.broadcast_to(t, (P, self.n, 3)).copy()
        tt[:, self.k] = (points - a) @ A - R[self.k] @ y
        RP = np.zeros((self.n, 3, 3))
        acc = np.eye(3)
        for i in range(self.n):
            acc = acc @ R[i]
            RP[i] = acc
        return R, tt, RP

    def _sensitivity(self, points: np.ndarray) -> np.ndarray:
        """d e / d [w_i, d_i] for every transform: (P, 3, n, 6)."""
        points = np.atleast_2d(np.asarray(points, dtype=float))
        R, tt, RP = self.nominal(points)
        P = len(points)
        # tip in frame i: y_i = T_{i+1}..T_n 0, per point
        ys = np.zeros((P, self.n, 3))
        y = np.zeros((P, 3))
        for i in range(self.n - 1, -1, -1):
            ys[:, i] = y
            y = y @ R[i].T + tt[:, i]
        out = np.zeros((P, 3, self.n, 6))
        for i in range(self.n):
            if not self.inverse[i]:
                # T_i Exp(w, d) y_i - T_i y_i ~ R_i (w x y_i + d), mapped by P_{i-1}: R_Pi (...)
                out[:, :, i, :3] = -RP[i] @ skew(ys[:, i])
                out[:, :, i, 3:] = RP[i]
            else:
                # (M Exp)^-1 = Exp^-1 M^-1 ~ (I - [w]x, -d) T_i: acting on z = T_i y_i (frame i-1)
                z = ys[:, i] @ R[i].T + tt[:, i]
                Rprev = RP[i - 1] if i > 0 else np.eye(3)
                # Exp^-1 z - z ~ -(w x z) - d  (noise in the measured body's frame = frame i-1)
                out[:, :, i, :3] = Rprev @ skew(z)
                out[:, :, i, 3:] = -Rprev
        return out

    # --- base interface ---------------------------------------------------------------------
    def draw_shared(self, rng, n_trials):
        if not self.shared_dim:
            return np.zeros((n_trials, 0))
        std = np.array([self.std[i, c] for i, c in self.shared_cols])
        return rng.standard_normal((n_trials, self.shared_dim)) * std

    def shared_sensitivity(self, points):
        points = np.atleast_2d(np.asarray(points, dtype=float))
        if not self.shared_dim:
            return np.zeros((len(points), 3, 0))
        s = self._sensitivity(points)
        return np.stack([s[:, :, i, c] for i, c in self.shared_cols], axis=2)

    def point_terms(self, points):
        if not self.point_cols:
            return []
        s = self._sensitivity(points)
        L = np.stack([s[:, :, i, c] * self.std[i, c] for i, c in self.point_cols], axis=2)
        return [PointTerm("normal", L)]

    def exact_displacement(self, points, theta, xi):
        """Exact noisy composition minus p, (T, P, 3)."""
        points = np.atleast_2d(np.asarray(points, dtype=float))
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        T, P = len(theta), len(points)
        R, tt, _ = self.nominal(points)
        noise = np.zeros((T, P, self.n, 6))
        for col, (i, c) in enumerate(self.shared_cols):
            noise[:, :, i, c] = theta[:, col, None]
        if self.point_cols:
            x = xi[0]
            for col, (i, c) in enumerate(self.point_cols):
                noise[:, :, i, c] = x[:, :, col] * self.std[i, c]
        dR = rotvec_to_matrix(noise[..., :3])  # (T, P, n, 3, 3)
        dt = noise[..., 3:]
        tip = np.zeros((T, P, 3))
        for i in range(self.n - 1, -1, -1):
            if not self.inverse[i]:
                # T_i Exp: y -> R_i (dR y + dt) + t_i
                y = np.einsum("tpij,tpj->tpi", dR[:, :, i], tip) + dt[:, :, i]
                tip = y @ R[i].T + tt[:, i]
            else:
                # (M Exp)^-1 y = Exp^-1 (M^-1 y) = dR^T (T_i y - dt)
                z = tip @ R[i].T + tt[:, i] - dt[:, :, i]
                tip = np.einsum("tpji,tpj->tpi", dR[:, :, i], z)
        return tip - points[None]

    def describe(self):
        names = " -> ".join(t.name for t in self.config.transforms)
        return f"navigation chain {names} (moving: {self.config.transforms[self.k].name})"
