"""`margin verify`: the certified risk of a plan made elsewhere."""

import json

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage, stats
from typer.testing import CliRunner

from cli.app import app
from margins.case.model import load_case
from margins.certify.verify import STREAM
from margins.engine.plan import error_model
from tests import casekit, synth

SPACING = (0.1, 0.1, 0.1)
SHAPE = (44, 44, 44)
R, SIGMA, M = 1.0, 0.15, 0.3


def sphere_case(tmp_path, plan_margin_mm=M, trials=4000):
    """A sphere of radius R (label 2) under one shared isotropic Gaussian; the plan: every voxel
    farther than `plan_margin_mm` from the sphere's voxels (a uniform margin cut away)."""
    i, j, k = np.indices(SHAPE)
    c = (np.asarray(SHAPE) - 1) / 2
    r = np.sqrt((i - c[0]) ** 2 + (j - c[1]) ** 2 + (k - c[2]) ** 2) * SPACING[0]
    lab = (r <= R).astype(np.uint8) * 2
    geo = dict(spacing=SPACING, origin=(3.0, -2.0, 7.5), direction=casekit.DIRECTION)
    dist = ndimage.distance_transform_edt(lab == 0, sampling=SPACING)
    plan = (dist > plan_margin_mm).astype(np.uint8)
    casekit.write_image(tmp_path / "plan.nii.gz", plan, **geo)
    case_file = casekit.shared_gaussian_case(tmp_path, lab, geo, [{"name": "ball", "label": 2, "preservation": 0.5}],
                                             SIGMA, {"trials": 200, "validation_trials": trials, "seed": 3})
    return case_file, lab == 2, plan.astype(bool)


def run(*args):
    return CliRunner().invoke(app, ["verify", *map(str, args)])


@pytest.mark.slow
def test_uniform_margin_around_a_sphere_hits_the_chi_square_form_and_a_brute_force_hit_test(tmp_path):
    """Drilling everything beyond a uniform margin m of a sphere under a shared isotropic Gaussian
    preserves it iff |t| <= m (up to the voxels): P = F_chi2,3((m / sigma)^2). The count equals an
    independent hit test of every plan voxel on the same trials, exactly."""
    case_file, S, plan = sphere_case(tmp_path)
    r = run(case_file, "--plan", tmp_path / "plan.nii.gz", "-o", tmp_path / "out", "--json")
    assert r.exit_code == 0, r.output
    rep = casekit.valid_output("verify", tmp_path / "out" / "verify.json")
    assert json.loads(r.stdout) == rep
    row = rep["structures"][0]
    n = row["trials"]
    # independent: the same trials' shared shifts, every plan voxel displaced, nearest-cell test
    case = load_case(case_file)
    model = error_model(case)
    theta = model.stream(STREAM, n).theta
    idx = np.argwhere(plan & (ndimage.distance_transform_edt(~S, sampling=SPACING) < M + 8 * SIGMA))
    minv = np.linalg.inv(case.grid.index_to_physical_matrix)
    failed = np.zeros(n, bool)
    for a in range(0, n, 500):
        q = idx[None].astype(float) + (theta[a:a + 500] @ minv.T)[:, None, :]
        failed[a:a + 500] = synth.in_cells(S, q).any(axis=1)
    assert row["preserved"] == n - failed.sum()
    # the closed form, with the margin known to within a voxel's half-diagonal
    h = np.sqrt(3) * SPACING[0] / 2
    lo, hi = (stats.chi2.cdf(((M + d) / SIGMA) ** 2, 3) for d in (-h, h))
    se = np.sqrt(0.25 / n)
    assert lo - 3 * se <= row["estimate"] <= hi + 3 * se, (lo, row["estimate"], hi)
    assert row["closest_mm"] >= M
    # the risk map: non-zero only on the plan, largest on the plan's voxels nearest the ball
    risk = np.transpose(sitk.GetArrayFromImage(sitk.ReadImage(str(tmp_path / "out" / "risk_ball.nii.gz"))), (2, 1, 0))
    dist = ndimage.distance_transform_edt(~S, sampling=SPACING)
    assert risk.max() > 0.01 and not risk[~plan].any()
    assert dist[np.unravel_index(np.argmax(risk), risk.shape)] <= dist[plan].min() + SPACING[0]


def test_a_plan_through_the_structure_preserves_it_never_and_exits_3(tmp_path):
    case_file, S, plan = sphere_case(tmp_path, plan_margin_mm=-1.0, trials=600)   # everything, the ball too
    r = run(case_file, "--plan", tmp_path / "plan.nii.gz", "-o", tmp_path / "out")
    assert r.exit_code == 3, r.output
    assert "verifying ball (1/1)" in r.stderr                    # verify showed no progress
    rep = casekit.valid_output("verify", tmp_path / "out" / "verify.json")["structures"][0]    # the inside variant
    assert rep["estimate"] == 0.0 and rep["lower_bound"] == 0.0 and rep["passed"] is False
    assert rep["plan_voxels_inside"] == int(S.sum()) and rep["closest_mm"] == 0.0
    assert "NOT preserved" in r.stdout


