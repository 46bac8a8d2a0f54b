"""Real-resolution anatomy: the cell hit test, exact culling (bit for bit), certification over the
whole drillable band against its closed form, and a thin oblique tube checked by cell membership."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from errormodels.base import SourceContext
from errormodels.robot import Robot, RobotConfig
from errormodels.segmentation import Segmentation, SegmentationConfig
from margins.case.model import load_case
from margins.case.settings import Settings
from margins.core.geometry import Grid
from margins.engine import cells
from margins.engine.errormodel import ErrorModel
from margins.engine.growth import grow
from margins.engine.plan import error_model
from margins.engine.region import make_crop
from margins.engine.trial import TrialModel
from tests import casekit, synth

ROOT = casekit.ROOT
SAMPLE = ROOT / "sample_cases" / "temporal_bone" / "case.yaml"
OBLIQUE = tuple(np.linalg.qr(np.array([[0.9, -0.3, 0.2], [0.4, 0.8, -0.1], [-0.1, 0.3, 0.95]]))[0].T.ravel())


def both(model, crop, S, grid, rows, stream, window=None):
    """failing / counts / union of culled and unculled trial models (the unculled one computes
    every linear form afresh; the culled one keeps them where the budget's form is costly)."""
    out = []
    for cull in (True, False):
        tm = TrialModel(model, crop, S, grid, cull=cull, form_cache_bytes=None if cull else 0)
        out.append((tm.failing(rows, stream, window), tm.counts(rows, stream, window),
                    tm.union_failures(rows, stream, window), tm))
    return out


def assert_same(a, b):
    (pa, fa), ca, ua, tma = a
    (pb, fb), cb, ub, tmb = b
    assert np.array_equal(pa, pb) and np.array_equal(fa, fb)
    assert np.array_equal(ca, cb) and np.array_equal(ua, ub)
    assert tmb.culled == 0 and tma.culled > 0


@pytest.mark.parametrize("budget", ["gaussian+uniform", "burr+segmentation", "robot", "oblique+extruded"])
@pytest.mark.slow
def test_culled_fail_sets_equal_unculled_bit_for_bit(budget):
    h = (0.2, 0.25, 0.3)
    direction = OBLIQUE if budget == "oblique+extruded" else synth.IDENTITY
    grid = synth.cube_grid((30, 28, 26), h, direction)
    centre = (0.0, -0.2, 0.05) if budget != "oblique+extruded" else \
        tuple(grid.index_to_physical(np.array([[0.0, 14.0, 13.0]]))[0])     # on the image face x = 0
    mask = synth.sphere(grid, 1.2, centre=centre)
    srcs = [synth.gaussian([0.15, 0.1, 0.25], "shared", grid), synth.gaussian(0.06, "per_point", grid),
            synth.uniform([0.03, 0.0, 0.05], "per_point", grid)]
    burr = 0.0
    if budget == "burr+segmentation":
        burr = 0.15
        srcs.append(Segmentation(SegmentationConfig(type="segmentation", sigma_mm=0.05, mean_mm=0.02),
                                 SourceContext(grid)))
    if budget == "robot":
        cfg = synth.preset_source("robot")
        cfg.pop("force_from_density", None)
        srcs = [Robot(RobotConfig(**cfg), SourceContext(grid)), synth.gaussian(0.1, "shared", grid)]
    model = ErrorModel(srcs, seed=5, burr_radius=burr)
    crop = make_crop(mask, grid, 2.0)
    S = mask[crop.slices]
    if budget == "oblique+extruded":
        assert crop.extrude.any()
    sd = cells.signed_distance(S, crop.grid.spacing)
    rows = np.argwhere(~S & (sd < 1.8))
    stream = model.stream("rank", 1500)
    culled, plain = both(model, crop, S, grid, rows, stream)
    assert_same(culled, plain)
    assert 0 < len(culled[0][1]) < 0.5 * len(rows) * 1500          # some, not most, pairs fail
    assert_same(*both(model, crop, S, grid, rows[::3], stream, (517, 1400)))   # a window of trials


@pytest.mark.slow
def test_kept_linear_forms_change_no_answer():
    """The robot's forms kept for part of the voxels (a small cap), the voxels asked in another
    order and batch: the same failing trials as forms computed afresh every time."""
    grid = synth.cube_grid((24, 24, 24), (0.25, 0.25, 0.25))
    mask = synth.sphere(grid, 1.0)
    cfg = synth.preset_source("robot")
    cfg.pop("force_from_density", None)
    model = ErrorModel([Robot(RobotConfig(**cfg), SourceContext(grid)), synth.gaussian(0.05, "per_point", grid)],
                       seed=2)
    assert model.costly_form
    crop = make_crop(mask, grid, 1.5)
    S = mask[crop.slices]
    rows = np.argwhere(~S & (cells.signed_distance(S, crop.grid.spacing) < 1.2))
    stream = model.stream("stop", 800)
    fresh = TrialModel(model, crop, S, grid, form_cache_bytes=0)
    kept = TrialModel(model, crop, S, grid, form_cache_bytes=300 * (24 * (model.shared_dim + len(model.fam)) + 4))
    assert kept.form.on and kept.form.cap == 300 < len(rows)
    want = fresh.failing(rows, stream)
    kept.counts(rows[::-2], stream)                      # fills the cache with other batches
    assert kept.form.n == 300
    got = kept.failing(rows, stream)
    assert np.array_equal(want[0], got[0]) and np.array_equal(want[1], got[1]) and len(want[1]) > 0
    assert np.array_equal(fresh.counts(rows[5:], stream), kept.counts(rows[5:], stream))


@pytest.mark.slow
def test_culled_equals_unculled_on_the_sample_with_the_preset():
    case = load_case(SAMPLE)
    model = error_model(case)
    s = next(x for x in case.structures if x.name == "chorda_tympani")
    crop = make_crop(s.mask, case.grid, 2.0)
    S = s.mask[crop.slices]
    sd = cells.signed_distance(S, crop.grid.spacing)
    rows = np.argwhere(~S & (sd < 1.6))[::4]
    stream = model.stream("stop", 2000)
    culled, plain = both(model, crop, S, case.grid, rows, stream)
    assert_same(culled, plain)
    assert culled[3].culled > 0.5 * len(rows) * 2000                 # most pairs never reach the kernel


# --- the hit test ----------------------------------------------------------------------------------

def tips(S, spacing, points, thresh=0.0):
    """Damage of tips at grid indices `points`: the crop's first voxel targeted, displaced by a
    shared translation (G = identity) that puts the tip there."""
    grid = Grid(S.shape, spacing, (0.0, 0.0, 0.0), synth.IDENTITY)
    src = synth.gaussian(1.0, "shared", grid)
    model = ErrorModel([src], seed=0, burr_radius=thresh)
    crop = make_crop(S, grid, 0.0)
    tm = TrialModel(model, crop, S[crop.slices], grid, cull=False)
    stream = model.stream("rank", len(points))
    stream.theta[:] = (np.asarray(points, float) - crop.lo) * np.asarray(spacing)
    (ptr, fails) = tm.failing(np.zeros((1, 3), int), stream)
    out = np.zeros(len(points), bool)
    out[fails] = True
    return out


@pytest.mark.parametrize("shape", ["single voxel", "oblique line"])
def test_every_point_inside_a_labelled_cell_is_damage(shape):
    spacing = (0.1, 0.12, 0.15)
    S = np.zeros((12, 12, 12), bool)
    if shape == "single voxel":
        S[6, 6, 6] = True
        cellz = [(6, 6, 6)]
    else:
        cellz = [(3 + k, 3 + k, 4 + k) for k in range(6)]     # a one-voxel-thick diagonal line
        for c in cellz:
            S[c] = True
    corners = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], float)
    edges = np.array([[a, b, 0] for a in (-1, 1) for b in (-1, 1)] + [[0, a, b] for a in (-1, 1) for b in (-1, 1)], float)
    inside, outside = [], []
    for c in cellz:
        for off in np.vstack([corners, edges]):
            inside.append(np.asarray(c) + 0.4999 * off)        # in the cell, at a corner or an edge
            p = np.asarray(c) + 0.5001 * off                   # just beyond the corner / edge
            if not synth.in_cells(S, p[None])[0]:
                outside.append(p)
    assert tips(S, spacing, inside).all()
    assert not tips(S, spacing, outside).any()
    assert len(outside) > 10


