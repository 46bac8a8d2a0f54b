"""Build the pedicle case on the real CT in ../shared/data (TotalSegmentator's example, 3 mm voxels).

Run ``python sample_cases/spine_ct/make_case.py``. It reads the CT and its label map from
``../../../shared/data/totalsegmentator_example/`` (not copied into the repository) and writes next
to itself, deterministically:

* ``pedicle_target.nii.gz`` - the drill's target on the CT's grid: the voxels within 4.5 mm of a
  left transpedicular path (the cord and the aorta excepted), from a posterior entry 6 mm medial of
  the pedicle's centre through the pedicle into the vertebral body, stopping 3 mm short of its
  anterior cortex: a path that breaches the medial pedicle wall next to the canal, as a hand-made
  plan might - the margins show what of it can be drilled safely;
* ``fiducials.mrk.json`` - four bone-screw fiducials on the labelled vertebrae, as a 3D Slicer
  point list: the spinous-process tip of T12 and L2 (their most posterior voxels) and the left and
  right transverse-process tips of L1 (its most lateral voxels), a spread-out, non-coplanar set.

The structures (spinal cord, label 79; aorta, label 52) are the label map's own. What the case
shows: the bone-attached preset of a mastoidectomy robot placed on a vertebra with no coordinate
written by hand; its calibration does not cover this geometry, and the plan says so.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import SimpleITK as sitk

HERE = Path(__file__).resolve().parent
DATA = HERE.parents[2] / "shared" / "data" / "totalsegmentator_example"
CORD, L1, T12, L2 = 79, 31, 32, 30
NAMES = {T12: "T12", L1: "L1", L2: "L2"}
PATH_RADIUS_MM, ANTERIOR_STOP_MM, MEDIAL_MM = 4.5, 3.0, 6.0


def physical(img: sitk.Image, idx: np.ndarray) -> np.ndarray:
    """Voxel indices (i, j, k) -> LPS mm."""
    d = np.asarray(img.GetDirection()).reshape(3, 3)
    return np.asarray(img.GetOrigin()) + (idx * np.asarray(img.GetSpacing())) @ d.T


def main() -> None:
    if not DATA.is_dir():
        sys.exit(f"error: {DATA}: the shared data folder is missing")
    lab_img = sitk.ReadImage(str(DATA / "labels.nii.gz"))
    lab = np.transpose(sitk.GetArrayFromImage(lab_img), (2, 1, 0))
    idx = np.indices(lab.shape).reshape(3, -1).T
    pts = physical(lab_img, idx).reshape(lab.shape + (3,))
    cord = pts[lab == CORD].mean(axis=0)
    l1 = pts[lab == L1]
    # the left pedicle: L1 bone left of the cord by 8-20 mm, at the cord's depth (+-10 mm), mid-L1
    zc = l1[:, 2].mean()
    ped = l1[(l1[:, 0] - cord[0] > 8) & (l1[:, 0] - cord[0] < 20) & (np.abs(l1[:, 1] - cord[1]) < 10)
             & (np.abs(l1[:, 2] - zc) < 8)]
    body = l1[l1[:, 1] < cord[1] - 12]                         # anterior of the canal (LPS: -y)
    # entry 10 mm posterior of the pedicle centre and MEDIAL_MM towards the canal (a path that hugs
    # the medial pedicle wall), tip 3 mm inside the anterior cortex, converging medially
    entry = ped.mean(axis=0) + np.array([-MEDIAL_MM, 10.0, 0.0])
    front = body[:, 1].min() + ANTERIOR_STOP_MM
    tip = np.array([cord[0] + 2.0, front, zc])
    seg = tip - entry
    t = np.clip(((pts - entry) @ seg) / (seg @ seg), 0.0, 1.0)
    dist = np.linalg.norm(pts - (entry + t[..., None] * seg), axis=-1)
    target = ((dist <= PATH_RADIUS_MM) & ~np.isin(lab, (CORD, 52))).astype(np.uint8)
    out = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(target, (2, 1, 0))))
    out.CopyInformation(lab_img)
    out.SetMetaData("ITK_FileNotes", "left L1 transpedicular drill path (margin sample case)")
    tmp = HERE / ".pedicle_target.tmp.nii.gz"
    sitk.WriteImage(out, os.fspath(tmp), useCompression=True)
    os.replace(tmp, HERE / "pedicle_target.nii.gz")
    # fiducials
    fid = []
    for label, how in ((T12, "posterior"), (L2, "posterior"), (L1, "left"), (L1, "right")):
        p = pts[lab == label]
        k = {"posterior": np.argmax(p[:, 1]), "left": np.argmax(p[:, 0]), "right": np.argmin(p[:, 0])}[how]
        fid.append((f"{NAMES[label]}-{how}", p[k]))
    from margins.core.points import write_points
    write_points(HERE / "fiducials.mrk.json", np.array([p for _, p in fid]), [n for n, _ in fid])
    print(f"target: {int(target.sum())} voxels ({target.sum() * 27:.0f} mm^3), entry {np.round(entry, 1).tolist()}, "
          f"tip {np.round(tip, 1).tolist()} mm")
    for n, p in fid:
        print(f"fiducial {n}: {np.round(p, 1).tolist()} mm")


if __name__ == "__main__":
    main()
