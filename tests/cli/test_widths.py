"""Every printing command at 60, 80 and 120 columns (issue 27): at 80 columns `errors` showed
`0.…`, `verify` `0.921…`, `trajectory` `0.8…`, `check` cut names and headings, `sensitivity` cut
at 100, and the plan summary stacked even at 120. Now every table goes through cli.tables: no
`…` anywhere, no line wider than the console (but the lines kept whole for copying a path), and
every figure of the command's JSON (or of the file it wrote) appears in the text as printed.

Each (command, width) is run in process with the output console forced to the width (a real
terminal gets its width from rich: the same code path). The commands that plan compute once: at
the next widths their library call returns the first run's result, so only the printing runs again.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from contextlib import contextmanager

import numpy as np
import pytest
from rich.cells import cell_len
from typer.testing import CliRunner

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
from cli import console
from cli.app import app
from margins.characterise.scanner import phantom_points, simulate_scan
from margins.core.points import write_points_csv

WIDTHS = (60, 80, 120)
NAME = "external_auditory_canal"         # the sample cases' longest structure name
BUDGET = {"sources": [{"type": "gaussian", "name": "setup", "sigma_mm": 0.3, "coupling": "shared"},
                      {"type": "uniform", "name": "jitter", "half_width_mm": 0.05, "coupling": "per_point"}]}
LIGHT = {**ck.DEFAULT_SIMULATION, "trials": 200, "validation_trials": 500}   # sensitivity, batch, sweep
TRAJECTORY = ["--entry", "0.5,-26,13.5", "--target", "0.5,-26,9", "--diameter", "1"]   # down into the target block
# The library calls of the commands that plan, computed at the first width only.
COMPUTE = {"plan": ("margins.service", "plan_case"), "search": ("margins.certify.trajectory", "run_trajectory"),
           "sensitivity": ("margins.studies.sensitivity", "sensitivity_case"),
           "batch": ("margins.studies.batch", "run_batch"), "sweep": ("margins.studies.sweep", "run_sweep")}
# Lines printed whole (soft wrap) so that a path can be copied; only they may be wider.
WHOLE = ("outputs: ", "open: ", "  or: ", "written: ", "table: ", "variants (#): ")

runner = CliRunner()


@contextmanager
def columns(width: int):
    was = console.out.width
    console.out.width = width
    try:
        yield
    finally:
        console.out.width = was


def invoke(*args) -> str:
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == 0, r.output
    return r.stdout


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The tiny case (two sources, nested levels, a long structure name), a lighter one (one level,
    fewer trials: for the commands that plan it again and again) and the tools' points."""
    root = tmp_path_factory.mktemp("widths")
    case = ck.write_case(root / "case", budget=BUDGET, structures=[{"name": NAME, "label": ck.SPHERE_LABEL,
                                                                    "preservation": [0.8, 0.9]}])
    ck.write_case(root / "light", budget=BUDGET, simulation=LIGHT,
                  structures=[{"name": NAME, "label": ck.SPHERE_LABEL, "preservation": 0.9}])
    write_points_csv(root / "fid.csv", [[0.0, 0, 0], [80, 0, 0], [0, 60, 10], [10, 20, 70], [50, 50, 50]])
    write_points_csv(root / "tg.csv", [[20.0, 20, 20], [180, -30, 40]], ["cochlea", "far"])
    names, x = phantom_points()
    write_points_csv(root / "ph.csv", x, names)
    rng = np.random.default_rng(0)
    a = np.array([[1.002, 0.0004, 0], [0.0004, 0.999, 0], [0, 0, 1.001]])
    for i in range(2):
        write_points_csv(root / f"scan{i}.csv", simulate_scan(x, a, rng, 0.1), names)
    return root, case


class Words(str):
    """A phrase of prose (it may wrap): looked for in the text with its white space made one space."""


def _xyz(p):
    return ", ".join(f"{v:.2f}" for v in p)


def plan_figures(root, case, w):
    rep = json.loads((root / "plan" / "report.json").read_text())
    out = []
    for s in rep["structures"]:
        for lv in [s, *(s.get("levels") or [])]:
            v = lv["validation"]
            out += [s["name"], f"{lv['preservation_estimate']:.5f}", f"{v['estimate']:.5f} ({v['lower_bound']:.5f}, "
                    f"{v['trials']})", f"{lv['margin_volume_mm3']:.2f}", f"{lv['iterations']}",
                    " / ".join(f"{lv['thickness_mm'][k]:.2f}" for k in ("min", "median", "max"))]
        out += [f"{s['target_overlap_mm3']:.2f}", Words(f"penalty eta = {s['penalty']['eta']:.4g}")]
    return out


def check_figures(root, case, w):
    n = int((ck.label_array() == ck.SPHERE_LABEL).sum())
    return [NAME, str(n), f"{n * np.prod(ck.SPACING):.2f}", "0.9", "setup", "jitter", "per_point",
            Words("target 720 voxels")]


