"""The target against the structures (margins/case/overlap.py): a target that is a structure's voxels
is refused by `margin check` and `margin plan` alike (exit 1, one message, nothing written); one
partly inside a structure is a WARNING note in `check`, on `plan`'s stderr and in report.json."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
from cli.app import app
from margins.case.model import Structure
from margins.case.overlap import target_overlap
from margins.core.exceptions import InputError
from margins.core.geometry import Grid

runner = CliRunner()
SPHERE = ck.label_array() == ck.SPHERE_LABEL
BLOCK = ck.label_array() == ck.TARGET_LABEL
MM3 = float(np.prod(ck.SPACING))


def refused(command: str, case) -> str:
    """Run `command` on `case`, assert the exit-1 contract (one message, nothing written); the message."""
    before = ck.listing(case.parent)
    r = runner.invoke(app, [command, str(case)])
    assert r.exit_code == 1, (r.exit_code, r.stdout, r.stderr, r.exception)
    assert isinstance(r.exception, SystemExit), f"an exception escaped: {r.exception!r}"
    assert r.stdout == "" and r.stderr.count("error:") == 1, (r.stdout, r.stderr)
    assert ck.listing(case.parent) == before and not (case.parent / "out").exists()
    return ck.flat(r.stderr)


def test_a_target_that_is_a_structure_is_refused_by_check_and_plan(write_case):
    case = write_case(target={"label": ck.SPHERE_LABEL})           # the nerve's own label
    n = int(SPHERE.sum())
    expected = (f"error: {case}: target: it is structure 'nerve' itself (the same {n} voxels, {n * MM3:.2f} mm³): "
                "nothing is left to drill, since a plan never drills a structure; the target is the bone planned "
                "for removal (is it given a structure's label or mask?)")
    assert refused("check", case) == expected
    assert refused("plan", case) == expected


def test_a_target_wholly_inside_a_structure_is_refused(write_case):
    inner = SPHERE & (np.indices(ck.SIZE)[0] >= 12)                 # half the nerve
    case = write_case(target={"file": "target.nii.gz"})
    ck.write_image(case.parent / "target.nii.gz", inner.astype(np.uint8))
    n = int(inner.sum())
    assert refused("plan", case) == (
        f"error: {case}: target: all its {n} voxels ({n * MM3:.2f} mm³) lie inside structure 'nerve': nothing is "
        "left to drill, since a plan never drills a structure; the target is the bone planned for removal (is it "
        "given a structure's label or mask?)")


def note_of(inside: int, total: int, case) -> str:
    return (f"{case}: target: WARNING: {inside} of its {total} voxels ({inside * MM3:.2f} mm³) lie inside structure "
            f"'nerve'; a plan never drills a structure, so they stay in the bone (out of target_trimmed.nii.gz) and "
            f"the plan works on the other {total - inside} ({(total - inside) * MM3:.2f} mm³); check that the target "
            "and the structures are segmented apart")


@pytest.fixture
def partly_inside(write_case):
    """The tiny case with a target of the bone block and a slab of the nerve; (case, note)."""
    target = BLOCK | (SPHERE & (np.indices(ck.SIZE)[0] >= 14))
    case = write_case(target={"file": "target.nii.gz"})
    ck.write_image(case.parent / "target.nii.gz", target.astype(np.uint8))
    return case, note_of(int((target & SPHERE).sum()), int(target.sum()), case)


def test_a_target_partly_inside_a_structure_is_a_warning_in_check(partly_inside):
    case, note = partly_inside
    r = runner.invoke(app, ["check", str(case)])
    assert r.exit_code == 0, r.stderr
    assert f"note: {note}" in r.stdout.splitlines()
    assert "case is valid" in r.stdout


def test_a_target_partly_inside_a_structure_is_a_warning_in_the_plan_and_its_report(partly_inside):
    case, note = partly_inside
    r = runner.invoke(app, ["plan", str(case)])
    assert r.exit_code == 0, r.stderr
    assert f"note: {note}" in ck.flat(r.stderr)
    rep = json.loads((case.parent / "out" / "tiny" / "report.json").read_text())
    assert note in rep["notes"]
    assert rep["target"]["voxels_after"] > 0


def test_a_target_apart_from_the_structures_has_no_note(case_file):
    r = runner.invoke(app, ["check", str(case_file)])
    assert r.exit_code == 0 and "target:" not in r.stdout


# --- the check itself, on a tiny grid --------------------------------------------------------------

GRID = Grid((4, 4, 4), (0.5, 0.5, 0.5), (0.0, 0.0, 0.0), tuple(np.eye(3).ravel()))


def structure(name: str, mask: np.ndarray) -> Structure:
    return Structure(name, 0, 1, [0.9], mask)


def test_overlap_names_each_structure_with_its_share():
    a, b, target = (np.zeros((4, 4, 4), bool) for _ in range(3))
    a[0, 0, :2] = True                  # 2 voxels, both in the target: the whole structure
    b[1, :, :] = True                   # 16 voxels, 3 in the target
    target[0, 0, :] = True
    target[1, 0, :3] = True
    notes = target_overlap(target, [structure("a", a), structure("b", b)], GRID, "case.yaml")
    assert notes == ["case.yaml: target: WARNING: 5 of its 7 voxels (0.62 mm³) lie inside structures 'a' "
                     "(2 voxels, 0.25 mm³, the whole structure), 'b' (3 voxels, 0.38 mm³); a plan never drills a "
                     "structure, so they stay in the bone (out of target_trimmed.nii.gz) and the plan works on the "
                     "other 2 (0.25 mm³); check that the target and the structures are segmented apart"]
    assert target_overlap(target & ~a & ~b, [structure("a", a), structure("b", b)], GRID, "case.yaml") == []


def test_overlap_counts_a_voxel_of_two_structures_once_and_refuses_when_none_is_left():
    a, b = np.zeros((4, 4, 4), bool), np.zeros((4, 4, 4), bool)
    a[0, :2, 0] = True
    b[0, 1:3, 0] = True                 # shares (0, 1, 0) with a
    target = a | b
    with pytest.raises(InputError) as exc:
        target_overlap(target, [structure("a", a), structure("b", b)], GRID, "case.yaml")
    assert exc.value.field == "target"
    assert exc.value.text.startswith("case.yaml: target: all its 3 voxels (0.38 mm³) lie inside structures 'a' "
                                     "(2 voxels, 0.25 mm³, the whole structure), 'b' (2 voxels, 0.25 mm³, the whole "
                                     "structure): nothing is left to drill")
