"""One budget preset on three anatomies - the sample (a right temporal bone), a left ear
stored obliquely far from the image origin, and a vertebra on the real CT of ../shared/data - with
the placement found in each case's own images; the preset holds no patient coordinates."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from margins.service import plan_case, prepare
from tests import casekit as ck

pytestmark = pytest.mark.slow          # its fixture prepares three anatomies (about 25 s)

ROOT = ck.ROOT
PRESET = ROOT / "configs" / "bone_attached_mastoidectomy.yaml"
CASES = {"sample": ROOT / "sample_cases" / "temporal_bone" / "case.yaml",
         "left_oblique": ROOT / "sample_cases" / "temporal_bone_left_oblique" / "case.yaml",
         "spine": ROOT / "sample_cases" / "spine_ct" / "case.yaml"}
SHARED = ck.SHARED_DATA / "totalsegmentator_example"
PATIENT_KEYS = {"fiducials", "centre_mm", "base_translation_mm", "base_axes", "base_rotation_deg",
                "gravity_direction", "point_mm", "direction", "nodes_mm"}


def keys(node, frame="image"):
    """Every key of a YAML tree with the frame its values are in (attachment nodes: their block's)."""
    if isinstance(node, dict):
        frame = node.get("frame", frame)
        for k, v in node.items():
            yield k, frame
            yield from keys(v, frame)
    elif isinstance(node, list):
        for v in node:
            yield from keys(v, frame)


def test_no_preset_holds_patient_coordinates():
    """Image-space positions or directions in configs/ would tie a preset to one patient's CT; the
    attachment's nodes and screw directions are in the robot's base frame, which the case places."""
    for path in sorted((ROOT / "configs").glob("*.yaml")):
        found = {(k, f) for k, f in keys(yaml.safe_load(path.read_text())) if k in PATIENT_KEYS}
        assert all(f == "base" for k, f in found if k in ("nodes_mm", "direction")), (path.name, found)
        assert not {k for k, f in found if k not in ("nodes_mm", "direction")}, (path.name, found)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    out = tmp_path_factory.mktemp("anatomies")
    return {name: prepare(path, output=out / name, overrides={"trials": 2000 if name == "spine" else 600})
            for name, path in CASES.items()}


@pytest.mark.needs_data
def test_the_three_cases_use_the_same_preset_file(prepared):
    assert {Path(c.budget.source_file).resolve() for c in prepared.values()} == {PRESET.resolve()}
    for name, c in prepared.items():
        spec = c.spec.placement
        assert spec.robot_base.anchor is not None, name        # the base found on the bone
        assert c.robot_base_info is not None and c.fiducials is not None and len(c.fiducials) >= 4


@pytest.mark.needs_data
def test_calibration_holds_where_the_geometry_matches_and_the_plan_says_where_not(prepared):
    for name in ("sample", "left_oblique"):                     # the mastoid: the published geometry
        rows = prepared[name].calibration
        assert len(rows) == 4 and all(r["within"] for r in rows), (name, rows)
        assert all(0.3 <= r["mean_error_mm"] <= 0.5 for r in rows)
        assert not any("calibration" in n for n in prepared[name].notes)
    spine = {r["structure"]: r for r in prepared["spine"].calibration}
    assert spine["spinal_cord"]["within"]
    assert not spine["aorta"]["within"] and spine["aorta"]["mean_error_mm"] > 0.5
    note = [n for n in prepared["spine"].notes if "calibration" in n]
    assert len(note) == 1 and "'aorta'" in note[0] and "differs from the calibrated one" in note[0]


@pytest.mark.needs_data
def test_the_left_ear_finds_its_screws_and_its_lateral_cortex(prepared):
    """Fiducials: four pieces of label 6 (their centroids near the cortex); the base's z axis is the
    outward normal of the lateral cortex: for a left ear the anatomy's +x, turned into the CT's
    oblique frame (make_case.py: Q @ diag(-1, 1, 1))."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("make_case", CASES["left_oblique"].parent / "make_case.py")
    mk = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mk)
    c = prepared["left_oblique"]
    assert len(c.fiducials) == 4
    lateral = mk.rotation(mk.AXIS, mk.ANGLE_DEG) @ mk.MIRROR @ np.array([-1.0, 0.0, 0.0])
    R, origin = c.robot_base
    assert np.degrees(np.arccos(R[:, 2] @ lateral)) < 15.0
    assert np.linalg.norm(origin) > 250.0                      # far from the image origin
    direction = c.grid.direction_matrix
    assert np.abs(direction - np.diag(np.diag(direction))).max() > 0.1   # really oblique


@pytest.mark.needs_data
def test_the_vertebra_plans_with_the_mastoid_preset(prepared):
    """The real 3 mm CT: both structures certified; the path's voxels nearest the cord are one voxel
    (3 mm centre to centre, 1.5 mm to the cord's cells) away, five times the error's spread, so no
    margin is needed there at this resolution; the aorta's figures come from its voxels the robot
    reaches (its centre is beyond the stage travel), and its calibration is flagged."""
    result = plan_case(prepared["spine"])
    rep = result.report.model_dump(mode="json")
    by = {s["name"]: s for s in rep["structures"]}
    assert set(by) == {"spinal_cord", "aorta"}
    assert all(s["certified"] for s in by.values())
    assert rep["target"]["voxels_before"] == 140
    cord_total = by["spinal_cord"]["error_sources"][-1]
    assert cord_total["name"] == "total" and 0.3 < cord_total["mean_mm"] < 0.5
    assert by["aorta"]["error_sources"] and by["aorta"]["calibration"]["within"] is False
    md = (prepared["spine"].output / "report.md").read_text()
    assert "outside the budget's calibrated 0.3-0.5 mm" in md
