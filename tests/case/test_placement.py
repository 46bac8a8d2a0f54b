"""The case's placement: fiducials given by the case (a point file, inline, or a label's pieces)
instead of the budget, with the same plan whichever way; refusals; `margin check`'s report."""

import json

import nibabel as nib
import numpy as np
import pytest
from typer.testing import CliRunner

from cli.app import app
from margins.core.markups import write_mrk_json
from margins.core.pointreg import predict_tre_rms
from tests import casekit as ck

runner = CliRunner()
BEADS = [(2, 2, 2), (4, 20, 19), (20, 21, 3), (21, 3, 20)]   # label-9 beads, in scipy's (index) order


def physical(idx):
    M = np.reshape(ck.DIRECTION, (3, 3)) * np.asarray(ck.SPACING)
    return np.asarray(ck.ORIGIN) + np.asarray(idx, dtype=float) @ M.T


FID = physical(BEADS)


def budget(fiducials=None):
    reg = {"type": "registration", "name": "reg", "fle_rms_mm": 0.3}
    extra = []
    if isinstance(fiducials, dict):              # a distortion source with its own centre
        extra = [{"type": "image_distortion", "mode": "rectified", "characteristic_A": np.eye(3).tolist(),
                  "A_std": (np.ones((3, 3)) * 1e-4).tolist(), "centre_mm": [0.0, 0.0, 0.0]}]
    elif fiducials is not None:
        reg["fiducials"] = fiducials
    return {"sources": [reg, {"type": "gaussian", "name": "play", "sigma_mm": 0.05, "coupling": "per_point"}]
            + extra}


def with_beads(folder):
    lab = ck.label_array()
    for c in BEADS:
        lab[c[0] - 1:c[0] + 2, c[1] - 1:c[1] + 2, c[2] - 1:c[2] + 2] = 9
    ck.write_image(folder / "labels.nii.gz", lab)


def plan(folder, **kw):
    case = ck.write_case(folder, **kw)
    with_beads(folder)
    r = runner.invoke(app, ["plan", str(case), "--quiet"])
    assert r.exit_code == 0, r.output
    out = next((folder / "out").iterdir())
    return (np.asanyarray(nib.load(str(out / "margins.nii.gz")).dataobj),
            json.loads((out / "report.json").read_text())["structures"][0]["validation"])


@pytest.mark.slow
def test_the_same_plan_from_the_budget_or_the_case(tmp_path):
    ref = plan(tmp_path / "budget", budget=budget(FID.tolist()))
    write_mrk_json(tmp_path / "fid.mrk.json", FID)
    variants = {
        "inline": {"placement": {"fiducials": FID.tolist()}},
        "markups": {"placement": {"fiducials": str(tmp_path / "fid.mrk.json")}},
        "label": {"placement": {"fiducials": {"label": 9, "count": 4, "min_voxels": 20}}},
    }
    for name, extra in variants.items():
        got = plan(tmp_path / name, budget=budget(), extra=extra)
        assert np.array_equal(got[0], ref[0]) and got[1] == ref[1], name
    assert ref[0].any()


@pytest.mark.parametrize("budget_fid, extra, words", [
    (FID.tolist(), {"placement": {"fiducials": FID.tolist()}},
     "sources[0]: fiducials are given twice: here and in the case's placement.fiducials"),
    (None, {}, "sources[0]: no fiducials: give them in the case file's placement.fiducials (or here)"),
    (None, {"placement": {"fiducials": {"label": 7}}}, "placement.fiducials: label 7: label 7 does not occur"),
    (None, {"placement": {"fiducials": {"label": 9, "count": 5}}},
     "label 9: 4 connected component(s), 5 fiducials expected"),
    (None, {"placement": {"fiducials": "missing.mrk.json"}},
     "case.yaml: placement.fiducials: point file not found: "),
    (None, {"placement": {"fiducials": FID[:2].tolist()}},
     "placement.fiducials: at least 3 fiducials are needed for a registration (got [["),
    (None, {"placement": {"fiducials": [[0.0, 0.0, float("nan")]] * 3}}, "placement.fiducials"),
    ({"centre": True}, {"placement": {"fiducials": FID.tolist()}},
     "centre_mm and the case's placement.fiducials"),
    (None, {"placement": {"fiduciels": FID.tolist()}}, "placement.fiduciels"),
])
def test_placement_refusals_name_the_field(tmp_path, budget_fid, extra, words):
    case = ck.write_case(tmp_path, budget=budget(budget_fid), extra=extra)
    with_beads(tmp_path)
    r = runner.invoke(app, ["plan", str(case)])
    assert r.exit_code == 1 and words in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()


def test_a_missing_fiducials_file_is_named_with_the_case_file_and_field(tmp_path):
    case = ck.write_case(tmp_path, budget=budget(), extra={"placement": {"fiducials": "pts/missing.mrk.json"}})
    r = runner.invoke(app, ["check", str(case)])
    assert r.exit_code == 1, r.output
    assert ck.flat(r.stderr) == f"error: {case}: placement.fiducials: point file not found: " \
                                f"{tmp_path / 'pts' / 'missing.mrk.json'}"


