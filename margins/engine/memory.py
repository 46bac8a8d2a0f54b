"""Work and memory of a plan, estimated before the heavy work: figures for `margin check`, and a
guard that refuses what cannot fit.

The estimate is the peak resident memory of the whole process, deliberately on the high side:

* the process itself (`BASELINE_BYTES`): the interpreter, its libraries, the kernels loaded from
  numba's cache and the report's rendering; where that cache holds no code for the kernels (a
  first run, or one after an edit of their module: `kernels_compiled`), numba compiles them while
  the first structure grows (in every process that grows structures): its working memory
  (`COMPILE_BYTES`) beside that structure's share, and what it leaves behind (`COMPILED_BYTES`)
  for the rest of the plan, whichever is larger;
* the images and masks already loaded, and the draws of every stream a structure asks for (the
  model's DrawMemo keeps them for the next);
* per structure (planned one after another) its crop's arrays, the bookkeeping of every voxel of
  the drillable band within the error reach (each kept on the stopping stream), the failing trials
  of the first shell on the stopping stream's first prefix, the culling tables of every tile the
  band touches on the three streams, the per-stream draws, the kernel's scratch (the candidate
  lists' at the largest of any structure: it is kept between them) and, for a costly budget, the
  linear forms of the band its cache keeps (grown by doubling, the old arrays beside the new);
  with `method: analytic` no ranking or stopping stream, but the larger of the preview's moments
  of the band (a chunk of `analytic.CHUNK` voxels at a time: their forms and the budget's own
  scratch building them, `LINEAR_FORM_TEMP` forms: 2.6 measured for the robot) and the
  certification beside the full cache;
* then the full-grid outputs.

Measured (the peak resident memory, ru_maxrss, of `margin plan` in a fresh process on a 2-core
machine, numba's cache warm; MB = 2^20 bytes): the interpreter alone 14 MB, with every import
(cli, engine, outputs) 268, after a 24^3 plan's growth (its kernels loaded) 341 (a worker process:
`WORKER_BYTES`), after its outputs and report 417 (`BASELINE_BYTES`). A first run, the cache
cold: the tiny case's `margin plan` 1935 MB (estimated 1988: `COMPILE_BYTES`); the 64^3 sphere's
analytic growth (no outputs) 1991 MB at its peak, 1286 after it against 441 from the cache
(`COMPILED_BYTES`). Plans, measured / estimated (the cache warm):

    tests' tiny case (casekit, 24^3, 400 trials)          monte_carlo    417 /  452
    64^3 sphere, Gaussian budget, 20000 trials            monte_carlo    549 /  806
                                                          analytic       479 /  764
    sample_cases/temporal_bone, one structure alone:
      chorda tympani, 2000 trials                         analytic       551 /  723
      chorda tympani, 20000 trials                        monte_carlo    750 /  964
      facial nerve (50000 validation trials)              monte_carlo   1036 / 1474
                                                          analytic      1036 / 1495
      external auditory canal                             monte_carlo   1095 / 1386
                                                          analytic       975 / 1291
      sigmoid sinus                                       monte_carlo   1458 / 1941
                                                          analytic      1721 / 2141
    sample_cases/temporal_bone (4 structures)             monte_carlo   1651 / 2298
                                                          analytic      2019 / 2499

The limit is the memory available now (`MemAvailable`), or `MARGIN_MEMORY_LIMIT_GB`.
"""

from __future__ import annotations

import os

import numpy as np
from scipy import ndimage

from margins.case.model import Case
from margins.core.binomial import trials_to_certify
from margins.core.exceptions import InputError

from . import analytic, bounds, cells, kernel
from .errormodel import DrawMemo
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
BASELINE_BYTES = 420 * 2 ** 20  # this process: the same, and the report's rendering (module docstring)
COMPILE_BYTES = 1536 * 2 ** 20  # numba compiling the kernels (a cold cache), in each process that grows
COMPILED_BYTES = 860 * 2 ** 20  # ... and what that process keeps afterwards beyond a load from the cache
LINEAR_FORM_TEMP = 3.0          # a budget's linear form's own scratch, in forms (G, L) of its points
ANALYTIC_CROP_BYTES = 26        # the analytic scorer per crop voxel: slot, whitened distance, risk, flags
ANALYTIC_BAND_BYTES = 50        # ... per band voxel: clearance and spreads (grown by concatenation)


def kernels_compiled(method: str = "monte_carlo") -> bool:
    """Whether numba's cache holds this machine's code of the engine's kernels for their present
    source; if not (a first run, or one after an edit of their module), the plan compiles them
    (`estimate`: COMPILE_BYTES, COMPILED_BYTES). True without numba, or where its cache cannot be read."""
    dispatchers = [getattr(kernel, "_damage_numba", None)]
    if method == "analytic":
        dispatchers.append(analytic._log_phi_sum)
    try:
        from numba.core.registry import cpu_target
        codegen = cpu_target.target_context.codegen()
        for d in dispatchers:
            cache = getattr(d, "_cache", None)
            if cache is None or not hasattr(cache, "_cache_file"):      # no numba, or no cache
                continue
            want = cache._index_key(None, codegen)[1:]                   # this machine, this bytecode
            if not any(key[1:] == want for key in cache._cache_file._load_index()):
                return False
    except Exception:            # numba's cache layout is not public: read it where it can be read
        return True
    return True


