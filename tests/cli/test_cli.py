"""The `margin` command line: `plan` and `check` against interface.md (files, report keys, exit codes,
options), in process with typer's CliRunner and as a real subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from typer.testing import CliRunner

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
from cli.app import app
from margins import __version__

runner = CliRunner()
MAIN = "from cli.app import main; main()"

REVIEW_FILES = {"report.html", "plan.seg.nrrd", "margins.itksnap.txt", "margins.ctbl",
                "margins_labels.csv"}
MESH_FILES = {"margin_nerve.stl", "target_trimmed.stl"}
EXPECTED_FILES = {"margin_nerve.nii.gz", "thickness_nerve.nii.gz", "margins.nii.gz", "target_trimmed.nii.gz",
                  "removed_from_target.nii.gz", "report.json", "report.md"} | REVIEW_FILES | MESH_FILES
STRUCTURE_KEYS = {"name", "label", "preservation_target", "preservation_estimate", "validation",
                  "structure_voxels", "margin_voxels", "margin_volume_mm3", "thickness_mm",
                  "target_overlap_voxels", "target_overlap_mm3", "iterations", "converged"}
VALIDATION_KEYS = {"trials", "preserved", "estimate", "lower_bound", "confidence", "certified"}
TARGET_KEYS = {"voxels_before", "voxels_after", "removed_voxels", "removed_mm3"}
VOXEL_MM3 = float(np.prod(ck.SPACING))


def cli(*args):
    r = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in r.stderr + r.stdout
    return r


def sub(*args, cwd=None):
    r = subprocess.run([sys.executable, "-c", MAIN, *map(str, args)], capture_output=True, text=True,
                       cwd=cwd, timeout=120)
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr
    return r


def report(folder: Path) -> dict:
    return json.loads((Path(folder) / "report.json").read_text())


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    """One plan of the default tiny case (in process), shared by the read-only checks below."""
    folder = tmp_path_factory.mktemp("planned")
    case = ck.write_case(folder)
    r = cli("plan", case)
    return case, r, folder / "out" / "tiny"


# --- plan: exit 0 ------------------------------------------------------------------------------

@pytest.mark.slow
def test_plan_exit0_writes_exactly_the_documented_files(planned):
    case, r, out = planned
    assert r.exit_code == 0, r.stderr
    assert {p.name for p in out.iterdir()} == EXPECTED_FILES
    # nothing else beside the output folder (no temporary folder left)
    assert sorted(p.name for p in out.parent.iterdir()) == ["tiny"]
    assert "every structure reached its preservation" in ck.flat(r.stdout)
    assert "nerve" in r.stdout


def test_plan_report_json_has_the_documented_keys(planned):
    case, r, out = planned
    rep = report(out)
    assert {"case", "version", "seed", "trials", "structures", "target"} <= set(rep)
    assert rep["case"] == "tiny" and rep["version"] == __version__
    assert rep["seed"] == 0 and rep["trials"] == 400
    (s,) = rep["structures"]
    assert STRUCTURE_KEYS <= set(s), STRUCTURE_KEYS - set(s)
    assert VALIDATION_KEYS <= set(s["validation"]), VALIDATION_KEYS - set(s["validation"])
    assert set(s["thickness_mm"]) >= {"min", "median", "max"}
    assert TARGET_KEYS <= set(rep["target"])
    assert s["name"] == "nerve" and s["label"] == ck.SPHERE_LABEL and s["preservation_target"] == 0.9
    v = s["validation"]
    # round r is at 1 - alpha / 2^r, so the plan as a whole is at the stated 95 %
    assert v["trials"] == 1000 and v["confidence"] == 1 - 0.05 / 2 ** v["round"] and v["certified"] is True
    assert rep["settings"]["confidence"] == 0.95
    assert v["estimate"] == pytest.approx(v["preserved"] / v["trials"])
    assert 0.9 <= v["lower_bound"] <= v["estimate"]
    assert s["converged"] is True and 1 <= s["iterations"] <= 60
    assert 0.9 <= s["preservation_estimate"] <= 1.0
    assert 0 < s["thickness_mm"]["min"] <= s["thickness_mm"]["median"] <= s["thickness_mm"]["max"]
    assert rep["all_reached"] is True
    assert "nerve" in (out / "report.md").read_text()


def test_plan_outputs_agree_with_report_and_ct_grid(planned):
    case, r, out = planned
    rep = report(out)
    s, t = rep["structures"][0], rep["target"]
    ct_geometry = ck.geometry(case.parent / "ct.nii.gz")
    for f in EXPECTED_FILES - {"report.json", "report.md"} - REVIEW_FILES - MESH_FILES:
        g = ck.geometry(out / f)
        assert g[0] == ct_geometry[0], f
        for got, want in zip(g[1:], ct_geometry[1:], strict=True):
            assert np.allclose(got, want, atol=1e-6), f
    lab = ck.label_array()
    structure, target = lab == ck.SPHERE_LABEL, lab == ck.TARGET_LABEL
    margin = ck.read_array(out / "margin_nerve.nii.gz")
    assert set(np.unique(margin)) <= {0, 1}
    margin = margin.astype(bool)
    assert margin.any() and not (margin & structure).any()          # the structure itself excluded
    combined = ck.read_array(out / "margins.nii.gz")
    assert np.array_equal(combined == ck.SPHERE_LABEL, margin) and set(np.unique(combined)) == {0, 2}
    trimmed = ck.read_array(out / "target_trimmed.nii.gz").astype(bool)
    removed = ck.read_array(out / "removed_from_target.nii.gz").astype(bool)
    assert np.array_equal(trimmed, target & ~(margin | structure))
    assert np.array_equal(removed, target & (margin | structure))
    assert s["structure_voxels"] == int(structure.sum())
    assert s["margin_voxels"] == int(margin.sum())
    for mesh, mask in (("margin_nerve.stl", margin), ("target_trimmed.stl", trimmed)):   # on the maps' voxels
        header, records = ck.read_stl(out / mesh)
        assert header.startswith(b"SPACE=LPS") and len(records)
        img = sitk.ReadImage(str(case.parent / "ct.nii.gz"))              # the physical frame, LPS
        corner = np.array([[img.TransformPhysicalPointToContinuousIndex(v.tolist()) for v in tri]
                           for tri in records["vertices"].astype(float)]).reshape(-1, 3)  # (x, y, z) index
        near = np.zeros(len(corner), dtype=bool)
        for offset in np.ndindex(2, 2, 2):                      # the 8 voxel centres around the vertex
            i = np.clip(np.floor(corner).astype(int) + offset, 0, np.array(mask.shape) - 1)
            near |= mask[i[:, 0], i[:, 1], i[:, 2]]             # read_array: mask[i, j, k]
        assert near.all(), mesh           # every vertex lies between the centres of voxels one of which is the mask's
    assert s["margin_volume_mm3"] == pytest.approx(margin.sum() * VOXEL_MM3)
    assert s["target_overlap_voxels"] == int(removed.sum())
    assert s["target_overlap_mm3"] == pytest.approx(removed.sum() * VOXEL_MM3)
    assert t["voxels_before"] == int(target.sum()) and t["voxels_after"] == int(trimmed.sum())
    assert t["removed_voxels"] == int(removed.sum()) > 0
    assert t["removed_mm3"] == pytest.approx(removed.sum() * VOXEL_MM3)


def write_dicom_series(folder: Path, slices: int = 4) -> list[Path]:
    """A tiny CT series (one .dcm per slice, named against their order); its files in the
    order GDCM sorts them. GDCM's writer leaves the process in the C locale: restored after it."""
    import locale

    import SimpleITK as sitk
    saved = locale.setlocale(locale.LC_ALL)
    try:
        return _write_series(folder, slices, sitk)
    finally:
        locale.setlocale(locale.LC_ALL, saved)


