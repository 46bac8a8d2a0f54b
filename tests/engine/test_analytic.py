"""The analytic engine against Monte Carlo, and nested preservation levels."""

import json

import nibabel as nib
import numpy as np
import pytest
from scipy.stats import chi2
from typer.testing import CliRunner

from cli.app import app
from margins.case.settings import Settings
from margins.engine.growth import grow, thickness
from tests import casekit as ck
from tests import synth

H = 0.25
runner = CliRunner()


def both(mask, grid, sources, p, **kw):
    m = synth.model(sources)
    st = Settings(trials=6000, seed=4, **kw)
    return grow("mc", mask, grid, m, [p], st), grow("an", mask, grid, m, [p], st.model_copy(update={"method": "analytic"}))


@pytest.mark.parametrize("case", ["sphere", "anisotropic", "slab", "mixed"])
@pytest.mark.slow
def test_analytic_margins_are_certified_and_never_thinner_than_monte_carlo(case):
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
    # conservative by construction (a lower bound but for the documented exceptions), and not
    # grossly so: measured 1.00 (slab, exact), 1.14 (sphere), 1.22 (anisotropic), 1.57 (mixed)
    assert 0.97 * vm <= va <= 1.65 * vm, (vm, va)
    # the analytic margin is certified by Monte Carlo on an independent stream, in one round,
    # and that independent estimate is not below the analytic figure the engine stopped at
    v = an.validation
    assert v is not None and an.certified and v.lower_bound >= 0.99 and an.certification_rounds == 1
    assert v.estimate >= an.in_sample_stop - 3 * np.sqrt(an.in_sample_stop * (1 - an.in_sample_stop) / v.trials)
    # certification sized by the engine that ran: 50 / (1 - P*) for the analytic one, never
    # fewer than the decision trials for Monte Carlo
    assert v.trials == 5000 and mc.validation.trials == 6000


@pytest.mark.slow
def test_analytic_band_preservation_is_below_the_exact_one_on_a_fine_mixed_slab():
    """A slab at 0.1 mm under a shared shift along its normal (sigma_s) and a per-point error
    (sigma_p): exactly, P = E_t[prod_v Phi((sdf_v - t) / sigma_p)] over every drillable voxel v,
    t ~ N(0, sigma_s^2) (a one-dimensional integral). The shell-only product at the mean shift
    (the first analytic engine: F_chi2,3(d_w^2) x prod_shell Phi(d / sigma_p)) stopped at the
    shell 0.45 mm out, claiming 0.9959 where the exact preservation is 0.978; the analytic figure
    must stay below the exact one over the whole band, and the margin at most one layer thicker
    than the thinnest that reaches the level exactly."""
    from scipy.special import log_ndtr
    h, ss, sp = 0.1, 0.05, 0.1
    grid = synth.cube_grid((30, 30, 40), h)
    mask = np.zeros(grid.size, bool)
    mask[:, :, :12] = True
    src = [synth.gaussian([1e-6, 1e-6, ss], "shared", grid), synth.gaussian(sp, "per_point", grid)]
    res = grow("slab", mask, grid, synth.model(src), [0.99],
               Settings(trials=4000, seed=2, certify=False, method="analytic", connectivity=6))
    t = np.linspace(-8 * ss, 8 * ss, 2001)
    w = np.exp(-0.5 * (t / ss) ** 2)

    def exact(margin):
        sdf = res.sdf[(res.sdf < 2.0) & ~res.structure & ~margin]       # the drillable band
        logp = np.array([log_ndtr((sdf - x) / sp).sum() for x in t])
        return float((w * np.exp(logp)).sum() / w.sum())

    assert res.in_sample_stop <= exact(res.margin) and exact(res.margin) >= 0.99
    shell = float(thickness(res)[0].max())
    assert np.allclose(thickness(res)[0], shell)                      # a flat shell
    two_less = (res.sdf < shell - 2 * h - 1e-9) & ~res.structure
    assert exact(two_less) < 0.99, shell


