"""The linearisation of nonlinear sources, checked at run time for the user's own chain and poses."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from cli.app import app
from margins.case.model import load_case
from margins.engine import linearity
from margins.engine.errorstats import structure_points
from margins.engine.plan import error_model
from tests import casekit as ck

ROOT = ck.ROOT
NAV = yaml.safe_load((ROOT / "configs" / "optical_navigation.yaml").read_text())


def nav_case(tmp_path, rotation_std_deg: float) -> Path:
    budget = copy.deepcopy(NAV)
    budget["sources"][0]["transforms"][2]["rotation_std_deg"] = rotation_std_deg   # the tracker's DRB
    return ck.write_case(tmp_path, budget=budget)


@pytest.mark.slow
def test_the_sample_robot_is_linear_enough():
    case = load_case(ROOT / "sample_cases" / "temporal_bone" / "case.yaml")
    model = error_model(case)
    for s in case.structures:
        rel = linearity.source_differences(model, case.grid, structure_points(s.mask, case.grid))
        assert rel[:2] == [0.0, 0.0]                       # registration and distortion are affine
        assert 0.0 < rel[2] < linearity.WARN                # the robot: second order, small
    assert linearity.check_case(case, model, "case.yaml") == []


def test_nonlinearity_grows_with_the_rotation_noise(tmp_path):
    rel = []
    for k, deg in enumerate((2.0, 6.0)):
        c = load_case(nav_case(tmp_path / str(k), deg))
        rel.append(linearity.source_differences(error_model(c), c.grid, structure_points(c.structures[0].mask, c.grid))[0])
    assert linearity.WARN < rel[0] < linearity.REFUSE < rel[1]
    assert rel[1] == pytest.approx(3 * rel[0], rel=0.2)    # first order in the rotation: linear in it


def test_plan_warns_above_2_percent_and_refuses_above_10(tmp_path):
    runner = CliRunner()
    warn = nav_case(tmp_path / "warn", 2.0)
    c = load_case(warn)
    notes = linearity.check_case(c, error_model(c), str(warn))
    assert len(notes) == 1 and "errors.sources[0] (optical_navigation): at structure 'nerve'" in notes[0]
    assert "differs from the exact one by 3." in notes[0] or "differs from the exact one by 4." in notes[0]
    bad = nav_case(tmp_path / "bad", 6.0)
    before = ck.listing(tmp_path / "bad")
    r = runner.invoke(app, ["plan", str(bad)])
    assert r.exit_code == 1
    msg = ck.flat(r.stderr)
    assert msg.startswith(f"error: {bad}: errors.sources[0] (optical_navigation): at structure 'nerve' the "
                          "linearised model differs from the exact one by 1")
    assert "(more than 10 %)" in msg
    assert ck.listing(tmp_path / "bad") == before