def _write_series(folder: Path, slices: int, sitk) -> list[Path]:
    folder.mkdir(parents=True)
    img = sitk.GetImageFromArray(np.zeros((slices, 5, 6), np.int16))
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    uid = "1.2.826.0.1.3680043.2.1125.27"
    files = []
    for z in range(slices):
        s = img[:, :, z]
        for tag, value in (("0020|000d", uid + ".1"), ("0020|000e", uid + ".2"), ("0008|0060", "CT"),
                           ("0020|0013", str(z + 1)), ("0020|0037", "1\\0\\0\\0\\1\\0"),
                           ("0020|0032", f"0\\0\\{float(z)}")):
            s.SetMetaData(tag, value)
        files.append(folder / f"slice{slices - z:03d}.dcm")
        writer.SetFileName(str(files[-1]))
        writer.Execute(s)
    return files


def test_plan_says_how_to_open_the_outputs_with_their_labels_and_segmentation(planned, tmp_path):
    """The "open:" hints: ITK-SNAP gets the CT, margins.nii.gz and its label file; 3D Slicer the
    CT and plan.seg.nrrd. A DICOM CT: one file of the series for both (`-g` takes an image file),
    and a word on Slicer's DICOM module, with margins.seg.dcm when it was written."""
    import io

    from rich.console import Console

    from cli import views
    from margins.outputs.schema import PlanReport
    case, r, out = planned
    ct = case.parent / "ct.nii.gz"
    said = ck.flat(r.stdout)
    assert f"open: itksnap -g {ct} -s {out / 'margins.nii.gz'} -l {out / 'margins.itksnap.txt'}" in said
    assert (f"or: Slicer --python-code \"slicer.util.loadVolume(r'{ct}'); "
            f"slicer.util.loadSegmentation(r'{out / 'plan.seg.nrrd'}')\"") in said
    assert "DICOM" not in said
    rep = PlanReport.model_validate(report(out))
    files = write_dicom_series(tmp_path / "series")
    rep.inputs["image"].path = str(tmp_path / "series")
    seg_out = tmp_path / "out"
    seg_out.mkdir()
    for seg in (False, True):
        if seg:
            (seg_out / "margins.seg.dcm").write_bytes(b"")
        console = Console(file=io.StringIO(), width=400)
        views.summary(console, rep, seg_out)
        said = ck.flat(console.file.getvalue())
        first = files[0]                       # the series' first slice (by position), not the folder's first file
        assert f"open: itksnap -g {first} -s {seg_out / 'margins.nii.gz'} -l " in said
        assert f"slicer.util.loadVolume(r'{first}'); slicer.util.loadSegmentation(" in said
        assert f"DICOM module: import {tmp_path / 'series'}" in said
        assert (f"and {seg_out / 'margins.seg.dcm'}" in said) is seg
    rep.inputs["image"].path = str(ct)                  # --dicom-seg: the NIfTI CT's derived series
    (seg_out / "ct_dicom").mkdir()
    console = Console(file=io.StringIO(), width=400)
    views.summary(console, rep, seg_out)
    said = ck.flat(console.file.getvalue())
    assert f"open: itksnap -g {ct} -s " in said
    assert f"DICOM module: import {seg_out / 'ct_dicom'} and {seg_out / 'margins.seg.dcm'} there" in said


