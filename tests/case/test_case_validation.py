"""Bad case files and inputs: `margin plan` exits 1 with one message `<file>: <field>: <what>`.

Every test goes through the command line (`plan`) and checks: exit status 1 by a clean exit (no
exception escaped, no traceback), exactly one `error:` line on stderr that begins with the file
and the field path, stdout silent, and nothing created in the case folder (no output folder, no
temporary folder).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
from cli.app import app

DELETE = ck.DELETE

runner = CliRunner()

NERVE = {"name": "nerve", "label": ck.SPHERE_LABEL, "preservation": 0.9}


def nerve(**changes):
    s = {**NERVE, **changes}
    return [{k: v for k, v in s.items() if v is not DELETE}]


def plan_fails(case: Path, field: str | None, *contains: str, source=None, args=()) -> str:
    """Run `plan`, assert the exit-1 contract, return the message (white space flattened)."""
    folder = case.parent
    before = ck.listing(folder)
    r = runner.invoke(app, ["plan", str(case), *args])
    err = r.stderr
    assert r.exit_code == 1, (r.exit_code, r.stdout, err, r.exception)
    assert isinstance(r.exception, SystemExit), f"an exception escaped: {r.exception!r}"
    assert "Traceback" not in err and "Traceback" not in r.stdout
    assert r.stdout == ""
    assert err.startswith("error: ") and err.count("error:") == 1, err
    where = f"{source or case}: {field}: " if field else f"{source or case}: "
    assert err.startswith(f"error: {where}"), f"message does not begin with {where!r}:\n{err}"
    msg = ck.flat(err)
    for part in contains:
        assert part in msg, f"{part!r} not in message:\n{msg}"
    assert ck.listing(folder) == before, "the failed run created or removed files"
    assert not (folder / "out").exists()
    print("MSG", msg)
    return msg


# --- unknown keys ------------------------------------------------------------------------------

def test_unknown_top_level_key(tmp_path):
    case = ck.write_case(tmp_path, extra={"outptu": "elsewhere"})
    plan_fails(case, "outptu", "unknown key", "did you mean 'output'")


def test_unknown_nested_key_of_optional_field(tmp_path):
    case = ck.write_case(tmp_path, structures=nerve(label=DELETE, lable=ck.SPHERE_LABEL))
    plan_fails(case, "structures[0].lable", "unknown key", "did you mean 'label'")


def test_unknown_key_in_target(tmp_path):
    case = ck.write_case(tmp_path, target={"lable": ck.TARGET_LABEL})
    plan_fails(case, "target.lable", "unknown key", "did you mean 'label'")


def test_misspelt_required_nested_key_suggests_the_right_one(tmp_path):
    case = ck.write_case(tmp_path, structures=nerve(preservation=DELETE, presrvation=0.9))
    plan_fails(case, "structures[0].presrvation", "unknown key", "did you mean 'preservation'")


def test_unknown_simulation_key_suggests_trials(tmp_path):
    case = ck.write_case(tmp_path, simulation={"trails": 400})
    plan_fails(case, "simulation.trails", "unknown key", "did you mean 'trials'")


def test_unknown_key_in_error_source(tmp_path):
    case = ck.write_case(tmp_path, budget={"sources": [{"type": "gaussian", "sigma_mm": 0.3,
                                                         "couplng": "shared"}]})
    plan_fails(case, "errors.sources[0].couplng", "unknown key", "did you mean 'coupling'")


# --- values and types --------------------------------------------------------------------------

@pytest.mark.parametrize("value, words", [(0, "greater than 0"), (1, "less than 1"),
                                          (1.5, "less than 1"), (-0.1, "greater than 0")])
def test_preservation_out_of_range(tmp_path, value, words):
    case = ck.write_case(tmp_path, structures=nerve(preservation=value))
    plan_fails(case, "structures[0].preservation", words, f"(got {value})")


def test_preservation_of_second_structure_names_its_index(tmp_path):
    s = nerve() + [{"name": "block", "label": ck.TARGET_LABEL, "preservation": 1.0}]
    case = ck.write_case(tmp_path, structures=s, target=False)
    plan_fails(case, "structures[1].preservation", "less than 1")


def test_trials_not_a_number(tmp_path):
    case = ck.write_case(tmp_path, simulation={"trials": "many"})
    plan_fails(case, "simulation.trials", "valid integer", "'many'")


def test_a_bad_list_is_shown_by_its_values_shortened_when_long(tmp_path):
    case = ck.write_case(tmp_path / "a", structures=nerve(preservation=[0.9, 0.99, 0.5]))
    msg = plan_fails(case, "structures[0].preservation", "strictly increasing", "(got [0.9, 0.99, 0.5])")
    assert "a list of" not in msg
    many = [[float(i), 0.0, 0.0] for i in range(2)]
    case = ck.write_case(tmp_path / "b", extra={"placement": {"fiducials": many}})
    plan_fails(case, "placement.fiducials", "at least 3 fiducials", "(got [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])")
    levels = [round(0.9 - 0.001 * i, 3) for i in range(40)]          # long: its first values and its length
    case = ck.write_case(tmp_path / "c", structures=nerve(preservation=levels))
    msg = plan_fails(case, "structures[0].preservation", "(got [0.9, 0.899, 0.898, ", ", ...] (40 values))")
    assert len(msg.split("(got ")[-1]) < 110 and "0.861" not in msg


def test_structures_not_a_list(tmp_path):
    case = ck.write_case(tmp_path, structures=5)
    plan_fails(case, "structures", "valid list", "(got 5)")


def test_missing_required_image_key(tmp_path):
    case = ck.write_case(tmp_path, extra={"image": DELETE})
    plan_fails(case, "image", "required key is missing")


def test_connectivity_seven(tmp_path):
    case = ck.write_case(tmp_path, simulation={"trials": 400, "connectivity": 7})
    plan_fails(case, "simulation.connectivity", "6, 18 or 26", "(got 7)")


def test_duplicate_structure_names_refused(tmp_path):
    s = nerve() + [{"name": "nerve", "label": ck.TARGET_LABEL, "preservation": 0.9}]
    case = ck.write_case(tmp_path, structures=s, target=False)
    r = runner.invoke(app, ["plan", str(case)])
    assert r.exit_code == 1 and isinstance(r.exception, SystemExit)
    assert r.stderr.startswith(f"error: {case}: ") and "'nerve' is used twice" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "out").exists()


def test_duplicate_structure_names_message_names_the_field(tmp_path):
    s = nerve() + [{"name": "nerve", "label": ck.TARGET_LABEL, "preservation": 0.9}]
    case = ck.write_case(tmp_path, structures=s, target=False)
    r = runner.invoke(app, ["plan", str(case)])
    assert r.exit_code == 1
    assert re.match(rf"error: {re.escape(str(case))}: structures(\[1\](\.name)?)?: ", r.stderr), r.stderr


def test_label_and_file_both_given(tmp_path):
    case = ck.write_case(tmp_path, structures=nerve(file="nerve.nii.gz"))
    plan_fails(case, "structures[0]", "exactly one of 'label'", "'file'")


def test_structure_name_that_cannot_name_a_file(tmp_path):
    case = ck.write_case(tmp_path, structures=nerve(name="facial nerve/left"))
    plan_fails(case, "structures[0].name", "letters, digits")


# --- error budget ------------------------------------------------------------------------------

def test_unknown_source_type_suggests_gaussian(tmp_path):
    case = ck.write_case(tmp_path, budget={"sources": [{"type": "gausian", "sigma_mm": 0.3}]})
    plan_fails(case, "errors.sources[0].type", "unknown source type 'gausian'", "did you mean 'gaussian'")


@pytest.mark.parametrize("sigma, words", [(-0.3, "must be >= 0"), (float("nan"), "must be finite"),
                                          ([0.1, -0.1, 0.1], "must be >= 0")])
def test_bad_sigma(tmp_path, sigma, words):
    case = ck.write_case(tmp_path, budget={"sources": [{"type": "gaussian", "sigma_mm": sigma}]})
    if isinstance(sigma, float) and math.isnan(sigma):
        assert ".nan" in case.read_text()          # written the YAML way
    plan_fails(case, "errors.sources[0].sigma_mm", "sigma_mm", words)


def test_error_in_separate_budget_file_names_that_file(tmp_path):
    budget = {"sources": [{"type": "gaussian", "sigma_mm": 0.3},
                          {"type": "uniform", "half_width_mm": -0.05}]}
    case = ck.write_case(tmp_path, budget=budget, inline_budget=False)
    budget_file = (tmp_path / "budget.yaml").resolve()
    msg = plan_fails(case, "sources[1].half_width_mm", "must be >= 0", source=budget_file)
    assert "case.yaml" not in msg


def test_budget_file_missing(tmp_path):
    case = ck.write_case(tmp_path, inline_budget=False)
    (tmp_path / "budget.yaml").unlink()
    plan_fails(case, "errors", "error budget file not found", "budget.yaml")


# --- YAML --------------------------------------------------------------------------------------

def test_yaml_syntax_error_gives_line(tmp_path):
    text = "name: x\nimage: ct.nii.gz\nstructures: [\n  - name: a\n"
    case = ck.write_case(tmp_path, raw_yaml=text)
    plan_fails(case, None, "YAML syntax error at line 4")


def test_duplicate_yaml_key(tmp_path):
    body = yaml.safe_dump(ck.case_data(), sort_keys=False) + "image: other.nii.gz\n"
    case = ck.write_case(tmp_path, raw_yaml=body)
    line = body.splitlines().index("image: other.nii.gz") + 1
    plan_fails(case, None, "duplicate key 'image'", f"line {line}")


# --- images ------------------------------------------------------------------------------------

def test_image_file_missing_names_the_path(tmp_path):
    case = ck.write_case(tmp_path, extra={"image": "scans/missing_ct.nii.gz"})
    plan_fails(case, "image", "not found", str(tmp_path / "scans" / "missing_ct.nii.gz"))


def test_corrupt_nifti_header(tmp_path):
    case = ck.write_case(tmp_path)
    ct = tmp_path / "ct.nii.gz"
    ct.write_bytes(ct.read_bytes()[:100])        # not even a whole compressed header
    plan_fails(case, "image", "cannot read", str(ct))


def test_unreadable_image_message_says_why(tmp_path):
    case = ck.write_case(tmp_path)
    (tmp_path / "ct.nii.gz").write_bytes(b"garbage" * 30)
    msg = plan_fails(case, "image", "cannot read")
    assert ".cxx" not in msg and "Unable to determine ImageIO reader" in msg


def test_garbage_label_file(tmp_path):
    case = ck.write_case(tmp_path)
    (tmp_path / "labels.nii.gz").write_bytes(b"\x00not an image at all\xff" * 40)
    plan_fails(case, "labels", "label map", "cannot read")


@pytest.mark.parametrize("role, name, keep", [("image", "ct.nii.gz", 0.5), ("labels", "labels.nii", 0.55)])
def test_truncated_nifti(tmp_path, role, name, keep):
    case = ck.write_case(tmp_path, extra={role: name})
    f = tmp_path / name
    if role == "labels":
        ck.write_image(f, ck.label_array())
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * keep)])
    plan_fails(case, role, "cannot read", str(f))


def test_label_map_on_another_grid_shows_both(tmp_path):
    case = ck.write_case(tmp_path)
    ck.write_image(tmp_path / "labels.nii.gz", ck.label_array(), spacing=(0.6, 0.6, 0.6))
    msg = plan_fails(case, "labels", "not on the CT's physical grid")
    assert "CT: size 24 x 24 x 24, spacing 0.5 x 0.5 x 0.5 mm" in msg
    assert "label map: size 24 x 24 x 24, spacing 0.6 x 0.6 x 0.6 mm" in msg


@pytest.mark.slow
def test_label_map_with_flipped_axis_is_reordered(tmp_path):
    """The same physical grid stored with axis 0 reversed plans exactly as the original."""
    ref = ck.write_case(tmp_path / "ref")
    case = ck.write_case(tmp_path / "flip")
    flipped = np.ascontiguousarray(ck.label_array()[::-1])
    direction = list(ck.DIRECTION)
    direction[0] = -direction[0]                        # first axis points the other way
    last = np.array(ck.ORIGIN) + np.array(ck.DIRECTION[0:9:3]) * ck.SPACING[0] * (ck.SIZE[0] - 1)
    ck.write_image(tmp_path / "flip" / "labels.nii.gz", flipped, origin=tuple(last), direction=tuple(direction))
    r = runner.invoke(app, ["plan", str(case)])
    assert r.exit_code == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert "note: label map: stored with permuted/flipped axes against the CT; reordered exactly" \
        in ck.flat(r.stderr)
    r2 = runner.invoke(app, ["plan", str(ref), "--quiet"])
    assert r2.exit_code == 0 and "note:" not in r2.stderr
    out, out_ref = tmp_path / "flip" / "out" / "tiny", tmp_path / "ref" / "out" / "tiny"
    assert ck.geometry(out / "margins.nii.gz") == ck.geometry(tmp_path / "flip" / "ct.nii.gz")
    for f in ("margins.nii.gz", "margin_nerve.nii.gz", "target_trimmed.nii.gz"):
        assert np.array_equal(ck.read_array(out / f), ck.read_array(out_ref / f)), f
    rep = json.loads((out / "report.json").read_text())
    assert rep["structures"][0]["structure_voxels"] == int((ck.label_array() == ck.SPHERE_LABEL).sum())
    assert any("reordered exactly" in n for n in rep["notes"])


def test_structure_label_absent_from_map_names_the_structure(tmp_path):
    """The message names the structure, not only its index."""
    case = ck.write_case(tmp_path, structures=nerve(label=7))
    plan_fails(case, "structures[0] (nerve).label", "label 7 does not occur", "present: [1, 2]")


def test_empty_structure_mask_file_names_the_structure(tmp_path):
    case = ck.write_case(tmp_path, structures=nerve(label=DELETE, file="nerve_mask.nii.gz"))
    ck.write_image(tmp_path / "nerve_mask.nii.gz", np.zeros(ck.SIZE, np.uint8))
    plan_fails(case, "structures[0] (nerve).file", "is empty", str(tmp_path / "nerve_mask.nii.gz"))


@pytest.mark.parametrize("suffix", [".mha", ".nrrd"])
def test_nan_voxels_in_float_ct(tmp_path, suffix):
    case = ck.write_case(tmp_path, ct_dtype=np.float32, extra={"image": "ct" + suffix})
    ct = ck.ct_array(np.float32)
    ct[3, 4, 5] = np.nan
    ct[6, 7, 8] = np.inf
    ck.write_image(tmp_path / ("ct" + suffix), ct)
    plan_fails(case, "image", "2 NaN or infinite voxels", "first at index (3, 4, 5)")


def test_nan_voxels_in_float_nifti_ct(tmp_path):
    case = ck.write_case(tmp_path, ct_dtype=np.float32)
    ct = ck.ct_array(np.float32)
    ct[3, 4, 5] = np.nan
    ck.write_image(tmp_path / "ct.nii.gz", ct)
    plan_fails(case, "image", "NaN")


# --- output ------------------------------------------------------------------------------------

def test_output_equal_to_case_folder(tmp_path):
    case = ck.write_case(tmp_path)
    plan_fails(case, "output", "holds input", "choose another", args=("--output", str(tmp_path), "--force"))


def test_output_in_case_file_equal_to_its_folder(tmp_path):
    case = ck.write_case(tmp_path, extra={"output": "."})
    plan_fails(case, "output", "holds input")


def test_message_keeps_brackets_in_paths(tmp_path):
    case = ck.write_case(tmp_path / "case[v2]", structures=nerve(preservation=1.5))
    plan_fails(case, "structures[0].preservation", "less than 1")


def test_relative_case_path_is_named_as_given(tmp_path, monkeypatch):
    ck.write_case(tmp_path, structures=nerve(preservation=1.0))
    monkeypatch.chdir(tmp_path)
    plan_fails(Path("case.yaml"), "structures[0].preservation", "less than 1 (got 1.0)")


def test_validation_trials_too_few_to_ever_certify(tmp_path):
    """3/(1-P*) trials is the floor: fewer can never certify, so the case is refused up front."""
    case = ck.write_case(tmp_path, structures=[{"name": "nerve", "label": 2, "preservation": 0.999}],
                         simulation={"trials": 400, "validation_trials": 2000})
    plan_fails(case, "simulation.validation_trials", "can never certify 0.999", "2995")
