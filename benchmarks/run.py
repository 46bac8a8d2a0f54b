"""Benchmark of the margin pipeline on fixed cases: wall time per phase, throughput, peak memory and
the margins themselves (a faster but different answer shows).

    python -m benchmarks                    # every case, best of 3, table + JSON
    python benchmarks/run.py --quick        # fewer trials, one run each (a smoke test)
    python -m benchmarks --cases sphere --json out.json
    python -m benchmarks --only kernel      # just the kernel's evaluations per second

Sections
--------
* ``cases``: the real pipeline (margins.case.load_case, margins.plan.run_plan,
  margins.outputs.write_outputs into a temporary folder), each run in a fresh process so its peak
  memory (ru_maxrss) is its own. The phases are exclusive wall times, attributed by wrapping a few
  functions of the pipeline in the benchmark's own process (nothing in the package changes):
  load (load_case), sdf (crop and signed distance), sampling (shared draws, the linear form of the
  sources, pilot draws), hits (the damage kernel: per-point draws, the sum, trilinear SDF, the
  test), fail_sets (boolean rows to failing-trial sets), growth (the rest of the growth loop:
  unions, ranking, shell), certification (the rest of certification), maps (run_plan's other
  work: thickness, combined maps, per-source statistics) and writing (write_outputs).
* ``kernel``: `margins.kernel.damage_kernel` alone on a synthetic crop (10 000 voxels x 3 200
  trials), shared-only, shared + per-point Gaussian 3-D + uniform 3-D, and with a sphere family,
  for the numba kernel and the numpy fallback.
* ``scaling``: failing-trial sets of a shell (`TrialModel.fail_sets`) with the voxels doubled at
  fixed trials and the trials doubled at fixed voxels (up to 10^5 trials), with time, evaluations
  per second and the peak of traced (numpy) memory.

Cases: ``sphere`` (a 3 mm sphere, shared Gaussian + per-point Gaussian + per-point uniform),
``temporal_bone_gaussian`` (sample_cases/temporal_bone with configs/gaussian_setup.yaml),
``temporal_bone_preset`` (the same with configs/bone_attached_mastoidectomy.yaml; skipped with a
note when that file does not exist) and ``temporal_bone_preset_analytic`` (that case with
``simulation.method: analytic``: covariance propagation, then the Monte Carlo certification).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # `python benchmarks/run.py` from any folder
    sys.path.insert(0, str(ROOT))

SAMPLE = ROOT / "sample_cases" / "temporal_bone" / "case.yaml"
GAUSSIAN = ROOT / "configs" / "gaussian_setup.yaml"
PRESET = ROOT / "configs" / "bone_attached_mastoidectomy.yaml"
CASES = ("sphere", "temporal_bone_gaussian", "temporal_bone_preset", "temporal_bone_preset_analytic")
PHASES = ("load", "sdf", "sampling", "hits", "fail_sets", "growth", "certification", "maps",
          "writing")

SPHERE_BUDGET = {"sources": [
    {"type": "gaussian", "name": "setup (shared)", "sigma_mm": [0.15, 0.15, 0.22], "coupling": "shared"},
    {"type": "gaussian", "name": "deflection (per point)", "sigma_mm": 0.08, "coupling": "per_point"},
    {"type": "uniform", "name": "encoder (per point)", "half_width_mm": [0.02, 0.02, 0.02],
     "coupling": "per_point"},
]}


# --- machine -------------------------------------------------------------------------------------
def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    mem_gb = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_gb = round(int(line.split()[1]) / 2 ** 20, 1)
    except OSError:
        pass
    import numba
    import numpy

    from margins import kernel
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    return {"nproc": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "cpu": cpu, "memory_gb": mem_gb, "python": platform.python_version(),
            "numpy": numpy.__version__, "numba": numba.__version__,
            "numba_threads": numba.get_num_threads(), "kernel": kernel.backend(),
            "load_average": load, "platform": platform.platform()}


def rss_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 2 ** 20 if sys.platform == "darwin" else r / 1024


# --- phase attribution ---------------------------------------------------------------------------
class Phases:
    """Exclusive wall time per phase: wrapped functions push their phase, the innermost one counts."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self.stack: list[str] = []
        self.t = time.perf_counter()
        self.evaluations = 0
        self.kernel_calls = 0
        self._undo: list[tuple] = []

    def _switch(self):
        now = time.perf_counter()
        if self.stack:
            self.seconds[self.stack[-1]] += now - self.t
        self.t = now

    @contextmanager
    def phase(self, name: str):
        self._switch()
        self.stack.append(name)
        try:
            yield
        finally:
            self._switch()
            self.stack.pop()

    def _wrap(self, name, fn, count=False):
        @functools.wraps(fn)
        def timed(*args, **kwargs):
            if count:
                out = kwargs["out"] if "out" in kwargs else args[13]
                self.evaluations += int(out.size)
                self.kernel_calls += 1
            with self.phase(name):
                return fn(*args, **kwargs)
        return timed

    def patch(self, owner, attr: str, name: str, count=False, classmethod_=False):
        if not hasattr(owner, attr):
            return                       # the pipeline changed: that time stays with the caller
        original = owner.__dict__[attr] if isinstance(owner, type) else getattr(owner, attr)
        if classmethod_:
            new = classmethod(self._wrap(name, original.__func__))
        else:
            new = self._wrap(name, original, count)
        setattr(owner, attr, new)
        self._undo.append((owner, attr, original))

    def install(self):
        from margins import engine, plan, trial
        self.patch(engine, "make_crop", "sdf")
        self.patch(engine, "signed_distance", "sdf")
        self.patch(engine, "structure_reach", "sdf")
        self.patch(trial.ErrorModel, "reach_mm", "sdf")
        self.patch(trial.ErrorModel, "stream", "sampling")
        self.patch(trial.ErrorModel, "linear_form", "sampling")
        self.patch(trial, "point_draws", "sampling")
        self.patch(trial, "damage_kernel", "hits", count=True)
        self.patch(trial.FailSet, "from_row", "fail_sets", classmethod_=True)
        self.patch(engine, "certify", "certification")
        self.patch(plan, "grow", "growth")
        self.patch(plan, "run_plan", "maps")

    def uninstall(self):
        for owner, attr, original in reversed(self._undo):
            setattr(owner, attr, original)
        self._undo.clear()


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
    import yaml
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
        data = yaml.safe_load(SAMPLE.read_text())
        for key in ("image", "labels"):
            data[key] = str((SAMPLE.parent / data[key]).resolve())
        data["errors"] = str(errors)
        if name.endswith("_analytic"):
            data.setdefault("simulation", {})["method"] = "analytic"
            return _write_yaml(folder / "case.yaml", data), f"sample temporal bone, {errors.name}, analytic"
        return _write_yaml(folder / "case.yaml", data), f"sample temporal bone, {errors.name}"
    raise ValueError(f"unknown case {name!r} (cases: {', '.join(CASES)})")


