"""The benchmark cases, built in a temporary folder, and one timed plan of a case."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.measure import PHASES, Phases, rss_mb

ROOT = Path(__file__).resolve().parent.parent

SAMPLE = ROOT / "sample_cases" / "temporal_bone" / "case.yaml"
GAUSSIAN = ROOT / "configs" / "gaussian_setup.yaml"
PRESET = ROOT / "configs" / "bone_attached_mastoidectomy.yaml"
CASES = ("sphere", "temporal_bone_gaussian", "temporal_bone_preset", "temporal_bone_preset_analytic",
         "temporal_bone_fine", "temporal_bone_fine_preset", "temporal_bone_fine_analytic")
FINE = ("temporal_bone_fine", "temporal_bone_fine_preset", "temporal_bone_fine_analytic")
# The fine phantom (0.1 mm, the sinus with a dura sheet) is built once by make_phantom.py into this
# folder (about 4 minutes, 65 MB; not committed) and rebuilt when the generator changes.
FINE_CACHE = Path(os.environ.get("MARGIN_BENCH_CACHE", Path.home() / ".cache" / "margin-benchmarks"))
FINE_BUDGET = {"sources": [     # the plain budget of the real-bone measurement
    {"type": "gaussian", "name": "setup (shared)", "sigma_mm": [0.12, 0.12, 0.2], "coupling": "shared"},
    {"type": "gaussian", "name": "deflection (per point)", "sigma_mm": 0.05, "coupling": "per_point"},
]}

SPHERE_BUDGET = {"sources": [
    {"type": "gaussian", "name": "setup (shared)", "sigma_mm": [0.15, 0.15, 0.22], "coupling": "shared"},
    {"type": "gaussian", "name": "deflection (per point)", "sigma_mm": 0.08, "coupling": "per_point"},
    {"type": "uniform", "name": "encoder (per point)", "half_width_mm": [0.02, 0.02, 0.02],
     "coupling": "per_point"},
]}



# --- cases ---------------------------------------------------------------------------------------
def _write_yaml(path: Path, data) -> Path:
    import yaml
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _write_image(path: Path, array, spacing, origin) -> None:
    import numpy as np
    import SimpleITK as sitk
    img = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(array, (2, 1, 0))))
    img.SetSpacing(tuple(float(v) for v in spacing))
    img.SetOrigin(tuple(float(v) for v in origin))
    sitk.WriteImage(img, str(path), useCompression=True)


def build_case(name: str, folder: Path) -> tuple[Path | None, str]:
    """Write the case into `folder`; (case file, note) or (None, why it is skipped)."""
    import numpy as np
    if name == "sphere":
        n, h, radius = 72, 0.25, 3.0
        i = np.indices((n, n, n)) - (n - 1) / 2.0
        inside = np.sqrt((i ** 2).sum(0)) * h <= radius
        labels = inside.astype(np.uint8)
        ct = np.where(inside, 40, -800).astype(np.int16)
        origin = (-(n - 1) / 2 * h,) * 3
        _write_image(folder / "ct.nii.gz", ct, (h, h, h), origin)
        _write_image(folder / "labels.nii.gz", labels, (h, h, h), origin)
        data = {"name": "benchmark-sphere", "image": "ct.nii.gz", "labels": "labels.nii.gz",
                "structures": [{"name": "sphere", "label": 1, "preservation": 0.99}],
                "errors": SPHERE_BUDGET, "simulation": {"trials": 20000, "seed": 0}}
        return _write_yaml(folder / "case.yaml", data), "3 mm sphere, 0.25 mm voxels, shared + per-point"
    if name in ("temporal_bone_gaussian", "temporal_bone_preset", "temporal_bone_preset_analytic"):
        errors = GAUSSIAN if name == "temporal_bone_gaussian" else PRESET
        if not errors.exists():
            return None, f"{errors.relative_to(ROOT)} does not exist yet: case skipped"
        data = _sample_case()
        data["errors"] = str(errors)
        if name.endswith("_analytic"):
            data.setdefault("simulation", {})["method"] = "analytic"
            return _write_yaml(folder / "case.yaml", data), f"sample temporal bone, {errors.name}, analytic"
        return _write_yaml(folder / "case.yaml", data), f"sample temporal bone, {errors.name}"
    if name in FINE:
        images = fine_phantom()
        data = _sample_case()
        data["name"] = name.replace("_", "-")
        for key in ("image", "labels"):
            data[key] = str(images / f"{key if key == 'labels' else 'ct'}.nii.gz")
        data["errors"] = str(PRESET) if name == "temporal_bone_fine_preset" else FINE_BUDGET
        if name.endswith("_analytic"):
            data.setdefault("simulation", {})["method"] = "analytic"
        return _write_yaml(folder / "case.yaml", data), "temporal bone at 0.1 mm, sinus + dura"
    raise ValueError(f"unknown case {name!r} (cases: {', '.join(CASES)})")


def _sample_case() -> dict:
    """The sample case file's contents with its paths made absolute (the case is written elsewhere)."""
    import yaml
    data = yaml.safe_load(SAMPLE.read_text())
    for key in ("image", "labels"):
        data[key] = str((SAMPLE.parent / data[key]).resolve())
    if isinstance(data.get("placement", {}).get("fiducials"), str):
        data["placement"]["fiducials"] = str((SAMPLE.parent / data["placement"]["fiducials"]).resolve())
    return data


