"""Viewer files written by `plan`: ITK-SNAP label descriptions, the Slicer colour table,
the label CSV and the Slicer segmentation `plan.seg.nrrd`, read back independently of the writer."""

from __future__ import annotations

import gzip
import re
import shlex

import numpy as np
import pytest
import SimpleITK as sitk

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
from margins.case.model import load_case
from margins.engine.plan import run_plan
from margins.outputs import viewers
from margins.outputs.write import write_outputs

pytestmark = pytest.mark.slow          # its fixture runs a plan

TWO = [{"name": "nerve", "label": ck.SPHERE_LABEL, "preservation": 0.9},
       {"name": "block", "label": ck.TARGET_LABEL, "preservation": 0.8}]


def _plan(folder, **kw):
    case = load_case(ck.write_case(folder, **kw))
    plan = run_plan(case)
    out = folder / "out"
    write_outputs(plan, out)
    return case, plan, out


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    """Two structures, no target: the nerve's margin overlaps the block -> two layers."""
    return _plan(tmp_path_factory.mktemp("two"), structures=TWO, target=False)


@pytest.fixture(scope="module")
def one(tmp_path_factory):
    """One structure and the target: structure, margin and trimmed target never overlap -> 3-D."""
    return _plan(tmp_path_factory.mktemp("one"))


def parse_nrrd(path):
    """A minimal NRRD reader written for the test: fields, key-values and data (NRRD axis order
    reversed, i.e. C order with the fastest axis last)."""
    blob = path.read_bytes()
    end = blob.index(b"\n\n")
    lines = blob[:end].decode("ascii").split("\n")
    assert lines[0] == "NRRD0004"
    fields, kv = {}, {}
    for ln in lines[1:]:
        if ln.startswith("#"):
            continue
        if ":=" in ln:
            k, v = ln.split(":=", 1)
            kv[k] = v
        else:
            k, v = ln.split(": ", 1)
            fields[k] = v
    data = blob[end + 2:]
    assert fields["encoding"] == "gzip" and fields["type"] == "unsigned char"
    sizes = [int(v) for v in fields["sizes"].split()]
    arr = np.frombuffer(gzip.decompress(data), dtype=np.uint8)
    assert arr.size == np.prod(sizes)
    return fields, kv, arr.reshape(sizes[::-1])


def vectors(text):
    return [tuple(float(x) for x in m.split(",")) for m in re.findall(r"\(([^)]*)\)", text)]


def expected_segments(plan):
    out = []
    for p in plan.structures:
        i = p.structure.index
        out.append((p.structure.name, viewers.structure_colour(i), p.structure.mask))
        out.append((f"margin_{p.structure.name}", viewers.margin_colour(i), p.margin))
    if plan.target_trimmed is not None:
        out.append(("target_trimmed", viewers.TARGET_COLOUR, plan.target_trimmed))
    return out


def check_seg(case, plan, path, layers_wanted):
    fields, kv, raw = parse_nrrd(path)
    g = case.grid
    assert fields["space"] == "left-posterior-superior"
    dirs = vectors(fields["space directions"])
    assert np.allclose(np.array(dirs).T, g.index_to_physical_matrix)          # columns = axes
    assert np.allclose(vectors(fields["space origin"])[0], g.origin)
    assert kv["Segmentation_MasterRepresentation"] == "Binary labelmap"
    assert kv["Segmentation_ContainedRepresentationNames"] == "Binary labelmap|"
    if layers_wanted == 1:
        assert fields["dimension"] == "3" and fields["kinds"] == "domain domain domain"
        assert fields["sizes"] == " ".join(map(str, g.size))
        data = np.transpose(raw, (2, 1, 0))[None]
    else:
        assert fields["dimension"] == "4" and fields["kinds"] == "list domain domain domain"
        assert fields["space directions"].startswith("none ")
        assert fields["sizes"] == f"{layers_wanted} " + " ".join(map(str, g.size))
        data = np.transpose(raw, (3, 2, 1, 0))              # (layer, i, j, k)
    want = expected_segments(plan)
    assert f"Segment{len(want)}_ID" not in kv
    for n, (name, colour, mask) in enumerate(want):
        p = f"Segment{n}_"
        assert kv[p + "Name"] == name and kv[p + "ID"] == name
        assert np.allclose([float(v) for v in kv[p + "Color"].split()], colour, atol=1e-5)
        assert all(0.0 <= float(v) <= 1.0 for v in kv[p + "Color"].split())
        layer, value = int(kv[p + "Layer"]), int(kv[p + "LabelValue"])
        assert 0 <= layer < layers_wanted and value >= 1
        got = data[layer] == value
        assert np.array_equal(got, mask), name
        ext = [int(v) for v in kv[p + "Extent"].split()]
        if mask.any():
            idx = np.argwhere(mask)
            assert ext == [int(x) for a, b in zip(idx.min(0), idx.max(0), strict=True) for x in (a, b)]
        assert kv[p + "Tags"].endswith("|")
    # A Slicer-compatible reader (ITK's NRRD reader) sees the CT's grid; layers are components.
    img = sitk.ReadImage(str(path))
    ct = sitk.ReadImage(str(case.inputs["image"]))
    assert img.GetSize() == ct.GetSize()
    assert np.allclose(img.GetSpacing(), ct.GetSpacing())
    assert np.allclose(img.GetOrigin(), ct.GetOrigin())
    assert np.allclose(img.GetDirection(), ct.GetDirection())
    assert img.GetNumberOfComponentsPerPixel() == layers_wanted
    assert img.GetMetaData("Segment0_Name") == want[0][0]
    arr = sitk.GetArrayFromImage(img)                         # (k, j, i[, layer])
    arr = np.transpose(arr, (2, 1, 0) if layers_wanted == 1 else (3, 2, 1, 0))
    assert np.array_equal(arr.reshape(data.shape), data)


