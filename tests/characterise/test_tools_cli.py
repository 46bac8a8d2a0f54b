"""`margin tre`, `margin scanner`, `margin phantom` through the command line."""

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from cli.app import app
from errormodels import source_types
from errormodels.base import SourceContext
from margins.characterise.scanner import phantom_points, simulate_scan
from margins.core.pointreg import expected_fre_rms, predict_tre_rms
from margins.core.points import read_points_csv, write_points_csv

runner = CliRunner()
FID = [[0.0, 0, 0], [80, 0, 0], [0, 60, 10], [10, 20, 70], [50, 50, 50]]
TARGETS = [[20.0, 20, 20], [180, -30, 40]]


@pytest.fixture
def files(tmp_path):
    write_points_csv(tmp_path / "fid.csv", FID)
    write_points_csv(tmp_path / "tg.csv", TARGETS, ["cochlea", "far"])
    write_points_csv(tmp_path / "line.csv", [[0, 0, 0], [1, 1, 1], [2, 2, 2], [5, 5, 5]])
    (tmp_path / "noz.csv").write_text("name,x,y\na,1,2\n")
    return tmp_path


def test_tre_json(files):
    res = runner.invoke(app, ["tre", str(files / "fid.csv"), "--fle-rms", "0.3", "--targets",
                              str(files / "tg.csv"), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert set(doc) == {"fiducials", "fle_rms_mm", "fre_rms_expected_mm", "targets"}
    assert doc["fiducials"] == 5 and doc["fle_rms_mm"] == 0.3
    assert doc["fre_rms_expected_mm"] == pytest.approx(expected_fre_rms(5, 0.3))
    assert [set(t) for t in doc["targets"]] == [{"name", "point_mm", "tre_rms_mm", "tre_rms_simulated_mm"}] * 2
    assert [t["name"] for t in doc["targets"]] == ["cochlea", "far"]
    assert doc["targets"][1]["point_mm"] == TARGETS[1]
    assert np.allclose([t["tre_rms_mm"] for t in doc["targets"]], predict_tre_rms(np.array(FID), 0.3, TARGETS))
    assert all(t["tre_rms_simulated_mm"] is None for t in doc["targets"])


def test_tre_simulate_and_table(files):
    args = ["tre", str(files / "fid.csv"), "--fle-rms", "0.3", "--targets", str(files / "tg.csv")]
    doc = json.loads(runner.invoke(app, args + ["--json", "--simulate", "20000", "--seed", "3"]).stdout)
    for t in doc["targets"]:
        assert t["tre_rms_simulated_mm"] == pytest.approx(t["tre_rms_mm"], rel=0.03)
    res = runner.invoke(app, args + ["--simulate", "2000"])
    assert res.exit_code == 0 and "cochlea" in res.stdout and "simulated" in res.stdout


@pytest.mark.parametrize("fid, tg, words", [
    ("line.csv", "tg.csv", ["line.csv", "collinear"]),
    ("fid.csv", "noz.csv", ["noz.csv", "missing column(s) z"]),
    ("fid.csv", "absent.csv", ["absent.csv", "not found"]),
])
def test_tre_bad_input_exits_1(files, fid, tg, words):
    res = runner.invoke(app, ["tre", str(files / fid), "--fle-rms", "0.3", "--targets", str(files / tg)])
    assert res.exit_code == 1
    assert res.stderr.startswith("error: ") and all(w in res.stderr for w in words)
    assert "Traceback" not in res.output and res.stdout == ""


@pytest.mark.parametrize("extra", [[], ["--fle-rms", "-1"], ["--fle-rms", "abc"], ["--fle-rms", "nan"]])
def test_tre_usage_exits_2(files, extra):
    res = runner.invoke(app, ["tre", str(files / "fid.csv"), "--targets", str(files / "tg.csv"), *extra])
    assert res.exit_code == 2


@pytest.mark.slow
def test_subprocess_collinear_and_success(files):
    cmd = [sys.executable, "-c", "from cli.app import main; main()", "tre", str(files / "line.csv"),
           "--fle-rms", "0.3", "--targets", str(files / "tg.csv")]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 1
    assert proc.stderr.startswith("error: ") and "line.csv" in proc.stderr and "collinear" in proc.stderr
    assert "Traceback" not in proc.stderr
    cmd[4] = str(files / "fid.csv")
    proc = subprocess.run(cmd + ["--json"], capture_output=True, text=True)
    assert proc.returncode == 0 and json.loads(proc.stdout)["fiducials"] == 5


def _scans(tmp_path, n=4, fle=0.1):
    names, x = phantom_points()
    write_points_csv(tmp_path / "ph.csv", x, names)
    a = np.array([[1.002, 0.0004, 0], [0.0004, 0.999, 0], [0, 0, 1.001]])
    rng = np.random.default_rng(0)
    paths = []
    for i in range(n):
        paths.append(tmp_path / f"scan{i}.csv")
        write_points_csv(paths[-1], simulate_scan(x, a, rng, fle), names)
    return a, paths


def test_scanner_json_and_budget_snippet(tmp_path):
    a, scans = _scans(tmp_path)
    res = runner.invoke(app, ["scanner", str(tmp_path / "ph.csv"), *map(str, scans), "--json",
                              "--budget-out", str(tmp_path / "budget.yaml")])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert set(doc) == {"scans", "characteristic_A", "A_std", "p_d_mean", "p_d_std", "fle_rms_mm"}
    assert len(doc["scans"]) == 4 and set(doc["scans"][0]) == {"A", "p_d", "fre_rms_mm"}
    assert np.max(np.abs(np.array(doc["characteristic_A"]) - a)) < 3e-4
    snippet = yaml.safe_load((tmp_path / "budget.yaml").read_text())
    (block,) = snippet["sources"]
    assert block["type"] == "image_distortion" and block["mode"] == "rectified"
    assert np.allclose(block["characteristic_A"], doc["characteristic_A"], atol=1e-8)
    assert np.allclose(block["A_std"], doc["A_std"], atol=1e-8)
    assert "fle_rms_mm" in (tmp_path / "budget.yaml").read_text()
    write_points_csv(tmp_path / "fiducials.csv", FID)                # the snippet's placeholder
    cls = source_types()["image_distortion"]
    src = cls(cls.Config.model_validate(block), SourceContext(grid=None, base_dir=tmp_path))
    assert np.allclose(src.centre, np.mean(FID, axis=0))
    (tmp_path / "scanner.json").write_text(res.stdout)               # --json output as `scanner:` file
    src = cls(cls.Config.model_validate({"type": "image_distortion", "mode": "rectified",
                                         "scanner": "scanner.json", "centre_mm": [0, 0, 0]}),
              SourceContext(grid=None, base_dir=tmp_path))
    assert np.allclose(src.A_mean, doc["characteristic_A"])


def test_scanner_table_and_errors(tmp_path):
    _, scans = _scans(tmp_path, n=2)
    res = runner.invoke(app, ["scanner", str(tmp_path / "ph.csv"), *map(str, scans)])
    assert res.exit_code == 0 and "p_d" in res.stdout and "FLE" in res.stdout
    names, y = read_points_csv(scans[1])
    write_points_csv(tmp_path / "short.csv", y[:-1], names[:-1])
    res = runner.invoke(app, ["scanner", str(tmp_path / "ph.csv"), str(scans[0]), str(tmp_path / "short.csv")])
    assert res.exit_code == 1 and "short.csv" in res.stderr and "63 points" in res.stderr
    assert runner.invoke(app, ["scanner", str(tmp_path / "ph.csv")]).exit_code == 2


def test_phantom_command(tmp_path):
    res = runner.invoke(app, ["phantom", str(tmp_path / "ph.csv")])
    assert res.exit_code == 0
    names, pts = read_points_csv(tmp_path / "ph.csv")
    assert len(names) == 64 and np.allclose(pts, phantom_points()[1])
    res = runner.invoke(app, ["phantom", str(tmp_path / "no" / "dir" / "ph.csv")])
    assert res.exit_code == 1 and "ph.csv" in res.stderr


def test_tre_map_is_the_formula_on_the_ct_grid(tmp_path, case_file):
    import nibabel as nib
    import SimpleITK as sitk

    case = case_file
    fid = tmp_path / "fid.csv"
    fid.write_text("x,y,z\n30,0,0\n-20,25,5\n-15,-30,10\n5,5,-40\n")
    tg = tmp_path / "tg.csv"
    tg.write_text("x,y,z\n0,0,0\n")
    out = tmp_path / "tre_map.nii.gz"
    r = CliRunner().invoke(app, ["tre", str(fid), "--fle-rms", "0.3", "--targets", str(tg), "--map", str(case),
                                 "--map-output", str(out)])
    assert r.exit_code == 0, r.output
    ct = sitk.ReadImage(str(tmp_path / "case" / "ct.nii.gz"))
    m = sitk.ReadImage(str(out))
    assert m.GetSize() == ct.GetSize() and np.allclose(m.GetOrigin(), ct.GetOrigin())
    assert np.allclose(m.GetDirection(), ct.GetDirection())
    arr = np.asanyarray(nib.load(str(out)).dataobj)
    idx = np.array([[0, 0, 0], [5, 17, 3], [23, 23, 23]])
    pts = np.array([ct.TransformIndexToPhysicalPoint([int(v) for v in i]) for i in idx])
    from margins.core.pointreg import predict_tre_rms
    expected = predict_tre_rms(np.loadtxt(fid, delimiter=",", skiprows=1), 0.3, pts)
    assert np.allclose(arr[tuple(idx.T)], expected, rtol=1e-5)
    assert not list(tmp_path.glob(".tre_map*"))
