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

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "totalsegmentator_example"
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