def form_cache_peak(n_voxels: int, per_voxel: int, step: int, more: bool = False) -> int:
    """The most bytes trial.FormCache holds for `n_voxels` forms of `per_voxel` bytes stored up to
    `step` at a time: its arrays grow by doubling (from 1024, up to its cap), the old ones alive
    while the new ones fill. `more`: a few voxels beyond them join later (one more doubling)."""
    cap = FORM_CACHE_BYTES // per_voxel
    size = peak = stored = 0
    while stored < min(n_voxels + more, cap):
        stored = min(stored + step, n_voxels, cap) if stored < min(n_voxels, cap) else stored + 1
        if stored > size:
            new = min(cap, max(stored, 2 * size, 1024))
            peak, size = max(peak, size + new), new
    return peak * per_voxel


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
    trial_bytes = (m + 2 + 36 * (model.mount_source is not None)) * 8   # a stream's trial: theta, shift, mount
    streams = {("pilot", 4000), ("rank", st.trials)} | ({("stop", st.trials)} if st.method == "monte_carlo" else set())
    lists = 0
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
        n_band = int(band.sum())
        kept = n_band * KEPT_BYTES_PER_VOXEL
        prefix = int(first.sum()) * min(st.trials, MonteCarloScorer.FIRST_PREFIX) * 4
        tables = tiles * TABLE_BYTES_PER_TRIAL * (2 * st.trials + n_valid)
        draws = (2 * st.trials + n_valid) * trial_bytes
        streams |= {("certify", n_valid)}
        chunk = min(CHUNK_VOXELS, max(1, n_band))          # voxels per kernel batch, and their pairs
        # the candidate lists' scratch is kept between batches and structures (culling._SCRATCH):
        # the process holds the largest of any structure
        lists = max(lists, chunk * max(st.trials, n_valid) * 4)
        scratch = min(CHUNK_PAIRS, chunk * max(st.trials, n_valid)) * 9 + chunk * 3 * (m + 32) * 8 * 2
        form = 24 * (m + len(model.fam))                   # a voxel's linear form (G, L)
        cached = model.costly_form                         # trial.FormCache
        work = scratch + (form_cache_peak(n_band, form + 4, CHUNK_VOXELS) + 4 * n_crop if cached else 0)
        if st.method == "analytic":
            # no ranking or stopping streams (certification only): at most the preview's moments of
            # the whole band, a chunk at a time (a chunk's forms, its budget's scratch, the chunks
            # before it in the cache), or the certification's scratch beside the full cache
            k = min(n_band, analytic.CHUNK)
            kept = prefix = 0
            tables = tiles * TABLE_BYTES_PER_TRIAL * n_valid
            moments = int((1 + LINEAR_FORM_TEMP) * k * form)
            if cached:
                moments += form_cache_peak(n_band - k, form + 4, analytic.CHUNK)
                scratch += form_cache_peak(n_band, form + 4, analytic.CHUNK, more=True)   # shells beyond the band
            work = (n_crop * (ANALYTIC_CROP_BYTES + 4 * cached) + n_band * ANALYTIC_BAND_BYTES + max(scratch, moments))
        per_structure[s.name] = n_crop * CROP_BYTES_PER_VOXEL + kept + prefix + tables + draws + work
    outputs = case.grid.n_voxels * (len(case.structures) * 5 + 6)
    # the draws of every stream any structure asked for stay in the model's memo (DrawMemo), up to its cap
    memo = min(DrawMemo.CAP_BYTES, sum(n for _, n in streams) * trial_bytes)
    per_structure = {name: share + lists for name, share in per_structure.items()}
    at_once = sorted(per_structure.values(), reverse=True)[:max(1, workers)]
    # a worker holds its structure's mask, the target and its result besides its share
    extra = (len(at_once) - 1) * WORKER_BYTES + (len(at_once) > 1) * len(at_once) * 2 * case.grid.n_voxels
    warm = BASELINE_BYTES + base + memo + sum(at_once) + outputs + extra
    peak = warm
    if not kernels_compiled(st.method):
        # numba compiles while the first structure grows (with workers, each one's first): its
        # working memory beside that structure's share; afterwards the process keeps COMPILED_BYTES
        n = len(at_once)
        first = per_structure[case.structures[0].name] if n == 1 else sum(at_once)
        peak = max(warm + n * COMPILED_BYTES, warm - sum(at_once) - outputs + first + n * COMPILE_BYTES)
    return {"bytes": int(peak), "per_structure": per_structure, "available": available_bytes(),
            "baseline": BASELINE_BYTES, "compile": int(peak - warm)}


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
