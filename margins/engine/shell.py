"""The shell: voxels adjacent to structure + margin, outside both, inside the region.

Adjacency is the 6-, 18- or 26-neighbourhood. The shell stands in for every drillable voxel
(the outer ones are farther from the structure).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def offsets(connectivity: int) -> np.ndarray:
    """Neighbour offsets (K, 3) of the 6/18/26-neighbourhood."""
    if connectivity not in (6, 18, 26):
        raise ValueError("connectivity must be 6, 18 or 26")
    rank = {6: 1, 18: 2, 26: 3}[connectivity]
    grid = np.stack(np.meshgrid(*(np.arange(-1, 2),) * 3, indexing="ij"), -1).reshape(-1, 3)
    nz = np.abs(grid).sum(1)
    return grid[(nz > 0) & (nz <= rank)]


def structure_element(connectivity: int) -> np.ndarray:
    return ndimage.generate_binary_structure(3, {6: 1, 18: 2, 26: 3}[connectivity])


def initial_shell(occupied: np.ndarray, allowed: np.ndarray, connectivity: int) -> np.ndarray:
    """Boolean shell of `occupied` (structure + margin) restricted to `allowed`."""
    grown = ndimage.binary_dilation(occupied, structure=structure_element(connectivity))
    return grown & ~occupied & allowed


def new_neighbours(chosen: np.ndarray, occupied: np.ndarray, in_shell: np.ndarray, allowed: np.ndarray,
                   connectivity: int) -> np.ndarray:
    """Index rows (K, 3) of voxels that enter the shell when `chosen` (rows) join the margin.

    `occupied` must already include `chosen`; duplicates are removed; order is by flat index."""
    if len(chosen) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    shape = np.asarray(occupied.shape)
    cand = (chosen[:, None, :] + offsets(connectivity)[None, :, :]).reshape(-1, 3)
    ok = np.all((cand >= 0) & (cand < shape), axis=1)
    flat = np.ravel_multi_index(cand[ok].T, occupied.shape)
    flat = flat[~occupied.ravel()[flat] & ~in_shell.ravel()[flat] & allowed.ravel()[flat]]
    return np.stack(np.unravel_index(np.unique(flat), occupied.shape), axis=1)
