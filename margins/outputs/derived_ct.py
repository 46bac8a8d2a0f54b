"""`ct_dicom/`: a NIfTI / NRRD CT written as a derived DICOM CT series, so that margins.seg.dcm
has instances to reference when the case's CT is not a DICOM series (`margin plan --dicom-seg`).

One CT Image Storage instance per slice k of the CT's grid, ImageType DERIVED\\SECONDARY\\AXIAL:
the series and derivation descriptions say it was derived from the named image file and is not an
acquired series; the patient and study attributes are placeholders and say so. Geometry is
exactly the grid's, in LPS: ImageOrientationPatient = the direction matrix's first two columns
(i: along a row, j: down a column), ImagePositionPatient = the centre of voxel (0, 0, k),
PixelSpacing = (spacing j, spacing i). Voxels are int16 with a rescale slope and intercept chosen
to hold the HU: integral HU within 65 536 values exactly (slope 1), any other range to within
half a step. UIDs derive from the image file's SHA-256: every plan of the same CT writes the same
series, in the same frame of reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from margins import __version__
from margins.core.geometry import Grid

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
FOLDER = "ct_dicom"


def _ds(value: float) -> str:
    """A DICOM decimal string (at most 16 characters) for `value`."""
    from pydicom.valuerep import format_number_as_ds
    return format_number_as_ds(float(value))


def _lo(text: str) -> str:
    """`text` cut to DICOM's 64-character LO values."""
    return text if len(text) <= 64 else text[:61] + "..."


def rescale_of(image: np.ndarray) -> tuple[float, float]:
    """(slope, intercept) whose int16 values hold `image`'s HU: slope 1 when every value is an
    integer within 65 536 consecutive values (exact), else a slope spanning the range in 65 534
    steps (each value to within half a step). Both as their decimal strings read back."""
    lo, hi = float(image.min()), float(image.max())
    if np.all(np.mod(image, 1) == 0) and hi - lo <= 65535:
        intercept = 0.0 if lo >= -32768 and hi <= 32767 else lo + 32768
        return 1.0, intercept
    slope = float(_ds((hi - lo) / 65534 or 1.0))
    return slope, float(_ds((lo + hi) / 2))


def stored_slice(image: np.ndarray, k: int, slope: float, intercept: float) -> np.ndarray:
    """Slice k as the int16 pixel array of its instance (rows = j, columns = i)."""
    values = np.rint((np.asarray(image[:, :, k], dtype=np.float64).T - intercept) / slope)
    return np.clip(values, -32768, 32767).astype("<i2")


@dataclass
class DerivedSeries:
    """The instances' headers (one per slice, without pixel data) and the rescale of their voxels."""

    headers: list        # pydicom Datasets, slice k at position k
    slope: float
    intercept: float

    def instances(self) -> list[tuple[int, object]]:
        """(slice index, dataset) pairs, as margins.io.dicomseg_reader.series_instances gives them."""
        return list(enumerate(self.headers))

    def write(self, folder: Path, image: np.ndarray) -> None:
        """Write every instance, with its pixels, into `folder` (ct_0001.dcm, ...)."""
        import pydicom
        folder.mkdir(parents=True, exist_ok=True)
        for k, ds in enumerate(self.headers):
            ds.PixelData = stored_slice(image, k, self.slope, self.intercept).tobytes()
            pydicom.dcmwrite(folder / f"ct_{k + 1:04d}.dcm", ds, enforce_file_format=True)
            del ds.PixelData                         # one slice in memory at a time


def _placeholders(ds, name: str, digest: str) -> None:
    """Patient and study attributes: placeholders, said so (an image file carries no identity)."""
    ds.PatientName = "PLACEHOLDER^NO PATIENT IDENTITY"
    ds.PatientID = f"MARGIN-{digest[:12]}"
    ds.PatientBirthDate = ""
    ds.PatientSex = ""
    ds.PatientIdentityRemoved = "YES"
    ds.DeidentificationMethod = "no identity: the CT was an image file; placeholders"
    ds.PatientComments = (f"Placeholder patient: the CT was the image file {name}, which carries no patient "
                          "identity; every patient and study attribute of this series is a placeholder.")
    ds.StudyDescription = _lo(f"placeholder study: margin plan of {name}")
    ds.StudyID = "MARGIN"
    ds.StudyDate = ds.StudyTime = ""
    ds.AccessionNumber = ""
    ds.ReferringPhysicianName = ""


def derived_series(image: np.ndarray, grid: Grid, name: str, digest: str) -> DerivedSeries:
    """The derived CT series of `image` on `grid`, from the image file `name` of SHA-256 `digest`."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid
    slope, intercept = rescale_of(image)
    m = grid.direction_matrix
    row, col = m[:, 0], m[:, 1]
    uid = lambda *what: generate_uid(entropy_srcs=[f"image:{digest}", "margin derived CT", *what])  # noqa: E731
    headers = []
    for k in range(grid.size[2]):
        ds = Dataset()
        ds.file_meta = FileMetaDataset()
        ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID = CT_IMAGE_STORAGE
        ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = uid("instance", str(k))
        _placeholders(ds, name, digest)
        ds.StudyInstanceUID = uid("study")
        ds.SeriesInstanceUID = uid("series")
        ds.FrameOfReferenceUID = uid("frame of reference")
        ds.PositionReferenceIndicator = ""
        ds.Modality = "CT"
        ds.SeriesNumber = 9000
        ds.InstanceNumber = k + 1
        ds.SeriesDescription = _lo(f"DERIVED from {name}, not acquired")
        ds.ImageType = ["DERIVED", "SECONDARY", "AXIAL"]
        ds.DerivationDescription = (
            f"Derived by margin {__version__} from the image file {name} (SHA-256 {digest}): its voxels on its "
            "exact grid, stored as int16 with a rescale slope and intercept. Not an acquired series: no scanner "
            "wrote these instances, and the patient and study attributes are placeholders.")
        ds.Manufacturer = "margin"
        ds.SoftwareVersions = __version__
        ds.KVP = ""
        ds.AcquisitionNumber = ""
        ds.ImagePositionPatient = [_ds(v) for v in grid.index_to_physical(np.array([[0.0, 0.0, k]]))[0]]
        ds.ImageOrientationPatient = [_ds(v) for v in (*row, *col)]
        ds.PixelSpacing = [_ds(grid.spacing[1]), _ds(grid.spacing[0])]
        ds.SliceThickness = ds.SpacingBetweenSlices = _ds(grid.spacing[2])
        ds.Rows, ds.Columns = grid.size[1], grid.size[0]
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        ds.RescaleSlope, ds.RescaleIntercept, ds.RescaleType = _ds(slope), _ds(intercept), "HU"
        headers.append(ds)
    return DerivedSeries(headers, slope, intercept)