def errors_figures(root, case, w):
    table = json.loads(invoke("errors", case, "--trials", 400, "--json"))
    out = []
    for entry in table:
        out.append(entry["structure"])
        for r in entry["sources"]:
            out += [r["name"], r["coupling"], f"{r['rms_mm']:.3f}", f"{r['mean_mm']:.3f}", f"{100 * r['share']:.0f} %",
                    "/".join(f"{v:.3f}" for v in r["principal_std_mm"]), f"{r['anisotropy']:.2f}",
                    f"{100 * r['share_first_two']:.0f} %"]
    return out


def verify_figures(root, case, w):
    rep = json.loads((root / f"verify{w}" / "verify.json").read_text())
    out = [Words(f"{rep['plan_voxels']} voxels"), Words(f"{rep['plan_volume_mm3']:.1f} mm³")]
    for s in rep["structures"]:
        out += [s["name"], f"{s['estimate']:.5f}", f"{s['lower_bound']:.5f}", f"{s['trials']}",
                f"{s['closest_mm']:.2f}", f"{s['plan_voxels_inside']}"]
    return out


def trajectory_figures(root, case, w, folder="trajectory"):
    rep = json.loads((root / f"{folder}{w}" / "trajectory.json").read_text())
    t = rep["trajectory"]
    out = [Words(f"risk share {t['risk_share']:.3f}"), Words(f"{t['length_mm']:.1f} mm from")]
    for s in t["structures"]:
        out += [s["name"], f"{s['estimate']:.5f}", f"{s['lower_bound']:.5f}", f"{s['trials']}",
                f"{s['wall_clearance_mm']:.2f}", f"{s['tunnel_voxels_inside']}"]
    for d in (rep.get("search") or {}).get("finalists_ranked", []):
        worst = next(r for r in d["structures"] if r["name"] == d["worst_structure"])
        out += [_xyz(d["entry_mm"]), f"{d['risk_share']:.3f}", f"{worst['lower_bound']:.5f}",
                f"{d['min_clearance_mm']:.2f}"]
    return out


def search_figures(root, case, w):
    figures = trajectory_figures(root, case, "", "search")
    assert len(figures) > 8 + 6          # the finalists' too
    return figures


def sensitivity_figures(root, case, w):
    from margins.studies.sensitivity import ranked_rows
    res = json.loads((root / "sensitivity" / "sensitivity.json").read_text())
    out = []
    for s in [r["structure"] for r in res["variants"][0]["structures"]]:
        for r in ranked_rows(res, s):
            out += [r["variant"], f"{r['margin_volume_mm3']:.2f}", f"{r['change_mm3']:+.2f}",
                    f"{r['thickness_max_mm']:.2f}", f"{r['lower_bound']:.4f}"]
    for e in res["effects"]:
        out += [e["source"], f"{e['drop_when_removed_mm3']:.2f}", f"{e['alone_margin_mm3']:.2f}"]
    return out


def _study_figures(rows):
    out = []
    for r in rows:
        out += [r["structure"], f"{r['validation_estimate']:.5f}", f"{r['lower_bound']:.5f}",
                f"{r['margin_volume_mm3']:.2f}", f"{r['target_spared_mm3']:.2f}", f"{r['runtime_s']:.1f}"]
    return out


def batch_figures(root, case, w):
    from margins.studies.batch import table_rows
    doc = json.loads((root / "batch" / "batch.json").read_text())
    return ["tiny", *_study_figures(table_rows(doc["cases"]))]


def sweep_figures(root, case, w):
    from margins.studies.batch import table_rows
    doc = json.loads((root / "sweep" / "sweep.json").read_text())
    return ["sigma_mm", "0.3", *_study_figures(table_rows(doc["variants"]))]


def tre_figures(root, case, w):
    doc = json.loads(invoke("tre", "fid.csv", "--fle-rms", "0.3", "--targets", "tg.csv", "--json"))
    out = [Words(f"expected FRE {doc['fre_rms_expected_mm']:.4f} mm")]
    for t in doc["targets"]:
        out += [t["name"], *(f"{v:.2f}" for v in t["point_mm"]), f"{t['tre_rms_mm']:.4f}"]
    return out


def scanner_figures(root, case, w):
    doc = json.loads(invoke("scanner", "ph.csv", "scan0.csv", "scan1.csv", "--json"))
    out = [Words(f"p_d mean {100 * doc['p_d_mean']:.4f} %"), Words(f"FLE {doc['fle_rms_mm']:.4f} mm")]
    for name, s in zip(("scan0.csv", "scan1.csv"), doc["scans"], strict=True):
        out += [name, f"{100 * s['p_d']:.4f}", f"{s['fre_rms_mm']:.4f}"]
    for i, row in enumerate(doc["characteristic_A"]):
        out += [f"{a:.6f} +- {doc['A_std'][i][j]:.6f}" for j, a in enumerate(row)]
    return out