@pytest.mark.slow
def test_plan_subprocess_exit0_default_output(tmp_path):
    case = ck.write_case(tmp_path, simulation={"trials": 300, "validation_trials": 600, "add_fraction": 0.2})
    r = sub("plan", case)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out" / "tiny"                      # default: <case folder>/out/<name>
    assert {p.name for p in out.iterdir()} == EXPECTED_FILES
    assert report(out)["trials"] == 300


@pytest.mark.slow
def test_plan_without_target_writes_no_target_files(tmp_path):
    case = ck.write_case(tmp_path, target=False)
    r = cli("plan", case, "--quiet")
    assert r.exit_code == 0, r.stderr
    assert {p.name for p in (tmp_path / "out" / "tiny").iterdir()} == \
        EXPECTED_FILES - {"target_trimmed.nii.gz", "removed_from_target.nii.gz", "target_trimmed.stl"}


# --- plan: exit 3 ------------------------------------------------------------------------------

STRICT = [{"name": "nerve", "label": ck.SPHERE_LABEL, "preservation": 0.999}]


@pytest.mark.slow
def test_plan_exit3_when_preservation_not_reached(tmp_path):
    case = ck.write_case(tmp_path, structures=STRICT,
                         simulation={"trials": 400, "validation_trials": 4000, "max_iterations": 1})
    r = sub("plan", case)
    assert r.returncode == 3, r.stderr
    assert "did NOT reach" in ck.flat(r.stdout)
    out = tmp_path / "out" / "tiny"
    assert {p.name for p in out.iterdir()} == EXPECTED_FILES   # outputs and report are written
    rep = report(out)
    s = rep["structures"][0]
    assert rep["all_reached"] is False
    assert s["certified"] is False and s["converged"] is False and s["iterations"] == 1
    assert s["preservation_target"] == 0.999 and s["preservation_estimate"] < 0.999
    assert s["validation"] is None or s["validation"]["certified"] is False


