"""The speed targets, row by row: each a whole `margin` process as a user runs it (start-up,
loading, planning, every output), its wall time, its own peak RSS and its answers, beside the
figure it was measured at before and the target.

    python -m benchmarks --only targets                      # every row
    python -m benchmarks --only targets --rows sample,sphere_per_point
    python -m benchmarks --only targets --plain              # also the plain algorithm: margin ratios
    python -m benchmarks --only targets --tree /path/to/an/older/checkout   # the same rows, older code

With --plain, every Monte Carlo row is planned a second time with the plain algorithm (every shell
voxel ranked on all of stream A's trials, one shell step per iteration: `adaptive_ranking: false`,
`layered_growth: false`), and the margin volume of each structure is printed as a ratio to it. With
--tree the rows run with another checkout's code on the same case files (PYTHONPATH), for figures
side by side on one machine; the plain variant needs this version's settings.

Cases are built into the benchmark cache (benchmarks.cases.FINE_CACHE) once; the 0.1 mm phantom
by make_phantom.py (about 4 minutes the first time).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.cases import FINE_CACHE, ROOT, SAMPLE, build_case
from benchmarks.tables import grid

RUN = ("import resource, sys\nfrom cli.app import app\ntry:\n    app(sys.argv[1:])\nexcept SystemExit as e:\n"
       "    code = e.code\nprint('RSS-KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
       "sys.exit(code)\n")

# name: (what, the figure before (a 2-vCPU Xeon, CHANGELOG.md: the speed targets), the target, how it runs)
ROWS = {
    "fine_gaussian": ("fine 0.1 mm phantom, Gaussian, 20 000 trials, all certified", "1118 s", 180.0,
                      ("plan", "temporal_bone_fine")),
    "fine_preset": ("fine 0.1 mm phantom, bone-attached preset", "> 30 min", 300.0, ("plan", "temporal_bone_fine_preset")),
    "sample": ("sample as shipped (preset, uniform comparison included)", "170-235 s", 60.0, ("plan", "sample")),
    "sample_analytic": ("--method analytic, sample", "24-43 s", 10.0, ("plan", "sample", "--method", "analytic")),
    "fine_analytic": ("--method analytic, fine", "110 s", 60.0, ("plan", "temporal_bone_fine_analytic")),
    "sphere_per_point": ("1 mm sphere, per-point sigma 0.5 mm (5 voxels), 10 000 trials", "> 900 s (4x load)", 30.0,
                         ("plan", "sphere_per_point")),
    "sensitivity": ("margin sensitivity on the sample, default trials", "182 s", 90.0, ("sensitivity", "sample")),
    "small_sphere": ("small sphere (1 mm, 0.1 mm voxels, shared 0.12 + per-point 0.04), numpy / numba", "6x",
                     20.0, ("versus", "small_sphere")),
}


def sphere_case(folder: Path, radius_mm: float, spacing: float, n: int, budget: dict, trials: int,
                name: str) -> Path:
    """A sphere of `radius_mm` at the centre of an n^3 grid of `spacing`, P* = 0.99."""
    import numpy as np

    from benchmarks.cases import _write_image, _write_yaml
    folder.mkdir(parents=True, exist_ok=True)
    i = np.indices((n, n, n)) - (n - 1) / 2.0
    inside = np.sqrt((i ** 2).sum(0)) * spacing <= radius_mm
    origin = (-(n - 1) / 2 * spacing,) * 3
    _write_image(folder / "ct.nii.gz", np.where(inside, 40, -800).astype(np.int16), (spacing,) * 3, origin)
    _write_image(folder / "labels.nii.gz", inside.astype(np.uint8), (spacing,) * 3, origin)
    return _write_yaml(folder / "case.yaml", {
        "name": name, "image": "ct.nii.gz", "labels": "labels.nii.gz",
        "structures": [{"name": "sphere", "label": 1, "preservation": 0.99}],
        "errors": budget, "simulation": {"trials": trials, "seed": 0}})


def case_file(name: str) -> Path:
    """The case file of a row's case (built into the cache once)."""
    if name == "sample":
        return SAMPLE
    folder = FINE_CACHE / "targets" / name
    path = folder / "case.yaml"
    if path.is_file():
        return path
    if name == "sphere_per_point":     # the per-point-dominated case
        return sphere_case(folder, 1.0, 0.1, 120, {"sources": [
            {"type": "gaussian", "name": "per point", "sigma_mm": 0.5, "coupling": "per_point"}]}, 10000, name)
    if name == "small_sphere":         # numba against the numpy fallback
        return sphere_case(folder, 1.0, 0.1, 40, {"sources": [
            {"type": "gaussian", "name": "shared", "sigma_mm": 0.12, "coupling": "shared"},
            {"type": "gaussian", "name": "per point", "sigma_mm": 0.04, "coupling": "per_point"}]}, 10000, name)
    folder.mkdir(parents=True, exist_ok=True)
    built, note = build_case(name, folder)
    if built is None:
        raise RuntimeError(note)
    return built


