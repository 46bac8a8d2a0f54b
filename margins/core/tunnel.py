"""A straight drill tunnel and the skull-surface entry points around a planned one.

The tunnel of a drill of radius r from `entry` to `target` is the volume its spherical burr sweeps
along the segment: every point within r of the segment (a capsule; nothing beyond the entry is
drilled, the drill comes from outside). On a grid it is the voxels whose centres lie in it; the
voxelised tunnel and the swept capsule differ by at most half a voxel diagonal at the wall, so a
tunnel should be several voxels across (`margin trajectory` notes a diameter below four voxels).

Entry candidates for a search lie on the outer bone surface seen along the drill: bone voxels
(HU >= `bone_hu`) with a non-bone 6-neighbour, within the search radius of the planned entry, from
which the ray outward (from the target through the voxel: each candidate's own drill line) meets
no more bone and no `blocked` voxel (the structures) up to the image face. One candidate per cell
of a `step_mm` lattice in the plane across the planned axis (the voxel nearest the cell's centre),
so the candidates are spread evenly whatever the voxel size.
"""

from __future__ import annotations

import numpy as np

from .exceptions import InputError


def segment_distance(points: np.ndarray, a, b) -> np.ndarray:
    """Distance (mm) of each point (N, 3) to the segment [a, b]."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    d = b - a
    L2 = float(d @ d)
    p = np.asarray(points, dtype=float) - a
    t = np.clip(p @ d / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(p))
    return np.linalg.norm(p - t[:, None] * d[None, :], axis=1)


def tunnel_box(grid, a, b, radius: float) -> tuple[slice, ...] | None:
    """Index box (slices) holding every voxel centre within `radius` of [a, b]; None when it
    misses the grid."""
    ends = grid.physical_to_index(np.vstack([a, b]))
    pad = radius / np.min(grid.spacing) + 1
    lo = np.maximum(np.floor(ends.min(0) - pad).astype(int), 0)
    hi = np.minimum(np.ceil(ends.max(0) + pad).astype(int) + 1, np.asarray(grid.size))
    if np.any(hi <= lo):
        return None
    return tuple(slice(int(x), int(y)) for x, y in zip(lo, hi, strict=True))


def tunnel_mask(grid, a, b, radius: float) -> np.ndarray:
    """The voxelised tunnel on the whole grid (bool): voxel centres within `radius` of [a, b]."""
    mask = np.zeros(grid.size, dtype=bool)
    box = tunnel_box(grid, a, b, radius)
    if box is None:
        return mask
    idx = np.stack(np.meshgrid(*[np.arange(s.start, s.stop) for s in box], indexing="ij"), -1).reshape(-1, 3)
    inside = segment_distance(grid.index_to_physical(idx.astype(float)), a, b) <= radius
    mask[box] = inside.reshape(tuple(s.stop - s.start for s in box))
    return mask


def check_inside(grid, point, source: str, param: str) -> np.ndarray:
    """The point (mm) as an array, or an InputError (naming the argument `param`) when its voxel
    lies outside the grid."""
    p = np.asarray(point, dtype=float)
    i = np.rint(grid.physical_to_index(p[None])[0])
    if np.any(i < 0) or np.any(i > np.asarray(grid.size) - 1):
        raise InputError(source, f"the point {np.round(p, 3).tolist()} mm lies outside the CT", param=param)
    return p


def across_frame(axis) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unit axis, e1, e2): a right-handed frame with e1, e2 across the axis."""
    u = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    helper = np.eye(3)[int(np.argmin(np.abs(u)))]
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1)
    return u, e1, np.cross(u, e1)


def surface_entries(ct: np.ndarray, grid, entry, target, radius_mm: float, step_mm: float,
                    bone_hu: float = 300.0, blocked: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) entry candidates (mm) on the outer bone surface within `radius_mm` of `entry`
    (module docstring), ordered by distance from `entry`; possibly empty."""
    entry, target = np.asarray(entry, dtype=float), np.asarray(target, dtype=float)
    _, e1, e2 = across_frame(entry - target)
    box = tunnel_box(grid, entry, entry, radius_mm + max(grid.spacing))
    if box is None:
        return np.zeros((0, 3))
    bone = np.asarray(ct[box], dtype=float) >= bone_hu
    pad = np.pad(bone, 1, mode="edge")
    open_side = np.zeros_like(bone)
    n = bone.shape
    for ax in range(3):
        for sgn in (-1, 1):
            sl = [slice(1, n[0] + 1), slice(1, n[1] + 1), slice(1, n[2] + 1)]
            sl[ax] = slice(1 + sgn, n[ax] + 1 + sgn)
            open_side |= ~pad[tuple(sl)]
    idx = np.argwhere(bone & open_side) + np.array([s.start for s in box])
    pts = grid.index_to_physical(idx.astype(float))
    pts = pts[np.linalg.norm(pts - entry, axis=1) <= radius_mm]
    pts = pts[_clear_outward(ct, grid, pts, target, bone_hu, blocked)]
    if not len(pts):
        return pts
    rel = pts - entry
    cells = np.floor(np.stack([rel @ e1, rel @ e2], 1) / step_mm + 0.5).astype(np.int64)
    centre_off = np.linalg.norm(np.stack([rel @ e1, rel @ e2], 1) - cells * step_mm, axis=1)
    order = np.lexsort((centre_off, cells[:, 1], cells[:, 0]))
    keep = order[np.r_[True, np.any(np.diff(cells[order], axis=0) != 0, axis=1)]]
    pts = pts[keep]
    return pts[np.argsort(np.linalg.norm(pts - entry, axis=1), kind="stable")]


def _clear_outward(ct: np.ndarray, grid, pts: np.ndarray, target: np.ndarray, bone_hu: float,
                   blocked: np.ndarray | None) -> np.ndarray:
    """Whether each point's ray outward (away from `target`) meets no bone voxel beyond the point's
    own, and no `blocked` voxel at all, up to the image face."""
    if not len(pts):
        return np.zeros(0, dtype=bool)
    u = pts - np.asarray(target, dtype=float)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    h = 0.5 * min(grid.spacing)
    extent = float(np.linalg.norm(np.asarray(grid.size) * np.asarray(grid.spacing)))
    ok = np.ones(len(pts), dtype=bool)
    size = np.asarray(grid.size)
    start = np.rint(grid.physical_to_index(pts)).astype(np.int64)
    for s in np.arange(0, int(extent / h) + 2) * h:
        i = np.rint(grid.physical_to_index(pts + s * u)).astype(np.int64)
        inside = np.all((i >= 0) & (i < size), axis=1) & ok
        if not inside.any():
            break
        j = i[inside]
        hit = np.zeros(len(pts), dtype=bool)
        hit[inside] = (np.asarray(ct[j[:, 0], j[:, 1], j[:, 2]], dtype=float) >= bone_hu) & ~np.all(j == start[inside], axis=1)
        if blocked is not None:
            hit[inside] |= blocked[j[:, 0], j[:, 1], j[:, 2]]
        ok &= ~hit
    return ok
