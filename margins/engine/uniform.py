"""What the variable margin buys over a uniform one (issue 17, item 2).

A uniform margin of MM millimetres keeps every drillable voxel whose centre lies within MM of the
structure's voxel centres (a Euclidean dilation in physical space, as 3D Slicer's Margin effect
makes it); the rest of the drillable band is drilled. On the trials of a structure's final
certification (the same stream, so the comparison is on equal terms), a trial fails a uniform
margin of MM when some band voxel farther than MM fails in it. With d_k the largest distance of a
failing voxel in trial k (0 when none fails), the preservation of every MM at once is the share
of trials with d_k <= MM; d_k is found by evaluating the band's distance shells from the outside
in (each voxel once per trial, as one certification), at the resolution `STEP_MM`.

From that curve, per structure: the thinnest uniform margin whose one-sided lower bound reaches
the wanted preservation (at the certification's confidence), its volume and the target volume it
removes beyond the variable margin; and the preservation a uniform margin of the variable
margin's own volume gives.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from margins.core.binomial import lower_bound

STEP_MM = 0.02          # distance shells of the band (the uniform thickness is reported to it)
TOL = 1e-6              # in steps: a distance on a bin edge stays on it (float32 header spacings)


def largest_failing_distance(tm, band_idx: np.ndarray, dist: np.ndarray, stream) -> np.ndarray:
    """d_k (T,): per trial the largest distance bin (mm, upper edge) of a band voxel failing in it."""
    bins = np.ceil(dist / STEP_MM - TOL).astype(np.int64)
    out = np.zeros(stream.n_trials)
    open_ = np.ones(stream.n_trials, dtype=bool)
    for b in np.unique(bins)[::-1]:                      # outside in: the first failure is the largest
        if not open_.any():
            break
        rows = band_idx[bins == b]
        failed = tm.union_failures(rows, stream) & open_
        out[failed] = b * STEP_MM
        open_ &= ~failed
    return out


def comparison(tm, band_idx: np.ndarray, margin: np.ndarray, structure: np.ndarray, target, stream,
               level: float, confidence: float, voxel_mm3: float) -> dict:
    """The uniform-margin comparison of one structure (module docstring); `band_idx` the drillable
    band's crop indices (the variable margin's voxels included), `margin` and `target` crop masks."""
    dist_map = ndimage.distance_transform_edt(~structure, sampling=tm.crop.grid.spacing)
    dist = dist_map[tuple(band_idx.T)]
    d = largest_failing_distance(tm, band_idx, dist, stream)
    n = stream.n_trials
    grid_mm = np.unique(np.concatenate([[0.0], np.ceil(dist / STEP_MM - TOL) * STEP_MM]))
    d_sorted = np.sort(d)
    preserved = np.searchsorted(d_sorted, grid_mm + 1e-12, side="right")      # trials with d_k <= MM
    lbs = np.array([lower_bound(int(p), n, confidence) for p in preserved])
    ok = np.flatnonzero(lbs >= level)
    ours = int(margin.sum())
    within = np.sort(np.ceil(dist / STEP_MM - TOL) * STEP_MM)          # each voxel at its bin's edge
    vol_at = np.searchsorted(within, grid_mm + 1e-12, side="right")          # band voxels kept at MM
    eq = int(np.argmin(np.abs(vol_at - ours)))
    out = {"trials": n, "confidence": confidence, "step_mm": STEP_MM,
           "variable_margin_voxels": ours,
           "curve": [[round(float(m), 4), int(p)] for m, p in zip(grid_mm, preserved)],   # MM, preserved
           "equal_volume": {"thickness_mm": round(float(grid_mm[eq]), 4), "voxels": int(vol_at[eq]),
                            "estimate": round(float(preserved[eq] / n), 6), "lower_bound": round(float(lbs[eq]), 6),
                            "reaches": bool(lbs[eq] >= level)}}
    if not len(ok):
        out["same_preservation"] = None           # no uniform margin within the error reach reaches it
        return out
    k = int(ok[0])
    mm = float(grid_mm[k])
    uniform = np.zeros(structure.shape, dtype=bool)
    uniform[tuple(band_idx[np.ceil(dist / STEP_MM - TOL) * STEP_MM <= mm + 1e-12].T)] = True
    extra = int((uniform & ~margin & target).sum()) if target is not None else 0
    out["same_preservation"] = {"thickness_mm": round(mm, 4), "voxels": int(uniform.sum()),
                                "volume_mm3": round(float(uniform.sum() * voxel_mm3), 3),
                                "estimate": round(float(preserved[k] / n), 6), "lower_bound": round(float(lbs[k]), 6),
                                "target_removed_beyond_ours_voxels": extra,
                                "target_removed_beyond_ours_mm3": round(extra * voxel_mm3, 3)}
    return out