def test_check_reports_the_placement(tmp_path):
    case = ck.write_case(tmp_path, budget=budget(), extra={"placement": {
        "fiducials": {"label": 9, "count": 4},
        "robot_base": {"origin_mm": [1.0, 2.0, 3.0], "axes": [[0, 1, 0], [0, 0, -1], [-1, 0, 0]]}}})
    with_beads(tmp_path)
    r = runner.invoke(app, ["check", str(case)], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert ("robot base origin 1.00, 2.00, 3.00 mm, axes x [+0.000, +1.000, +0.000]; "
            "y [+0.000, +0.000, -1.000]; z [-1.000, +0.000, +0.000]") in r.stdout
    centre = FID.mean(0)
    assert "placement 4 fiducials (the case's placement.fiducials), centroid " + \
        ", ".join(f"{v:.2f}" for v in centre) + " mm, FLE 0.300 mm RMS" in r.stdout
    sphere = physical(ck.CENTRE)
    tre = predict_tre_rms(FID, 0.3, sphere[None])[0]
    lines = r.stdout.splitlines()
    at = next(i for i, line in enumerate(lines) if "structures against the fiducials" in line)
    row = next(line for line in lines[at:] if "nerve" in line)
    assert f"{np.linalg.norm(sphere - centre):.1f}" in row and f"{tre:.3f}" in row and "yes" in row
    assert "warning" not in r.stdout
    # a structure beyond the fiducials is warned about
    far = FID + [0.0, 0.0, 30.0]
    case2 = ck.write_case(tmp_path / "far", budget=budget(), extra={"placement": {"fiducials": far.tolist()}})
    r2 = runner.invoke(app, ["check", str(case2)], env={"COLUMNS": "200"})
    ratio = predict_tre_rms(far, 0.3, sphere[None])[0] / (0.3 / 2)
    assert r2.exit_code == 0 and f"warning: nerve: the predicted registration error there, " \
        f"{ratio * 0.15:.3f} mm RMS, is {ratio:.2f}x its minimum (0.150 mm at the fiducials' centroid)" in r2.stdout, \
        r2.stdout


# --- the predicted TRE's growth away from the fiducials ---------------------------------------

def test_the_sample_case_checks_without_a_warning():
    """The flagship sample's screws lie on the skull's surface around the ear and its structures
    10-25 mm deep: outside the screws' (shallow) convex hull, but within 1.5x the minimal TRE."""
    r = runner.invoke(app, ["check", str(ck.ROOT / "sample_cases" / "temporal_bone" / "case.yaml")],
                      env={"COLUMNS": "200"})
    assert r.exit_code == 0 and "case is valid" in r.stdout, r.output
    assert "warning" not in r.output.lower(), r.output


def _tetrahedron(centre, a):
    """A regular tetrahedron's vertices, circumradius `a`: isotropic, so the predicted TRE at a
    distance D from its centroid is FLE/sqrt(4) sqrt(1 + D^2/a^2) in every direction."""
    v = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])
    return np.asarray(centre) + v * a / np.sqrt(3.0)