def fiducials_figures(root, case, w):
    doc = json.loads(invoke("fiducials", case.parent / "labels.nii.gz", "--label", ck.SPHERE_LABEL, "--json"))
    return [f"{v:.3f}" for f in doc["fiducials"] for v in f["point_mm"]] + [str(f["voxels"]) for f in doc["fiducials"]]


# command: (arguments at width w, the figures the text must show)
COMMANDS = {
    "plan": (lambda r, c, w: ["plan", c, "-o", r / "plan", "--force"], plan_figures),
    "check": (lambda r, c, w: ["check", c], check_figures),
    "errors": (lambda r, c, w: ["errors", c, "--trials", 400], errors_figures),
    "verify": (lambda r, c, w: ["verify", c, "--uniform-margin", 1.0, "-o", r / f"verify{w}"], verify_figures),
    "trajectory": (lambda r, c, w: ["trajectory", c, *TRAJECTORY, "-o", r / f"trajectory{w}"], trajectory_figures),
    "search": (lambda r, c, w: ["trajectory", c, *TRAJECTORY, "--search", 1, "--step", 0.5, "-o", r / "search",
                                "--force"], search_figures),
    "sensitivity": (lambda r, c, w: ["sensitivity", r / "light" / "case.yaml", "-q", "-o", r / "sensitivity",
                                     "--force"], sensitivity_figures),
    "batch": (lambda r, c, w: ["batch", r / "light" / "case.yaml", "-j", 1, "--output-root", r / "batch"],
              batch_figures),
    "sweep": (lambda r, c, w: ["sweep", r / "light" / "case.yaml", "--set", "setup.sigma_mm=0.3", "-j", 1,
                               "--output-root", r / "sweep"], sweep_figures),
    "tre": (lambda r, c, w: ["tre", "fid.csv", "--fle-rms", "0.3", "--targets", "tg.csv"], tre_figures),
    "scanner": (lambda r, c, w: ["scanner", "ph.csv", "scan0.csv", "scan1.csv"], scanner_figures),
    "fiducials": (lambda r, c, w: ["fiducials", c.parent / "labels.nii.gz", "--label", ck.SPHERE_LABEL],
                  fiducials_figures),
}
SLOW = set(COMPUTE)                      # their first run plans (or ranks entries)


@pytest.fixture(scope="module")
def computed():
    return {}


@pytest.mark.parametrize("width", WIDTHS)
@pytest.mark.parametrize("command", [pytest.param(c, marks=pytest.mark.slow) if c in SLOW else c for c in COMMANDS])
def test_nothing_is_cut_and_every_figure_is_shown(files, computed, command, width, monkeypatch):
    root, case = files
    monkeypatch.chdir(root)                  # the tools' point files by short relative names
    args, figures = COMMANDS[command]
    if command in COMPUTE:
        module = importlib.import_module(COMPUTE[command][0])
        real = getattr(module, COMPUTE[command][1])

        def once(*a, **kw):
            if command not in computed:
                computed[command] = real(*a, **kw)
            return computed[command]
        monkeypatch.setattr(module, COMPUTE[command][1], once)
    with columns(width):
        text = invoke(*args(root, case, width))
    if command == "plan":                    # from the summary on (the progress display is being rewritten)
        lines = text.splitlines()
        text = "\n".join(lines[next(i for i, line in enumerate(lines) if "margin plan: tiny" in line):])
    assert "…" not in text, text
    wide = [line for line in text.splitlines() if cell_len(line) > width and not line.startswith(WHOLE)]
    assert not wide, "\n".join(wide)
    missing = [f for f in figures(root, case, width) if f not in (ck.flat(text) if isinstance(f, Words) else text)]
    assert not missing, (missing, text)
    if command == "plan" and width == 120:   # the summary side by side: a structure's figures on its line
        row = next(line for line in text.splitlines() if line.lstrip().startswith(NAME))
        assert all(f in row for f in plan_figures(root, case, width)[1:5]), text


@pytest.mark.slow
def test_a_process_given_columns_prints_what_the_forced_console_does(files):
    """COLUMNS sets a piped process's width as a terminal's does (rich reads either): the text is
    the forced console's, character for character."""
    root, case = files
    with columns(60):
        text = invoke("errors", case, "--trials", 400)
    r = subprocess.run([sys.executable, "-c", "from cli.app import main; main()", "errors", str(case), "--trials",
                        "400"], capture_output=True, encoding="utf-8", cwd=ck.ROOT, timeout=120,
                       env={**os.environ, "COLUMNS": "60"})
    assert r.returncode == 0, r.stderr
    assert r.stdout == text and "coupling: per_point" in text     # stacked at 60
