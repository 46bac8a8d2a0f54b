"""What each error source contributes at a structure: RMS, mean length, principal axes.

Figures come from a pilot stream of trials (independent of every decision stream), at the points
given (a structure's centre for reports; several points for `margin errors`,
margins.characterise.error_table).
"""

from __future__ import annotations

import numpy as np

from errormodels.navigation import principal_axes

from .errormodel import ErrorModel


def displacement_stats(e: np.ndarray) -> dict:
    """Statistics of displacements e (T, P, 3) pooled over points: RMS and mean length, the
    principal standard deviations (descending) and axes of the covariance, the anisotropy (largest
    over smallest principal std) and the share of variance of the first two components (H 4.4)."""
    flat = e.reshape(-1, 3)
    length = np.linalg.norm(flat, axis=1)
    std, share, v = principal_axes(flat, return_axes=True)
    return {"rms_mm": float(np.sqrt((length ** 2).mean())), "mean_mm": float(length.mean()),
            "principal_std_mm": std.tolist(), "principal_axes": v.T.tolist(),
            "anisotropy": float(std[0] / std[2]) if std[2] > 0 else float("inf"),
            "share_first_two": share}


def source_stats(model: ErrorModel, grid, points: np.ndarray, n_trials: int = 4000) -> list[dict]:
    """One row per source of `model` (each followed by rows for its named parts, e.g. the robot's
    skull attachment, type 'component') and a final 'total' row, at physical `points` (P, 3).
    `share` is a row's mean squared error over the total's (parts of correlated sources need
    not add up to 1)."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    vids = grid.linear_ids(np.round(grid.physical_to_index(points)).astype(int))
    rows = []
    for sid, src in zip(model.source_ids, model.sources, strict=True):
        one = ErrorModel([src], model.seed, model.burr, source_ids=[sid])
        stream = one.stream("pilot", n_trials)
        e = one.displacements(points, stream, vids)
        rows.append({"name": src.name, "type": src.type_name, "coupling": src.coupling,
                     **displacement_stats(e)})
        for part, (cols, mount) in src.components().items():
            e = one.component_displacements(points, stream, vids, cols, mount)
            rows.append({"name": f"{src.name}: {part}", "type": "component", "coupling": src.coupling,
                         **displacement_stats(e)})
    e = model.displacements(points, model.stream("pilot", n_trials), vids)
    rows.append({"name": "total", "type": "total", "coupling": "-", **displacement_stats(e)})
    total = rows[-1]["rms_mm"] ** 2
    for r in rows:
        r["share"] = r["rms_mm"] ** 2 / total if total > 0 else 0.0
    return rows


def structure_points(mask: np.ndarray, grid, n: int = 16, seed: int = 0, model: ErrorModel | None = None) -> np.ndarray:
    """The centre of a structure and up to n - 1 of its voxels (fixed choice), physical mm. With
    `model`, only points where its every source exists (a robot reaches them): where some of those
    do not, the structure's evaluable voxels nearest its centre stand in (P may be 0: none is)."""
    idx = np.argwhere(mask)
    pick = np.random.default_rng(seed).choice(len(idx), size=min(n - 1, len(idx)), replace=False)
    pts = grid.index_to_physical(np.vstack([idx.mean(0, keepdims=True), idx[np.sort(pick)].astype(float)]))
    if model is None:
        return pts
    ok = model.evaluable(pts)
    if ok.all():
        return pts
    every = grid.index_to_physical(idx.astype(float))
    good = every[model.evaluable(every)]
    near = np.argsort(np.linalg.norm(good - pts[0], axis=1), kind="stable")[:n]
    return good[near]


def centre_point(mask: np.ndarray, grid, model: ErrorModel) -> np.ndarray:
    """(1, 3) the structure's centre, or its evaluable voxel nearest it; (0, 3) when none is."""
    return structure_points(mask, grid, model=model)[:1]
