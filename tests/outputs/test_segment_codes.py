"""margins.seg.dcm's structure codes (margins.case.segment_codes): the shipped table's every code
is the DICOM concept its source names (pydicom's dictionary of DICOM PS3.16's context groups); a
structure's name finds its concept ignoring case, '_', '-' and spaces; an unknown name keeps
"Body structure"; a case's own table is merged over the shipped one, and every bad entry of it is
refused before any work with the file, the field and what is wrong (exit 1)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import yaml
from pydicom.sr.codedict import codes
from typer.testing import CliRunner

from cli.app import app
from margins.case.segment_codes import SHIPPED, code_lookup, normalised, read_table
from margins.core.geometry import Grid
from margins.outputs.derived_ct import derived_series
from margins.outputs.dicomseg_writer import seg_of_instances
from margins.outputs.viewers import Segment
from tests import casekit as ck

runner = CliRunner()
ENTRY = "{name: x, type: {scheme: SCT, value: 56052001, meaning: m}, source: s}"
# DICOM PS3.16 CID 4028 "Craniofacial Anatomic Region" (version 20250908), the ear's rows, as the
# standard lists them (transcribed independently of the shipped table; pydicom 3.0 lacks them)
CID_4028 = {"41845008": "Auditory ossicle", "80169004": "Cochlea", "35395007": "Incus", "34080009": "Malleus",
            "279726004": "Semicircular canal", "22718006": "Stapes", "51837005": "Tympanic cavity",
            "42859004": "Tympanic membrane"}


def test_every_shipped_code_is_the_dicom_concept_its_source_names():
    table = read_table(SHIPPED)
    assert len(table.codes) >= 40
    for e in table.codes:
        cid = int(re.search(r"CID (\d+)", e.source).group(1))
        if cid == 4028:                                              # the ear's parts pydicom 3.0 lacks
            assert CID_4028[e.type.value] == e.type.meaning and e.type.scheme == "SCT", e.name
            assert not hasattr(codes.SCT, e.type.meaning.title().replace(" ", "")), e.name  # else cite pydicom
            continue
        keyword = re.search(r"codes\.SCT\.(\w+)", e.source).group(1)
        concept = getattr(codes.SCT, keyword)                       # pydicom's dictionary
        assert (e.type.scheme, e.type.value, e.type.meaning) == ("SCT", concept.value, concept.meaning), e.name
        assert getattr(getattr(codes, f"cid{cid}"), keyword) == concept, (e.name, cid)  # a member of that CID
        assert e.category == e.category.__class__(scheme="SCT", value=codes.cid7150.AnatomicalStructure.value,
                                                   meaning=codes.cid7150.AnatomicalStructure.meaning)


def test_the_structures_of_a_temporal_bone_spine_or_skull_base_case_are_known():
    table = code_lookup()
    wanted = {"facial_nerve": "56052001", "external_auditory_canal": "84301002", "spinal_cord": "2748008",
              "aorta": "15825003", "internal_carotid_artery": "86117002", "internal_jugular_vein": "12123001",
              "dura": "18545000", "brain": "12738006", "vertebra": "51282000", "vertebrae_L1": "66794005",
              "C2": "39976000", "vestibulocochlear_nerve": "8598002", "sigmoid_sinus": None, "chorda_tympani": None,
              "jugular_bulb": None, "ossicles": "41845008", "cochlea": "80169004", "stapes": "22718006",
              "semicircular canals": "279726004"}
    for name, value in wanted.items():
        entry = table.get(normalised(name))
        assert (entry.type.value if entry else None) == value, name


def test_names_match_ignoring_case_underscores_hyphens_and_spaces():
    table = code_lookup()
    for name in ("Facial-Nerve", "FACIAL NERVE", "facial__nerve", " facial - nerve ", "CN VII", "cn_vii"):
        assert table[normalised(name)].type.value == "56052001", name
    assert normalised("facialnerve") not in table


def _grid() -> Grid:
    return Grid((6, 5, 4), (0.5, 0.6, 0.7), (1.0, 2.0, 3.0), (1, 0, 0, 0, 1, 0, 0, 0, 1))


def _seg_codes(names: list[str], table=None) -> dict[str, tuple]:
    """{segment label: (category, type)} of a SEG of one small structure per name, on a derived series."""
    grid = _grid()
    series = derived_series(np.zeros(grid.size, np.int16), grid, "ct.nii.gz", "0" * 64)
    mask = np.zeros(grid.size, bool)
    mask[1:3, 1:3, 1:3] = True
    segs = [Segment(n, n, (1.0, 0.0, 0.0), mask, "structure", n) for n in names]
    seg = seg_of_instances(segs, grid, series.instances(), ["test"], table)
    out = {}
    for d in seg.SegmentSequence:
        cat, kind = d.SegmentedPropertyCategoryCodeSequence[0], d.SegmentedPropertyTypeCodeSequence[0]
        out[d.SegmentLabel] = ((cat.CodingSchemeDesignator, cat.CodeValue, cat.CodeMeaning),
                               (kind.CodingSchemeDesignator, kind.CodeValue, kind.CodeMeaning))
    return out


def test_a_facial_nerve_segment_carries_its_code_and_an_unknown_name_body_structure():
    got = _seg_codes(["facial_nerve", "Spinal-Cord", "mystery"])
    anatomical = ("SCT", "91723000", "Anatomical Structure")
    assert got["facial_nerve"] == (anatomical, ("SCT", "56052001", "facial nerve"))
    assert got["Spinal-Cord"] == (anatomical, ("SCT", "2748008", "Spinal cord"))
    assert got["mystery"] == (anatomical, ("SCT", codes.SCT.BodyStructure.value, codes.SCT.BodyStructure.meaning))


def test_a_users_table_is_merged_over_the_shipped_one(tmp_path):
    mine = ck.write_yaml(tmp_path / "mine.yaml", {"codes": [
        {"name": "mystery", "type": {"scheme": "99LOCAL", "value": "M1", "meaning": "Mystery structure"},
         "category": {"scheme": "SCT", "value": "85756007", "meaning": "Tissue"}, "source": "our own"},
        {"name": "Facial Nerve", "type": {"scheme": "SCT", "value": 280193007, "meaning": "Entire facial nerve"},
         "source": "a test"}]})
    got = _seg_codes(["facial_nerve", "mystery", "CN VII", "aorta"], code_lookup(mine))
    assert got["mystery"] == (("SCT", "85756007", "Tissue"), ("99LOCAL", "M1", "Mystery structure"))
    assert got["facial_nerve"][1] == ("SCT", "280193007", "Entire facial nerve")       # overridden by name
    assert got["CN VII"][1] == ("SCT", "56052001", "facial nerve")                      # the shipped synonym stays
    assert got["aorta"][1] == ("SCT", "15825003", "Aorta")


def _case_with_table(tmp_path, text: str | None, field="codes.yaml"):
    case = ck.write_case(tmp_path / "case", extra={"segment_codes": field})
    if text is not None:
        (case.parent / "codes.yaml").write_text(text)
    return case


BAD = [
    ("missing type", "codes:\n  - {name: x, source: s}\n", "codes[0].type", "required key is missing"),
    ("unknown key", "codes:\n  - {name: x, typ: {scheme: SCT, value: 56052001, meaning: m}, source: s}\n",
     "codes[0].typ", "unknown key (did you mean 'type'?); allowed: name, synonyms, category, type, source"),
    ("missing source", "codes:\n  - {name: x, type: {scheme: SCT, value: 56052001, meaning: m}}\n",
     "codes[0].source", "required key is missing"),
    ("empty source", "codes:\n  - {name: x, type: {scheme: SCT, value: 56052001, meaning: m}, source: ''}\n",
     "codes[0].source", "String should have at least 1 character (got '')"),
    ("SCT not digits", "codes:\n  - {name: x, type: {scheme: SCT, value: 5605200x, meaning: m}, source: s}\n",
     "codes[0].type.value", "a SNOMED CT (SCT) code is 6 to 18 digits (got '5605200x')"),
    ("SCT too short", "codes:\n  - {name: x, type: {scheme: SCT, value: 123, meaning: m}, source: s}\n",
     "codes[0].type.value", "a SNOMED CT (SCT) code is 6 to 18 digits (got '123')"),
    ("meaning too long", "codes:\n  - {name: x, type: {scheme: SCT, value: 56052001, meaning: " + "m" * 65
     + "}, source: s}\n", "codes[0].type.meaning", f"String should have at most 64 characters (got '{'m' * 65}')"),
    ("backslash", "codes:\n  - {name: x, type: {scheme: SCT, value: 56052001, meaning: 'a\\b'}, source: s}\n",
     "codes[0].type.meaning", "DICOM text takes no backslash and no control character (got 'a\\\\b')"),
    ("scheme too long", "codes:\n  - {name: x, type: {scheme: SNOMEDCTINTERNATIONAL, value: 1, meaning: m}, source: s}\n",
     "codes[0].type.scheme", "String should have at most 16 characters (got 'SNOMEDCTINTERNATIONAL')"),
    ("empty category meaning", "codes:\n  - {name: x, category: {scheme: SCT, value: 91723000, meaning: ''}, "
     "type: {scheme: SCT, value: 56052001, meaning: m}, source: s}\n",
     "codes[0].category.meaning", "String should have at least 1 character (got '')"),
    ("names alike", f"codes:\n  - {ENTRY}\n  - {{name: X, type: {{scheme: SCT, value: 56052001, meaning: m}}, "
     "source: s}\n", "codes[1].name", "'X' is already codes[0].name (names match ignoring case, '_', '-' and spaces)"),
    ("synonym alike", "codes:\n  - {name: facial_nerve, synonyms: [Facial-Nerve], type: {scheme: SCT, value: 56052001,"
     " meaning: m}, source: s}\n", "codes[0].synonyms[0]",
     "'Facial-Nerve' is already codes[0].name (names match ignoring case, '_', '-' and spaces)"),
    ("no letter", "codes:\n  - {name: x, synonyms: ['__'], type: {scheme: SCT, value: 56052001, meaning: m}, source: s}\n",
     "codes[0].synonyms[0]", "a name needs a letter or digit (got '__')"),
    ("not a list", "codes: facial_nerve\n", "codes", "Input should be a valid list (got 'facial_nerve')"),
    ("not a mapping", "- facial_nerve\n", None, "expected a mapping of keys, got list"),
    ("other key", "name: mine\n", "name", "unknown key; allowed: codes"),
    ("empty file", "", "codes", "required key is missing"),
]


@pytest.mark.parametrize("text, field, what", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_every_bad_entry_is_refused_with_the_file_the_field_and_what_is_wrong(tmp_path, text, field, what):
    case = _case_with_table(tmp_path, text)
    r = runner.invoke(app, ["check", str(case)])
    located = ": ".join(p for p in (str(case.parent / "codes.yaml"), field, what) if p)
    assert r.exit_code == 1 and ck.flat(r.output) == ck.flat(f"error: {located}"), r.output


def test_a_missing_or_empty_table_field_names_the_case_file(tmp_path):
    case = _case_with_table(tmp_path, None)
    r = runner.invoke(app, ["check", str(case)])
    assert r.exit_code == 1
    assert ck.flat(r.output) == ck.flat(f"error: {case}: segment_codes: segment code table not found: "
                                        f"{case.parent / 'codes.yaml'}")
    case = _case_with_table(tmp_path / "e", None, field="")
    r = runner.invoke(app, ["check", str(case)])
    assert r.exit_code == 1
    assert ck.flat(r.output) == ck.flat(f"error: {case}: segment_codes: String should have at least 1 character (got '')")


def test_plan_refuses_a_bad_table_before_any_work_and_writes_nothing(tmp_path):
    case = _case_with_table(tmp_path, "codes:\n  - {name: x, type: {scheme: SCT, value: 12, meaning: m}, source: s}\n")
    r = runner.invoke(app, ["plan", str(case), "--dicom-seg"])
    assert r.exit_code == 1 and "codes[0].type.value: a SNOMED CT (SCT) code is 6 to 18 digits" in ck.flat(r.output)
    assert not (case.parent / "out").exists()


def test_a_good_table_is_an_input_of_the_plan(tmp_path):
    from margins.service import prepare
    case = _case_with_table(tmp_path, yaml.safe_dump({"codes": []}))
    prepared = prepare(case)
    assert prepared.inputs["segment_codes"] == case.parent / "codes.yaml"