def plain_variant(path: Path, folder: Path) -> Path:
    """The case with the plain algorithm (its paths made absolute)."""
    import yaml
    data = yaml.safe_load(path.read_text())
    for key in ("image", "labels"):
        data[key] = str((path.parent / data[key]).resolve())
    errors = data.get("errors")
    if isinstance(errors, str):
        data["errors"] = str((path.parent / errors).resolve())
    placement = data.get("placement") or {}
    if isinstance(placement.get("fiducials"), str):
        placement["fiducials"] = str((path.parent / placement["fiducials"]).resolve())
    sim = data.setdefault("simulation", {})
    sim.update({"adaptive_ranking": False, "layered_growth": False})
    out = folder / "plain.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def run_margin(args: list[str], tree: Path | None = None, env: dict | None = None) -> dict:
    """`margin ARGS` in a fresh process: wall time, peak RSS, exit code, stdout."""
    e = {**os.environ, **(env or {})}
    if tree is not None:
        e["PYTHONPATH"] = str(tree)
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", RUN, *args], capture_output=True, text=True, env=e,
                       cwd=str(tree or ROOT))
    wall = time.perf_counter() - t
    rss = next((int(line.split()[1]) for line in r.stderr.splitlines() if line.startswith("RSS-KB")), 0)
    if r.returncode not in (0, 3):
        raise RuntimeError(f"margin {' '.join(args[:2])} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return {"wall_s": round(wall, 2), "peak_rss_mb": round(rss / 1024), "exit": r.returncode, "stdout": r.stdout}


def _plan(path: Path, out: Path, extra: list[str], tree: Path | None, env: dict | None = None) -> dict:
    res = run_margin(["plan", str(path), "--output", str(out), "--force", "--quiet", *extra], tree, env)
    rep = json.loads((out / "report.json").read_text())
    res.pop("stdout")
    res["runtime_s"] = rep.get("runtime_s")
    res["all_certified"] = all(s.get("certified") for s in rep["structures"])
    res["structures"] = [{"name": s["name"], "margin_voxels": s["margin_voxels"],
                          "margin_mm3": s["margin_volume_mm3"], "certified": s["certified"],
                          "lower_bound": (s.get("validation") or {}).get("lower_bound"),
                          "iterations": s["iterations"]} for s in rep["structures"]]
    return res


def run_row(key: str, tree: Path | None = None, plain: bool = False) -> dict:
    what, before, target, how = ROWS[key]
    kind, case = how[0], how[1]
    path = case_file(case)
    with tempfile.TemporaryDirectory(prefix="margin-targets-") as tmp:
        tmp = Path(tmp)
        if kind == "plan":
            res = _plan(path, tmp / "out", list(how[2:]), tree)
            if plain and "--method" not in how:
                ref = _plan(plain_variant(path, tmp), tmp / "plain", [], tree)
                res["plain"] = ref
                res["ratios"] = {s["name"]: round(s["margin_voxels"] / p["margin_voxels"], 4) if p["margin_voxels"] else None
                                 for s, p in zip(res["structures"], ref["structures"], strict=True)}
        elif kind == "sensitivity":
            res = run_margin(["sensitivity", str(path), "--json"], tree)
            rep = json.loads(res.pop("stdout"))
            res["dominant"] = rep.get("dominant_source")
        else:                          # versus: the numpy fallback against numba, the same plan
            _plan(path, tmp / "warm", [], tree)
            fast = _plan(path, tmp / "numba", [], tree)
            slow = _plan(path, tmp / "numpy", [], tree, {"MARGIN_KERNEL": "numpy"})
            if fast["structures"] != slow["structures"]:
                raise RuntimeError(f"the kernels disagree: {fast['structures']} vs {slow['structures']}")
            res = {"wall_s": fast["wall_s"], "numpy_wall_s": slow["wall_s"], "peak_rss_mb": fast["peak_rss_mb"],
                   "speedup": round(slow["wall_s"] / fast["wall_s"], 2), "structures": fast["structures"]}
    res.update({"row": key, "what": what, "before": before, "target": target})
    return res


def run_targets(rows: list[str], tree: Path | None = None, plain: bool = False) -> list[dict]:
    with tempfile.TemporaryDirectory(prefix="margin-warm-") as tmp:       # numba's cache, as a second run
        run_margin(["plan", str(case_file("small_sphere")), "--output", tmp, "--force", "--quiet", "--trials", "500"],
                   tree)
    out = []
    for key in rows:
        res = run_row(key, tree, plain)
        print(f"  {key}: {res['wall_s']} s" + (f", {res['speedup']}x" if "speedup" in res else ""), file=sys.stderr)
        out.append(res)
    return out


def table(rows: list[dict]) -> list[str]:
    lines = ["", "targets (whole process, wall s; the figure before was measured on a 2-vCPU Xeon, CHANGELOG.md):"]
    head = ["row", "before", "now", "target", "met", "peak RSS MB", "certified", "margin ratio to plain"]
    body = []
    for r in rows:
        if "speedup" in r:
            now, met = f"{r['speedup']}x ({r['numpy_wall_s']} / {r['wall_s']} s)", r["speedup"] >= r["target"]
            tgt = f">= {r['target']:g}x"
        else:
            now, met, tgt = f"{r['wall_s']}", r["wall_s"] <= r["target"], f"<= {r['target']:g}"
        cert = "" if "structures" not in r or "speedup" in r else ("yes" if r.get("all_certified") else "NO")
        ratios = " ".join(f"{k}: {v}" for k, v in (r.get("ratios") or {}).items())
        body.append([r["row"], r["before"], now, tgt, "yes" if met else "no", str(r.get("peak_rss_mb", "")), cert, ratios])
    lines.extend(grid(head, body))
    return lines
