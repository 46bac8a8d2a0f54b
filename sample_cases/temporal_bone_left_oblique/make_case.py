"""Generate the left-ear, oblique, far-from-origin case from the sample temporal bone.

Run ``python sample_cases/temporal_bone_left_oblique/make_case.py``. It reads the sample phantom
(``../temporal_bone/ct.nii.gz``, ``labels.nii.gz``), and writes next to itself ``ct.nii.gz`` and
``labels.nii.gz``: another patient for the same budget preset (the same preset on three
anatomies). Deterministic: running it again rewrites the same bytes.

What differs from the sample
----------------------------
* a LEFT ear: the anatomy mirrored through its sagittal plane (lateral is +x of the anatomy);
* four fiducial screw heads (label 6, 3000 HU, 1.2 mm radius) on the lateral cortex around the
  mastoid, as a scanner shows them, so the case's placement finds them in the label map;
* the anatomy rotated by 25 deg about (0.3, -0.5, 0.8) and moved to about (140, -90, 260) mm: far
  from the image origin, and the CT stored with that oblique direction matrix (its grid follows the
  anatomy, as a scanner's gantry tilt or a reformatted series would);
* 0.3 mm voxels (the sample: 0.25 mm), resampled from the sample: HU linearly, labels by nearest
  neighbour.

Nothing in the case file is a coordinate but the direction of gravity: the fiducials come from the
label map, the robot base from the bone surface (placement.robot_base.anchor).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import SimpleITK as sitk

HERE = Path(__file__).resolve().parent
SAMPLE = HERE.parent / "temporal_bone"
FIDUCIAL_LABEL, FIDUCIAL_HU, FIDUCIAL_R = 6, 3000, 1.2
SPACING = 0.3
AXIS, ANGLE_DEG = np.array([0.3, -0.5, 0.8]), 25.0
SHIFT = np.array([140.0, -90.0, 260.0])
MIRROR = np.diag([-1.0, 1.0, 1.0])            # right ear -> left ear (anatomy frame)
# fiducial screw heads on the sample's lateral cortex (x = cortex_x(y, z)), right-ear frame
FIDUCIAL_YZ = [(-15.0, -13.0), (16.0, -12.0), (-13.0, 14.0), (15.0, 13.0)]


def rotation(axis, deg) -> np.ndarray:
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(deg)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def cortex_x(y, z):
    """The sample's lateral bone surface (make_phantom.py: x0 -13 mm, curvature 0.01 / mm about (2, 0))."""
    return -13.0 + 0.010 * ((y - 2.0) ** 2 + z ** 2)


def with_fiducials(ct: sitk.Image, labels: sitk.Image) -> tuple[np.ndarray, np.ndarray]:
    """The sample's arrays (x, y, z order) with four screw heads sitting on the cortex."""
    c = np.ascontiguousarray(np.transpose(sitk.GetArrayFromImage(ct), (2, 1, 0)), dtype=np.int16)
    lab = np.ascontiguousarray(np.transpose(sitk.GetArrayFromImage(labels), (2, 1, 0)), dtype=np.uint8)
    idx = np.indices(c.shape).reshape(3, -1).T
    origin, h = np.array(ct.GetOrigin()), np.array(ct.GetSpacing())
    pts = origin + idx * h                                   # identity direction (make_phantom.py)
    for y, z in FIDUCIAL_YZ:
        centre = np.array([cortex_x(y, z) - FIDUCIAL_R, y, z])
        inside = np.linalg.norm(pts - centre, axis=1) <= FIDUCIAL_R
        flat = np.flatnonzero(inside)
        c.reshape(-1)[flat] = FIDUCIAL_HU
        lab.reshape(-1)[flat] = FIDUCIAL_LABEL
    return c, lab


def image(array: np.ndarray, like: sitk.Image) -> sitk.Image:
    out = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(array, (2, 1, 0))))
    out.CopyInformation(like)
    return out


def main() -> None:
    ct0, lab0 = sitk.ReadImage(str(SAMPLE / "ct.nii.gz")), sitk.ReadImage(str(SAMPLE / "labels.nii.gz"))
    c, lab = with_fiducials(ct0, lab0)
    ct1, lab1 = image(c, ct0), image(lab, lab0)
    Q = rotation(AXIS, ANGLE_DEG)
    A = Q @ MIRROR                                   # anatomy (sample frame) -> new patient: p' = A p + SHIFT
    # the new grid: axes Q (oblique), covering the sample's box after the move
    size0 = np.array(ct0.GetSize())
    lo0 = np.array(ct0.GetOrigin())
    hi0 = lo0 + (size0 - 1) * np.array(ct0.GetSpacing())
    corners = np.array([[x, y, z] for x in (lo0[0], hi0[0]) for y in (lo0[1], hi0[1]) for z in (lo0[2], hi0[2])])
    moved = corners @ A.T + SHIFT
    local = moved @ Q                                # in the new grid's axes
    lo, hi = local.min(axis=0), local.max(axis=0)
    size = (np.floor((hi - lo) / SPACING).astype(int) + 1).tolist()
    origin = Q @ lo
    ref = sitk.Image(size, sitk.sitkInt16)
    ref.SetSpacing((SPACING,) * 3)
    ref.SetOrigin(tuple(origin))
    ref.SetDirection(tuple(Q.ravel()))
    back = sitk.AffineTransform(3)                   # output physical point -> sample physical point
    Ainv = np.linalg.inv(A)
    back.SetMatrix(tuple(Ainv.ravel()))
    back.SetTranslation(tuple(-Ainv @ SHIFT))
    ct = sitk.Resample(ct1, ref, back, sitk.sitkLinear, -1000.0, sitk.sitkInt16)
    labels = sitk.Resample(lab1, ref, back, sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    for img, name, note in ((ct, "ct.nii.gz", "left temporal bone phantom, oblique, far from the origin (HU)"),
                            (labels, "labels.nii.gz", "1 target 2 facial nerve 3 chorda 4 sinus 5 EAC 6 fiducials")):
        img.SetMetaData("ITK_FileNotes", note)
        tmp = HERE / f".{name}.tmp.nii.gz"
        sitk.WriteImage(img, os.fspath(tmp), useCompression=True)
        os.replace(tmp, HERE / name)
    arr = sitk.GetArrayFromImage(labels)
    print(f"grid {size} voxels, {SPACING} mm, origin {np.round(origin, 2).tolist()} mm, direction rows "
          f"{np.round(Q, 4).tolist()}")
    for v in range(1, 7):
        print(f"label {v}: {(arr == v).sum()} voxels")
    g = A @ np.array([0.866, 0.5, 0.0])              # the sample's gravity, for this patient
    print(f"gravity for the case file: {np.round(g / np.linalg.norm(g), 4).tolist()}")
    for name in ("ct.nii.gz", "labels.nii.gz"):
        print(f"{name}: {(HERE / name).stat().st_size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