def warm_up() -> None:
    """Load (or compile) the numba kernels so no case pays for it."""
    import numpy as np

    from margins import kernel
    fam = np.array([0, 1, 2, 3, 3, 3])
    out = np.zeros((1, 1), dtype=bool)
    kernel.damage_kernel(np.ones((1, 3)), np.zeros(1, np.uint64), np.zeros((1, 3, 1)), np.zeros((1, 1)),
                         np.zeros((1, 3, 6)), fam, np.arange(6, dtype=np.uint64), 1, 0, np.zeros(1),
                         np.zeros((3, 3, 3)), np.ones(3), np.zeros((3, 2), bool), out)
    kernel.point_draws(np.zeros(1, np.uint64), np.arange(1), fam, np.arange(6, dtype=np.uint64), 1)


def run_case(name: str, trials: int | None) -> dict:
    import numpy as np

    from margins import case as case_mod
    from margins import outputs, plan as plan_mod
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
                case = case_mod.load_case(path, trials=trials)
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
            "name": r.name, "preservation": p.structure.preservation,
            "margin_voxels": int(r.margin.sum()), "margin_mm3": round(float(r.margin.sum()) * voxel_mm3, 3),
            "iterations": int(r.iterations), "certified": bool(r.certified),
            "lower_bound": None if v is None else round(float(v.lower_bound), 6),
            "evaluations": int(r.evaluations),
            "timings": {k: round(float(s), 3) for k, s in r.timings.items()}})
    seconds = {k: round(ph.seconds.get(k, 0.0), 3) for k in PHASES}
    mc = ph.seconds["hits"] + ph.seconds["fail_sets"]
    return {"case": name, "note": note, "trials": case.settings.trials, "total_s": round(total, 3),
            "phases_s": seconds, "evaluations": ph.evaluations, "kernel_calls": ph.kernel_calls,
            "kernel_evals_per_s": ph.evaluations / ph.seconds["hits"] if ph.seconds["hits"] else None,
            "hits_and_sets_evals_per_s": ph.evaluations / mc if mc else None,
            "pipeline_evals_per_s": ph.evaluations / total,
            "cpu_s": round(cpu, 2), "cores_used": round(cpu / total, 2),
            "peak_rss_mb": round(rss_mb(), 1), "baseline_rss_mb": round(base, 1),
            "structures": structures}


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

    from margins import streams
    rng = np.random.default_rng(seed)
    n = 64
    r = np.sqrt(((np.indices((n, n, n)) - 31.5) ** 2).sum(0))
    sdf = np.ascontiguousarray((r - 12.0) * 0.3)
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
                skey=np.uint64(streams.stream_key(0, "rank")), trial0=0, thresh=np.zeros(T), sdf=sdf,
                spacing=np.full(3, 0.3), extrude=np.zeros((3, 2), dtype=bool))


