"""Whole-process time of `margin trajectory` on the cochlear-access phantom (0.1 mm,
sample_cases/cochlear_access), as the README runs it: one trajectory verified (entry_planned), and
the search within 2 mm of it (every entry ranked on 10 000 trials, five certified). Each run in a
fresh process: wall time, its own peak RSS, and the answers (per structure, and the search's best
entry), so a faster but different result shows."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CASE = ROOT / "sample_cases" / "cochlear_access"
RUN = ("import resource, sys\nfrom cli.app import app\ntry:\n    app(sys.argv[1:])\nexcept SystemExit as e:\n"
       "    code = e.code\nprint('RSS-KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
       "sys.exit(code)\n")


def _run(args: list[str]) -> dict:
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", RUN, "trajectory", *args, "--json"], capture_output=True, text=True,
                       cwd=str(ROOT))
    wall = time.perf_counter() - t
    if r.returncode not in (0, 3):
        raise RuntimeError(f"margin trajectory failed ({r.returncode}):\n{r.stderr[-3000:]}")
    rss = next(int(line.split()[1]) for line in r.stderr.splitlines() if line.startswith("RSS-KB"))
    rep = json.loads(r.stdout)
    t0 = rep["trajectory"]
    out = {"wall_s": round(wall, 2), "exit": r.returncode, "peak_rss_mb": round(rss / 1024),
           "entry_mm": t0["entry_mm"], "risk_share": t0["risk_share"],
           "structures": [{k: s[k] for k in ("name", "estimate", "lower_bound", "wall_clearance_mm", "trials",
                                             "evaluated_voxels")} for s in t0["structures"]]}
    if "search" in rep:
        out["candidates"] = rep["search"]["candidates"]
    return out


def run_trajectory() -> dict:
    base = [str(CASE / "case.yaml"), "--points", str(CASE / "points.mrk.json"), "--entry", "entry_planned",
            "--target", "round_window", "--diameter", "1.5"]
    with tempfile.TemporaryDirectory(prefix="margin-trajectory-") as tmp:
        _run(base + ["-o", f"{tmp}/warm"])                    # numba's cache, as any second run
        single = _run(base + ["-o", f"{tmp}/single"])
        search = _run(base + ["--search", "2", "-o", f"{tmp}/search"])
    return {"single": single, "search": search}


def table(res: dict) -> list[str]:
    lines = ["", "margin trajectory, cochlear-access phantom (whole process; wall s, peak RSS MB):"]
    for key in ("single", "search"):
        r = res[key]
        extra = f", {r['candidates']} entries" if "candidates" in r else ""
        lines.append(f"  {key}: {r['wall_s']} s, {r['peak_rss_mb']} MB, exit {r['exit']}{extra}; entry "
                     f"{r['entry_mm']}, risk share {r['risk_share']}")
        for s in r["structures"]:
            lines.append(f"    {s['name']}: {s['estimate']} (bound {s['lower_bound']}, {s['trials']} trials, "
                         f"{s['evaluated_voxels']} voxels), clearance {s['wall_clearance_mm']} mm")
    return lines
