"""The region of interest (crop) around one structure.

The crop is the structure's bounding box grown by the largest plausible error reach (plus the burr
radius and two voxels), clipped to the image. All work for the structure happens in the crop, so
a 512^3 label map with small structures plans in little memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from margins.core.geometry import Grid


@dataclass
class Crop:
    lo: np.ndarray          # index box [lo, hi) in the image
    hi: np.ndarray
    grid: Grid              # the crop's own grid (same physical frame)
    extrude: np.ndarray     # (3, 2): image faces the structure touches (it continues beyond them)

    @property
    def slices(self) -> tuple[slice, slice, slice]:
        (a0, a1, a2), (b0, b1, b2) = (int(v) for v in self.lo), (int(v) for v in self.hi)
        return slice(a0, b0), slice(a1, b1), slice(a2, b2)

    @property
    def shape(self) -> tuple[int, int, int]:
        n0, n1, n2 = (int(v) for v in self.hi - self.lo)
        return n0, n1, n2

    def at_image_border(self, image_size) -> np.ndarray:
        """(3, 2): which crop faces are image faces."""
        size = np.asarray(image_size)
        return np.stack([self.lo == 0, self.hi == size], axis=1)


def make_crop(mask: np.ndarray, grid: Grid, reach_mm: float) -> Crop:
    idx = np.argwhere(mask)
    size = np.asarray(grid.size)
    pad = np.ceil(reach_mm / np.asarray(grid.spacing)).astype(int) + 2
    lo = np.maximum(idx.min(0) - pad, 0)
    hi = np.minimum(idx.max(0) + 1 + pad, size)
    touches = np.stack([idx.min(0) == 0, idx.max(0) == size - 1], axis=1)
    crop = Crop(lo, hi, grid.sub_grid(lo, hi), np.zeros((3, 2), dtype=bool))
    # A structure touching an image face may continue beyond the field of view: it is taken to
    # continue straight out (extruded) across that face (documented in the README).
    crop.extrude = crop.at_image_border(size) & touches
    return crop