@pytest.mark.slow
def test_the_plans_own_trimmed_target_verifies_and_the_risk_map_lies_on_the_grid(tmp_path):
    """`margin plan`'s trimmed target, verified on a stream no planning decision saw: every
    certified structure passes, its estimate not below the certification's lower bound; the risk
    map is on the CT's grid, within [0, 1], zero off the plan, largest next to the structure."""
    case_file = casekit.write_case(tmp_path / "case", simulation={**casekit.DEFAULT_SIMULATION, "trials": 600,
                                                                  "validation_trials": 3000})
    r = CliRunner().invoke(app, ["plan", str(case_file), "-o", str(tmp_path / "plan"), "-q"])
    assert r.exit_code == 0, r.output
    planned = json.loads((tmp_path / "plan" / "report.json").read_text())["structures"][0]
    r = run(case_file, "--plan", tmp_path / "plan" / "target_trimmed.nii.gz", "-o", tmp_path / "ver", "--json")
    assert r.exit_code == 0, r.output
    row = json.loads(r.stdout)["structures"][0]
    assert row["passed"] and row["estimate"] >= planned["validation"]["lower_bound"]
    ct = sitk.ReadImage(str(tmp_path / "case" / "ct.nii.gz"))
    risk_img = sitk.ReadImage(str(tmp_path / "ver" / "risk_nerve.nii.gz"))
    for f in ("GetOrigin", "GetSpacing", "GetDirection", "GetSize"):
        assert np.allclose(getattr(risk_img, f)(), getattr(ct, f)()), f
    import nibabel as nib
    assert np.allclose(nib.load(str(tmp_path / "ver" / "risk_nerve.nii.gz")).affine,
                       nib.load(str(tmp_path / "case" / "ct.nii.gz")).affine, atol=1e-5)
    risk = np.transpose(sitk.GetArrayFromImage(risk_img), (2, 1, 0))
    plan = np.transpose(sitk.GetArrayFromImage(sitk.ReadImage(str(tmp_path / "plan" / "target_trimmed.nii.gz"))),
                        (2, 1, 0)) > 0
    assert risk.min() >= 0 and risk.max() <= 1 and not risk[~plan].any()
    dist = ndimage.distance_transform_edt(casekit.label_array() != casekit.SPHERE_LABEL, sampling=casekit.SPACING)
    if risk.max() > 0:
        assert dist[np.unravel_index(np.argmax(risk), risk.shape)] <= dist[plan].min() + 1.0


@pytest.mark.parametrize("args,field,what", [
    ([], "--plan", "give the plan as --plan FILE"),
    (["--plan", "missing.nii.gz"], "--plan", "plan file not found"),
    (["--plan-label", "9"], "--plan-label", "label 9 does not occur"),
])
def test_bad_plans_are_refused_before_any_work(tmp_path, case_file, args, field, what):
    r = run(case_file, *args, "-o", tmp_path / "out")
    assert r.exit_code == 1, r.output
    assert f": {field}: " in r.output and what in r.output and "Traceback" not in r.output
    assert not (tmp_path / "out").exists()


def test_a_plan_off_the_ct_grid_is_refused(tmp_path, case_file):
    casekit.write_image(tmp_path / "plan.nii.gz", np.ones(casekit.SIZE, np.uint8), spacing=(0.6, 0.5, 0.5))
    r = run(case_file, "--plan", tmp_path / "plan.nii.gz", "-o", tmp_path / "out")
    assert r.exit_code == 1 and "--plan" in r.output and "not on the CT's physical grid" in r.output
    assert not (tmp_path / "out").exists()


def test_plan_label_verifies_the_target_label(tmp_path, case_file):
    r = run(case_file, "--plan-label", casekit.TARGET_LABEL, "-o", tmp_path / "out", "--json")
    assert r.exit_code in (0, 3), r.output
    rep = json.loads(r.stdout)
    assert rep["plan_voxels"] == int((casekit.label_array() == casekit.TARGET_LABEL).sum())
    assert rep["plan"].startswith(f"label {casekit.TARGET_LABEL} of ")