def time_kernel(pr, kernel: str, repeat: int) -> tuple[float, float]:
    import numpy as np

    from margins.kernel import damage_kernel
    out = np.zeros((len(pr["idx"]), len(pr["theta"])), dtype=bool)
    args = [pr[k] for k in ("idx", "vids", "Gi", "theta", "Li", "fam", "colkey", "skey", "trial0",
                            "thresh", "sdf", "spacing", "extrude")]
    damage_kernel(*args, out, kernel=kernel)
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        damage_kernel(*args, out, kernel=kernel)
        best = min(best, time.perf_counter() - t)
    return out.size / best, float(out.mean())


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

    from margins.case import load_case
    from margins.plan import error_model
    from margins.region import make_crop, signed_distance
    from margins.trial import TrialModel
    warm_up()
    with tempfile.TemporaryDirectory(prefix="margin-bench-") as tmp:
        path, _ = build_case("sphere", Path(tmp))
        case = load_case(path)
    model = error_model(case)
    mask = case.structures[0].mask
    probe = case.grid.index_to_physical(np.argwhere(mask)[::50])
    crop = make_crop(mask, case.grid, model.reach_mm(probe) + 2 * max(case.grid.spacing))
    S = np.ascontiguousarray(mask[crop.slices])
    sdf = signed_distance(S, case.grid.spacing)
    tm = TrialModel(model, crop, sdf, case.grid)
    band = np.argwhere((sdf > 0) & (sdf < 3.0))
    band = band[np.argsort(sdf[tuple(band.T)], kind="stable")]      # nearest the structure first

    def point(P, T):
        stream = model.stream("rank", T)
        rows = band[:P]
        best = float("inf")
        for _ in range(repeat):
            t = time.perf_counter()
            sets = tm.fail_sets(rows, stream)
            best = min(best, time.perf_counter() - t)
        tracemalloc.start()
        sets = tm.fail_sets(rows, stream)
        traced = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        failing = sum(s.count for s in sets)
        return {"voxels": len(rows), "trials": T, "seconds": round(best, 4),
                "evals_per_s": len(rows) * T / best, "traced_peak_mb": round(traced / 2 ** 20, 1),
                "rss_mb": round(rss_mb(), 1), "failing_pairs": int(failing)}

    v0, t0 = (500, 2000) if quick else (1000, 10000)
    voxels = [point(v0 * 2 ** k, t0) for k in range(4 if quick else 5) if v0 * 2 ** k <= len(band)]
    tv, tt = (500, 6250) if quick else (2000, 12500)
    trials = [point(tv, tt * 2 ** k) for k in range(3 if quick else 4)]
    return {"shell_band_voxels": int(len(band)), "voxels_doubling": voxels, "trials_doubling": trials}


# --- driver --------------------------------------------------------------------------------------
def _worker(args) -> int:
    if args.worker == "kernel":
        res = run_kernel(args.repeat, args.quick)
    elif args.worker == "scaling":
        res = run_scaling(args.repeat, args.quick)
    else:
        res = run_case(args.worker, args.trials)
    print("BENCHMARK-JSON " + json.dumps(res))
    return 0


def _spawn(what: str, args, repeat: int) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", what, "--repeat", str(repeat)]
    if args.trials:
        cmd += ["--trials", str(args.trials)]
    if args.quick:
        cmd += ["--quick"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=str(ROOT))
    for line in r.stdout.splitlines():
        if line.startswith("BENCHMARK-JSON "):
            return json.loads(line[len("BENCHMARK-JSON "):])
    raise RuntimeError(f"benchmark worker {what} failed ({r.returncode}):\n{r.stderr[-4000:]}")


def _fmt_rate(v) -> str:
    return "-" if v is None else f"{v:.3g}"


