"""The budget presets in configs/: they load, and their error figures are what their comments say."""


import numpy as np
import pytest

from errormodels.base import SourceContext
from margins.case.budget import load_budget
from margins.core.pointreg import predict_tre_rms
from margins.core.points import read_points
from margins.engine.errormodel import ErrorModel
from margins.engine.errorstats import source_stats
from tests import casekit, synth

CONFIGS = casekit.ROOT / "configs"
GRID = synth.cube_grid(160, 0.25)
# mastoid targets: the target region of the sample temporal bone (around the image origin)
MASTOID = np.array([[x, y, z] for x in (-12.0, -8.0, -4.0) for y in (-8.0, 0.0, 8.0) for z in (-8.0, 0.0, 8.0)])


# the sample case's placement (presets hold no patient coordinates)
FIDUCIALS = read_points(casekit.ROOT / "sample_cases" / "temporal_bone" / "fiducials.mrk.json")[1]


_R, _ORIGIN, GRAVITY = synth.sample_placement()
ROBOT_BASE = (_R, _ORIGIN)


def budget(name):
    return load_budget(name, CONFIGS / "case.yaml", SourceContext(grid=GRID, fiducials=FIDUCIALS,
                                                                   fiducials_from="fiducials.mrk.json",
                                                                   robot_base=ROBOT_BASE, robot_base_from="sample",
                                                                   gravity=GRAVITY, gravity_from="sample"))


def stats(b, points, n=6000):
    return source_stats(ErrorModel(b.sources, seed=1), GRID, points, n)


@pytest.mark.parametrize("preset", ["bone_attached_mastoidectomy.yaml", "gaussian_setup.yaml"])
@pytest.mark.slow
def test_mean_free_space_error_at_mastoid_targets_is_in_the_published_range(preset):
    """Dillon et al. 2015 measured <= 0.50 mm mean free-space error (0.38 mm at the cavity border)."""
    total = stats(budget(preset), MASTOID)[-1]
    assert 0.30 <= total["mean_mm"] <= 0.50, total


@pytest.mark.slow
def test_bone_attached_preset_has_every_model_source():
    b = budget("bone_attached_mastoidectomy.yaml")
    assert [s.type_name for s in b.sources] == ["registration", "image_distortion", "robot"]
    rows = stats(b, MASTOID, 4000)
    reg = rows[0]
    fid = FIDUCIALS
    predicted = np.sqrt(np.mean(predict_tre_rms(fid, b.raw["sources"][0]["fle_rms_mm"], MASTOID) ** 2))
    assert reg["rms_mm"] == pytest.approx(predicted, rel=0.04)
    robot = rows[2]
    assert robot["coupling"] == "mixed" and robot["rms_mm"] > reg["rms_mm"]
    # the robot's deflection along the spindle / feed makes the total error anisotropic
    assert rows[-1]["anisotropy"] > 1.3


def test_optical_navigation_preset_loads_and_reports_principal_axes():
    b = budget("optical_navigation.yaml")
    assert {s.type_name for s in b.sources} == {"navigation_chain"}
    total = stats(b, MASTOID, 4000)[-1]
    assert 0.1 < total["rms_mm"] < 1.5
    std = total["principal_std_mm"]
    assert std[0] >= std[1] >= std[2] > 0
    axes = np.asarray(total["principal_axes"])
    assert np.allclose(axes @ axes.T, np.eye(3), atol=1e-9)
    assert 2 / 3 <= total["share_first_two"] <= 1.0


@pytest.mark.slow
def test_margin_errors_prints_each_source_at_each_structure():
    import json

    from typer.testing import CliRunner

    from cli.app import app
    case = casekit.ROOT / "sample_cases" / "temporal_bone" / "case.yaml"
    r = CliRunner().invoke(app, ["errors", str(case), "--json", "--trials", "1000"])
    assert r.exit_code == 0, r.output
    table = json.loads(r.stdout)
    assert [t["structure"] for t in table] == ["facial_nerve", "chorda_tympani", "sigmoid_sinus",
                                               "external_auditory_canal"]
    for t in table:
        names = [row["name"] for row in t["sources"]]
        assert names == ["registration", "ct-distortion", "robot", "robot: attachment", "total"]
        rows = {row["name"]: row for row in t["sources"]}
        tot = rows["total"]
        sources = [rows[n] for n in ("registration", "ct-distortion", "robot")]
        assert tot["rms_mm"] ** 2 == pytest.approx(sum(r["rms_mm"] ** 2 for r in sources), rel=0.1)
        # the skull attachment (frame + screw-bone interfaces) carries a visible part of the error
        att = rows["robot: attachment"]
        assert att["type"] == "component" and 0.04 < att["share"] < 0.25
        assert att["rms_mm"] < rows["robot"]["rms_mm"]
    r = CliRunner().invoke(app, ["errors", str(case), "--trials", "300"])
    assert r.exit_code == 0 and "robot: attachment" in r.stdout and "share" in r.stdout


def test_the_attachment_row_is_the_frame_under_force_and_weight_trial_by_trial():
    """`margin errors`' attachment row re-simulated independently: per pilot trial, the frame's
    compliance at that trial's screw factors (Attachment.tip_compliance) on the force along the
    engine's unit vector, plus the weight's sag at the same factors."""
    from margins.engine.errormodel import ErrorModel
    from margins.engine.errorstats import displacement_stats
    from margins.engine.kernel import point_draws
    b = budget("bone_attached_mastoidectomy.yaml")
    rows = stats(b, MASTOID, 400)
    att_row = next(r for r in rows if r["name"] == "robot: attachment")
    robot, sid = b.sources[2], 2
    one = ErrorModel([robot], seed=1, source_ids=[sid])
    stream = one.stream("pilot", 400)
    vids = GRID.linear_ids(np.round(GRID.physical_to_index(MASTOID)).astype(int))
    c = one.mount_col
    u = point_draws(vids, np.arange(400), one.fam[c:c + 3], one.colkey[c:c + 3], stream.key)
    att, F = robot.attachment, robot.force_magnitude(MASTOID)
    s = robot.stiffness_factors(stream.theta)
    e = np.stack([np.einsum("pij,pj->pi", att.tip_compliance(MASTOID, s[k]), u[k] * F[:, None])
                  + att.weight_displacement(MASTOID, s[k]) for k in range(400)])
    assert displacement_stats(e)["rms_mm"] == pytest.approx(att_row["rms_mm"], rel=1e-9)
