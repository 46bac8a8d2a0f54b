"""A robot base pose from the anatomy: the bone surface nearest an anchor, its outward normal, and
a stand-off along it (a preset placed on any patient's CT without hand-made coordinates).

* bone: voxels of HU >= `bone_hu`, in the box of half-width `search_mm` around the anchor;
* outside: the non-bone voxels connected (6-neighbours) to the box's faces - air and soft tissue
  around the bone; closed cavities (marrow, air cells) are not outside;
* surface: bone voxels with an outside 6-neighbour;
* the surface point s0: the one nearest the anchor, or with `outward` (a direction, image space)
  the outermost one along the ray from the anchor in that direction (within `normal_radius_mm` of
  the ray: the bone surface above the anchor seen from outside); the normal: the direction of
  least spread (PCA) of the
  surface points within `normal_radius_mm` of s0, turned to point to the outside (along `outward`
  where given, else the mean direction from those surface voxels to their outside neighbours);
* the base: origin s0 + standoff n, z = n (outward, away from the bone), x = `x_axis` (or the CT
  axis most perpendicular to n) projected onto the surface plane, y = z x x. With
  `normal_from: outward`, n is the given `outward` direction itself (a ridge like a spinous
  process, or coarse voxels, fit no plane); the fitted normal and its angle are reported.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .exceptions import InputError

_FACES = [np.array(v) for v in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))]


def surface_pose(ct: np.ndarray, grid, anchor_mm, standoff_mm: float, bone_hu: float = 300.0,
                 normal_radius_mm: float = 10.0, search_mm: float = 60.0, outward=None, x_axis=None,
                 source: str = "", field: str = "placement.robot_base",
                 normal_from: str = "surface") -> tuple[np.ndarray, np.ndarray, dict]:
    """(R (columns = base x, y, z in image space), origin (mm), what was found) for the bone
    surface nearest `anchor_mm` (module docstring). InputError naming `field` where no surface is."""
    a = np.asarray(anchor_mm, dtype=float)
    ai = np.asarray(grid.physical_to_index(a[None])[0])
    half = np.ceil(search_mm / np.asarray(grid.spacing)).astype(int)
    lo = np.maximum(np.floor(ai).astype(int) - half, 0)
    hi = np.minimum(np.ceil(ai).astype(int) + half + 1, np.asarray(ct.shape))
    if np.any(hi <= lo):
        raise InputError(source, f"the anchor {np.round(a, 2).tolist()} mm lies outside the CT", f"{field}.anchor")
    box = np.asarray(ct[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], dtype=float) >= bone_hu
    comp, _ = ndimage.label(~box)
    faces = np.unique(np.concatenate([comp[0].ravel(), comp[-1].ravel(), comp[:, 0].ravel(), comp[:, -1].ravel(),
                                      comp[:, :, 0].ravel(), comp[:, :, -1].ravel()]))
    outside = np.isin(comp, faces[faces > 0])
    pad = np.pad(outside, 1)
    n = np.array(box.shape)
    towards = np.zeros(box.shape + (3,))
    for f in _FACES:
        nb = pad[1 + f[0]:1 + f[0] + n[0], 1 + f[1]:1 + f[1] + n[1], 1 + f[2]:1 + f[2] + n[2]]
        towards += nb[..., None] * f
    surface = box & np.any(towards != 0, axis=-1)
    idx = np.argwhere(surface)
    if not len(idx):
        raise InputError(source, f"no bone surface (HU >= {bone_hu:g}) within {search_mm:g} mm of the anchor "
                                 f"{np.round(a, 2).tolist()} mm", f"{field}.anchor")
    pts = grid.index_to_physical(idx + lo)
    out_dir = towards[tuple(idx.T)] @ grid.direction_matrix.T           # index offsets -> image axes
    if outward is not None:
        # the outermost bone surface the ray from the anchor along `outward` meets (within the
        # normal's radius of the ray): the surface above the anchor as seen from outside
        h = np.asarray(outward, dtype=float)
        h = h / np.linalg.norm(h)
        along = (pts - a) @ h
        across = np.linalg.norm((pts - a) - along[:, None] * h, axis=1)
        keep = (along > 0) & (across <= normal_radius_mm)
        if not keep.any():
            raise InputError(source, f"no bone surface on the 'outward' side of the anchor within {search_mm:g} mm",
                             f"{field}.outward")
        s0 = pts[keep][np.argmax(along[keep] - 1e-6 * across[keep])]
    else:
        s0 = pts[np.argmin(np.linalg.norm(pts - a, axis=1))]
    near = np.linalg.norm(pts - s0, axis=1) <= normal_radius_mm
    if near.sum() < 3:
        raise InputError(source, f"fewer than 3 bone surface voxels within {normal_radius_mm:g} mm of the surface "
                                 f"point: the normal is undefined (raise normal_radius_mm)", f"{field}.normal_radius_mm")
    q = pts[near] - pts[near].mean(axis=0)
    lam, vec = np.linalg.eigh(q.T @ q / len(q))
    normal = vec[:, 0]
    side = np.asarray(outward, dtype=float) if outward is not None else out_dir[near].sum(axis=0)
    if normal @ side < 0:
        normal = -normal
    fitted = normal
    if normal_from == "outward":          # a ridge or coarse voxels: the stated direction, not the fit
        normal = np.asarray(outward, dtype=float) / np.linalg.norm(outward)
    z = normal
    axes = np.asarray(grid.direction_matrix, dtype=float)
    ref = np.asarray(x_axis, dtype=float) if x_axis is not None else axes[:, int(np.argmin(np.abs(axes.T @ z)))]
    x = ref - (ref @ z) * z
    if np.linalg.norm(x) < 1e-6:
        raise InputError(source, "x_axis is along the surface normal: give a direction across it", f"{field}.x_axis")
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    origin = s0 + standoff_mm * z
    info = {"anchor_mm": a.tolist(), "surface_point_mm": s0.tolist(), "normal": z.tolist(),
            "depth_mm": float(np.linalg.norm(s0 - a)), "surface_voxels": int(near.sum()),
            "flatness_mm": float(np.sqrt(max(lam[0], 0.0))), "normal_from": normal_from,
            "fitted_normal": fitted.tolist(),
            "fit_vs_base_deg": float(np.degrees(np.arccos(np.clip(fitted @ z, -1.0, 1.0))))}
    return R, origin, info