@pytest.mark.slow
def test_plan_exit3_report_keeps_the_validation_block(tmp_path):
    case = ck.write_case(tmp_path, structures=STRICT,
                         simulation={"trials": 400, "validation_trials": 4000, "max_iterations": 1})
    r = cli("plan", case, "--quiet")
    assert r.exit_code == 3
    s = report(tmp_path / "out" / "tiny")["structures"][0]
    assert VALIDATION_KEYS <= set(s["validation"] or {}) and s["validation"]["certified"] is False


# --- plan: options -----------------------------------------------------------------------------

@pytest.mark.slow
def test_output_trials_seed_override(tmp_path):
    case = ck.write_case(tmp_path / "case", extra={"output": "from_case_file"})
    out = tmp_path / "elsewhere" / "plan1"
    r = cli("plan", case, "--output", out, "--trials", 300, "--seed", 7, "--quiet")
    assert r.exit_code == 0, r.stderr
    assert {p.name for p in out.iterdir()} == EXPECTED_FILES
    assert not (tmp_path / "case" / "from_case_file").exists() and not (tmp_path / "case" / "out").exists()
    rep = report(out)
    assert rep["seed"] == 7 and rep["trials"] == 300
    assert rep["structures"][0]["in_sample"]["trials"] == 300


@pytest.mark.slow
def test_output_from_case_file_is_relative_to_it(tmp_path):
    case = ck.write_case(tmp_path / "case", extra={"output": "../results/x"})
    r = cli("plan", case, "-q")
    assert r.exit_code == 0, r.stderr
    assert (tmp_path / "results" / "x" / "report.json").is_file()


def test_non_empty_output_refused_without_force(tmp_path):
    case = ck.write_case(tmp_path)
    out = tmp_path / "result"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    (out / "report.json").write_text("{}")
    before = ck.tree(tmp_path)
    listing = ck.listing(tmp_path)
    r = cli("plan", case, "--output", out)
    assert r.exit_code == 1 and isinstance(r.exception, SystemExit)
    assert r.stderr.startswith(f"error: {case}: output: ") and r.stderr.count("error:") == 1
    assert "not empty" in r.stderr and "--force" in r.stderr
    assert ck.tree(tmp_path) == before and ck.listing(tmp_path) == listing


@pytest.mark.slow
def test_force_replaces_the_output(tmp_path):
    case = ck.write_case(tmp_path)
    out = tmp_path / "result"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    (out / "report.json").write_text("{}")
    r = cli("plan", case, "--output", out, "--force", "--quiet")
    assert r.exit_code == 0, r.stderr
    assert {p.name for p in out.iterdir()} == EXPECTED_FILES
    assert report(out)["case"] == "tiny"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []   # no tmp/old left


@pytest.mark.slow
def test_empty_existing_output_needs_no_force(tmp_path):
    case = ck.write_case(tmp_path)
    (tmp_path / "result").mkdir()
    r = cli("plan", case, "--output", tmp_path / "result", "-q")
    assert r.exit_code == 0, r.stderr


@pytest.mark.slow
def test_quiet_prints_nothing_on_stdout(tmp_path):
    case = ck.write_case(tmp_path)
    r = cli("plan", case, "--quiet")
    assert r.exit_code == 0, r.stderr
    assert r.stdout == "" and r.stderr == ""
    assert (tmp_path / "out" / "tiny" / "report.json").is_file()


# --- usage errors (exit 2) ---------------------------------------------------------------------

@pytest.mark.parametrize("args, words", [
    ([], "Missing argument"),
    (["{case}", "--bogus"], "No such option"),
    (["{case}", "--trials", "abc"], "Invalid value for '--trials'"),
    (["{case}", "--seed", "x"], "Invalid value for '--seed'"),
])
def test_usage_errors_exit2(tmp_path, args, words):
    case = ck.write_case(tmp_path)
    before = ck.listing(tmp_path)
    r = cli("plan", *[a.format(case=case) for a in args])
    assert r.exit_code == 2, (r.stdout, r.stderr)
    assert words in ck.flat(r.stderr)
    assert ck.listing(tmp_path) == before


