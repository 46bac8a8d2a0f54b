"""Work and memory of a plan, estimated before the heavy work: figures for `margin check`, and a
guard that refuses what cannot fit.

The estimate is deliberately on the high side: the images and masks already loaded, and per
structure (planned one after another) its crop's arrays, the bookkeeping of every voxel of the
drillable band within the error reach (each kept on the stopping stream), the failing trials of
the first shell on the stopping stream's first prefix, the culling tables of every tile the band
touches on the three streams, the per-stream draws and the kernel's scratch; then the full-grid
outputs. The limit is the memory available now (`MemAvailable`), or `MARGIN_MEMORY_LIMIT_GB`.
"""

from __future__ import annotations

import os

import numpy as np
from scipy import ndimage

from margins.case.model import Case
from margins.core.binomial import trials_to_certify
from margins.core.exceptions import InputError

from . import bounds, cells
from .montecarlo import MonteCarloScorer
from .region import case_structure_region
from .shell import structure_element
from .trial import CHUNK_PAIRS, CHUNK_VOXELS, FORM_CACHE_BYTES

# sd (8), cells + occupied + band + shell + region (5), risk (8), fail-store slot (8), the
# distance transforms of the cell distance and of the thickness map with its indices (~45)
CROP_BYTES_PER_VOXEL = 80
KEPT_BYTES_PER_VOXEL = 96      # a kept voxel's slot: index, flag, start and length per window
TABLE_BYTES_PER_TRIAL = 12     # culling tables: two float32 keys and an int32 trial per tile
WORKER_BYTES = 350 * 2 ** 20   # a worker process's interpreter, libraries and loaded kernels


def available_bytes() -> int:
    env = os.environ.get("MARGIN_MEMORY_LIMIT_GB")
    if env:
        return int(float(env) * 2 ** 30)
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def estimate(case: Case, model, workers: int = 1) -> dict:
    """Estimated peak bytes of the plan, with each structure's share. With `workers` > 1 the
    largest structures grow at once, each in its own process. A structure whose error reach
    cannot be evaluated (beyond a robot's reach) is an InputError naming it."""
    st = case.settings
    base = case.image.nbytes + sum(s.mask.nbytes for s in case.structures) * 2
    if case.target is not None:
        base += case.target.nbytes * 3
    m = model.shared_dim
    per_structure = {}
    for s in case.structures:
        region = case_structure_region(case, s, model, case.target)     # reach and crop only: nothing built
        reach, crop = region.reach, region.crop
        n_crop = int(np.prod(crop.shape))
        sub = s.mask[crop.slices]
        band = cells.box_distance(sub, crop.grid.spacing) < reach
        band &= ~sub
        first = ndimage.binary_dilation(sub, structure=structure_element(st.connectivity)) & ~sub
        tile = np.maximum(1, np.round(bounds.TILE_MM / np.asarray(crop.grid.spacing))).astype(int)
        tiles = len(np.unique(np.ravel_multi_index((np.argwhere(band) // tile).T,
                                                   tuple(-(-np.asarray(crop.shape) // tile))))) if band.any() else 0
        n_valid = st.validation_count(s.strictest)
        kept = int(band.sum()) * KEPT_BYTES_PER_VOXEL
        prefix = int(first.sum()) * min(st.trials, MonteCarloScorer.FIRST_PREFIX) * 4
        tables = tiles * TABLE_BYTES_PER_TRIAL * (2 * st.trials + n_valid)
        draws = (2 * st.trials + n_valid) * (m + 2) * 8
        scratch = CHUNK_PAIRS * 9 + CHUNK_VOXELS * max(st.trials, n_valid) * 4 + CHUNK_VOXELS * 3 * (m + 32) * 8 * 2
        forms = (min(FORM_CACHE_BYTES, int(band.sum()) * (24 * (m + len(model.fam)) + 4)) + 4 * n_crop
                 if model.costly_form else 0)            # trial.FormCache
        per_structure[s.name] = n_crop * CROP_BYTES_PER_VOXEL + kept + prefix + tables + draws + scratch + forms
    outputs = case.grid.n_voxels * (len(case.structures) * 5 + 6)
    at_once = sorted(per_structure.values(), reverse=True)[:max(1, workers)]
    # a worker holds its structure's mask, the target and its result besides its share
    extra = (len(at_once) - 1) * WORKER_BYTES + (len(at_once) > 1) * len(at_once) * 2 * case.grid.n_voxels
    peak = base + sum(at_once) + outputs + extra
    return {"bytes": int(peak), "per_structure": per_structure, "available": available_bytes()}


def refusal(est: dict, workers: int = 1) -> str | None:
    """Why a plan of this estimate is refused (its peak above 90 % of the available memory), with
    what to do about it; None when it fits."""
    if est["bytes"] <= 0.9 * est["available"]:
        return None
    worst = max(est["per_structure"], key=est["per_structure"].get)
    return (f"the plan needs about {est['bytes'] / 2**30:.2f} GB of memory but {est['available'] / 2**30:.2f} GB "
            f"are available (largest: structure '{worst}'); use fewer trials (simulation.trials), fewer "
            "validation_trials, crop the images to the region of surgery, or `region: target`"
            + (", or fewer worker processes" if workers > 1 else ""))


def guard(case: Case, model, source: str, workers: int = 1) -> dict:
    """Raise InputError with a hint when the estimated peak exceeds 90 % of what is available."""
    est = estimate(case, model, workers)
    why = refusal(est, workers)
    if why:
        raise InputError(source, why, "simulation.trials")
    return est


def work_estimate(case: Case) -> dict:
    """Rough work figures for `margin check`: shell sizes and voxel-trial evaluations per layer."""
    out = {}
    for s in case.structures:
        shell = ndimage.binary_dilation(s.mask, structure=structure_element(26)) & ~s.mask
        n_valid = case.settings.validation_count(s.strictest)
        out[s.name] = {"first_shell_voxels": int(shell.sum()),
                       "evaluations_per_layer": int(shell.sum()) * 2 * case.settings.trials,
                       "validation_trials": n_valid,
                       "validation_trials_floor": trials_to_certify(s.strictest, case.settings.confidence)}
    return out
