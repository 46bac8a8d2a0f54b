"""Outputs lie on the CT's exact grid (read back with SimpleITK and nibabel); real data plans."""

import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import SimpleITK as sitk
import yaml
from typer.testing import CliRunner

from cli.app import app
from margins.core.geometry import Grid, reorient_to
from tests import casekit as ck

DATA = ck.SHARED_DATA / "totalsegmentator_example"
pytestmark = [pytest.mark.needs_data, pytest.mark.slow]     # the real data, and plans of it
runner = CliRunner()


def write_case(folder: Path, image, labels, structures, target=None, sigma=2.0, trials=400) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    case = {"name": folder.name, "image": str(image), "labels": str(labels), "structures": structures,
            "errors": {"sources": [{"type": "gaussian", "sigma_mm": sigma, "coupling": "shared"}]},
            "simulation": {"trials": trials, "validation_trials": 1000}}
    if target is not None:
        case["target"] = {"label": target}
    path = folder / "case.yaml"
    path.write_text(yaml.safe_dump(case))
    return path


@pytest.fixture(scope="module")
def nifti_plan(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ts") / "ts"
    case = write_case(folder, DATA / "ct.nii.gz", DATA / "labels.nii.gz",
                      [{"name": "spinal_cord", "label": 79, "preservation": 0.95},
                       {"name": "aorta", "label": 52, "preservation": 0.9}], target=31)
    r = runner.invoke(app, ["plan", str(case), "--quiet"])
    assert r.exit_code == 0, r.output
    return folder / "out" / "ts"


def test_every_output_is_on_the_ct_grid_for_both_libraries(nifti_plan):
    ct_s = sitk.ReadImage(str(DATA / "ct.nii.gz"))
    ct_n = nib.load(str(DATA / "ct.nii.gz"))
    assert np.allclose(np.array(ct_s.GetDirection()).reshape(3, 3), np.diag([-1, -1, 1]))
    files = sorted(nifti_plan.glob("*.nii.gz"))
    assert len(files) == 7
    for f in files:
        img = sitk.ReadImage(str(f))
        assert img.GetSize() == ct_s.GetSize()
        assert np.allclose(img.GetSpacing(), ct_s.GetSpacing(), atol=1e-6)
        assert np.allclose(img.GetOrigin(), ct_s.GetOrigin(), atol=1e-4)
        assert np.allclose(img.GetDirection(), ct_s.GetDirection(), atol=1e-6)
        n = nib.load(str(f))
        assert n.shape == ct_n.shape
        assert np.allclose(n.affine, ct_n.affine, atol=1e-4)
        # nibabel's array is in index order; it must equal SimpleITK's voxels transposed
        assert np.array_equal(np.asanyarray(n.dataobj), np.transpose(sitk.GetArrayFromImage(img), (2, 1, 0)))


def test_margins_surround_their_structures_and_target_is_trimmed(nifti_plan):
    lab = np.transpose(sitk.GetArrayFromImage(sitk.ReadImage(str(DATA / "labels.nii.gz"))), (2, 1, 0))
    read = lambda name: np.asanyarray(nib.load(str(nifti_plan / name)).dataobj)  # noqa: E731
    cord, aorta, target = lab == 79, lab == 52, lab == 31
    m_cord, m_aorta = read("margin_spinal_cord.nii.gz") > 0, read("margin_aorta.nii.gz") > 0
    assert m_cord.sum() > 0 and not (m_cord & cord).any()
    from scipy import ndimage
    # the margin is around the cord: every margin voxel is within a few voxels of it
    dist = ndimage.distance_transform_edt(~cord, sampling=(3, 3, 3))
    assert dist[m_cord].max() < 15.0
    trimmed, removed = read("target_trimmed.nii.gz") > 0, read("removed_from_target.nii.gz") > 0
    expected = target & ~(cord | aorta | m_cord | m_aorta)
    assert np.array_equal(trimmed, expected)
    assert np.array_equal(removed, target & ~expected)
    combined = read("margins.nii.gz")
    assert set(np.unique(combined)) <= {0, 79, 52}
    assert np.array_equal(combined == 79, m_cord)          # the stricter (0.95) wins in overlaps
    assert np.array_equal(combined == 52, m_aorta & ~m_cord)
    rep = json.loads((nifti_plan / "report.json").read_text())
    t = rep["target"]
    assert t["voxels_before"] == target.sum() and t["voxels_after"] == trimmed.sum()
    assert t["removed_voxels"] == removed.sum()


def test_dicom_series_with_flipped_labels_plans_around_the_cord(tmp_path):
    case = write_case(tmp_path / "dcm", DATA / "dicom", DATA / "labels_dicom.nii.gz",
                      [{"name": "spinal_cord", "label": 79, "preservation": 0.95}], sigma=1.0)
    r = runner.invoke(app, ["plan", str(case)])
    assert r.exit_code == 0, r.output
    assert "reordered exactly" in r.stderr
    out = tmp_path / "dcm" / "out" / "dcm"
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(DATA / "dicom")))
    ct = reader.Execute()
    margin = sitk.ReadImage(str(out / "margin_spinal_cord.nii.gz"))
    assert margin.GetSize() == ct.GetSize()
    assert np.allclose(margin.GetOrigin(), ct.GetOrigin(), atol=1e-4)
    assert np.allclose(margin.GetDirection(), ct.GetDirection())
    # the real cord, resampled independently by SimpleITK onto the CT grid (nearest neighbour)
    lab = sitk.Resample(sitk.ReadImage(str(DATA / "labels_dicom.nii.gz")), ct, sitk.Transform(),
                        sitk.sitkNearestNeighbor, 0)
    cord = sitk.GetArrayFromImage(lab) == 79
    m = sitk.GetArrayFromImage(margin) > 0
    assert cord.sum() > 1000 and m.sum() > 0 and not (m & cord).any()
    from scipy import ndimage
    near = ndimage.binary_dilation(cord, iterations=6)
    assert (m & near).sum() == m.sum()                   # the margin hugs the real cord
    shell = ndimage.binary_dilation(cord) & ~cord
    assert (m & shell).sum() > 0.5 * shell.sum()


