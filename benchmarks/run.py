"""Benchmark of the margin pipeline on fixed cases: wall time per phase, throughput, peak memory and
the margins themselves (a faster but different answer shows).

    python -m benchmarks                    # every case, best of 3, table + JSON
    python benchmarks/run.py --quick        # fewer trials, one run each (a smoke test)
    python -m benchmarks --cases sphere --json out.json
    python -m benchmarks --only kernel      # just the kernel's evaluations per second
    python -m benchmarks --only cases --cases temporal_bone_fine --repeat 1   # the 0.1 mm phantom

Sections
--------
* ``cases``: the real pipeline (margins.case.model.load_case, margins.engine.plan.run_plan,
  margins.outputs.write.write_outputs into a temporary folder), each run in a fresh process so its peak
  memory (ru_maxrss) is its own. The phases are exclusive wall times, attributed by wrapping a few
  functions of the pipeline in the benchmark's own process (nothing in the package changes):
  load (load_case), sdf (crop and signed distance), sampling (shared draws, the linear form of the
  sources, pilot draws), hits (the damage kernel: per-point draws, the sum, trilinear SDF, the
  test), fail_sets (boolean rows to failing-trial sets), growth (the rest of the growth loop:
  unions, ranking, shell), certification (the rest of certification), maps (run_plan's own
  work outside growth) and writing (write_outputs, which also derives the full-grid maps,
  thickness and per-source statistics on first use).
* ``kernel``: `margins.engine.kernel.damage_kernel` alone on a synthetic crop (10 000 voxels x 3 200
  trials), shared-only, shared + per-point Gaussian 3-D + uniform 3-D, and with a sphere family,
  for the numba kernel and the numpy fallback.
* ``versus``: `margin plan` as a user runs it (whole process) on the small sphere (1 mm,
  0.1 mm voxels, 10 000 trials), with the numba kernels and with the numpy fallback
  (MARGIN_KERNEL=numpy), side by side (benchmarks/versus.py).
* ``trajectory``: `margin trajectory` as the README runs it on the 0.1 mm cochlear-access phantom,
  one path and the search, each a fresh process (benchmarks/trajectory.py).
* ``scaling``: failing-trial sets of a shell (`TrialModel.failing`) with the voxels doubled at
  fixed trials and the trials doubled at fixed voxels (up to 10^5 trials), with time, evaluations
  per second and the peak of traced (numpy) memory.

Cases: ``sphere`` (a 3 mm sphere, shared Gaussian + per-point Gaussian + per-point uniform),
``temporal_bone_gaussian`` (sample_cases/temporal_bone with configs/gaussian_setup.yaml),
``temporal_bone_preset`` (the same with configs/bone_attached_mastoidectomy.yaml; skipped with a
note when that file does not exist) and ``temporal_bone_preset_analytic`` (that case with
``simulation.method: analytic``: covariance propagation, then the Monte Carlo certification).
On request (``--cases``), the same anatomy at 0.1 mm with the sinus extended by a dura sheet
(`make_phantom.py --spacing 0.1 --dura`, built once into ~/.cache/margin-benchmarks or
$MARGIN_BENCH_CACHE): ``temporal_bone_fine`` (shared Gaussian [0.12, 0.12, 0.2] mm + per-point
0.05 mm), ``temporal_bone_fine_preset`` (the bone-attached preset), ``temporal_bone_fine_analytic``.
The phase ``culling`` is the candidate selection; ``culled`` counts pairs never evaluated.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:          # `python benchmarks/run.py` from any folder
    sys.path.insert(0, str(ROOT))

from benchmarks.cases import CASES, FINE, run_case  # noqa: E402
from benchmarks.kernels import run_kernel, run_scaling  # noqa: E402
from benchmarks.measure import PHASES, machine  # noqa: E402
from benchmarks.tables import grid as _grid  # noqa: E402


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
        head = ["case", "trials"] + [p[:8] for p in PHASES] + ["total", "cores", "evals", "culled", "drawn", "kernel/s",
                                                             "hits+sets/s", "pipe/s", "RSS MB"]
        rows = []
        for c in result["cases"]:
            if "skipped" in c:
                rows.append([c["case"], "skipped: " + c["skipped"]])
                continue
            rows.append([c["case"], str(c["trials"])] + [f"{c['phases_s'][p]:.2f}" for p in PHASES]
                        + [f"{c['total_s']:.2f}", f"{c['cores_used']:.2f}", f"{c['evaluations']:.3g}",
                           f"{c.get('culled', 0):.3g}", f"{c.get('drawn', 0):.3g}", _fmt_rate(c["kernel_evals_per_s"]),
                           _fmt_rate(c["hits_and_sets_evals_per_s"]), _fmt_rate(c["pipeline_evals_per_s"]),
                           f"{c['peak_rss_mb']:.0f}"])
        lines.append("")
        lines.append(f"cases (seconds per phase, best run of {result['repeat']}; evaluations = point-trial pairs):")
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
            lines.append(f"scaling, {label} (TrialModel.failing, culled, sphere case):")
            lines.extend(_grid(["voxels", "trials", "seconds", "evals/s", "traced peak MB", "RSS MB"],
                               [[str(r["voxels"]), str(r["trials"]), f"{r['seconds']:.3f}",
                                 _fmt_rate(r["evals_per_s"]), f"{r['traced_peak_mb']:.1f}",
                                 f"{r['rss_mb']:.0f}"] for r in s[key]]))
    if result.get("trajectory"):
        from benchmarks.trajectory import table as trajectory_table
        lines.extend(trajectory_table(result["trajectory"]))
    if result.get("targets"):
        from benchmarks.targets import table as targets_table
        lines.extend(targets_table(result["targets"]))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default=",".join(c for c in CASES if c not in FINE),
                    help="comma-separated cases (%(default)s; also: " + ", ".join(FINE) + ", at 0.1 mm)")
    ap.add_argument("--only", choices=("cases", "kernel", "scaling", "versus", "trajectory", "targets"), action="append",
                    help="run only these sections (repeatable); default all")
    ap.add_argument("--repeat", type=int, default=3, help="runs per case, the best is reported")
    ap.add_argument("--trials", type=int, default=None, help="override the cases' trial count")
    ap.add_argument("--quick", action="store_true", help="4000 trials, one run, small kernel/scaling")
    ap.add_argument("--json", type=Path, default=None, help="also write the JSON result here")
    ap.add_argument("--rows", default=None, help="targets: comma-separated rows (default all: "
                    "fine_gaussian, fine_preset, sample, sample_analytic, fine_analytic, sphere_per_point, "
                    "sensitivity, small_sphere)")
    ap.add_argument("--plain", action="store_true", help="targets: also plan with the plain algorithm (margin ratios)")
    ap.add_argument("--tree", type=Path, default=None, help="targets: run another checkout's code on the same cases")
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
    if "versus" in sections:
        from benchmarks.versus import run_versus
        result["versus"] = run_versus()
        print(f"  versus: numba {result['versus']['runs'][0]['wall_s']} s, numpy "
              f"{result['versus']['runs'][1]['wall_s']} s wall: {result['versus']['speedup_wall']}x", file=sys.stderr)
    if "targets" in sections:
        from benchmarks.targets import ROWS, run_targets
        rows = [r.strip() for r in (args.rows or ",".join(ROWS)).split(",") if r.strip()]
        unknown = [r for r in rows if r not in ROWS]
        if unknown:
            ap.error(f"unknown rows {unknown} (rows: {', '.join(ROWS)})")
        result["targets"] = run_targets(rows, args.tree, args.plain)
    if "trajectory" in sections:
        from benchmarks.trajectory import run_trajectory
        result["trajectory"] = run_trajectory()
        print(f"  trajectory: {result['trajectory']['single']['wall_s']} s one path, "
              f"{result['trajectory']['search']['wall_s']} s the search", file=sys.stderr)
    text = json.dumps(result, indent=1)
    if args.json:
        args.json.write_text(text)
    print(table(result))
    print()
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