@pytest.mark.parametrize("with_fle", [True, False])
def test_a_structure_far_from_clustered_fiducials_is_warned(tmp_path, with_fle):
    from margins.case.model import load_case
    from margins.case.placement import TRE_GROWTH_WARN, placement_report
    sphere, a = physical(ck.CENTRE), 4.0
    fid = _tetrahedron(sphere + [3.0 * a, 0.0, 0.0], a)           # clustered on one side, 3x their spread away
    play = {"sources": [{"type": "gaussian", "name": "play", "sigma_mm": 0.05, "coupling": "per_point"}]}
    case = ck.write_case(tmp_path, budget=budget() if with_fle else play,
                         extra={"placement": {"fiducials": fid.tolist()}})
    row = placement_report(load_case(case))["structures"][0]
    D = row["distance_mm"]
    assert abs(D - 3.0 * a) < 0.5 and row["tre_ratio"] == pytest.approx(np.sqrt(1.0 + D ** 2 / a ** 2), abs=1e-12)
    assert row["tre_ratio"] > TRE_GROWTH_WARN and not row["inside_hull"]
    tre = predict_tre_rms(fid, 0.3, np.array(row["centroid_mm"])[None])[0]
    assert row["tre_ratio"] == pytest.approx(tre / (0.3 / np.sqrt(4)), abs=1e-12)
    r = runner.invoke(app, ["check", str(case)], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    warned = [line for line in r.stdout.splitlines() if line.startswith("warning:")]
    assert len(warned) == 1 and f"is {row['tre_ratio']:.2f}x its minimum" in warned[0], r.stdout
    assert ("3.16x" in warned[0]) and "relative to their spread" in warned[0]
    if with_fle:
        assert row["tre_rms_mm"] == pytest.approx(tre, abs=1e-12) and f"{tre:.3f} mm RMS" in warned[0]
        assert "(0.150 mm at the fiducials' centroid)" in warned[0]
    else:
        assert row["tre_rms_mm"] is None and "no registration source gives an FLE" in warned[0]
    # nearer than 1.5x (D < sqrt(1.25) a), no warning
    near = ck.write_case(tmp_path / "near", budget=budget(), extra={"placement": {"fiducials": _tetrahedron(
        sphere + [a, 0.0, 0.0], a).tolist()}})
    r = runner.invoke(app, ["check", str(near)], env={"COLUMNS": "200"})
    assert r.exit_code == 0 and "warning" not in r.stdout, r.stdout


# --- the robot base pose ---------------------------------------------------------------------

def _robot(pose, **change):
    from errormodels.base import SourceContext
    from errormodels.robot import Robot, RobotConfig
    from tests.synth import preset_source
    cfg = {k: v for k, v in preset_source("robot").items() if k not in ("base_translation_mm", "base_axes")}
    cfg["attachment"] = {**cfg["attachment"], "robot_mass_kg": 0.0, **change}
    return Robot(RobotConfig(**cfg), SourceContext(grid=None, robot_base=pose, robot_base_from="test"))


def test_the_robot_and_its_frame_move_with_the_placed_base():
    """A base pose moved by a rigid motion (Q, s) moves every shared error of the robot, its
    positioning frame and screws included, with it: G at Q p + s is Q G(p), to rounding."""
    from errormodels.robot_config import base_rotation
    from tests.synth import sample_placement
    R, t, _ = sample_placement()
    Q, s = base_rotation(rotation_deg=[20.0, -35.0, 50.0]), np.array([40.0, -15.0, 120.0])
    a, b = _robot((R, t)), _robot((Q @ R, Q @ t + s))
    pts = np.array([[-10.0, 0.0, 0.0], [-6.0, 5.0, -4.0], [-12.0, -6.0, 7.0]])
    Ga, Gb = a.shared_sensitivity(pts), b.shared_sensitivity(pts @ Q.T + s)
    assert Ga.shape == Gb.shape and np.abs(Ga).max() > 0
    assert np.allclose(Gb, np.einsum("ij,pjm->pim", Q, Ga), atol=1e-9 * np.abs(Ga).max())
    # the tip force's compliance (robot and frame at nominal screws, a unit-vector term): C at
    # Q p + s is Q C(p) Q^T
    def force_term(robot, p):
        fixed = next(term.L for term in robot.point_terms(p) if term.family == "mount")
        frame = robot.attachment.tip_compliance(p, np.ones(robot.attachment.n_factors))
        return fixed + robot.mount_arms(p)[:, 3, None, None] * frame
    La, Lb = force_term(a, pts), force_term(b, pts @ Q.T + s)
    assert np.allclose(Lb, Q @ La @ Q.T, atol=1e-9 * np.abs(La).max())
    # the same frame given in image space at pose A gives A's figures; left there, it does not
    # follow the base to B (so the check above can fail)
    att = a.config.attachment

    def in_image(rot, origin):
        return {"frame": "image", "nodes_mm": (np.asarray(att.nodes_mm) @ rot.T + origin).tolist(),
                "screws": [{"node": sc.node, "direction": (np.asarray(sc.direction) @ rot.T).tolist()}
                           for sc in att.screws],
                "beams": [{"nodes": list(bm.nodes), "section": bm.section,
                           "y_ref": (np.asarray(bm.y_ref) @ rot.T).tolist()} for bm in att.beams],
                "skull_inward_normal": (np.asarray(att.skull_inward_normal) @ rot.T).tolist(),
                "robot_com_mm": (np.asarray(att.robot_com_mm) @ rot.T + origin).tolist()}
    assert np.allclose(force_term(_robot((R, t), **in_image(R, t)), pts), La, atol=1e-12 * np.abs(La).max())
    stuck = _robot((Q @ R, Q @ t + s), **in_image(R, t))
    assert not np.allclose(force_term(stuck, pts @ Q.T + s), Lb, atol=1e-3 * np.abs(La).max())


def test_robot_base_given_twice_is_refused(tmp_path):
    from errormodels.base import SourceContext
    from errormodels.robot import Robot, RobotConfig
    from tests.synth import preset_source
    with pytest.raises(ValueError, match="the robot base pose is given twice: here and in the case's "
                                         "placement.robot_base \\(case.yaml: placement.robot_base\\)"):
        Robot(RobotConfig(**preset_source("robot")),
              SourceContext(grid=None, robot_base=(np.eye(3), np.zeros(3)), robot_base_from="case.yaml: placement.robot_base"))
    case = ck.write_case(tmp_path, extra={"placement": {"robot_base": {"origin_mm": [0, 0, 0],
                                                                       "axes": [[1, 0, 0], [0, 1, 0], [0, 1, 0]]}}})
    r = runner.invoke(app, ["check", str(case)])
    assert r.exit_code == 1 and "placement.robot_base.axes: base axes must be orthonormal" in r.stderr, r.stderr
