"""The analytic engine against Monte Carlo, and nested preservation levels."""

import json

import nibabel as nib
import numpy as np
import pytest
from scipy.stats import chi2
from typer.testing import CliRunner

from cli.app import app
from margins.engine.analytic import surface_points
from margins.case.settings import Settings
from margins.engine.growth import grow, thickness

from . import casekit as ck
from . import synth

H = 0.25
runner = CliRunner()


def both(mask, grid, sources, p, **kw):
    m = synth.model(sources)
    st = Settings(trials=6000, seed=4, **kw)
    return grow("mc", mask, grid, m, [p], st), grow("an", mask, grid, m, [p], st.model_copy(update={"method": "analytic"}))


@pytest.mark.parametrize("case", ["sphere", "anisotropic", "slab", "mixed"])
def test_analytic_and_monte_carlo_margins_agree(case):
    if case == "slab":
        grid = synth.cube_grid((16, 16, 40), H)
        mask = np.zeros(grid.size, bool)
        mask[:, :, :12] = True
        sources, kw = [synth.gaussian(0.2, "per_point", grid)], {"connectivity": 6}
    else:
        grid = synth.cube_grid((40, 40, 52), H)
        mask = synth.sphere(grid, 2.0)
        sigma = {"sphere": 0.3, "anisotropic": [0.12, 0.12, 0.4], "mixed": [0.2, 0.15, 0.25]}[case]
        sources, kw = [synth.gaussian(sigma, "shared", grid)], {}
        if case == "mixed":
            sources.append(synth.gaussian(0.08, "per_point", grid))
    mc, an = both(mask, grid, sources, 0.99, **kw)
    assert an.method == "analytic" and mc.method == "monte_carlo"
    vm, va = mc.margin.sum(), an.margin.sum()
    assert abs(va - vm) <= 0.15 * vm, (vm, va)
    # the analytic margin is certified by Monte Carlo on an independent stream
    assert an.validation is not None and an.certified and an.validation.lower_bound >= 0.99
    # certification sized by the engine that ran: 50 / (1 - P*) for the analytic one, never
    # fewer than the decision trials for Monte Carlo
    assert an.validation.trials == 5000 and mc.validation.trials == 6000


def test_analytic_sphere_hits_the_chi2_radius():
    grid = synth.cube_grid(48, H)
    mask = synth.sphere(grid, 2.0)
    res = grow("s", mask, grid, synth.model([synth.gaussian(0.3, "shared", grid)]), [0.99],
               Settings(trials=4000, seed=1, certify=False, method="analytic"))
    assert abs(np.median(thickness(res)[0]) - 0.3 * np.sqrt(chi2.ppf(0.99, 3))) <= H


def test_surface_points_sit_on_the_zero_level():
    grid = synth.cube_grid(20, 0.5)
    mask = synth.sphere(grid, 3.0)
    pts = surface_points(mask, grid)
    from scipy import ndimage
    from margins.engine.cells import signed_distance
    sdf = signed_distance(mask, grid.spacing)
    val = ndimage.map_coordinates(sdf, grid.physical_to_index(pts).T, order=1)
    assert np.abs(val).max() < 1e-9


def test_nested_levels_are_layered_and_each_certified():
    grid = synth.cube_grid(44, H)
    mask = synth.sphere(grid, 1.5)
    m = synth.model([synth.gaussian(0.2, "shared", grid)])
    res = grow("n", mask, grid, m, [0.9, 0.99], Settings(trials=4000, seed=3))
    inner, outer = res.level_results
    assert inner.level == 0.9 and outer.level == 0.99 and res.levels == [0.9, 0.99]
    assert inner.certified and outer.certified and res.certified
    assert np.all(outer.margin[inner.margin]) and outer.margin.sum() > inner.margin.sum()
    assert np.median(thickness(res, inner)[0]) < np.median(thickness(res, outer)[0])
    # the inner level is what a single 0.9 plan gives
    single = grow("s", mask, grid, m, [0.9], Settings(trials=4000, seed=3))
    assert np.array_equal(single.margin, inner.margin)


