"""Engine options: burr radius, connectivity, region of interest, the target-limited region."""

import numpy as np
import pytest
from scipy.stats import chi2

from margins.case.settings import Settings
from margins.engine.growth import grow, thickness
from margins.engine.shell import offsets
from tests import synth

H = 0.25


@pytest.mark.slow
def test_burr_radius_adds_to_the_margin():
    grid = synth.cube_grid(44, H)
    mask = synth.sphere(grid, 1.5)
    m0 = synth.model([synth.gaussian(0.2, "shared", grid)])
    m1 = synth.model([synth.gaussian(0.2, "shared", grid)], burr=0.5)
    st = Settings(trials=4000, seed=5)
    a = grow("a", mask, grid, m0, [0.99], st)
    b = grow("b", mask, grid, m1, [0.99], Settings(trials=4000, seed=5, burr_radius_mm=0.5))
    ta, tb = np.median(thickness(a)[0]), np.median(thickness(b)[0])
    expected = 0.2 * np.sqrt(chi2.ppf(0.99, 3))
    assert abs(ta - expected) <= H
    assert abs((tb - ta) - 0.5) <= H          # a burr of radius r needs r more
    assert a.certified and b.certified


def test_neighbourhoods_have_the_right_sizes():
    assert [len(offsets(c)) for c in (6, 18, 26)] == [6, 18, 26]
    assert np.abs(offsets(6)).sum(1).max() == 1 and np.abs(offsets(18)).sum(1).max() == 2


def test_connectivity_changes_the_shell_not_the_answer():
    grid = synth.cube_grid(40, H)
    mask = synth.sphere(grid, 1.5)
    m = synth.model([synth.gaussian(0.25, "shared", grid)])
    r6 = grow("c6", mask, grid, m, [0.99], Settings(trials=3000, seed=1, connectivity=6))
    r26 = grow("c26", mask, grid, m, [0.99], Settings(trials=3000, seed=1, connectivity=26))
    assert len(r6.shell) < len(r26.shell)
    assert abs(np.median(thickness(r6)[0]) - np.median(thickness(r26)[0])) <= H
    assert r6.certified and r26.certified


@pytest.mark.slow
def test_a_small_structure_in_a_large_volume_plans_on_a_crop():
    grid = synth.cube_grid((256, 256, 128), 0.5)
    mask = synth.sphere(grid, 1.5, centre=(10.0, -5.0, 3.0))
    m = synth.model([synth.gaussian(0.3, "shared", grid), synth.gaussian(0.05, "per_point", grid)])
    res = grow("small", mask, grid, m, [0.99], Settings(trials=2000, seed=2))
    assert res.certified
    assert np.prod(res.crop.shape) < 0.002 * np.prod(grid.size)   # the work is local
    assert res.margin.shape == res.crop.shape
    # the crop covers the margin with room to spare (it never reached the crop border)
    occ = np.argwhere(res.margin | res.structure)
    assert occ.min() >= 2 and np.all(occ.max(0) <= np.array(res.crop.shape) - 3)


def test_region_target_limits_the_shell_to_where_the_drill_goes():
    grid = synth.cube_grid((60, 30, 30), H)
    pts = synth.points_of(grid)
    slab = pts[..., 2] < -1.0                                     # a large structure (dura-like)
    target = (pts[..., 0] > 3.0) & (pts[..., 0] < 5.0) & (pts[..., 2] > -0.5) & (pts[..., 2] < 2.0)
    m = synth.model([synth.gaussian(0.2, "shared", grid)])
    full = grow("dura", slab, grid, m, [0.99], Settings(trials=2000, seed=3))
    local = grow("dura", slab, grid, m, [0.99], Settings(trials=2000, seed=3, region="target"), target=target)
    assert local.region == "target" and full.region == "structure"
    assert 0 < local.margin.sum() < 0.5 * full.margin.sum()
    # every voxel of the limited margin lies within reach of the target
    lm = np.argwhere(local.margin) + local.crop.lo
    tx = grid.index_to_physical(lm)[:, 0]
    assert tx.min() > 3.0 - local.reach_mm - H and tx.max() < 5.0 + local.reach_mm + H
    assert local.certified
