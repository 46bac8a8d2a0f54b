"""`margin plan` on a target the plan cannot drill (margins/engine/targetnotes.py): nothing left to drill
is a WARNING note and exit 3; a structure out of the target's reach is a note in report.json."""

from __future__ import annotations

import json

import numpy as np
from scipy import ndimage
from typer.testing import CliRunner

from cli.app import app
from tests import casekit as ck

runner = CliRunner()
SPHERE = ck.label_array() == ck.SPHERE_LABEL


def plan(write_case, target: np.ndarray, sigma_mm: float, **simulation):
    case = ck.target_file_case(write_case, target, sigma_mm, **simulation)
    r = runner.invoke(app, ["plan", str(case)])
    assert "Traceback" not in r.stdout + r.stderr
    return r, json.loads((case.parent / "out" / "tiny" / "report.json").read_text())


def test_plan_with_nothing_left_to_drill_exits_3_and_says_so(write_case):
    shell = ndimage.binary_dilation(SPHERE) & ~SPHERE            # the nerve's face neighbours: all margin
    r, rep = plan(write_case, shell, 0.3)
    assert rep["all_reached"] and rep["target"]["voxels_after"] == 0
    assert any(n.startswith("target: WARNING: nothing is left to drill") for n in rep["notes"])
    assert "nothing is left to drill" in ck.flat(r.stderr)
    assert r.exit_code == 3


def test_plan_report_names_a_structure_out_of_the_targets_reach(write_case):
    far = np.zeros(ck.SIZE, bool)
    far[0:3, 6:18, 6:18] = True
    r, rep = plan(write_case, far, 0.1, region="target")
    assert r.exit_code == 0 and rep["structures"][0]["margin_voxels"] == 0
    assert any(n.startswith("nerve: margin of 0 voxels: out of reach") for n in rep["notes"])
