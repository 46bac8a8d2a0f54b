"""`margin errors`: what each error source contributes at each structure of a case."""

from __future__ import annotations

import numpy as np

from margins.engine.errorstats import source_stats
from margins.engine.plan import error_model


def structure_points(mask: np.ndarray, grid, n: int = 16, seed: int = 0) -> np.ndarray:
    """The centre of a structure and up to n - 1 of its voxels (fixed choice), physical mm."""
    idx = np.argwhere(mask)
    pick = np.random.default_rng(seed).choice(len(idx), size=min(n - 1, len(idx)), replace=False)
    pts = np.vstack([idx.mean(0, keepdims=True), idx[np.sort(pick)].astype(float)])
    return grid.index_to_physical(pts)


def case_error_table(case, n_trials: int = 4000) -> list[dict]:
    """`margin errors`: per structure, each source's and the total error at the structure."""
    model = error_model(case)
    return [{"structure": s.name, "sources": source_stats(model, case.grid, structure_points(s.mask, case.grid),
                                                          n_trials)}
            for s in case.structures]