def test_nested_levels_in_outputs_and_report(tmp_path):
    case = ck.write_case(tmp_path, structures=[{"name": "nerve", "label": 2, "preservation": [0.8, 0.95],
                                                "penalty_weights": [1.0, 10.0]}],
                         simulation={"trials": 600, "validation_trials": 2000})
    r = runner.invoke(app, ["plan", str(case), "--quiet"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "out" / "case"
    if not out.exists():
        out = next((tmp_path / "out").iterdir())
    rep = json.loads((out / "report.json").read_text())
    s = rep["structures"][0]
    assert [lv["preservation_target"] for lv in s["levels"]] == [0.8, 0.95]
    assert all(lv["certified"] for lv in s["levels"])
    eta = 1.0 * (1 - s["levels"][0]["validation"]["estimate"]) + 10.0 * (1 - s["levels"][1]["validation"]["estimate"])
    assert s["penalty"]["eta"] == pytest.approx(eta, abs=1e-7)
    levels = np.asanyarray(nib.load(str(out / "margin_nerve_levels.nii.gz")).dataobj)
    margin = np.asanyarray(nib.load(str(out / "margin_nerve.nii.gz")).dataobj)
    assert set(np.unique(levels)) == {0, 1, 2}
    assert np.array_equal(levels > 0, margin > 0)
    assert (levels == 1).sum() == s["levels"][0]["margin_voxels"]


def test_cli_method_analytic(tmp_path):
    case = ck.write_case(tmp_path)
    r = runner.invoke(app, ["plan", str(case), "--quiet", "--method", "analytic"])
    assert r.exit_code == 0, r.output
    out = next((tmp_path / "out").iterdir())
    rep = json.loads((out / "report.json").read_text())
    assert rep["structures"][0]["method"] == "analytic"
    bad = runner.invoke(app, ["plan", str(case), "--method", "guess"])
    assert bad.exit_code == 1      # validated like simulation.method in the file
    assert "simulation.method (--method): Input should be 'monte_carlo' or 'analytic' (got 'guess')" in bad.stderr


def test_nested_levels_must_increase(tmp_path):
    case = ck.write_case(tmp_path, structures=[{"name": "nerve", "label": 2, "preservation": [0.99, 0.9]}])
    r = runner.invoke(app, ["plan", str(case)])
    assert r.exit_code == 1
    assert "structures[0].preservation: nested levels must be strictly increasing" in r.stderr


def test_nested_levels_in_the_slicer_segmentation(tmp_path):
    import SimpleITK as sitk
    case = ck.write_case(tmp_path, structures=[{"name": "nerve", "label": 2, "preservation": [0.8, 0.95]}],
                         simulation={"trials": 600, "validation_trials": 2000})
    r = runner.invoke(app, ["plan", str(case), "--quiet"])
    assert r.exit_code == 0, r.output
    out = next((tmp_path / "out").iterdir())
    img = sitk.ReadImage(str(out / "plan.seg.nrrd"))          # ITK's NRRD reader, as Slicer's
    arr = sitk.GetArrayFromImage(img)                           # (k, j, i[, layer])
    data = np.transpose(arr, (2, 1, 0))[None] if arr.ndim == 3 else np.transpose(arr, (3, 2, 1, 0))
    names, n = {}, 0
    while img.HasMetaDataKey(f"Segment{n}_Name"):
        names[img.GetMetaData(f"Segment{n}_Name")] = n
        n += 1
    assert "margin_nerve_level1" in names and "margin_nerve_level2" in names
    levels = np.asanyarray(nib.load(str(out / "margin_nerve_levels.nii.gz")).dataobj)
    for k in (1, 2):
        p = f"Segment{names[f'margin_nerve_level{k}']}_"
        layer, value = int(img.GetMetaData(p + "Layer")), int(img.GetMetaData(p + "LabelValue"))
        assert (levels == k).any()
        assert np.array_equal(data[layer] == value, levels == k)
