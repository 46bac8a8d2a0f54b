"""What the variable margin buys over a uniform one.

A uniform margin of MM millimetres keeps every drillable voxel whose centre lies within MM of the
structure's voxel centres (a Euclidean dilation in physical space, as 3D Slicer's Margin effect
makes it); the rest of the drillable band is drilled. On the trials of a structure's final
certification (the same stream, so the comparison is on equal terms), a trial fails a uniform
margin of MM when some band voxel farther than MM fails in it. With d_k the largest distance of a
failing voxel in trial k (0 when none fails), the preservation of every MM at once is the share
of trials with d_k <= MM; it is found by evaluating the band's distance shells from the outside
in, at the resolution `STEP_MM`, down to where it no longer matters (`comparison`).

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
TOL = 1e-6              # relative: a distance on a bin edge stays on it (float32 header spacings)


def distance_bins(structure: np.ndarray, spacing) -> np.ndarray:
    """Crop-shaped: each voxel's distance shell (its Euclidean distance to the structure's voxel
    centres in steps of STEP_MM, rounded up; >= 1 outside the structure, 0 on it)."""
    dist = ndimage.distance_transform_edt(~structure, sampling=spacing)
    return np.ceil(dist / STEP_MM * (1.0 - TOL)).astype(np.int32)


def comparison(tm, band_idx: np.ndarray, margin: np.ndarray, structure: np.ndarray, target, stream,
               level: float, confidence: float, voxel_mm3: float, bins_map: np.ndarray,
               worst: np.ndarray | None = None) -> dict:
    """The uniform-margin comparison of one structure (module docstring); `band_idx` the drillable
    band's crop indices (the variable margin's voxels included), `margin` and `target` crop masks,
    `bins_map` their distance shells (`distance_bins`).

    The band's distance shells are evaluated from the outside in: after the shells beyond MM, the
    trials with no failure yet are those a uniform margin of MM preserves. The scan stops once the
    lower bound has fallen below the wanted preservation at a thickness no larger than the uniform
    margin of this margin's volume: every thinner uniform margin preserves fewer trials (the curve
    only falls inwards), and the inner shells, next to the structure, are the costly ones.

    `worst`, when given, is the certification's own evaluation of this stream over the band
    outside the margin (each trial's largest shell among its failing voxels,
    margins.engine.montecarlo.certify): those voxels are then not evaluated again, only the
    margin's, and the curve is the same (a trial still open at shell b fails there through a
    voxel outside the margin exactly when its worst shell is b)."""
    bins = bins_map[tuple(band_idx.T)].astype(np.int64)
    in_margin = margin[tuple(band_idx.T)]
    n = stream.n_trials
    ours = int(margin.sum())
    sorted_bins = np.sort(bins)
    levels = np.unique(np.concatenate([[0], bins]))                  # candidate thicknesses, in steps
    kept = np.searchsorted(sorted_bins, levels, side="right")         # band voxels a uniform margin keeps
    eq_bin = int(levels[np.argmin(np.abs(kept - ours))])
    open_ = np.ones(n, dtype=bool)
    curve = [(int(levels[-1]), n)]                                    # the whole band kept: nothing drilled
    outer = levels[::-1]
    for i, b in enumerate(outer[:-1]):
        if worst is None:
            failed = tm.union_failures(band_idx[bins == b], stream)
        else:
            failed = worst == b
            inner = band_idx[(bins == b) & in_margin]
            if len(inner):
                failed |= tm.union_failures(inner, stream)
        failed &= open_
        open_ &= ~failed
        nxt = int(outer[i + 1])
        p = int(open_.sum())
        curve.append((nxt, p))
        if nxt <= eq_bin and lower_bound(p, n, confidence) < level:
            break
    curve_mm = [(round(b * STEP_MM, 4), p) for b, p in curve]
    by_bin = dict(curve)
    lbs = {b: lower_bound(p, n, confidence) for b, p in curve}
    reach = [b for b, _ in curve if lbs[b] >= level]
    out = {"level": level, "trials": n, "confidence": confidence, "step_mm": STEP_MM, "variable_margin_voxels": ours,
           "curve": [[m, p] for m, p in curve_mm]}               # [MM, trials preserved], MM descending
    p_eq = by_bin[eq_bin]
    out["equal_volume"] = {"thickness_mm": round(eq_bin * STEP_MM, 4),
                           "voxels": int(kept[np.searchsorted(levels, eq_bin)]),
                           "estimate": round(p_eq / n, 6), "lower_bound": round(float(lbs[eq_bin]), 6),
                           "reaches": bool(lbs[eq_bin] >= level)}
    if not reach:
        out["same_preservation"] = None          # no uniform margin within the error reach reaches it
        return out
    b = min(reach)
    uniform = np.zeros(structure.shape, dtype=bool)
    uniform[tuple(band_idx[bins <= b].T)] = True
    extra = int((uniform & ~margin & target).sum()) if target is not None else 0
    out["same_preservation"] = {"thickness_mm": round(b * STEP_MM, 4), "voxels": int(uniform.sum()),
                                "volume_mm3": round(float(uniform.sum() * voxel_mm3), 3),
                                "estimate": round(by_bin[b] / n, 6), "lower_bound": round(float(lbs[b]), 6),
                                "target_removed_beyond_ours_voxels": extra,
                                "target_removed_beyond_ours_mm3": round(extra * voxel_mm3, 3)}
    return out
