"""The `segmentation` source (beyond the seeds; D section 6 names it as missing): uncertainty of the
segmented boundary of the vital structure, as one per-trial shift of the whole boundary.

Budget block:

    - type: segmentation
      sigma_mm: 0.2        # std of the boundary shift (mm), Gaussian, one draw per trial
      mean_mm: 0.0         # optional bias (mm); positive = the true structure is larger

Trial k moves the boundary outward by b_k = mean_mm + sigma_mm * N(0, 1) (the engine tests damage
as sdf(p + e) < r + b_k). It displaces no point: shared_dim 0, no point terms.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import field_validator

from .base import ErrorSource, SourceConfig, register


class SegmentationConfig(SourceConfig):
    type: Literal["segmentation"]
    sigma_mm: float
    mean_mm: float = 0.0

    @field_validator("sigma_mm")
    @classmethod
    def _sigma(cls, v):
        if not math.isfinite(v) or v < 0:
            raise ValueError("sigma_mm must be finite and >= 0")
        return v

    @field_validator("mean_mm")
    @classmethod
    def _mean(cls, v):
        if not math.isfinite(v):
            raise ValueError("mean_mm must be finite")
        return v


@register
class Segmentation(ErrorSource):
    type_name = "segmentation"
    Config = SegmentationConfig
    has_boundary_shift = True

    def draw_boundary_shift(self, rng: np.random.Generator, n_trials: int) -> np.ndarray:
        return self.config.mean_mm + self.config.sigma_mm * rng.standard_normal(n_trials)

    def describe(self):
        return f"segmentation boundary shift {self.config.mean_mm:+g} +- {self.config.sigma_mm:g} mm (shared)"
