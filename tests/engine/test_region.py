"""One structure region for every user (margins.engine.region): what the growth works in, the one
translation of a structure beyond the robot's reach, and a memory guard that builds no trial model."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.app import app
from margins.case.model import load_case
from margins.core.exceptions import InputError
from margins.engine import memory, region
from margins.engine.errormodel import ErrorModel
from margins.engine.growth import Growth
from margins.engine.plan import error_model
from tests import casekit


def test_growth_starts_from_the_region_prepare_structure_gives(case_file):
    case = load_case(case_file)
    model = error_model(case)
    s = case.structures[0]
    r = region.prepare_structure(s.mask, case.grid, model, case.settings, case.target)
    g = Growth(s.name, s.mask, case.grid, model, [s.strictest], case.settings, case.target, None)
    assert g.reach == r.reach and np.array_equal(g.crop.lo, r.crop.lo) and np.array_equal(g.crop.hi, r.crop.hi)
    assert np.array_equal(g.S, r.S) and np.array_equal(g.sdf, r.tm.sd)
    assert np.array_equal(g.band, r.band | g.in_shell)         # the first shell joins the band
    assert r.band.any() and not (r.band & r.S).any() and (r.tm.sd[r.band] < r.reach).all()


def test_region_target_bounds_the_band_by_the_target(write_case):
    case = load_case(write_case(simulation={**casekit.DEFAULT_SIMULATION, "region": "target"}))
    model = error_model(case)
    s = case.structures[0]
    r = region.prepare_structure(s.mask, case.grid, model, case.settings, case.target)
    free = region.prepare_structure(s.mask, case.grid, model, case.settings.model_copy(update={"region": "structure"}),
                                    case.target)
    assert r.region == "target" and free.region == "structure" and free.allowed.all()
    assert r.band.sum() < free.band.sum() and not (r.band & ~free.band).any()


def test_the_memory_guard_builds_no_trial_model(case_file, monkeypatch):
    """The guard needs the reach and the crop only: the trial model (the signed distance of every
    crop voxel) is not built for it."""
    def refuse(self):
        raise AssertionError("the memory guard built a trial model")
    monkeypatch.setattr(region.StructureRegion, "tm", property(refuse))
    case = load_case(case_file)
    est = memory.estimate(case, error_model(case))
    assert est["bytes"] > 0 and set(est["per_structure"]) == {"nerve"}


def test_a_structure_beyond_the_robots_reach_is_one_input_error(case_file, monkeypatch):
    """Nothing of the structure nor near it can be evaluated: `check` (memory guard) and the
    region itself name the case file, the structure's field and the structure, exit 1."""
    monkeypatch.setattr(ErrorModel, "evaluable", lambda self, pts: np.zeros(len(pts), dtype=bool))
    case = load_case(case_file)
    with pytest.raises(InputError) as exc:
        region.case_structure_region(case, case.structures[0], error_model(case))
    assert exc.value.field == "structures[0]" and "structure 'nerve': it lies wholly outside" in exc.value.message
    r = CliRunner().invoke(app, ["check", str(case_file)])
    assert r.exit_code == 1
    assert f"error: {case_file}: structures[0]: structure 'nerve': it lies wholly outside the workspace" in \
        casekit.flat(r.output)
