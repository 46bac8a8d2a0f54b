"""A structure's voxels are no other structure's margin in any output: margin_<name>.nii.gz, its
thickness and level maps, margins.nii.gz and the report's margin volumes (the engine grows each
margin blind to the others; the drill region is the same either way)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.app import app
from margins.case.model import load_case
from margins.engine.plan import run_plan
from tests import casekit as ck

WALL_LABEL = 5


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    """The nerve (a 2 mm ball) with a wall one voxel beside it, two nested levels for the nerve;
    the nerve's margin as grown reaches into the wall."""
    folder = tmp_path_factory.mktemp("maps")
    structures = [{"name": "nerve", "label": ck.SPHERE_LABEL, "preservation": [0.8, 0.9]},
                  {"name": "wall", "label": WALL_LABEL, "preservation": 0.8}]
    case = ck.write_case(folder / "case", structures=structures)
    lab = ck.read_array(folder / "case" / "labels.nii.gz")
    wall = np.zeros(lab.shape, bool)
    wall[17:19, 8:17, 8:17] = True                  # the ball spans index 8..16 around 12: x = 17, 18 beside it
    wall &= lab != ck.SPHERE_LABEL
    lab[wall] = WALL_LABEL
    ck.write_image(folder / "case" / "labels.nii.gz", lab)
    r = CliRunner().invoke(app, ["plan", str(case), "-o", str(folder / "out"), "-q"])
    assert r.exit_code in (0, 3), r.output
    plan = run_plan(load_case(case))                # the same plan in process: the engine's own margins
    return folder / "out", plan, wall, lab


def test_the_grown_margin_reaches_into_the_other_structure(planned):
    """The premise: without the outputs' rule the nerve's margin would hold wall voxels."""
    _, plan, wall, _ = planned
    nerve = plan.structures[0]
    grown = np.zeros(wall.shape, bool)
    grown[nerve.result.crop.slices] = nerve.result.margin
    assert (grown & wall).sum() > 10


def test_no_margin_map_holds_another_structures_voxels(planned):
    out, plan, wall, lab = planned
    structures = (lab == ck.SPHERE_LABEL) | wall
    rep = json.loads((out / "report.json").read_text())
    for s in rep["structures"]:
        margin = ck.read_array(out / f"margin_{s['name']}.nii.gz").astype(bool)
        assert margin.any() and not (margin & structures).any(), s["name"]
        assert s["margin_voxels"] == int(margin.sum())
        thick = ck.read_array(out / f"thickness_{s['name']}.nii.gz")
        assert not thick[structures].any() and (thick[margin] > 0).all()
    levels = ck.read_array(out / "margin_nerve_levels.nii.gz")
    assert not levels[structures].any()
    nested = rep["structures"][0]["levels"]
    assert nested[-1]["margin_voxels"] == rep["structures"][0]["margin_voxels"]
    assert not ck.read_array(out / "margins.nii.gz")[structures].any()


def test_the_drill_region_is_unchanged_by_the_rule(planned):
    """target_trimmed is the target minus every structure and every margin as grown."""
    out, plan, wall, lab = planned
    case = plan.case
    taken = np.zeros(wall.shape, bool)
    for p in plan.structures:
        taken[p.result.crop.slices] |= p.result.margin
        taken |= p.structure.mask
    assert np.array_equal(ck.read_array(out / "target_trimmed.nii.gz").astype(bool), case.target & ~taken)
