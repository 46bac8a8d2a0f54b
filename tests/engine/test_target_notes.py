"""What a finished plan says about its target (margins/engine/targetnotes.py): nothing left to drill
when the margins cover it all, and a structure the target is out of the error reach of (`region:
target`: a 0-voxel margin, explained)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
from margins.engine.plan import run_plan
from margins.engine.targetnotes import nothing_to_drill, target_notes
from margins.service import prepare

SPHERE = ck.label_array() == ck.SPHERE_LABEL


def planned(write_case, target: np.ndarray, sigma_mm: float, **simulation):
    return run_plan(prepare(ck.target_file_case(write_case, target, sigma_mm, **simulation)))


def test_a_target_the_margin_covers_leaves_nothing_to_drill(write_case):
    shell = ndimage.binary_dilation(SPHERE) & ~SPHERE           # the nerve's face neighbours: all margin
    plan = planned(write_case, shell, 0.3)
    assert plan.all_certified and not plan.target_trimmed.any()
    assert nothing_to_drill(plan)
    n = int(shell.sum())
    assert target_notes(plan) == [
        f"target: WARNING: nothing is left to drill: the structures and their margins cover all {n} voxels "
        f"({n * 0.125:.2f} mm³) of the target (target_trimmed.nii.gz is empty); the plan removes no bone"]


def test_a_structure_out_of_the_targets_reach_has_no_margin_and_a_note(write_case):
    far = np.zeros(ck.SIZE, bool)
    far[0:3, 6:18, 6:18] = True                                 # >= 2.5 mm from the nerve; reach about 1.6 mm
    plan = planned(write_case, far, 0.1, region="target")
    (p,) = plan.structures
    assert not p.margin.any() and p.result.certified and p.result.reach_mm < 2.5
    assert not nothing_to_drill(plan)
    (note,) = target_notes(plan)
    assert note.startswith(f"nerve: margin of 0 voxels: out of reach - no voxel of the target outside the structures "
                           f"lies within its error reach ({p.result.reach_mm:.2f} mm; the nearest lies ")
    assert note.endswith("so drilling the target cannot touch it (region: target); it needs no margin, which is not "
                         "an error")


def test_a_target_in_reach_gets_no_note(write_case):
    plan = planned(write_case, ck.label_array() == ck.TARGET_LABEL, 0.3, region="target")
    assert plan.structures[0].margin.any() and plan.target_trimmed.any()
    assert target_notes(plan) == [] and not nothing_to_drill(plan)