@pytest.mark.parametrize("start", [None, 0.01, 3.9])
@pytest.mark.slow
def test_best_rho_finds_the_maximum_of_the_bound(start):
    """Against a dense search of rho, from any start; the derivatives it uses against differences."""
    from scipy.special import log_ndtr

    from margins.engine.analytic import _log_phi_sum, best_rho
    rng = np.random.default_rng(3)
    d = rng.uniform(0.3, 1.2, 5000)
    tau, sigma = rng.uniform(0.08, 0.2, 5000), rng.uniform(0.03, 0.08, 5000)
    rho_max = 4.0

    def g(r):
        return chi2.logcdf(r * r, 3) + log_ndtr((d - r * tau) / sigma).sum()

    grid = np.linspace(1e-3, rho_max, 20001)
    dense = max(g(r) for r in grid)
    rho, val = best_rho(rho_max, d, tau, sigma, start)
    assert val == pytest.approx(g(rho), abs=1e-9) and val >= dense - 1e-9
    s0, s1, s2 = _log_phi_sum(d, tau, sigma, 1.5)
    h = 1e-5
    up, dn = _log_phi_sum(d, tau, sigma, 1.5 + h), _log_phi_sum(d, tau, sigma, 1.5 - h)
    assert s1 == pytest.approx((up[0] - dn[0]) / (2 * h), rel=1e-5)
    assert s2 == pytest.approx((up[1] - dn[1]) / (2 * h), rel=1e-5)


def test_box_distance_is_the_exact_distance_to_a_cell():
    """Identity metric: the Euclidean distance to a unit cube (closed form); a random metric:
    never above a dense search of the cell and within its grid's resolution."""
    from margins.engine.whitened import box_distance2
    rng = np.random.default_rng(1)
    c = rng.normal(size=(40, 3)) * 2
    cent = np.round(rng.normal(size=(40, 3, 3)) * 2)
    eye = np.broadcast_to(np.eye(3), (40, 3, 3))
    gap = np.maximum(np.abs(cent - c[:, None, :]) - 0.5, 0.0)
    assert np.allclose(box_distance2(c, eye, cent), (gap ** 2).sum(-1), atol=1e-12)
    B = rng.normal(size=(40, 3, 3))
    A = B @ np.swapaxes(B, 1, 2) + 0.05 * np.eye(3)
    d2 = box_distance2(c, A, cent)
    g = np.linspace(-0.5, 0.5, 31)
    grid_pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    for k in range(40):
        for j in range(3):
            y = cent[k, j] + grid_pts - c[k]
            dense = np.einsum("ni,ij,nj->n", y, A[k], y).min()
            assert d2[k, j] <= dense + 1e-9 and d2[k, j] >= 0.99 * dense - 1e-9


def test_analytic_sphere_hits_the_chi2_radius():
    grid = synth.cube_grid(48, H)
    mask = synth.sphere(grid, 2.0)
    res = grow("s", mask, grid, synth.model([synth.gaussian(0.3, "shared", grid)]), [0.99],
               Settings(trials=4000, seed=1, certify=False, method="analytic"))
    assert abs(np.median(thickness(res)[0]) - 0.3 * np.sqrt(chi2.ppf(0.99, 3))) <= H


def test_whitened_distance_search_is_exhaustive():
    """The bounded scan finds the same minimum as solving every boundary cell of an irregular
    structure, for rotated, anisotropic metrics."""
    from scipy import ndimage

    from margins.engine.analytic import AnalyticScorer
    from margins.engine.region import make_crop
    from margins.engine.trial import TrialModel
    from margins.engine.whitened import box_distance2
    rng = np.random.default_rng(7)
    grid = synth.cube_grid(24, 0.2)
    mask = ndimage.binary_opening(rng.random(grid.size) < 0.5, iterations=1)
    mask &= synth.sphere(grid, 1.4)
    m = synth.model([synth.gaussian(0.1, "shared", grid)])
    crop = make_crop(mask, grid, 1.0)
    S = mask[crop.slices]
    sc = AnalyticScorer(TrialModel(m, crop, S, grid), Settings(trials=500, seed=0, method="analytic"),
                        S.copy(), ~S)
    rows = np.argwhere(~S)[rng.choice(int((~S).sum()), 60, replace=False)]
    B = rng.normal(size=(60, 3, 3)) * 0.1
    cov = B @ np.swapaxes(B, 1, 2) + 1e-3 * np.eye(3)
    centres = sc.grid.index_to_physical(rows) + rng.normal(size=(60, 3)) * 0.05
    dw = sc._whitened_distance(rows, centres, cov)
    Minv = np.linalg.inv(sc.grid.index_to_physical_matrix)
    A = np.linalg.inv(Minv[None] @ cov @ Minv.T[None])
    cidx = sc.grid.physical_to_index(centres)
    cells = np.broadcast_to(sc.cells_idx.astype(float), (60,) + sc.cells_idx.shape)
    every = np.sqrt(box_distance2(cidx, A, np.ascontiguousarray(cells)).min(axis=1))
    assert np.allclose(dw, every, rtol=1e-9, atol=1e-9)


