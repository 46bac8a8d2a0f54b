"""The shared part collapsed to one affine map per trial (margins.engine.affine): the same linear
form of the budget on every voxel of a crop, used voxel by voxel, refused where G is not affine."""

from __future__ import annotations

import numpy as np
import pytest

from margins.case.model import load_case
from margins.engine.affine import TOL, AffineShared
from margins.engine.plan import error_model
from margins.engine.region import make_crop, structure_reach
from margins.engine.trial import TrialModel
from tests import casekit

ROOT = casekit.ROOT
SAMPLE = ROOT / "sample_cases" / "temporal_bone" / "case.yaml"


@pytest.mark.slow
def test_the_bone_attached_preset_collapses_exactly_on_every_voxel_of_a_crop():
    """Registration, scanner distortion and the robot's kinematics at a fixed tilt (62 shared
    parameters): the collapsed displacement B_k i + d_k equals M^-1 G(p) theta_k at every voxel of
    the chorda's crop to rounding, on 300 trials, and every voxel takes the collapsed form."""
    case = load_case(SAMPLE, overrides={"trials": 300})
    model = error_model(case)
    assert model.shared_dim >= 60
    s = next(x for x in case.structures if x.name == "chorda_tympani")
    crop = make_crop(s.mask, case.grid, structure_reach(s.mask, case.grid, model, case.settings))
    tm = TrialModel(model, crop, s.mask[crop.slices], case.grid)
    assert tm.affine is not None
    stream = model.stream("rank", 300)
    theta = tm.affine.theta(stream)
    rows = np.argwhere(np.ones(crop.shape, bool))
    worst = 0.0
    for v0 in range(0, len(rows), 4096):
        r = rows[v0:v0 + 4096]
        G = model.shared_form(crop.grid.index_to_physical(r))
        Gi = tm.minv @ G
        form = tm.affine.voxel_form(r, G, Gi)
        assert not form[:, :, 12:].any()                    # every voxel collapsed
        e_collapsed = np.einsum("pim,tm->tpi", form, theta)
        e_linear = np.einsum("pim,tm->tpi", Gi, stream.theta)
        worst = max(worst, float(np.abs((e_collapsed - e_linear) @ tm.M.T).max()))   # in mm
    scale = float(np.abs(np.einsum("pim,tm->tpi", Gi, stream.theta) @ tm.M.T).max())
    assert scale > 0.05 and worst < 1e-9, (worst, scale)


@pytest.mark.slow
def test_a_form_that_is_not_affine_is_not_collapsed():
    """A shared form quadratic in p is refused by the fit; a voxel whose own G departs from an
    accepted fit keeps its own form (the kernel then reads the original parameters)."""
    case = load_case(SAMPLE, overrides={"trials": 300})
    model = error_model(case)
    s = next(x for x in case.structures if x.name == "chorda_tympani")
    crop = make_crop(s.mask, case.grid, structure_reach(s.mask, case.grid, model, case.settings))

    class Bent:
        shared_dim = 14

        def evaluable(self, pts):
            return np.ones(len(pts), bool)

        def shared_form(self, pts):
            G = np.zeros((len(pts), 3, 14))
            G[:, 0, 0] = 1.0
            G[:, 1, 1] = pts[:, 0] * pts[:, 1] * 1e-3        # curved in p
            return G
    assert AffineShared.fit(Bent(), crop.grid) is None
    fit = AffineShared.fit(model, crop.grid)
    rows = np.array([[1, 2, 3], [4, 5, 6]])
    G = model.shared_form(crop.grid.index_to_physical(rows))
    G[1, 2, 5] += 1e3 * TOL * fit.scale                     # this voxel's G is not the fit's
    Gi = np.linalg.inv(crop.grid.index_to_physical_matrix) @ G
    form = fit.voxel_form(rows, G, Gi)
    assert not form[0, :, 12:].any() and np.array_equal(form[1, :, 12:], Gi[1]) and not form[1, :, :12].any()