def fine_phantom() -> Path:
    """The 0.1 mm phantom's folder, built by make_phantom.py when missing or out of date."""
    import hashlib
    generator = SAMPLE.parent / "make_phantom.py"
    tag = hashlib.sha256(generator.read_bytes()).hexdigest()[:12]
    folder = FINE_CACHE / f"fine-0.1-{tag}"
    if not (folder / "labels.nii.gz").is_file():
        folder.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, str(generator), "--spacing", "0.1", "--dura", "--out", str(folder)],
                       check=True, capture_output=True)
    return folder


def warm_up() -> None:
    """Load (or compile) the numba kernels so no case pays for it: a tiny plan of every path."""
    import numpy as np

    from errormodels.base import SourceContext
    from errormodels.generic import Gaussian, GaussianConfig, Uniform, UniformConfig
    from margins.core.geometry import Grid
    from margins.engine.errormodel import ErrorModel
    from margins.engine.region import make_crop
    from margins.engine.trial import TrialModel
    grid = Grid((12, 12, 12), (0.2, 0.2, 0.2), (0.0, 0.0, 0.0), (1, 0, 0, 0, 1, 0, 0, 0, 1))
    mask = np.zeros(grid.size, bool)
    mask[5:7, 5:7, 5:7] = True
    ctx = SourceContext(grid)
    sources = [Gaussian(GaussianConfig(type="gaussian", sigma_mm=0.1, coupling="shared"), ctx),
               Gaussian(GaussianConfig(type="gaussian", sigma_mm=0.05, coupling="per_point"), ctx),
               Uniform(UniformConfig(type="uniform", half_width_mm=0.05, coupling="per_point"), ctx)]
    for burr in (0.0, 0.1):
        model = ErrorModel(sources, seed=0, burr_radius=burr)
        crop = make_crop(mask, grid, 1.0)
        tm = TrialModel(model, crop, mask[crop.slices], grid)
        rows = np.argwhere(~mask[crop.slices])[:50]
        stream = model.stream("rank", 200)
        tm.counts(rows, stream), tm.failing(rows, stream), tm.union_failures(rows, stream)


def run_case(name: str, trials: int | None) -> dict:
    import numpy as np

    from margins.case import model as case_mod
    from margins.engine import plan as plan_mod
    from margins.outputs import write as outputs
    warm_up()
    base = rss_mb()
    with tempfile.TemporaryDirectory(prefix="margin-bench-") as tmp:
        path, note = build_case(name, Path(tmp))
        if path is None:
            return {"case": name, "skipped": note}
        ph = Phases()
        ph.install()
        cpu0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        try:
            with ph.phase("load"):
                case = case_mod.load_case(path, overrides={"trials": trials})
            plan = plan_mod.run_plan(case)              # wrapped: its own work counts as "maps"
            with ph.phase("writing"):
                outputs.write_outputs(plan, Path(tmp) / "out")
        finally:
            ph.uninstall()
        total = time.perf_counter() - t0
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    structures = []
    voxel_mm3 = float(abs(np.linalg.det(case.grid.index_to_physical_matrix)))
    for p in plan.structures:
        r = p.result
        v = getattr(r, "validation", None)
        structures.append({
            "name": r.name, "preservation": p.structure.strictest,
            "margin_voxels": int(r.margin.sum()), "margin_mm3": round(float(r.margin.sum()) * voxel_mm3, 3),
            "iterations": int(r.iterations), "certified": bool(r.certified),
            "lower_bound": None if v is None else round(float(v.lower_bound), 6),
            "evaluations": int(r.evaluations), "culled": int(r.culled), "drawn": int(getattr(r, "drawn", 0)),
            "timings": {k: round(float(s), 3) for k, s in r.timings.items()}})
    seconds = {k: round(ph.seconds.get(k, 0.0), 3) for k in PHASES}
    mc = ph.seconds["hits"] + ph.seconds["fail_sets"]
    return {"case": name, "note": note, "trials": case.settings.trials, "total_s": round(total, 3),
            "phases_s": seconds, "evaluations": ph.evaluations, "kernel_calls": ph.kernel_calls,
            "culled": int(sum(p.result.culled for p in plan.structures)),
            "drawn": int(sum(getattr(p.result, "drawn", 0) for p in plan.structures)),
            "kernel_evals_per_s": ph.evaluations / ph.seconds["hits"] if ph.seconds["hits"] else None,
            "hits_and_sets_evals_per_s": ph.evaluations / mc if mc else None,
            "pipeline_evals_per_s": ph.evaluations / total,
            "cpu_s": round(cpu, 2), "cores_used": round(cpu / total, 2),
            "peak_rss_mb": round(rss_mb(), 1), "baseline_rss_mb": round(base, 1),
            "structures": structures}