def test_a_burr_counts_the_distance_to_the_cells_and_never_less():
    """With a threshold, damage iff a lower bound of the distance to the cells is below it: every
    tip within the burr of a cell is damage (never less conservative than the exact test)."""
    spacing = (0.1, 0.1, 0.1)
    S = np.zeros((14, 14, 14), bool)
    S[7, 7, 7] = True
    rng = np.random.default_rng(3)
    pts = 7 + rng.uniform(-4, 4, (4000, 3))
    box = np.clip(np.abs(pts - 7) - 0.5, 0, None) * 0.1                 # exact distance to the cell (mm)
    exact = np.sqrt((box ** 2).sum(1))
    hit = tips(S, spacing, pts, thresh=0.2)
    assert hit[exact < 0.2].all()                                       # nothing closer is missed
    in_crop = np.all((pts >= 4.5) & (pts <= 9.5), axis=1)               # the crop pads 2 voxels
    assert not hit[in_crop & (exact >= 0.2 + 2 * cells.half_diagonal(spacing))].any()
    assert not hit[~in_crop & (exact >= 0.5)].any()                     # beyond: the distance grows


# --- certification over the whole drillable band --------------------------------------------------

def band_truth(S: np.ndarray, drillable: np.ndarray, s: float) -> float:
    """Exact preservation when every drillable voxel is targeted with an isotropic per-point Gaussian
    (std s voxels, index-aligned grid): voxels are independent, so it is the product of 1 - p_v, and
    p_v = sum over labelled cells j of prod_a [Phi((j_a - v_a + 1/2) / s) - Phi((j_a - v_a - 1/2) / s)]."""
    lab = np.argwhere(S)
    log_pres = 0.0
    for chunk in np.array_split(np.argwhere(drillable), max(1, int(drillable.sum()) // 2000)):
        d = lab[None, :, :] - chunk[:, None, :]
        p = np.prod(norm.cdf((d + 0.5) / s) - norm.cdf((d - 0.5) / s), axis=2).sum(axis=1)
        log_pres += np.log1p(-np.minimum(p, 1 - 1e-300)).sum()
    return float(np.exp(log_pres))


@pytest.fixture(scope="module")
def per_point_sphere():
    h, sigma = 0.1, 0.2                    # sigma / voxel = 2
    grid = synth.cube_grid(40, h)
    mask = synth.sphere(grid, 0.4)
    model = synth.model([synth.gaussian(sigma, "per_point", grid)], seed=5)
    return grid, mask, model, sigma / h


@pytest.mark.parametrize("seed", [5, 3])
@pytest.mark.slow
def test_certified_bound_holds_over_every_drillable_voxel(per_point_sphere, seed):
    grid, mask, model, s = per_point_sphere
    model = synth.model(model.sources, seed=seed)
    res = grow("s", mask, grid, model, [0.9], Settings(trials=2000, seed=seed))
    occ = np.zeros(grid.size, bool)
    occ[res.crop.slices] = res.structure | res.margin
    truth = band_truth(mask, ~occ, s)
    shell = np.zeros(grid.size, bool)
    shell[res.crop.slices][tuple(res.shell.T)] = True
    shell_only = band_truth(mask, shell, s)
    assert shell_only > truth                        # the voxels beyond the shell do fail now and then
    v = res.validation
    assert v.lower_bound < truth                     # the reported bound holds for the whole band
    assert res.certified and truth >= 0.9            # and a certified plan's truth reaches P*
    assert res.history[-1]["certification"]["band_voxels"] > 3 * len(res.shell)


# --- a thin oblique tube, checked by an independent cell-membership Monte Carlo --------------------

@pytest.mark.slow
def test_thin_oblique_tube_is_preserved_by_cell_membership():
    h = 0.1
    grid = synth.cube_grid((36, 36, 36), h)
    pts = synth.points_of(grid)
    axis = np.array([1.0, 0.7, 0.45]) / np.linalg.norm([1.0, 0.7, 0.45])
    rel = pts - (pts @ axis)[..., None] * axis
    mask = (np.linalg.norm(rel, axis=-1) <= 0.2) & (np.abs(pts @ axis) <= 1.2)
    sigma = np.array([0.10, 0.08, 0.12])
    model = synth.model([synth.gaussian(sigma.tolist(), "shared", grid)], seed=7)
    res = grow("tube", mask, grid, model, [0.99], Settings(trials=6000, seed=7))
    assert res.certified
    occ = res.structure | res.margin
    sd = cells.signed_distance(res.structure, res.crop.grid.spacing)
    band = np.argwhere(~occ & (sd < res.reach_mm)).astype(float)
    rng = np.random.default_rng(2024)
    n = 6000
    t = rng.standard_normal((n, 3)) * sigma / h
    ok = np.array([not synth.in_cells(res.structure, band + t[k]).any() for k in range(n)])
    assert ok.mean() >= 0.99 - 2 * np.sqrt(0.99 * 0.01 / n)