@pytest.mark.parametrize("args, message", [
    (["--trials", "5"], "simulation.trials (--trials): Input should be greater than or equal to 100 (got 5)"),
    (["--trials", "20000000"],
     "simulation.trials (--trials): Input should be less than or equal to 10000000 (got 20000000)"),
    (["--seed", "-1"], "simulation.seed (--seed): Input should be greater than or equal to 0 (got -1)"),
    (["--method", "mc"], "simulation.method (--method): Input should be 'monte_carlo' or 'analytic' (got 'mc')"),
])
def test_overrides_are_validated_like_the_case_file(tmp_path, args, message):
    """--trials / --seed / --method meet the bounds of `simulation:` with its messages (exit 1)."""
    case = ck.write_case(tmp_path)
    before = ck.listing(tmp_path)
    r = cli("plan", case, *args)
    assert r.exit_code == 1, (r.stdout, r.stderr)
    assert ck.flat(r.stderr) == f"error: {case}: {message}"
    assert ck.listing(tmp_path) == before
    key = args[0].lstrip("-")               # the same value in the file: the same message, no option
    ck.write_case(tmp_path, simulation={key: args[1] if key == "method" else int(args[1])})
    r = cli("plan", case)
    assert r.exit_code == 1 and ck.flat(r.stderr) == f"error: {case}: {message.replace(f' ({args[0]})', '')}"


@pytest.mark.slow
def test_usage_errors_exit2_subprocess(tmp_path):
    case = ck.write_case(tmp_path)
    before = ck.listing(tmp_path)
    for args, words in ((["plan"], "Missing argument 'CASE'"), (["plan", case, "--trials", "abc"], "--trials"),
                        (["plan", case, "--frobnicate"], "No such option"), (["nosuchcommand"], "No such command")):
        r = sub(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert words.lower() in ck.flat(r.stderr).lower(), (args, r.stderr)
    assert ck.listing(tmp_path) == before


# --- check -------------------------------------------------------------------------------------

def test_check_prints_geometry_structures_budget_and_writes_nothing(tmp_path):
    case = ck.write_case(tmp_path)
    before = ck.tree(tmp_path)
    r = cli("check", case)
    assert r.exit_code == 0, r.stderr
    text = ck.flat(r.stdout)
    assert "size 24 x 24 x 24, spacing 0.5 x 0.5 x 0.5 mm, origin (10.0000, -20.0000, 5.0000) mm" in text
    assert "direction [-1.0000 +0.0000 +0.0000; +0.0000 -1.0000 +0.0000; +0.0000 +0.0000 +1.0000]" in text
    n_sphere = int((ck.label_array() == ck.SPHERE_LABEL).sum())
    row = next(line for line in r.stdout.splitlines() if "nerve" in line)
    assert str(n_sphere) in row and "0.9" in row
    assert "gaussian sigma [0.3, 0.3, 0.3] mm, shared" in text
    assert "target 720 voxels" in text
    assert "case is valid" in text and "nothing was simulated" in text
    assert ck.tree(tmp_path) == before and not (tmp_path / "out").exists()


@pytest.mark.slow
def test_check_subprocess_bad_case_exit1(tmp_path):
    case = ck.write_case(tmp_path, simulation={"trials": 10})
    r = sub("check", case)
    assert r.returncode == 1
    assert r.stderr.startswith(f"error: {case}: simulation.trials: ")
    assert not (tmp_path / "out").exists()


def test_help_lists_the_commands():
    r = cli("--help")
    assert r.exit_code == 0
    for command in ("plan", "check", "tre", "scanner"):
        assert f" {command} " in r.stdout, command
    r = sub("--help")
    assert r.returncode == 0 and all(c in r.stdout for c in ("plan", "check", "tre", "scanner"))


# --- reproducibility ---------------------------------------------------------------------------

@pytest.mark.slow
def test_same_seed_gives_identical_plans(tmp_path):
    case = ck.write_case(tmp_path, simulation={"trials": 500, "validation_trials": 800, "seed": 3,
                                               "add_fraction": 0.1})
    a, b = tmp_path / "a", tmp_path / "b"
    assert cli("plan", case, "-o", a, "-q").exit_code == 0
    assert cli("plan", case, "-o", b, "-q").exit_code == 0
    for f in ("margin_nerve.nii.gz", "margins.nii.gz", "thickness_nerve.nii.gz", "target_trimmed.nii.gz",
              "removed_from_target.nii.gz"):
        assert np.array_equal(ck.read_array(a / f), ck.read_array(b / f)), f
    ra, rb = ck.without_runtime(report(a)), ck.without_runtime(report(b))
    assert ra == rb
    assert ra["seed"] == 3
