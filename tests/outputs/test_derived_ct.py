"""`margin plan --dicom-seg`: a NIfTI CT written as a derived DICOM CT series (ct_dicom/,
margins.outputs.derived_ct) that SimpleITK reads back on the CT's exact grid with its voxels, and
margins.seg.dcm on it, which highdicom and margin's own SEG reader give back as the plan's masks.
Small grids, oblique ones among them."""

from __future__ import annotations

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from typer.testing import CliRunner

from cli.app import app
from margins.core.geometry import Grid, embed_on_grid, reorient_to
from margins.io.dicomseg_reader import read_seg, series_instances
from margins.outputs.derived_ct import derived_series
from margins.outputs.dicomseg_writer import seg_of_instances
from margins.outputs.viewers import Segment
from tests import casekit as ck

runner = CliRunner()


def rotation(axis, degrees) -> np.ndarray:
    """A right-handed rotation about `axis` (Rodrigues)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.radians(degrees)
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


OBLIQUE = Grid.of((7, 6, 5), (0.4, 0.55, 0.8), (12.3, -45.6, 78.9), rotation([1, 2, 3], 27).ravel())
AXIAL_FLIPPED = Grid.of((6, 5, 4), (0.5, 0.5, 1.0), (10.0, -20.0, 5.0), (-1, 0, 0, 0, -1, 0, 0, 0, 1))
LEFT_HANDED = Grid.of((5, 4, 6), (0.5, 0.6, 0.7), (1.0, 2.0, 3.0), (rotation([0, 1, 1], 40) @ np.diag([1, 1, -1])).ravel())


def write_series(folder, image, grid, digest="ab" * 32):
    series = derived_series(image, grid, "ct.nii.gz", digest)
    series.write(folder, image)
    return series


def read_series(folder, pixel_type=sitk.sitkFloat64) -> sitk.Image:
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(reader.GetGDCMSeriesFileNames(str(folder)))
    reader.SetOutputPixelType(pixel_type)
    return reader.Execute()


def assert_on_grid(img: sitk.Image, grid: Grid):
    assert img.GetSize() == grid.size
    assert np.allclose(img.GetOrigin(), grid.origin, atol=1e-6)
    assert np.allclose(img.GetSpacing(), grid.spacing, atol=1e-6)
    assert np.allclose(img.GetDirection(), grid.direction, atol=1e-6)


@pytest.mark.parametrize("grid", [OBLIQUE, AXIAL_FLIPPED], ids=["oblique", "axial-flipped"])
def test_integral_hu_read_back_exactly_on_the_cts_grid(tmp_path, grid):
    rng = np.random.default_rng(1)
    image = rng.integers(-1024, 3000, grid.size).astype(np.int16)
    series = write_series(tmp_path / "ct_dicom", image, grid)
    assert (series.slope, series.intercept) == (1.0, 0.0)
    img = read_series(tmp_path / "ct_dicom")
    assert_on_grid(img, grid)
    assert np.array_equal(np.transpose(sitk.GetArrayFromImage(img), (2, 1, 0)), image)


@pytest.mark.parametrize("values", ["float", "wide"])
def test_other_values_within_the_rescales_quantisation(tmp_path, values):
    rng = np.random.default_rng(2)
    if values == "float":                     # fractional HU: a slope spanning the range
        image = rng.uniform(-1000.25, 2500.75, OBLIQUE.size).astype(np.float32)
    else:                                     # integers beyond int16, within 65 536 values: exact, shifted
        image = rng.integers(0, 60000, OBLIQUE.size).astype(np.int32)
    series = write_series(tmp_path / "ct_dicom", image, OBLIQUE)
    img = read_series(tmp_path / "ct_dicom")
    assert_on_grid(img, OBLIQUE)
    back = np.transpose(sitk.GetArrayFromImage(img), (2, 1, 0))
    step = series.slope
    assert np.abs(back - image.astype(np.float64)).max() <= step / 2 * (1 + 1e-6)
    if values == "wide":
        assert step == 1.0 and np.array_equal(back, image)
    else:
        assert 0 < step < 0.06


def test_a_left_handed_grid_reads_as_the_same_voxels_with_its_slices_reversed(tmp_path):
    grid = LEFT_HANDED
    image = np.random.default_rng(3).integers(-500, 500, grid.size).astype(np.int16)
    write_series(tmp_path / "ct_dicom", image, grid)
    img = read_series(tmp_path / "ct_dicom", sitk.sitkInt16)
    back = Grid.of(img.GetSize(), img.GetSpacing(), img.GetOrigin(), img.GetDirection())
    assert not back.matches(grid)
    assert np.array_equal(reorient_to(np.transpose(sitk.GetArrayFromImage(img), (2, 1, 0)), back, grid), image)


def test_the_series_says_it_is_derived_and_its_patient_a_placeholder(tmp_path):
    image = np.zeros(OBLIQUE.size, np.int16)
    write_series(tmp_path / "a", image, OBLIQUE)
    files = sorted((tmp_path / "a").glob("*.dcm"))
    assert [f.name for f in files] == [f"ct_{k:04d}.dcm" for k in range(1, 6)]
    ds = pydicom.dcmread(files[0])
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.2" and ds.Modality == "CT"
    assert list(ds.ImageType) == ["DERIVED", "SECONDARY", "AXIAL"]
    assert "ct.nii.gz" in ds.SeriesDescription and "not acquired" in ds.SeriesDescription
    assert "ct.nii.gz" in ds.DerivationDescription and "Not an acquired series" in ds.DerivationDescription
    assert "PLACEHOLDER" in str(ds.PatientName) and ds.PatientIdentityRemoved == "YES"
    assert "placeholder" in ds.PatientComments and "placeholder" in ds.StudyDescription
    assert (ds.BitsAllocated, ds.PixelRepresentation, float(ds.RescaleSlope)) == (16, 1, 1.0)
    assert np.allclose([float(v) for v in ds.ImageOrientationPatient], OBLIQUE.direction_matrix[:, :2].T.ravel())
    # UIDs from the CT's digest: the same CT names the same series, another CT another one
    write_series(tmp_path / "b", image, OBLIQUE)
    write_series(tmp_path / "c", image, OBLIQUE, digest="cd" * 32)
    uids = {d: [pydicom.dcmread(f).SOPInstanceUID for f in sorted((tmp_path / d).glob("*.dcm"))] for d in "abc"}
    assert uids["a"] == uids["b"] and not set(uids["a"]) & set(uids["c"]) and len(set(uids["a"])) == 5
    other = pydicom.dcmread(sorted((tmp_path / "c").glob("*.dcm"))[0])
    assert other.FrameOfReferenceUID != ds.FrameOfReferenceUID


def masks_of(grid: Grid) -> list[np.ndarray]:
    rng = np.random.default_rng(4)
    a = rng.random(grid.size) < 0.3
    b = np.zeros(grid.size, bool)
    b[2:5, 1:4, 1:3] = True                    # overlaps a; empty on some slices
    return [a, b, a & ~b]


@pytest.mark.parametrize("grid", [OBLIQUE, AXIAL_FLIPPED, LEFT_HANDED], ids=["oblique", "axial-flipped", "left-handed"])
def test_the_seg_on_the_derived_series_reads_back_as_the_masks(tmp_path, grid):
    import highdicom as hd
    series = write_series(tmp_path / "ct_dicom", np.zeros(grid.size, np.int16), grid)
    masks = masks_of(grid)
    segs = [Segment(n, n, (1.0, 0.0, 0.0), m, "structure", n) for n, m in zip(("facial_nerve", "b", "c"), masks, strict=True)]
    seg_of_instances(segs, grid, series.instances(), ["t"]).save_as(str(tmp_path / "margins.seg.dcm"))
    instances, _ = series_instances(tmp_path / "ct_dicom", grid)         # the files as written, by position
    uids = [ds.SOPInstanceUID for _, ds in instances]
    assert uids == [ds.SOPInstanceUID for _, ds in series.instances()]
    seg = hd.seg.segread(str(tmp_path / "margins.seg.dcm"))
    pix = seg.get_pixels_by_source_instance(uids, segment_numbers=[1, 2, 3], assert_missing_frames_are_empty=True)
    seg_grid, arrays, labels = read_seg(tmp_path / "margins.seg.dcm", "t", "labels")
    assert labels == {"facial_nerve": [1], "b": [2], "c": [3]}
    for c, m in enumerate(masks):
        assert np.array_equal(np.transpose(pix[..., c], (2, 1, 0)) > 0, m)               # highdicom, by instance
        assert np.array_equal(embed_on_grid(arrays[c + 1], seg_grid, grid), m)        # margin's reader


def _oblique_case(tmp_path, structures, extra=None):
    """The tiny case of casekit with its CT and labels on an oblique grid."""
    case = ck.write_case(tmp_path, structures=structures, extra=extra)
    d = rotation([1, -1, 2], 20).ravel()
    for name, array in (("ct.nii.gz", ck.ct_array()), ("labels.nii.gz", ck.label_array())):
        ck.write_image(case.parent / name, array, direction=d)
    return case


@pytest.mark.slow
def test_plan_dicom_seg_writes_the_series_and_a_seg_of_the_plans_masks(tmp_path):
    from margins.case.model import load_case
    case = _oblique_case(tmp_path / "c", [{"name": "facial_nerve", "label": ck.SPHERE_LABEL, "preservation": 0.9}])
    r = runner.invoke(app, ["plan", str(case), "--dicom-seg", "--quiet"])
    assert r.exit_code == 0, r.output
    out = case.parent / "out" / "tiny"
    ct = sitk.ReadImage(str(case.parent / "ct.nii.gz"))
    img = read_series(out / "ct_dicom", sitk.sitkInt16)
    loaded = load_case(case)
    assert_on_grid(img, loaded.grid)
    assert np.array_equal(sitk.GetArrayFromImage(img), sitk.GetArrayFromImage(ct))
    # the SEG, by margin's own reader, on the CT's grid: the plan's structure, margin and trimmed target
    seg_grid, arrays, labels = read_seg(out / "margins.seg.dcm", "t", "labels")
    assert labels == {"facial_nerve": [1], "margin_facial_nerve": [2], "target_trimmed": [3]}
    on_ct = {n: embed_on_grid(a, seg_grid, loaded.grid) for n, a in arrays.items()}
    assert np.array_equal(on_ct[1], loaded.structures[0].mask)
    assert np.array_equal(on_ct[2], ck.read_array(out / "margin_facial_nerve.nii.gz") > 0) and on_ct[2].any()
    assert np.array_equal(on_ct[3], ck.read_array(out / "target_trimmed.nii.gz") > 0)
    raw = pydicom.dcmread(str(out / "margins.seg.dcm"))
    kind = raw.SegmentSequence[0].SegmentedPropertyTypeCodeSequence[0]
    assert (kind.CodeValue, kind.CodeMeaning) == ("56052001", "facial nerve")
    first = pydicom.dcmread(str(out / "ct_dicom" / "ct_0001.dcm"))
    assert raw.FrameOfReferenceUID == first.FrameOfReferenceUID
    assert raw.ReferencedSeriesSequence[0].SeriesInstanceUID == first.SeriesInstanceUID
    notes = ck.valid_output("report", out / "report.json")["notes"]
    assert any(n.startswith("ct_dicom/ is a DICOM CT series derived from ct.nii.gz") for n in notes)
    # DICOM in: the derived series as the image and the SEG as the labels plan the same structure
    (tmp_path / "in").mkdir()
    back = ck.write_yaml(tmp_path / "in" / "case.yaml", {
        "image": str(out / "ct_dicom"), "labels": str(out / "margins.seg.dcm"),
        "structures": [{"name": "nerve", "segment": "facial_nerve", "preservation": 0.9}],
        "errors": ck.DEFAULT_BUDGET})
    assert np.array_equal(load_case(back).structures[0].mask, loaded.structures[0].mask)
    # without the option: neither
    r = runner.invoke(app, ["plan", str(case), "--quiet", "--force"])
    assert r.exit_code == 0 and not (out / "ct_dicom").exists() and not (out / "margins.seg.dcm").exists()