def table(result: dict) -> str:
    lines = []
    m = result["machine"]
    lines.append(f"machine: {m['nproc']} CPUs ({m['cpu']}), {m['memory_gb']} GB, numba {m['numba']} "
                 f"({m['numba_threads']} threads), kernel {m['kernel']}, load average {m['load_average']}")
    if result.get("cases"):
        head = ["case", "trials"] + [p[:8] for p in PHASES] + ["total", "cores", "evals", "kernel/s",
                                                             "hits+sets/s", "pipe/s", "RSS MB"]
        rows = []
        for c in result["cases"]:
            if "skipped" in c:
                rows.append([c["case"], "skipped: " + c["skipped"]])
                continue
            rows.append([c["case"], str(c["trials"])] + [f"{c['phases_s'][p]:.2f}" for p in PHASES]
                        + [f"{c['total_s']:.2f}", f"{c['cores_used']:.2f}", f"{c['evaluations']:.3g}",
                           _fmt_rate(c["kernel_evals_per_s"]),
                           _fmt_rate(c["hits_and_sets_evals_per_s"]), _fmt_rate(c["pipeline_evals_per_s"]),
                           f"{c['peak_rss_mb']:.0f}"])
        lines.append("")
        lines.append("cases (seconds per phase, best run of %d; evaluations = point-trial pairs):"
                     % result["repeat"])
        lines.extend(_grid(head, rows))
        mrows = []
        for c in result["cases"]:
            for s in c.get("structures", []):
                mrows.append([c["case"], s["name"], str(s["preservation"]), str(s["margin_voxels"]),
                              f"{s['margin_mm3']:.1f}", str(s["iterations"]), str(s["certified"]),
                              str(s["lower_bound"])])
        if mrows:
            lines.append("")
            lines.append("margins (same seed, same numbers, whatever the kernel):")
            lines.extend(_grid(["case", "structure", "P*", "voxels", "mm3", "iter", "certified", "lower bound"],
                               mrows))
    if result.get("kernel"):
        k = result["kernel"]
        lines.append("")
        lines.append(f"kernel alone ({k['voxels']} voxels x {k['trials']} trials; evaluations per second):")
        lines.extend(_grid(["variant", "numba", "numpy fallback", "hit fraction"],
                           [[r["variant"], _fmt_rate(r["numba_evals_per_s"]), _fmt_rate(r["numpy_evals_per_s"]),
                             str(r["hit_fraction"])] for r in k["variants"]]))
    if result.get("scaling"):
        s = result["scaling"]
        for key, label in (("voxels_doubling", "shell voxels doubled"), ("trials_doubling", "trials doubled")):
            lines.append("")
            lines.append(f"scaling, {label} (TrialModel.fail_sets, sphere case):")
            lines.extend(_grid(["voxels", "trials", "seconds", "evals/s", "traced peak MB", "RSS MB"],
                               [[str(r["voxels"]), str(r["trials"]), f"{r['seconds']:.3f}",
                                 _fmt_rate(r["evals_per_s"]), f"{r['traced_peak_mb']:.1f}",
                                 f"{r['rss_mb']:.0f}"] for r in s[key]]))
    return "\n".join(lines)


def _grid(head, rows) -> list[str]:
    width = [max(len(str(r[i])) if i < len(r) else 0 for r in [head] + rows) for i in range(len(head))]
    out = ["  ".join(str(h).ljust(w) for h, w in zip(head, width))]
    for r in rows:
        if len(r) < len(head):
            out.append("  ".join(r))
        else:
            out.append("  ".join(str(v).ljust(w) for v, w in zip(r, width)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated cases (%(default)s)")
    ap.add_argument("--only", choices=("cases", "kernel", "scaling"), action="append",
                    help="run only these sections (repeatable); default all")
    ap.add_argument("--repeat", type=int, default=3, help="runs per case, the best is reported")
    ap.add_argument("--trials", type=int, default=None, help="override the cases' trial count")
    ap.add_argument("--quick", action="store_true", help="4000 trials, one run, small kernel/scaling")
    ap.add_argument("--json", type=Path, default=None, help="also write the JSON result here")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.quick:
        args.repeat = 1
        args.trials = args.trials or 4000
    if args.worker:
        return _worker(args)
    sections = args.only or ["cases", "kernel", "scaling"]
    result = {"machine": machine(), "repeat": args.repeat, "quick": args.quick}
    if "cases" in sections:
        result["cases"] = []
        for name in [c.strip() for c in args.cases.split(",") if c.strip()]:
            if name not in CASES:
                ap.error(f"unknown case {name!r} (cases: {', '.join(CASES)})")
            runs = [_spawn(name, args, 1) for _ in range(args.repeat)]
            done = [r for r in runs if "skipped" not in r]
            if not done:
                print(f"note: {name}: {runs[0]['skipped']}", file=sys.stderr)
                result["cases"].append(runs[0])
                continue
            best = min(done, key=lambda r: r["total_s"])
            best["all_totals_s"] = [r["total_s"] for r in done]
            result["cases"].append(best)
            print(f"  {name}: {best['total_s']:.1f} s (runs {best['all_totals_s']})", file=sys.stderr)
    if "kernel" in sections:
        result["kernel"] = _spawn("kernel", args, args.repeat)
    if "scaling" in sections:
        result["scaling"] = _spawn("scaling", args, args.repeat)
    text = json.dumps(result, indent=1)
    if args.json:
        args.json.write_text(text)
    print(table(result))
    print()
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
