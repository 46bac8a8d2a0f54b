"""Reading and writing images with SimpleITK; the physical frame is SimpleITK's (LPS, mm).

Supported inputs: .nii, .nii.gz, .nrrd, .nhdr, .mha, .mhd, and a folder holding one DICOM series.
Arrays are returned in the `Grid` convention (array[i, j, k], first index = image x).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from margins.core.exceptions import InputError
from margins.core.geometry import Grid

IMAGE_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd")


def grid_of(image: sitk.Image) -> Grid:
    if image.GetDimension() != 3:
        raise ValueError(f"a 3-D image is needed, this one has {image.GetDimension()} dimensions")
    return Grid.of(image.GetSize(), image.GetSpacing(), image.GetOrigin(), image.GetDirection())


def read_sitk(path: Path, what: str, source: str) -> sitk.Image:
    """Read an image file or DICOM series folder; any failure becomes an InputError naming `source`."""
    path = Path(path)
    if not path.exists():
        raise InputError(source, f"{what} not found: {path}")
    try:
        if path.is_dir():
            files = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(path))
            if not files:
                raise InputError(source, f"{what}: no DICOM series in folder {path}")
            reader = sitk.ImageSeriesReader()
            reader.SetFileNames(files)
            image = reader.Execute()
        else:
            if not str(path).lower().endswith(IMAGE_SUFFIXES):
                raise InputError(source, f"{what}: unsupported file type {path.name} "
                                         f"(use {', '.join(IMAGE_SUFFIXES)} or a DICOM folder)")
            image = sitk.ReadImage(str(path))
            if str(path).lower().endswith((".nii", ".nii.gz")):
                check_nifti(path, what, source)
    except InputError:
        raise
    except RuntimeError as exc:  # SimpleITK reports unreadable / truncated files as RuntimeError
        raise InputError(source, f"{what}: cannot read {path}: {itk_reason(exc)}") from None
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(source, f"{what}: {path} has {image.GetNumberOfComponentsPerPixel()} components per "
                                 "voxel; a scalar image is needed")
    if image.GetDimension() != 3:
        raise InputError(source, f"{what}: {path} is {image.GetDimension()}-D; a 3-D image is needed")
    return image


def itk_reason(exc: Exception) -> str:
    """The line of a SimpleITK exception that says why (not the C++ source location)."""
    lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
    for ln in reversed(lines):
        if "ERROR:" in ln:
            return ln.split("ERROR:", 1)[1].strip()[:200]
    return (lines[-1] if lines else "unknown error")[:200]


def check_nifti(path: Path, what: str, source: str) -> None:
    """SimpleITK reads a truncated NIfTI without complaint (missing voxels become 0) and turns NaN
    into 0: check the data length, and the finiteness of float data, with nibabel."""
    import gzip

    import nibabel as nib
    try:
        img = nib.load(str(path))
        hdr = img.header
        need = int(hdr.get_data_offset()) + int(np.prod(img.shape)) * hdr.get_data_dtype().itemsize
        if str(path).lower().endswith(".gz"):
            have = 0
            with gzip.open(path, "rb") as fh:
                while True:
                    block = fh.read(1 << 22)
                    if not block:
                        break
                    have += len(block)
        else:
            have = Path(path).stat().st_size
    except (OSError, EOFError, ValueError, nib.filebasedimages.ImageFileError) as exc:
        raise InputError(source, f"{what}: cannot read {path}: {exc}") from None
    if have < need:
        raise InputError(source, f"{what}: cannot read {path}: the file is truncated "
                                 f"({have} of {need} bytes of header and voxels)")
    if np.issubdtype(hdr.get_data_dtype(), np.floating):
        data = np.asanyarray(img.dataobj)
        bad = ~np.isfinite(data)
        if bad.any():
            first = tuple(int(v) for v in np.argwhere(bad)[0][:3])
            raise InputError(source, f"{what} {path} has {int(bad.sum())} NaN or infinite voxels "
                                     f"(first at index {first})")


def to_array(image: sitk.Image) -> np.ndarray:
    """Voxel array in the Grid convention (array[i, j, k])."""
    return np.ascontiguousarray(np.transpose(sitk.GetArrayFromImage(image), (2, 1, 0)))


def read_image(path: Path, what: str, source: str) -> tuple[np.ndarray, Grid]:
    image = read_sitk(path, what, source)
    try:
        array = to_array(image)
    except RuntimeError as exc:
        raise InputError(source, f"{what}: cannot read voxels of {path}: {str(exc)[:200]}") from None
    return array, grid_of(image)


def to_sitk(array: np.ndarray, grid: Grid) -> sitk.Image:
    if tuple(array.shape) != tuple(grid.size):
        raise ValueError(f"array shape {array.shape} is not the grid size {grid.size}")
    image = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(array, (2, 1, 0))))
    image.SetSpacing(grid.spacing)
    image.SetOrigin(grid.origin)
    image.SetDirection(grid.direction)
    return image


def write_image(path: Path, array: np.ndarray, grid: Grid, description: str | None = None) -> None:
    """Write `array` on `grid`; compressed. The caller writes into a temporary folder (atomic outputs)."""
    image = to_sitk(array, grid)
    if description and str(path).endswith((".nii", ".nii.gz")):
        image.SetMetaData("descrip", description[:79])
    sitk.WriteImage(image, os.fspath(path), useCompression=True)
