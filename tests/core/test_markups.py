"""3D Slicer markups wherever points are read: .mrk.json and .fcsv in, .mrk.json out (LPS inside)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.app import app
from errormodels import source_types
from errormodels.base import SourceContext
from margins.characterise.scanner import phantom_points
from margins.core.exceptions import InputError
from margins.core.points import read_points, write_points, write_points_csv

runner = CliRunner()
LPS = np.array([[10.0, -20.5, 30.0], [-4.25, 7.0, 0.5], [60.0, 5.0, -12.0], [0.0, 40.0, 25.0]])


def slicer_json(points, system="RAS", status=None):
    """A point list as 3D Slicer 5 saves it (abridged to the keys it always writes)."""
    cps = [{"id": str(i + 1), "label": f"F-{i + 1}", "description": "", "associatedNodeID": "vtkMRMLScalarVolumeNode1",
            "position": list(map(float, p)), "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": False, "visibility": True,
            "positionStatus": (status or {}).get(i, "defined")} for i, p in enumerate(points)]
    return json.dumps({"@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
                                  "Resources/Schema/markups-schema-v1.0.3.json#",
                       "markups": [{"type": "Fiducial", "coordinateSystem": system, "coordinateUnits": "mm",
                                    "locked": False, "fixedNumberOfControlPoints": False, "labelFormat": "%N-%d",
                                    "lastUsedControlPointNumber": len(cps), "controlPoints": cps,
                                    "measurements": [], "display": {"visibility": True, "opacity": 1.0}}]})


def ras(p):
    return np.asarray(p) * [-1.0, -1.0, 1.0]


def test_mrk_json_round_trip_and_slicer_ras_files(tmp_path):
    write_points(tmp_path / "out.mrk.json", LPS, ["a", "b", "c", "d"])
    names, pts = read_points(tmp_path / "out.mrk.json")
    assert names == ["a", "b", "c", "d"] and np.array_equal(pts, LPS)
    doc = json.loads((tmp_path / "out.mrk.json").read_text())
    assert doc["markups"][0]["coordinateSystem"] == "LPS" and doc["markups"][0]["type"] == "Fiducial"
    (tmp_path / "ras.mrk.json").write_text(slicer_json(ras(LPS), "RAS"))
    names, pts = read_points(tmp_path / "ras.mrk.json")
    assert names == ["F-1", "F-2", "F-3", "F-4"] and np.allclose(pts, LPS, atol=0)
    (tmp_path / "lps.mrk.json").write_text(slicer_json(LPS, "LPS"))
    assert np.array_equal(read_points(tmp_path / "lps.mrk.json")[1], LPS)


@pytest.mark.parametrize("header, convert", [
    ("# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n", False),
    ("# Markups fiducial file version = 4.11\n# CoordinateSystem = RAS\n", True),
    ("# Markups fiducial file version = 4.6\n# CoordinateSystem = 0\n", True),
    ("# Markups fiducial file version = 4.4\n", True),           # older files: RAS, unsaid
])
def test_fcsv_in_each_coordinate_system(tmp_path, header, convert):
    rows = "".join(f"vtkMRMLMarkupsFiducialNode_{i},{p[0]},{p[1]},{p[2]},0,0,0,1,1,1,0,F-{i + 1},,\n"
                   for i, p in enumerate(ras(LPS) if convert else LPS))
    text = header + "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n" + rows
    (tmp_path / "f.fcsv").write_text(text)
    names, pts = read_points(tmp_path / "f.fcsv")
    assert names == ["F-1", "F-2", "F-3", "F-4"] and np.allclose(pts, LPS, atol=0)


@pytest.mark.parametrize("name, text, words", [
    ("a.mrk.json", "{not json", "not valid JSON"),
    ("a.mrk.json", json.dumps({"points": []}), "no 'markups' list"),
    ("a.mrk.json", slicer_json(LPS, "LPS", {2: "undefined"}), "controlPoints[2] (F-3): point is not placed"),
    ("a.mrk.json", slicer_json(LPS, "XYZ"), "coordinate system 'XYZ' is neither LPS nor RAS"),
    ("a.mrk.json", slicer_json(LPS).replace('"mm"', '"um"'), "coordinate units 'um'"),
    ("a.mrk.json", json.dumps({"markups": [1]}), "markups[0]: a markup is not a JSON object"),
    ("a.mrk.json", json.dumps({"markups": [{"controlPoints": [5]}]}), "controlPoints[0]: a control point is not"),
    ("a.mrk.json", json.dumps({"markups": [{"controlPoints": {"a": 1}}]}), "controlPoints is not a list"),
    ("a.mrk.json", slicer_json(LPS, "LPS").replace('"position": [10.0, -20.5, 30.0]', '"position": "123"'),
     "controlPoints[0] (F-1): position '123' is not three numbers"),
    ("a.fcsv", "# CoordinateSystem = LPS\n", "no points in the file"),
    ("a.fcsv", "# CoordinateSystem = LPS\nid1,1,2,zz,0,0,0,1,1,1,0,A,,\n", "line 2: position"),
    ("a.txt", "1,2,3\n", "unknown point file type"),
])
def test_bad_markups_name_the_file_and_the_point(tmp_path, name, text, words):
    (tmp_path / name).write_text(text)
    with pytest.raises(InputError) as err:
        read_points(tmp_path / name)
    assert str(tmp_path / name) in str(err.value) and words in str(err.value), str(err.value)


def test_tre_reads_markups_as_it_reads_csv(tmp_path):
    fid = LPS * 3 + [5.0, 0, 0]
    tg = np.array([[1.0, 2, 3], [30, -10, 5]])
    write_points_csv(tmp_path / "fid.csv", fid)
    write_points_csv(tmp_path / "tg.csv", tg, ["F-1", "F-2"])
    (tmp_path / "fid.mrk.json").write_text(slicer_json(ras(fid), "RAS"))
    (tmp_path / "tg.fcsv").write_text("# CoordinateSystem = LPS\n" + "".join(
        f"p{i},{p[0]},{p[1]},{p[2]},0,0,0,1,1,1,0,F-{i + 1},,\n" for i, p in enumerate(tg)))
    docs = []
    for f, t in (("fid.csv", "tg.csv"), ("fid.mrk.json", "tg.fcsv")):
        r = runner.invoke(app, ["tre", str(tmp_path / f), "--fle-rms", "0.25", "--targets", str(tmp_path / t), "--json"])
        assert r.exit_code == 0, r.output
        docs.append(json.loads(r.stdout))
    assert docs[0] == docs[1]


def test_budget_fiducials_from_markups(tmp_path):
    fid = LPS * 3
    write_points_csv(tmp_path / "fid.csv", fid)
    (tmp_path / "fid.mrk.json").write_text(slicer_json(ras(fid), "RAS"))
    cls = source_types()["registration"]
    pts = np.array([[10.0, 10, 10], [40, -5, 20]])
    forms = []
    for f in ("fid.csv", "fid.mrk.json"):
        block = {"type": "registration", "fiducials": f, "fle_rms_mm": 0.3}
        src = cls(cls.Config.model_validate(block), SourceContext(grid=None, base_dir=tmp_path))
        forms.append(src.shared_sensitivity(pts))
    assert np.allclose(forms[0], forms[1], atol=1e-12)


def test_phantom_writes_a_point_list_slicer_opens(tmp_path):
    r = runner.invoke(app, ["phantom", str(tmp_path / "phantom.mrk.json")])
    assert r.exit_code == 0, r.output
    names, pts = read_points(tmp_path / "phantom.mrk.json")
    want_names, want = phantom_points()
    assert names == list(want_names) and np.array_equal(pts, want)
    bad = runner.invoke(app, ["phantom", str(tmp_path / "phantom.fcsv")])
    assert bad.exit_code == 1 and "points are written as .csv or .mrk.json" in bad.stderr


def _beads(tmp_path, speck=False):
    """Four 3 x 3 x 3 beads (label 7) in a label map with an oblique direction and a far origin;
    their centres in LPS mm, from the grid's own formula and from nibabel's (RAS) affine."""
    import nibabel as nib
    import SimpleITK as sitk
    a = np.zeros((40, 36, 30), np.uint8)
    centres = np.array([[5, 6, 7], [12, 28, 20], [30, 8, 9], [33, 30, 24]])     # in scipy's (index) order
    for c in centres:
        a[c[0] - 1:c[0] + 2, c[1] - 1:c[1] + 2, c[2] - 1:c[2] + 2] = 7
    a[20, 20, 3] = 7 if speck else 0
    img = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(a, (2, 1, 0))))
    c, s = np.cos(0.4), np.sin(0.4)
    direction = (c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
    img.SetSpacing((0.3, 0.25, 0.5))
    img.SetOrigin((120.0, -80.0, 300.0))
    img.SetDirection(direction)
    sitk.WriteImage(img, str(tmp_path / "labels.nii.gz"))
    M = np.reshape(direction, (3, 3)) * [0.3, 0.25, 0.5]
    lps = np.array([120.0, -80.0, 300.0]) + centres @ M.T
    aff = nib.load(str(tmp_path / "labels.nii.gz")).affine
    ras = centres @ aff[:3, :3].T + aff[:3, 3]
    return lps, ras


def test_fiducials_from_a_label_on_an_oblique_grid(tmp_path):
    lps, ras = _beads(tmp_path)
    assert np.allclose(lps, ras * [-1, -1, 1], atol=1e-4)          # the two libraries agree
    r = runner.invoke(app, ["fiducials", str(tmp_path / "labels.nii.gz"), "--label", "7", "--count", "4",
                            "--output", str(tmp_path / "fid.mrk.json"), "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert [f["voxels"] for f in doc["fiducials"]] == [27] * 4
    assert np.allclose([f["point_mm"] for f in doc["fiducials"]], lps, atol=1e-4)
    names, pts = read_points(tmp_path / "fid.mrk.json")
    assert names == ["F-1", "F-2", "F-3", "F-4"] and np.allclose(pts, lps, atol=1e-4)


@pytest.mark.parametrize("args, words", [
    (["--label", "7", "--count", "3"], "label 7: 4 connected component(s), 3 fiducials expected (sizes 27, 27, 27, 27 voxels)"),
    (["--label", "5"], "label 5: label 5 does not occur in the label map"),
    (["--label", "7", "--min-voxels", "30"], "label 7: component 1 of 4 has 27 voxel(s), fewer than 30"),
])
def test_fiducials_refusals(tmp_path, args, words):
    _beads(tmp_path)
    r = runner.invoke(app, ["fiducials", str(tmp_path / "labels.nii.gz"), *args, "--output", str(tmp_path / "f.mrk.json")])
    assert r.exit_code == 1 and words in r.stderr, r.stderr
    assert not (tmp_path / "f.mrk.json").exists()


def test_a_speck_beside_the_beads_is_named(tmp_path):
    _beads(tmp_path, speck=True)
    r = runner.invoke(app, ["fiducials", str(tmp_path / "labels.nii.gz"), "--label", "7", "--min-voxels", "5"])
    assert r.exit_code == 1 and "has 1 voxel(s), fewer than 5" in r.stderr and "a speck" in r.stderr, r.stderr