def test_whitened_distance_reaches_cell_corners():
    """A voxel diagonal to a lone cell: its whitened distance is to the cell's corner (the hit
    test's structure), not to the cell's face midpoints (which the engine once used: too far)."""
    from margins.engine.analytic import AnalyticScorer
    from margins.engine.region import make_crop
    from margins.engine.trial import TrialModel
    grid = synth.cube_grid(15, 0.2)
    mask = np.zeros(grid.size, bool)
    mask[7, 7, 7] = True
    m = synth.model([synth.gaussian(0.1, "shared", grid)])
    crop = make_crop(mask, grid, 1.0)
    S = mask[crop.slices]
    tm = TrialModel(m, crop, S, grid)
    sc = AnalyticScorer(tm, Settings(trials=2000, seed=0, method="analytic"), S.copy(), ~S)
    cell = np.argwhere(S)[0]
    rows = (cell + np.array([[1, 1, 1], [2, 0, 0], [1, 1, 0]])).astype(int)
    d, tau, sigma, centres, cov = sc._moments(rows, np.ravel_multi_index(rows.T, sc.sdf.shape))
    dw = sc._whitened_distance(rows, centres, cov)
    # sigma 0.1 mm, cells 0.2 mm: to the corner (0.1, 0.1, 0.1) mm away, the face 0.3 mm away, the edge
    expect = np.array([np.sqrt(3.0), 3.0, np.sqrt(2.0)])
    assert np.allclose(dw, expect, rtol=0.05), (dw, expect)   # the sample's covariance, 2000 trials
    inside = sc._whitened_distance(np.array([cell]), sc.grid.index_to_physical(np.array([cell])) + 0.03,
                                   cov[:1])
    assert inside[0] == 0.0                            # a mean position in the structure: distance 0
    mid = np.sqrt(1.0 + 4.0 + 4.0)             # the nearest face midpoint of the diagonal voxel: 3
    assert dw[0] < 0.6 * mid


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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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


class _Biased:
    """A shared Gaussian whose draws carry a fixed mean offset (mm): a biased source."""

    @staticmethod
    def make(sigma, bias, grid):
        from errormodels.generic import Gaussian

        class Biased(Gaussian):
            def draw_shared(self, rng, n_trials):
                return super().draw_shared(rng, n_trials) + np.asarray(bias, dtype=float)
        g = synth.gaussian(sigma, "shared", grid)
        g.__class__ = Biased
        return g


def _slab_thickness(bias, burr=0.0):
    grid = synth.cube_grid((20, 20, 40), 0.1)
    mask = np.zeros(grid.size, bool)
    mask[:, :, :12] = True
    src = [_Biased.make(0.02, [0.0, 0.0, bias], grid), synth.gaussian(0.05, "per_point", grid)]
    res = grow("slab", mask, grid, synth.model(src, burr=burr), [0.99],
               Settings(trials=3000, seed=1, certify=False, method="analytic", connectivity=6, burr_radius_mm=burr))
    return float(thickness(res)[0].max())


@pytest.mark.slow
def test_a_bias_towards_the_structure_thickens_the_analytic_margin():
    """The mean shared displacement moves every voxel: towards the slab (-z) the margin must grow
    by about the bias, away from it (+z) shrink (the clearance is sdf(p + mu), not sdf(p - mu))."""
    none, toward, away = _slab_thickness(0.0), _slab_thickness(-0.1), _slab_thickness(0.1)
    assert toward >= none + 0.1 - 1e-9 and away <= none - 0.1 + 1e-9, (none, toward, away)


def test_burr_radius_enters_the_shared_bound():
    """Shared only (no per-point spread): the burr radius must keep the whole margin r thicker,
    as the Monte Carlo engine's is (before, the chi-square bound ignored it and certification failed
    round after round)."""
    grid = synth.cube_grid(40, 0.25)
    mask = synth.sphere(grid, 1.5)
    m = synth.model([synth.gaussian(0.2, "shared", grid)], burr=0.6)
    st = Settings(trials=4000, seed=2, method="analytic", burr_radius_mm=0.6)
    res = grow("s", mask, grid, m, [0.99], st)
    assert res.certified and res.certification_rounds <= 2, (res.certification_rounds, res.stop_reason)
    assert np.median(thickness(res)[0]) >= 0.6 + 0.2 * np.sqrt(chi2.ppf(0.99, 3)) - 0.25


def test_best_rho_at_a_shell_inside_the_structure_is_zero_preservation():
    from margins.engine.analytic import best_rho
    d, tau, sigma = np.array([0.5]), np.array([0.1]), np.array([0.05])
    assert best_rho(0.0, d, tau, sigma) == (0.0, -np.inf)
    rho, val = best_rho(1e-120, d, tau, sigma)
    assert np.isfinite(val) and val < -500                     # F_chi(rho^2) ~ rho^3, no underflow crash
