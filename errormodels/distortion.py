"""Image distortion of the CT scanner (D 3.1, D 1-3, docs/method.md): a shared affine stretch.

Points are taken relative to the centroid c of the registration fiducials, p~ = p - c. The
matrices are the scanner's, along the CT's axes (its direction matrix D: M in image space is
D M D^T), so an obliquely stored CT or a rigidly moved case keeps the scanner's distortion.

* mode `unknown` (D 2): no measurement of this scanner; per trial draw A_c from a population of
  similar scanners (entries: mean `A_mean`, std `A_std`, kept symmetric); p* = A_c p~, so
  e = (A_c - I) p~ (the mean distortion is part of the error).
* mode `rectified` (D 3): the image was rectified with the measured Â_c (`characteristic_A`);
  what remains is its uncertainty: A_i = Â_c + delta, delta symmetric with entries drawn from
  `A_std` (the spread of A over the phantom scans); p* = Â_c^-1 A_i p~, e = p* - p~.

Both are affine, hence exactly G(p) theta with G(p) = [p~1 I, p~2 I, p~3 I, I] and
theta = [vec(M) by columns, 0], M = A_c - I or Â_c^-1 A_i - I.

Budget block:

    - type: image_distortion
      mode: rectified                  # or unknown
      scanner: scanner.json            # written by `margin scanner --json` (relative to the budget),
      # characteristic_A: [[..], [..], [..]]  # or inline (rectified) / A_mean (unknown)
      # A_std: [[..], [..], [..]]
      fiducials: fiducials.csv         # the registration fiducials (a point file or inline), or
      # centre_mm: [x, y, z]           #   their centroid; with neither, the case's placement.fiducials
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import field_validator, model_validator

from margins.core.exceptions import InputError

from .base import ErrorSource, SourceConfig, register
from .registration import Mat3, Vec3, affine_sensitivity, affine_theta, check_matrix, source_fiducials

_MEAN_KEY = {"unknown": "A_mean", "rectified": "characteristic_A"}


class DistortionConfig(SourceConfig):
    type: Literal["image_distortion"]
    mode: Literal["unknown", "rectified"]
    scanner: str | None = None
    A_mean: Mat3 | None = None
    characteristic_A: Mat3 | None = None
    A_std: Mat3 | None = None
    fiducials: str | list[Vec3] | None = None
    centre_mm: Vec3 | None = None

    @field_validator("A_mean", "characteristic_A")
    @classmethod
    def _mean(cls, v, info):
        if v is not None:
            check_matrix(v, info.field_name, symmetric=True, positive_definite=True)
        return v

    @field_validator("A_std")
    @classmethod
    def _std(cls, v):
        if v is not None:
            check_matrix(v, "A_std", symmetric=True, nonneg=True)
        return v

    @field_validator("centre_mm")
    @classmethod
    def _centre(cls, v):
        if v is not None and not np.all(np.isfinite(v)):
            raise ValueError("centre_mm must be finite")
        return v

    @field_validator("fiducials")
    @classmethod
    def _fiducials(cls, v):
        if isinstance(v, list):
            if not v:
                raise ValueError("fiducials must hold at least one point")
            if not np.all(np.isfinite(np.asarray(v, dtype=float))):
                raise ValueError("fiducials must be finite")
        return v

    @model_validator(mode="after")
    def _keys(self):
        if self.fiducials is not None and self.centre_mm is not None:
            raise ValueError("give one of fiducials (the registration fiducials) or centre_mm "
                             "(their centroid), not both: distortion acts about that centre (with "
                             "neither, the case's placement.fiducials)")
        mean_key = _MEAN_KEY[self.mode]
        other = _MEAN_KEY["unknown" if self.mode == "rectified" else "rectified"]
        if getattr(self, other) is not None:
            raise ValueError(f"{other} does not apply to mode {self.mode}: use {mean_key}")
        if self.scanner is None:
            missing = [k for k in (mean_key, "A_std") if getattr(self, k) is None]
            if missing:
                raise ValueError(f"mode {self.mode} needs {' and '.join(missing)} "
                                 f"(inline, or from a `scanner:` file of `margin scanner --json`)")
        else:
            both = [k for k in (mean_key, "A_std") if getattr(self, k) is not None]
            if both:
                raise ValueError(f"{', '.join(both)} given both inline and by scanner: keep one")
        return self


def read_scanner_json(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """characteristic_A and A_std of a `margin scanner --json` file (InputError naming it)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except (OSError, ValueError) as exc:
        raise InputError(path, f"not a readable JSON file: {exc}") from None
    out = []
    for key, kw in (("characteristic_A", dict(positive_definite=True)), ("A_std", dict(nonneg=True))):
        if not isinstance(data, dict) or key not in data:
            raise InputError(path, f"missing key '{key}' (expected the output of `margin scanner --json`)")
        try:
            out.append(check_matrix(data[key], key, symmetric=True, **kw))
        except (ValueError, TypeError) as exc:
            raise InputError(path, str(exc), field=key) from None
    return out[0], out[1]


@register
class ImageDistortion(ErrorSource):
    """Affine scanner stretch about the fiducial centroid, shared per trial."""

    type_name = "image_distortion"
    Config = DistortionConfig
    shared_dim = 12

    def __init__(self, config: DistortionConfig, context):
        super().__init__(config, context)
        mean_key = _MEAN_KEY[config.mode]
        if config.scanner is not None:
            self.A_mean, self.A_std = read_scanner_json(Path(context.base_dir) / config.scanner)
            self.input_files.append(Path(context.base_dir) / config.scanner)
        else:
            self.A_mean = np.asarray(getattr(config, mean_key), dtype=float)
            self.A_std = np.asarray(config.A_std, dtype=float)
        if config.centre_mm is not None:
            if getattr(context, "fiducials", None) is not None:
                raise ValueError(f"centre_mm and the case's placement.fiducials ({context.fiducials_from}) "
                                 f"both fix the distortion's centre: keep the case's")
            self.centre = np.asarray(config.centre_mm, dtype=float)
        else:
            pts, csv_path, from_case = source_fiducials(config.fiducials, context)
            self.centre = pts.mean(axis=0)
            if csv_path is not None and not from_case:
                self.input_files.append(Path(csv_path))
        self.A_inv = np.linalg.inv(self.A_mean)

    def draw_matrices(self, rng: np.random.Generator, n_trials: int) -> np.ndarray:
        """Per-trial A (T, 3, 3): A_c (unknown) or A_i (rectified) = mean + symmetric delta."""
        z = np.triu(rng.standard_normal((n_trials, 3, 3)) * self.A_std)
        delta = z + np.swapaxes(np.triu(z, 1), -1, -2)
        return self.A_mean + delta

    def linear_part(self, a: np.ndarray) -> np.ndarray:
        """M (T, 3, 3) with e = M p~ for the per-trial matrices a."""
        if self.config.mode == "unknown":
            return a - np.eye(3)
        return self.A_inv @ a - np.eye(3)

    def draw_shared(self, rng, n_trials):
        m = self.linear_part(self.draw_matrices(rng, n_trials))
        d = self.ct_axes                 # A is the scanner's, along the CT's axes: D M D^T in image space
        if d is not None:
            m = d @ m @ d.T
        return affine_theta(m, np.zeros((n_trials, 3)))

    def shared_sensitivity(self, points):
        return affine_sensitivity(points, self.centre)

    def describe(self):
        return (f"image distortion ({self.config.mode}), A std max {self.A_std.max():.2g}, "
                f"about {np.round(self.centre, 2).tolist()} mm")
