"""The closed forms of docs/method.md, each re-checked by an independent Monte Carlo.

The independent check is written here: its own signed distance (scipy EDT), its own trilinear
interpolation (scipy map_coordinates), its own random numbers (numpy, a fresh seed).
"""

import numpy as np
import pytest
from scipy.stats import chi2, norm

from margins.case.settings import Settings
from margins.engine.growth import grow, thickness
from tests import synth

H = 0.25


def axis_thickness(res, axis: int) -> float:
    """Distance to the structure of the first drillable voxel along +axis and -axis from the centre."""
    occ = res.structure | res.margin
    centre = np.round(np.argwhere(res.structure).mean(0)).astype(int)
    vals = []
    for step in (1, -1):
        p = centre.copy()
        while 0 <= p[axis] < occ.shape[axis] and occ[tuple(p)]:
            p[axis] += step
        vals.append(res.sdf[tuple(p)])
    return float(np.mean(vals))


def independent_preservation_shared(res, sigma, n, seed):
    """Shared translation: a trial preserves S when no drillable voxel within the reach, moved by t,
    lands in a labelled cell (cell membership, written independently of the engine)."""
    occ = res.structure | res.margin
    sdf = synth.cell_sdf(res.structure, res.crop.grid.spacing)
    band = np.argwhere(~occ & (sdf < res.reach_mm)).astype(float)
    rng = np.random.default_rng(seed)
    t = rng.standard_normal((n, 3)) * np.asarray(sigma) / np.asarray(res.crop.grid.spacing)
    ok = np.empty(n, bool)
    for k in range(n):
        ok[k] = not synth.in_cells(res.structure, band + t[k]).any()
    return ok.mean()


@pytest.fixture(scope="module")
def sphere_iso():
    grid = synth.cube_grid(48, H)
    mask = synth.sphere(grid, 2.0)
    m = synth.model([synth.gaussian(0.3, "shared", grid)])
    return grow("s", mask, grid, m, [0.99], Settings(trials=8000, seed=1))


def test_sphere_shared_isotropic_margin_is_the_chi2_radius(sphere_iso):
    expected = 0.3 * np.sqrt(chi2.ppf(0.99, 3))
    values, _ = thickness(sphere_iso)
    assert sphere_iso.certified
    assert abs(np.median(values) - expected) <= H
    for axis in range(3):  # uniform: the same along every axis
        assert abs(axis_thickness(sphere_iso, axis) - expected) <= H


@pytest.mark.slow
def test_sphere_shared_isotropic_independent_check(sphere_iso):
    n = 3000
    p = independent_preservation_shared(sphere_iso, 0.3, n, seed=12345)
    se = np.sqrt(0.99 * 0.01 / n)
    assert p >= 0.99 - 2 * se


@pytest.mark.slow
def test_anisotropic_shared_margin_follows_the_ellipsoid():
    sigma = np.array([0.12, 0.12, 0.4])
    grid = synth.cube_grid((40, 40, 56), H)
    mask = synth.sphere(grid, 2.0)
    m = synth.model([synth.gaussian(sigma.tolist(), "shared", grid)])
    res = grow("a", mask, grid, m, [0.99], Settings(trials=8000, seed=2))
    k = np.sqrt(chi2.ppf(0.99, 3))
    tx, ty, tz = (axis_thickness(res, a) for a in range(3))
    assert abs(tz - sigma[2] * k) <= H
    assert abs(tx - sigma[0] * k) <= H and abs(ty - sigma[1] * k) <= H
    assert tz / tx > 2.0   # the margin is thick where the error is large, thin where it is small
    p = independent_preservation_shared(res, sigma, 3000, seed=777)
    assert p >= 0.99 - 2 * np.sqrt(0.99 * 0.01 / 3000)


def test_slab_per_point_margin_pays_for_the_union():
    """Per-point errors: S preserved iff none of the n facing voxels fails -> sigma * Phi^-1(P^(1/n))."""
    sigma, p_target = 0.2, 0.99
    grid = synth.cube_grid((16, 16, 40), H)
    mask = np.zeros(grid.size, bool)
    mask[:, :, :12] = True            # a slab filling the field of view laterally
    m = synth.model([synth.gaussian(sigma, "per_point", grid)])
    res = grow("slab", mask, grid, m, [p_target], Settings(trials=6000, seed=3, connectivity=6))
    n = 16 * 16
    expected = sigma * norm.ppf(p_target ** (1.0 / n))
    single = sigma * norm.ppf(p_target)
    values, _ = thickness(res)
    assert res.certified
    assert abs(np.median(values) - expected) <= H
    assert np.median(values) > single + H      # clearly above the single-voxel answer
    # Independent check: only the z displacement matters for a laterally infinite slab.
    occ = res.structure | res.margin
    shell = np.argwhere(synth.drillable_shell(occ, 6))
    sdf = synth.cell_sdf(res.structure, grid.spacing)
    z_sdf = sdf[shell[:, 0], shell[:, 1], shell[:, 2]]
    rng = np.random.default_rng(99)
    ok = np.ones(4000, bool)
    for k in range(4000):
        ez = rng.standard_normal(len(shell)) * sigma
        # sdf of the slab is linear in z away from the face: sdf(p + e) = sdf(p) + e_z
        ok[k] = np.all(z_sdf + ez >= 0.0)
    assert ok.mean() >= p_target - 2 * np.sqrt(p_target * (1 - p_target) / 4000)