@pytest.mark.slow
def test_the_uniform_margin_curve_is_the_union_of_the_band_beyond_each_thickness(tmp_path):
    """engine.uniform on a plan's certification trials: the preserved count at each thickness MM
    equals the union of failures of the band voxels farther than MM on the same trials (a direct
    evaluation), and the curve follows the chi-square form of the sphere; grow() attaches the
    comparison on its own band (which also holds the shell's voxels beyond the reach)."""
    from margins.engine.growth import grow
    from margins.engine.trial import TrialModel
    case_file, S_full, _ = sphere_case(tmp_path, trials=3000)
    case = load_case(case_file)
    model = error_model(case)
    st = case.settings.model_copy(update={"trials": 400, "validation_trials": 3000})
    res = grow("ball", S_full, case.grid, model, [0.5], st)
    u = res.uniform
    assert u is not None and u["trials"] == 3000
    tm = TrialModel(model, res.crop, res.structure, case.grid)
    stream = model.stream("certify", 3000, res.last.certification_rounds)
    band = np.argwhere((tm.sd < res.reach_mm) & ~res.structure)
    dist = ndimage.distance_transform_edt(~res.structure, sampling=SPACING)[tuple(band.T)]
    from margins.engine import uniform
    bins = uniform.distance_bins(res.structure, SPACING)
    mine = uniform.comparison(tm, band, res.last.margin, res.structure, None, stream, 0.5,
                              res.last.validation.confidence, case.grid.voxel_volume_mm3, bins)
    # fused into the certification's pass: the band outside the margin evaluated once (its
    # worst failing shell per trial), the same comparison
    outside = band[~res.last.margin[tuple(band.T)]]
    worst = tm.worst(outside, stream, bins[tuple(outside.T)])
    assert np.array_equal(worst > 0, tm.union_failures(outside, stream))
    fused = uniform.comparison(tm, band, res.last.margin, res.structure, None, stream, 0.5,
                               res.last.validation.confidence, case.grid.voxel_volume_mm3, bins, worst)
    assert fused == mine
    curve = {mm: p for mm, p in mine["curve"]}
    assert min(curve) <= 0.3 and max(curve) >= 0.9        # scanned from the whole band down past the level
    for mm in (0.3, 0.4, 0.6):
        key = min(curve, key=lambda k: abs(k - mm))
        beyond = np.ceil(dist / uniform.STEP_MM * (1 - uniform.TOL)) * uniform.STEP_MM > key + 1e-12
        direct = 3000 - tm.union_failures(band[beyond], stream).sum()
        assert curve[key] == direct, (key, curve[key], direct)
        h = np.sqrt(3) * SPACING[0] / 2
        lo, hi = (stats.chi2.cdf(((key + d) / SIGMA) ** 2, 3) for d in (-h, h))
        assert lo - 0.03 <= curve[key] / 3000 <= hi + 0.03
    same = u["same_preservation"]
    assert same is not None and same["lower_bound"] >= 0.5
    ref = {mm: p for mm, p in u["curve"]}
    assert abs(ref[0.4] - curve[0.4]) <= 30                # the engine's band: a few more voxels


def test_uniform_margin_plan_is_the_target_trimmed_by_the_dilated_structures(tmp_path, case_file):
    """--uniform-margin MM verifies exactly the plan file target & (distance > MM): same figures."""
    lab = casekit.label_array()
    dist = ndimage.distance_transform_edt(lab != casekit.SPHERE_LABEL, sampling=casekit.SPACING)
    plan = ((lab == casekit.TARGET_LABEL) & (dist > 0.75)).astype(np.uint8)
    casekit.write_image(tmp_path / "plan.nii.gz", plan)
    a = run(case_file, "--uniform-margin", 0.75, "-o", tmp_path / "a", "--json")
    b = run(case_file, "--plan", tmp_path / "plan.nii.gz", "-o", tmp_path / "b", "--json")
    assert a.exit_code == b.exit_code and a.exit_code in (0, 3), a.output
    ra, rb = json.loads(a.stdout), json.loads(b.stdout)
    assert ra["plan_voxels"] == int(plan.sum()) and ra["plan"].startswith("the target trimmed by a uniform")
    assert ra["structures"] == rb["structures"]
    r = run(case_file, "--uniform-margin", -1, "-o", tmp_path / "c")
    assert r.exit_code == 1 and "--uniform-margin" in r.output and not (tmp_path / "c").exists()


def band_beyond(case, mm) -> np.ndarray:
    """Every voxel within some structure's error reach (the planner's band, `within_reach`) whose
    centre lies farther than `mm` from every structure's voxel centres."""
    from margins.engine.region import case_structure_region
    model = error_model(case)
    band = np.zeros(case.grid.size, bool)
    far = np.ones(case.grid.size, bool)
    for s in case.structures:
        region = case_structure_region(case, s, model)
        band[region.crop.slices] |= region.within_reach
        far &= ndimage.distance_transform_edt(~s.mask, sampling=case.grid.spacing) > mm
    return band & far


