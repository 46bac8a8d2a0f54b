"""The damage kernel alone (every pair, no culling), and the scaling of failing-trial sets (with
culling, as the engine runs) with voxels and trials."""

from __future__ import annotations

import tempfile
import time
import tracemalloc
from pathlib import Path

from benchmarks.cases import build_case, warm_up
from benchmarks.measure import rss_mb

# --- kernel alone --------------------------------------------------------------------------------
KERNEL_VARIANTS = {   # label: (per-point family codes, shared dimensions)
    "shared-only": ((), 3),
    "shared+normal3+uniform3": ((0, 0, 0, 1, 1, 1), 3),
    "shared+normal3+uniform3+sphere": ((0, 0, 0, 1, 1, 1, 3, 3, 3), 3),
    # like the bone-attached preset: 62 shared parameters (registration, distortion, robot; about a
    # third of the sensitivities non-zero), per-point signs, uniforms and a sphere
    "preset-like (62 shared, 13 per-point)": ((2, 2, 2, 1, 1, 1, 1, 1, 1, 1, 3, 3, 3), 62),
}


def kernel_problem(fams, P=10000, T=3200, m=3, seed=0):
    """A 64^3 sphere SDF, P voxels in a shell around it, m shared dimensions (Gaussian) and the
    given per-point columns; errors of a few tenths of a voxel to a few voxels."""
    import numpy as np

    from margins.engine import streams
    from margins.engine.cells import signed_distance
    rng = np.random.default_rng(seed)
    n = 64
    r = np.sqrt(((np.indices((n, n, n)) - 31.5) ** 2).sum(0))
    structure = r <= 12.0
    sd = signed_distance(structure, (0.3, 0.3, 0.3))
    idx = np.argwhere(np.abs(r - 14.0) < 1.0)[:P].astype(float)
    P = len(idx)
    Gi = np.zeros((P, 3, m))
    if m <= 3:
        for a in range(m):
            Gi[:, a, a] = 0.5
    else:
        Gi[:, :, :] = rng.normal(0, 0.5 / np.sqrt(m / 3), (1, 3, m)) * (rng.random((1, 3, m)) < 1 / 3)
    d = len(fams)
    Li = np.zeros((P, 3, d))
    for c in range(d):
        Li[:, c % 3, c] = 0.2
    return dict(idx=idx, vids=(np.arange(P) * 7 + 3).astype(np.uint64), Gi=Gi,
                theta=rng.standard_normal((T, m)), Li=Li, fam=np.array(fams, dtype=np.int64),
                colkey=np.array([streams.column_key(0, 0, c) for c in range(d)], dtype=np.uint64),
                skey=np.uint64(streams.stream_key(0, "rank")), trial0=0, thresh=np.zeros(T),
                cells=structure.astype(np.uint8), sd=sd, spacing=np.full(3, 0.3),
                extrude=np.zeros((3, 2), dtype=bool))


def time_kernel(pr, kernel: str, repeat: int) -> tuple[float, float]:

    from margins.engine.culling import all_trials
    from margins.engine.kernel import PAIRS, damage_kernel
    cands = all_trials(len(pr["idx"]), (0, len(pr["theta"])))
    args = [pr[k] for k in ("idx", "vids", "Gi", "theta", "Li", "fam", "colkey", "skey", "trial0",
                            "thresh", "cells", "sd", "spacing", "extrude")]
    out = damage_kernel(*args, cands, PAIRS, kernel=kernel)
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        damage_kernel(*args, cands, PAIRS, kernel=kernel)
        best = min(best, time.perf_counter() - t)
    return cands.pairs / best, float(out.mean())


def run_kernel(repeat: int, quick: bool) -> dict:
    warm_up()
    rows = []
    for label, (fams, m) in KERNEL_VARIANTS.items():
        rate, hit = time_kernel(kernel_problem(fams, T=800 if quick else 3200, m=m), "numba", repeat)
        rate_np, _ = time_kernel(kernel_problem(fams, P=500, T=800 if quick else 3200, m=m), "numpy",
                                 max(1, repeat // 3))
        rows.append({"variant": label, "numba_evals_per_s": rate, "numpy_evals_per_s": rate_np,
                     "hit_fraction": round(hit, 5)})
    return {"voxels": 10000, "trials": 800 if quick else 3200, "variants": rows}


# --- scaling -------------------------------------------------------------------------------------
def run_scaling(repeat: int, quick: bool) -> dict:
    import numpy as np

    from margins.case.model import load_case
    from margins.engine.plan import error_model
    from margins.engine.region import case_structure_region
    warm_up()
    with tempfile.TemporaryDirectory(prefix="margin-bench-") as tmp:
        path, _ = build_case("sphere", Path(tmp))
        case = load_case(path)
    model = error_model(case)
    tm = case_structure_region(case, case.structures[0], model).tm
    sdf = tm.sd
    band = np.argwhere((sdf > 0) & (sdf < 3.0))
    band = band[np.argsort(sdf[tuple(band.T)], kind="stable")]      # nearest the structure first

    def point(P, T):
        stream = model.stream("rank", T)
        rows = band[:P]
        best = float("inf")
        for _ in range(repeat):
            t = time.perf_counter()
            tm.failing(rows, stream)
            best = min(best, time.perf_counter() - t)
        tracemalloc.start()
        ptr, _ = tm.failing(rows, stream)
        traced = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        failing = int(ptr[-1])
        return {"voxels": len(rows), "trials": T, "seconds": round(best, 4),
                "evals_per_s": len(rows) * T / best, "traced_peak_mb": round(traced / 2 ** 20, 1),
                "rss_mb": round(rss_mb(), 1), "failing_pairs": int(failing)}

    v0, t0 = (500, 2000) if quick else (1000, 10000)
    voxels = [point(v0 * 2 ** k, t0) for k in range(4 if quick else 5) if v0 * 2 ** k <= len(band)]
    tv, tt = (500, 6250) if quick else (2000, 12500)
    trials = [point(tv, tt * 2 ** k) for k in range(3 if quick else 4)]
    return {"shell_band_voxels": int(len(band)), "voxels_doubling": voxels, "trials_doubling": trials}
