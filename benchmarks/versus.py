"""Whole-process time of `margin plan` on the small sphere (1 mm radius, 0.1 mm voxels,
shared Gaussian 0.12 mm + per-point 0.04 mm, 10 000 trials, P* = 0.99), with the numba kernels
and with the numpy fallback (MARGIN_KERNEL=numpy: the same algorithm and random numbers), side by
side in one run: start-up, loading, planning and every output, as a user pays for them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.cases import _write_image, _write_yaml


def build(folder: Path) -> Path:
    import numpy as np
    n, h, radius = 40, 0.1, 1.0
    i = np.indices((n, n, n)) - (n - 1) / 2.0
    inside = np.sqrt((i ** 2).sum(0)) * h <= radius
    origin = (-(n - 1) / 2 * h,) * 3
    _write_image(folder / "ct.nii.gz", np.where(inside, 40, -800).astype(np.int16), (h, h, h), origin)
    _write_image(folder / "labels.nii.gz", inside.astype(np.uint8), (h, h, h), origin)
    budget = {"sources": [{"type": "gaussian", "name": "shared", "sigma_mm": 0.12, "coupling": "shared"},
                          {"type": "gaussian", "name": "per point", "sigma_mm": 0.04, "coupling": "per_point"}]}
    return _write_yaml(folder / "case.yaml", {
        "name": "sphere-small", "image": "ct.nii.gz", "labels": "labels.nii.gz",
        "structures": [{"name": "sphere", "label": 1, "preservation": 0.99}],
        "errors": budget, "simulation": {"trials": 10000, "seed": 0}})


def _plan(case: Path, out: Path, kernel: str) -> dict:
    env = {**os.environ, "MARGIN_KERNEL": kernel}
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", "from cli.app import main; main()", "plan", str(case), "--output", str(out), "--quiet"],
                   env=env, check=True, capture_output=True)
    wall = time.perf_counter() - t
    rep = json.loads((out / "report.json").read_text())
    s = rep["structures"][0]
    return {"kernel": kernel, "wall_s": round(wall, 3), "plan_s": rep["runtime_s"],
            "margin_voxels": s["margin_voxels"], "lower_bound": s["validation"]["lower_bound"]}


def run_versus() -> dict:
    with tempfile.TemporaryDirectory(prefix="margin-versus-") as tmp:
        case = build(Path(tmp))
        _plan(case, Path(tmp) / "warm", "numba")               # numba's cache, as any second run
        runs = [_plan(case, Path(tmp) / k, k) for k in ("numba", "numpy")]
    fast, slow = runs
    if (fast["margin_voxels"], fast["lower_bound"]) != (slow["margin_voxels"], slow["lower_bound"]):
        raise RuntimeError(f"the kernels disagree: {fast} vs {slow}")
    return {"runs": runs, "speedup_wall": round(slow["wall_s"] / fast["wall_s"], 2),
            "speedup_plan": round(slow["plan_s"] / fast["plan_s"], 2)}
