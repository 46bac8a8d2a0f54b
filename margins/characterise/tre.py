"""`margin tre`: target registration error predicted by Fitzpatrick, West and Maurer (1998) at
target points, beside a Monte Carlo of the rigid registration, and at every voxel of a case's CT
grid (`--map`)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from margins.case.schema import load_yaml
from margins.core import pointreg
from margins.core.exceptions import InputError
from margins.core.points import read_points
from margins.io.images import grid_of, read_sitk, write_image


def tre_report(fid_path: Path, fle_rms: float, targets_path: Path, simulate: int = 0,
               seed: int = 0) -> dict:
    """The JSON document of `margin tre`: predicted (and, with `simulate`, simulated) RMS TRE."""
    _, fid = read_points(fid_path)
    fid = pointreg.check_fiducials(fid, str(fid_path))
    names, tg = read_points(targets_path)
    pred = pointreg.predict_tre_rms(fid, fle_rms, tg)
    sim = (pointreg.simulate_tre_rms(fid, fle_rms, tg, simulate, np.random.default_rng(seed))
           if simulate else [None] * len(tg))
    return {
        "fiducials": len(fid),
        "fle_rms_mm": fle_rms,
        "fre_rms_expected_mm": pointreg.expected_fre_rms(len(fid), fle_rms),
        "targets": [{"name": n, "point_mm": p.tolist(), "tre_rms_mm": float(e),
                     "tre_rms_simulated_mm": None if s is None else float(s)}
                    for n, p, e, s in zip(names, tg, pred, sim, strict=True)],
    }


def tre_field(grid, fiducials: np.ndarray, fle_rms: float, chunk: int = 1 << 20) -> np.ndarray:
    """Predicted RMS TRE (mm, float32) at every voxel centre of `grid`."""
    out = np.empty(grid.n_voxels, dtype=np.float32)
    flat = np.arange(grid.n_voxels)
    for a in range(0, grid.n_voxels, chunk):
        idx = np.stack(np.unravel_index(flat[a:a + chunk], grid.size), axis=1)
        out[a:a + chunk] = pointreg.predict_tre_rms(fiducials, fle_rms, grid.index_to_physical(idx))
    return out.reshape(grid.size)


def check_map_output(output: Path) -> None:
    """Refuse, before any work, a map file that cannot be written: a folder, a folder that is not
    there or is a file, or one a probe file cannot be made in (permissions, a read-only file
    system). InputError naming the file and `map_output`."""
    import tempfile
    output = Path(output)
    folder = anc = Path(os.path.abspath(output)).parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    what = ("it is a folder: give the map's file (.nii.gz)" if output.is_dir() else
            f"{anc} is a file, not a folder" if not anc.is_dir() else
            f"the folder {folder} does not exist" if anc != folder else None)
    if what is None:
        try:
            fd, probe = tempfile.mkstemp(prefix=".margin-probe-", dir=folder)
        except OSError as exc:
            what = f"{folder} is not writable ({exc.strerror or exc})"
        else:
            os.close(fd)
            os.unlink(probe)
    if what is not None:
        raise InputError(str(output), f"cannot write the map: {what}", param="map_output")


def write_tre_map(case_path: Path, fiducials_path: Path, fle_rms: float, output: Path) -> Path:
    """Write the map on the CT grid of `case_path` (only its `image` is read), atomically; the
    output is probed first (`check_map_output`)."""
    check_map_output(output)
    case_path = Path(case_path)
    data = load_yaml(case_path, "case file")
    if not isinstance(data, dict) or "image" not in data:
        raise InputError(str(case_path), "required key is missing", "image")
    image = Path(data["image"])
    image = image if image.is_absolute() else case_path.parent / image
    grid = grid_of(read_sitk(image, "CT image", f"{case_path}: image"))
    _, fid = read_points(fiducials_path)
    fid = pointreg.check_fiducials(fid, str(fiducials_path))
    output = Path(output)
    tmp = output.with_name(f".{output.name}.tmp-{os.getpid()}.nii.gz")
    try:
        write_image(tmp, tre_field(grid, fid, fle_rms), grid, "predicted RMS TRE mm")
        os.replace(tmp, output)
    finally:
        tmp.unlink(missing_ok=True)
    return output
