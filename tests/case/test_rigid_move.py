"""Invariance: the same case moved and rotated rigidly (a new image origin and direction
matrix over the very same voxel array, its placement - fiducials, robot base, gravity - moved with
it) plans the same margins voxel for voxel with the same budget preset.

What makes it hold (and would break it): the preset holds no patient coordinates; the robot, its
frame and screws are in the base frame; FLE, the scanner's distortion, the controller's following
error and the milling force's direction are drawn along the CT's axes (errormodels.base,
`ct_axes`), so they turn with the image; per-point draws are keyed by voxel index, not position.
"""

from pathlib import Path

import numpy as np
import pytest

from errormodels.robot_config import base_rotation
from margins.service import plan_case
from tests.casekit import ROOT, write_image, write_yaml
from tests.synth import sample_placement as sample_placement_of_the_sample

PRESET = ROOT / "configs" / "bone_attached_mastoidectomy.yaml"
SHAPE = (30, 36, 32)
SPACING = (0.3, 0.25, 0.35)


def labels() -> np.ndarray:
    """A nerve (a tube along the image's second axis) beside a block of bone to drill."""
    i, j, k = np.indices(SHAPE)
    x, z = i * SPACING[0], k * SPACING[2]
    lab = np.zeros(SHAPE, dtype=np.uint8)
    lab[(i >= 4) & (i < 14) & (j >= 6) & (j < 30) & (k >= 6) & (k < 26)] = 1
    lab[((x - 6.0) ** 2 + (z - 5.6) ** 2 <= 0.7 ** 2) & (j >= 2) & (j < 35)] = 2   # centroid on a voxel
    return lab


def write(folder: Path, origin, direction, fiducials, base, gravity) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    lab = labels()
    ct = np.where(lab == 1, 1400, np.where(lab == 2, 40, 600)).astype(np.int16)
    geo = dict(spacing=SPACING, origin=tuple(origin), direction=tuple(np.asarray(direction).ravel()))
    write_image(folder / "ct.nii.gz", ct, **geo)
    write_image(folder / "labels.nii.gz", lab, **geo)
    R, t = base
    case = {"name": "moved", "image": "ct.nii.gz", "labels": "labels.nii.gz",
            "structures": [{"name": "nerve", "label": 2, "preservation": 0.95}],
            "target": {"label": 1},
            "placement": {"fiducials": np.asarray(fiducials).tolist(),
                          "robot_base": {"origin_mm": np.asarray(t).tolist(), "axes": R.T.tolist()},
                          "gravity_direction": np.asarray(gravity).tolist()},
            "errors": str(PRESET),
            "simulation": {"trials": 500, "validation_trials": 1500, "seed": 4, "add_fraction": 0.25,
                           "max_iterations": 40}}
    return write_yaml(folder / "case.yaml", case)


def sample_placement():
    """Case A: the sample's fiducials, robot base and gravity; the anatomy at its mastoid in an
    oblique CT (origin o, direction D)."""
    from margins.core.points import read_points
    fid = read_points(ROOT / "sample_cases" / "temporal_bone" / "fiducials.mrk.json")[1]
    R, t, g = sample_placement_of_the_sample()
    D = base_rotation(rotation_deg=[8.0, -5.0, 12.0])
    centre_idx = (np.asarray(SHAPE) - 1) / 2 * np.asarray(SPACING)
    return fid, R, t, g, D, np.array([-8.0, 0.0, 0.0]) - D @ centre_idx


@pytest.mark.slow
def test_a_rigidly_moved_case_plans_the_same_margins_voxel_for_voxel(tmp_path):
    fid, R, t, g, D, o = sample_placement()
    # case B: everything moved by (Q, s), far from the origin
    Q = base_rotation(rotation_deg=[25.0, -40.0, 70.0])
    s = np.array([180.0, -260.0, 95.0])
    a = write(tmp_path / "a", o, D, fid, (R, t), g)
    b = write(tmp_path / "b", Q @ o + s, Q @ D, fid @ Q.T + s, (Q @ R, Q @ t + s), Q @ g)
    ra = plan_case(a, output=tmp_path / "a" / "out")
    rb = plan_case(b, output=tmp_path / "b" / "out")
    ma, mb = ra.structures[0].margin, rb.structures[0].margin
    assert ma.sum() > 50                                  # a real margin, several voxels thick
    assert np.array_equal(ma, mb)
    assert np.array_equal(ra.margins_label, rb.margins_label)
    ca, cb = ra.structures[0].result, rb.structures[0].result
    assert ca.history == cb.history and ca.validation == cb.validation
    # the physical error moved with the case: at the nerve, each source's figures are the same (to
    # the NIfTI header's float32 origin and direction: ~1e-5 mm at 300 mm from the origin)
    for x, y in zip(ra.structures[0].error_sources, rb.structures[0].error_sources, strict=True):
        assert x["name"] == y["name"] and x["rms_mm"] == pytest.approx(y["rms_mm"], rel=1e-6)


@pytest.mark.slow
def test_moving_only_the_image_and_not_the_placement_changes_the_plan(tmp_path):
    """The same move without moving the placement (the robot left where it was): the margins
    differ, so the test above can fail."""
    fid, R, t, g, D, o = sample_placement()
    Q = base_rotation(rotation_deg=[0.0, 0.0, 20.0])      # a turn about the base origin's neighbourhood
    a = write(tmp_path / "a", o, D, fid, (R, t), g)
    b = write(tmp_path / "b", Q @ o, Q @ D, fid @ Q.T, (Q @ R, Q @ t), g)   # gravity left behind
    ma = plan_case(a, output=tmp_path / "a" / "out").structures[0].margin
    mb = plan_case(b, output=tmp_path / "b" / "out").structures[0].margin
    assert not np.array_equal(ma, mb)