@pytest.mark.slow
def test_seg_nrrd_single_layer(one):
    case, plan, out = one
    assert plan.target_trimmed is not None and plan.structures[0].margin.any()
    check_seg(case, plan, out / "plan.seg.nrrd", 1)


@pytest.mark.slow
def test_seg_nrrd_overlapping_segments_go_to_separate_layers(two):
    case, plan, out = two
    segs = viewers.segments(plan)
    assert any((a.mask & b.mask).any() for i, a in enumerate(segs) for b in segs[i + 1:])   # the case overlaps
    check_seg(case, plan, out / "plan.seg.nrrd", 2)


def test_itksnap_label_file_describes_margins_nii(two):
    case, plan, out = two
    rows = [ln for ln in (out / "margins.itksnap.txt").read_text().splitlines() if not ln.startswith("#")]
    assert (out / "margins.itksnap.txt").read_text().startswith("#")
    parsed = {}
    for ln in rows:
        idx, r, g, b, a, vis, msh, label = shlex.split(ln)
        assert all(0 <= int(c) <= 255 for c in (r, g, b)) and 0.0 <= float(a) <= 1.0
        assert vis in ("0", "1") and msh in ("0", "1")
        parsed[int(idx)] = ((int(r), int(g), int(b)), label)
    assert parsed[0][1] == "Clear Label"
    labels = set(np.unique(ck.read_array(out / "margins.nii.gz"))) - {0}
    assert labels <= set(parsed) - {0}
    for p in plan.structures:
        rgb, label = parsed[p.structure.label]
        assert label == f"margin_{p.structure.name}"
        assert rgb == viewers.rgb255(viewers.margin_colour(p.structure.index))


def test_slicer_colour_table_and_label_csv(two):
    case, plan, out = two
    lines = [ln for ln in (out / "margins.ctbl").read_text().splitlines() if not ln.startswith("#")]
    table = {}
    for ln in lines:
        parts = ln.split(" ")
        assert len(parts) == 6                       # index name R G B A: no spaces in names
        table[int(parts[0])] = (parts[1], tuple(int(v) for v in parts[2:]))
    assert table[0][0] == "Background"
    csv = (out / "margins_labels.csv").read_text().splitlines()
    assert csv[0] == "label,name,structure,preservation,r,g,b"
    for p, row in zip(plan.structures, csv[1:], strict=True):
        name, rgba = table[p.structure.label]
        assert name == f"margin_{p.structure.name}"
        assert rgba == viewers.rgb255(viewers.margin_colour(p.structure.index)) + (255,)
        assert row.split(",")[:3] == [str(p.structure.label), name, p.structure.name]


def test_layer_assignment_is_greedy_and_disjoint():
    a = np.zeros((4, 4, 4), bool)
    a[0] = True
    b = np.zeros_like(a)
    b[1] = True
    c = a | b
    assert viewers.assign_layers([a, b, c, a]) == [0, 0, 1, 2]