def test_reorient_handles_permutation_and_flips():
    rng = np.random.default_rng(0)
    ct = Grid((5, 6, 7), (0.5, 0.7, 1.1), (10.0, -3.0, 2.0), (0, 1, 0, -1, 0, 0, 0, 0, 1))
    arr = rng.integers(0, 9, ct.size)
    # the same physical grid stored with axes (z, x, y) and x flipped
    idx = np.indices(ct.size).reshape(3, -1).T
    phys = ct.index_to_physical(idx)
    perm = [2, 0, 1]
    dct = ct.direction_matrix
    new_dir = dct[:, perm].copy()
    new_dir[:, 1] *= -1
    size = tuple(ct.size[p] for p in perm)
    spacing = tuple(ct.spacing[p] for p in perm)
    origin = ct.index_to_physical(np.array([[ct.size[0] - 1, 0, 0]]))[0]
    other = Grid(size, spacing, tuple(origin), tuple(new_dir.ravel()))
    stored = np.zeros(size, arr.dtype)
    oidx = np.round(other.physical_to_index(phys)).astype(int)
    stored[tuple(oidx.T)] = arr[tuple(idx.T)]
    back = reorient_to(stored, other, ct)
    assert back is not None and np.array_equal(back, arr)
    shifted = Grid(size, spacing, tuple(origin + 0.3), tuple(new_dir.ravel()))
    assert reorient_to(stored, shifted, ct) is None          # not the same physical grid


