"""Fiducials found in a label map: each connected component of one label value is one fiducial
(a screw head, a bead), its centroid in mm in the image's physical frame (LPS).

The components are 26-connected (a voxelised sphere is one piece however it is sampled) and
numbered from the lowest voxel index (scipy's order), so the same image gives the same names.
A component smaller than `min_voxels` is refused, not dropped: a speck beside a bead is a
segmentation error the user must see, and dropping it silently would change the fiducial set.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from margins.core.exceptions import InputError


def label_centroids(labels: np.ndarray, grid, value: int, source: str, count: int | None = None,
                    min_voxels: int = 1) -> tuple[list[str], np.ndarray, list[int]]:
    """(names, (N, 3) centroids in mm, voxels per component) of the connected components of
    `labels == value`. With `count`, exactly that many components are required. Every problem
    is an InputError naming `source` and the label."""
    field = f"label {value}"
    mask = labels == value
    if not mask.any():
        raise InputError(source, f"label {value} does not occur in the label map", field=field)
    comp, n = ndimage.label(mask, structure=np.ones((3, 3, 3), dtype=bool))
    idx = np.arange(1, n + 1)
    sizes = ndimage.sum_labels(np.ones(mask.shape), comp, idx).astype(int)
    centres = np.asarray(ndimage.center_of_mass(mask, comp, idx), dtype=float).reshape(n, 3)
    points = grid.index_to_physical(centres)
    small = [k for k in range(n) if sizes[k] < min_voxels]
    if small:
        k = small[0]
        where = ", ".join(f"{v:.2f}" for v in points[k])
        raise InputError(source, f"component {k + 1} of {n} has {sizes[k]} voxel(s), fewer than "
                                 f"{min_voxels} (at {where} mm): a speck, or a fiducial cut by the "
                                 f"segmentation", field=field)
    if count is not None and n != count:
        raise InputError(source, f"{n} connected component(s), {count} fiducials expected "
                                 f"(sizes {', '.join(map(str, sizes))} voxels)", field=field)
    return [f"F-{k + 1}" for k in range(n)], points, [int(s) for s in sizes]
