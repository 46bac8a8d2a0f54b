"""Generic sources: Gaussian and uniform translations, shared per trial or fresh per point.

For budgets measured elsewhere and for the closed-form tests. Axes are the CT's physical frame
(LPS, mm).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import field_validator

from .base import ErrorSource, PointTerm, SourceConfig, register

Vec3 = float | tuple[float, float, float]


def _check_vec(value, key: str):
    arr = np.broadcast_to(np.asarray(value, dtype=float), (3,))
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{key} must be finite")
    if np.any(arr < 0):
        raise ValueError(f"{key} must be >= 0")
    return value


class _Translation(ErrorSource):
    """A translation scaled per axis: shared (theta = scale * xi_k) or per point (L = diag(scale))."""

    family = "normal"
    scale_key = "sigma_mm"        # the config key holding the per-axis scale
    label = "gaussian sigma"

    def __init__(self, config, context):
        super().__init__(config, context)
        self.scale = np.broadcast_to(np.asarray(self._scale_value(), dtype=float), (3,)).copy()
        shared = config.coupling == "shared"
        self.shared_dim = 3 if shared else 0
        self.has_point_terms = not shared

    def _scale_value(self):
        return getattr(self.config, self.scale_key)

    def describe(self):
        return f"{self.label} {np.round(self.scale, 4).tolist()} mm, {self.config.coupling}"

    def _standard(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.family == "normal":
            return rng.standard_normal((n, 3))
        return rng.uniform(-1.0, 1.0, (n, 3))

    def draw_shared(self, rng, n_trials):
        if not self.shared_dim:
            return np.zeros((n_trials, 0))
        return self._standard(rng, n_trials) * self.scale

    def shared_sensitivity(self, points):
        if not self.shared_dim:
            return np.zeros((len(points), 3, 0))
        return np.broadcast_to(np.eye(3), (len(points), 3, 3)).copy()

    def point_terms(self, points):
        if not self.has_point_terms:
            return []
        return [PointTerm(self.family, np.broadcast_to(np.diag(self.scale), (len(points), 3, 3)).copy())]


class GaussianConfig(SourceConfig):
    type: Literal["gaussian"]
    sigma_mm: Vec3
    coupling: Literal["shared", "per_point"] = "shared"

    @field_validator("sigma_mm")
    @classmethod
    def _sigma(cls, v):
        return _check_vec(v, "sigma_mm")


@register
class Gaussian(_Translation):
    """Normal translation with std `sigma_mm` per axis."""

    type_name = "gaussian"
    Config = GaussianConfig
    family = "normal"


class UniformConfig(SourceConfig):
    type: Literal["uniform"]
    half_width_mm: Vec3
    coupling: Literal["shared", "per_point"] = "per_point"

    @field_validator("half_width_mm")
    @classmethod
    def _hw(cls, v):
        return _check_vec(v, "half_width_mm")


@register
class Uniform(_Translation):
    """Uniform translation on [-h, h] per axis."""

    type_name = "uniform"
    Config = UniformConfig
    family = "uniform"
    scale_key = "half_width_mm"
    label = "uniform half width"