def test_dicom_series_plan_writes_a_dicom_seg_that_reads_back_onto_the_series(tmp_path):
    """DICOM out: `margin plan` on the DICOM series writes margins.seg.dcm - one segment
    per structure, margin and trimmed target, the names and colours of plan.seg.nrrd - whose frames
    reference the series' instances at their own positions, and whose pixels, read back by
    highdicom and pydicom, are the NIfTI outputs on the series' geometry. DICOM in: that SEG as the
    case's `labels`, by segment number and by segment label, gives the structure the plan had."""
    import highdicom as hd
    import pydicom

    from margins.case.model import load_case
    from margins.io.dicomseg_reader import series_instances
    from margins.outputs.viewers import margin_colour, structure_colour
    case = write_case(tmp_path / "dcm", DATA / "dicom", DATA / "labels_dicom.nii.gz",
                      [{"name": "spinal_cord", "label": 79, "preservation": 0.95}], sigma=1.0, target=32)
    r = runner.invoke(app, ["plan", str(case), "--quiet"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "dcm" / "out" / "dcm"
    seg = hd.seg.segread(str(out / "margins.seg.dcm"))
    names = [seg.get_segment_description(n).segment_label for n in seg.get_segment_numbers()]
    assert names == ["spinal_cord", "margin_spinal_cord", "target_trimmed"]
    plan_case = load_case(case)
    instances, filled = series_instances(DATA / "dicom", plan_case.grid)
    assert len(instances) == 20 and any("SOPInstanceUID" in f for f in filled)
    by_uid = {ds.SOPInstanceUID: (k, ds) for k, ds in instances}
    raw = pydicom.dcmread(str(out / "margins.seg.dcm"))
    assert raw.SOPClassUID == "1.2.840.10008.5.1.4.1.1.66.4" and raw.Modality == "SEG"
    assert raw.FrameOfReferenceUID == instances[0][1].FrameOfReferenceUID
    assert {i.ReferencedSOPInstanceUID for i in raw.ReferencedSeriesSequence[0].ReferencedInstanceSequence} == set(by_uid)
    assert raw.Rows == 512 and raw.Columns == 512
    for fg in raw.PerFrameFunctionalGroupsSequence:              # every frame at its instance's position
        uid = fg.DerivationImageSequence[0].SourceImageSequence[0].ReferencedSOPInstanceUID
        k, ds = by_uid[uid]
        assert np.allclose(fg.PlanePositionSequence[0].ImagePositionPatient, ds.ImagePositionPatient, atol=1e-4)
    # the pixels, slice by slice of the series, are the NIfTI outputs on the CT grid
    uids = [ds.SOPInstanceUID for _, ds in instances]
    pix = seg.get_pixels_by_source_instance(uids, segment_numbers=[1, 2, 3], assert_missing_frames_are_empty=True)
    for c, f in enumerate(["margin_spinal_cord.nii.gz", "target_trimmed.nii.gz"], start=1):
        nifti = np.transpose(sitk.GetArrayFromImage(sitk.ReadImage(str(out / f))), (2, 1, 0)) > 0
        assert np.array_equal(np.transpose(pix[..., c], (2, 1, 0)) > 0, nifti), f
        assert nifti.any()
    cord = plan_case.structures[0].mask
    assert np.array_equal(np.transpose(pix[..., 0], (2, 1, 0)) > 0, cord)
    # recommended display colours: the viewer files' (CIELab round trip)
    for n, rgb in ((1, structure_colour(0)), (2, margin_colour(0))):
        lab = seg.get_segment_description(n).RecommendedDisplayCIELabValue
        back = hd.color.CIELabColor.from_dicom_value(lab).to_rgb()
        assert np.allclose(np.asarray(back, float) / 255, rgb, atol=0.01), (back, rgb)
    # DICOM in: the SEG as labels, by number and by label
    seg_case = write_case(tmp_path / "in", DATA / "dicom", out / "margins.seg.dcm",
                          [{"name": "cord_by_number", "label": 1, "preservation": 0.95},
                           {"name": "cord_by_label", "segment": "spinal_cord", "preservation": 0.95}])
    c2 = load_case(seg_case)
    assert np.array_equal(c2.structures[0].mask, cord) and np.array_equal(c2.structures[1].mask, cord)
    bad = write_case(tmp_path / "bad", DATA / "dicom", out / "margins.seg.dcm",
                     [{"name": "x", "segment": "facial_nerve", "preservation": 0.95}])
    r = runner.invoke(app, ["check", str(bad)])
    assert r.exit_code == 1 and "segment 'facial_nerve' is not in the DICOM SEG" in r.output
    assert "1 (spinal_cord), 2 (margin_spinal_cord), 3 (target_trimmed)" in " ".join(r.output.split())


def test_dicom_seg_labels_partial_duplicate_foreign_and_an_unreferencable_series(tmp_path):
    """A SEG holding only some slices (empty frames omitted) lands on the right slices; a segment
    label naming two segments, an empty segment and a SEG of another frame of reference are
    refused by name; a series without a frame of reference plans without the SEG, with a note."""
    import pydicom

    from margins.case.model import load_case
    from margins.outputs.dicomseg_writer import seg_dataset
    from margins.outputs.viewers import Segment
    base = write_case(tmp_path / "base", DATA / "dicom", DATA / "labels_dicom.nii.gz",
                      [{"name": "cord", "label": 79, "preservation": 0.95}])
    grid = load_case(base).grid
    slab = np.zeros(grid.size, bool)
    slab[200:260, 150:230, 5:11] = True                     # slices 5-10 only
    other = np.zeros(grid.size, bool)
    other[100:120, 100:140, 2:4] = True
    segs = [Segment("slab", "slab", (1.0, 0.0, 0.0), slab, "structure"),
            Segment("twice", "twice", (0.0, 1.0, 0.0), other, "structure"),
            Segment("twice", "twice", (0.0, 0.0, 1.0), other, "structure"),
            Segment("empty", "empty", (0.5, 0.5, 0.5), np.zeros(grid.size, bool), "structure")]
    seg_dataset(segs, grid, DATA / "dicom", ["test"]).save_as(str(tmp_path / "mine.seg.dcm"))
    case = write_case(tmp_path / "a", DATA / "dicom", tmp_path / "mine.seg.dcm",
                      [{"name": "slab", "segment": "slab", "preservation": 0.95},
                       {"name": "by_number", "label": 3, "preservation": 0.95}])
    c = load_case(case)
    assert np.array_equal(c.structures[0].mask, slab) and np.array_equal(c.structures[1].mask, other)
    for name, spec, what in (("dup", {"segment": "twice"}, "segment label 'twice' names segments [2, 3]"),
                             ("emp", {"segment": "empty"}, "segment 'empty' of the DICOM SEG"),
                             ("emp2", {"label": 4}, "segment 4 of the DICOM SEG")):
        bad = write_case(tmp_path / name, DATA / "dicom", tmp_path / "mine.seg.dcm",
                         [{"name": "x", "preservation": 0.95, **spec}])
        r = runner.invoke(app, ["check", str(bad)])
        assert r.exit_code == 1 and what in " ".join(r.output.split()), r.output
        assert "Traceback" not in r.output
    foreign = pydicom.dcmread(str(tmp_path / "mine.seg.dcm"))
    foreign.FrameOfReferenceUID = "1.2.3.4.5"
    foreign.save_as(str(tmp_path / "foreign.seg.dcm"))
    bad = write_case(tmp_path / "f", DATA / "dicom", tmp_path / "foreign.seg.dcm",
                     [{"name": "x", "label": 1, "preservation": 0.95}])
    r = runner.invoke(app, ["check", str(bad)])
    assert r.exit_code == 1 and "belongs to another frame of reference" in " ".join(r.output.split())
    # a series without a frame of reference: the plan runs, margins.seg.dcm is not written, a note says why
    series = tmp_path / "nofor"
    series.mkdir()
    for f in sorted((DATA / "dicom").glob("*.dcm")):
        ds = pydicom.dcmread(str(f))
        del ds.FrameOfReferenceUID
        ds.save_as(str(series / f.name))
    case = write_case(tmp_path / "nf", series, DATA / "labels_dicom.nii.gz",
                      [{"name": "cord", "label": 79, "preservation": 0.95}], sigma=1.0)
    r = runner.invoke(app, ["plan", str(case), "--quiet"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "nf" / "out" / "nf"
    rep = json.loads((out / "report.json").read_text())
    assert not (out / "margins.seg.dcm").exists() and (out / "margins.nii.gz").exists()
    assert any(n.startswith("margins.seg.dcm is not written: the series' instances lack FrameOfReferenceUID")
               for n in rep["notes"])


def test_a_label_map_dicom_seg_is_read_as_labels(tmp_path):
    """DICOM's Label Map Segmentation (SOP class ...66.7; one integer per pixel) is a SEG too."""
    import highdicom as hd
    from pydicom.sr.codedict import codes

    from margins.case.model import load_case
    from margins.io.dicomseg_reader import series_instances
    base = write_case(tmp_path / "base", DATA / "dicom", DATA / "labels_dicom.nii.gz",
                      [{"name": "cord", "label": 79, "preservation": 0.95}])
    grid = load_case(base).grid
    instances, _ = series_instances(DATA / "dicom", grid)
    pix = np.zeros((20, 512, 512), np.uint8)                # frames in slice order: (k, row j, column i)
    pix[5:9, 150:230, 200:260] = 1
    pix[2:4, 100:140, 100:120] = 2
    descs = [hd.seg.SegmentDescription(segment_number=n, segment_label=f"s{n}", segmented_property_category=codes.SCT.Tissue,
                                       segmented_property_type=codes.SCT.Bone, algorithm_type="MANUAL") for n in (1, 2)]
    seg = hd.seg.Segmentation(source_images=[d for _, d in instances], pixel_array=pix,
                              segmentation_type=hd.seg.SegmentationTypeValues.LABELMAP, segment_descriptions=descs,
                              series_instance_uid=hd.UID(), series_number=1, sop_instance_uid=hd.UID(), instance_number=1,
                              manufacturer="test", manufacturer_model_name="test", software_versions="1",
                              device_serial_number="1")
    assert seg.SOPClassUID == "1.2.840.10008.5.1.4.1.1.66.7"
    seg.save_as(str(tmp_path / "lm.dcm"))
    case = write_case(tmp_path / "c", DATA / "dicom", tmp_path / "lm.dcm",
                      [{"name": "a", "segment": "s1", "preservation": 0.95}, {"name": "b", "label": 2, "preservation": 0.95}])
    c = load_case(case)
    assert np.array_equal(c.structures[0].mask, np.transpose(pix == 1, (2, 1, 0)))
    assert np.array_equal(c.structures[1].mask, np.transpose(pix == 2, (2, 1, 0)))