@pytest.mark.slow
def test_uniform_margin_without_a_target_around_a_sphere_is_the_band_beyond_it_and_the_chi_square_form(tmp_path):
    """A case without a target: --uniform-margin m verifies every voxel within the structures'
    error reach farther than m from them (as `plan` drills around a structure, `region:
    structure`); for the sphere under a shared isotropic Gaussian that preserves it iff |t| <= m,
    up to the voxels: P = F_chi2,3((m / sigma)^2), within the binomial spread of the trials; and
    the figures are exactly those of the plan file that drills everything beyond m."""
    from margins.certify.verify import read_plan
    n = 1200
    case_file, S, _ = sphere_case(tmp_path, trials=n)
    case = load_case(case_file)
    assert case.target is None
    plan, plan_from = read_plan(case, None, None, str(case_file), M)
    want = band_beyond(case, M)
    assert np.array_equal(plan, want) and plan_from.startswith("every voxel within the structures' error reach")
    dist = ndimage.distance_transform_edt(~S, sampling=SPACING)
    assert dist[plan].min() > M and dist[plan].max() > M + 4 * SIGMA     # a ring from m out to the reach
    r = run(case_file, "--uniform-margin", M, "-o", tmp_path / "out", "--json")
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["plan_voxels"] == int(want.sum()) and rep["plan"] == plan_from
    row = rep["structures"][0]
    assert row["trials"] == n and row["closest_mm"] >= M and row["passed"]
    h = np.sqrt(3) * SPACING[0] / 2
    lo, hi = (stats.chi2.cdf(((M + d) / SIGMA) ** 2, 3) for d in (-h, h))
    spread = 4 * np.sqrt(0.25 / n)                          # 4 binomial standard deviations at most
    assert lo - spread <= row["estimate"] <= hi + spread, (lo, row["estimate"], hi)
    # beyond the reach a voxel counts as safe: drilling everything beyond m (the plan file) is the same plan
    r = run(case_file, "--plan", tmp_path / "plan.nii.gz", "-o", tmp_path / "file", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["structures"] == rep["structures"]


def test_uniform_margin_without_a_target_is_the_union_of_the_bands_beyond_every_structure(tmp_path):
    """Two structures, no target: the plan is every voxel within either's error reach, without
    the voxels within MM of either (the other structure's voxels are never drilled)."""
    from margins.certify.verify import read_plan
    from margins.core.exceptions import InputError
    block = {"name": "block", "label": casekit.TARGET_LABEL, "preservation": 0.9}
    case = load_case(casekit.write_case(tmp_path, target=False, structures=casekit.DEFAULT_STRUCTURES + [block]))
    for mm in (0.0, 0.6):
        plan, _ = read_plan(case, None, None, "case.yaml", mm)
        assert np.array_equal(plan, band_beyond(case, mm)), mm
        assert not (plan & (case.structures[0].mask | case.structures[1].mask)).any()
    with pytest.raises(InputError, match="leaves nothing to drill within the structures' error reach"):
        read_plan(case, None, None, "case.yaml", 50.0)


def test_force_never_replaces_the_folder_holding_the_plan(tmp_path, case_file):
    (tmp_path / "out").mkdir()
    casekit.write_image(tmp_path / "out" / "plan.nii.gz", (casekit.label_array() == casekit.TARGET_LABEL).astype(np.uint8))
    r = run(case_file, "--plan", tmp_path / "out" / "plan.nii.gz", "-o", tmp_path / "out", "--force")
    assert r.exit_code == 1 and "holds input 'plan'" in r.output
    assert (tmp_path / "out" / "plan.nii.gz").exists()


@pytest.mark.slow
def test_uniform_comparison_is_against_the_outer_level_only_when_it_was_grown(tmp_path):
    """Nested levels: the comparison names the level it judged (the outer one); when an inner
    level fails and the outer is never grown, there is none."""
    sim = {**casekit.DEFAULT_SIMULATION, "trials": 400, "validation_trials": 2000}
    ok = casekit.write_case(tmp_path / "a", simulation=sim,
                            structures=[{"name": "nerve", "label": 2, "preservation": [0.5, 0.9]}])
    r = CliRunner().invoke(app, ["plan", str(ok), "-o", str(tmp_path / "a" / "out"), "-q"])
    u = json.loads((tmp_path / "a" / "out" / "report.json").read_text())["structures"][0]["uniform_margin"]
    assert r.exit_code == 0 and u["level"] == 0.9
    stuck = casekit.write_case(tmp_path / "b", simulation={**sim, "max_iterations": 1},
                               structures=[{"name": "nerve", "label": 2, "preservation": [0.5, 0.99]}])
    CliRunner().invoke(app, ["plan", str(stuck), "-o", str(tmp_path / "b" / "out"), "-q"])
    rep = json.loads((tmp_path / "b" / "out" / "report.json").read_text())["structures"][0]
    assert len(rep.get("levels", [])) < 2 or not rep["levels"][-1]["certified"]
    assert rep["uniform_margin"] is None
