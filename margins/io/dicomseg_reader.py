"""DICOM: the CT series' instances and DICOM Segmentation (SEG) label input, with pydicom and
highdicom (navigation systems and PACS exchange segmentations as DICOM SEG).

* `series_instances(folder, grid)`: the CT series' datasets (pydicom, pixel data not decoded),
  each with its slice index k on the CT's grid, found from its ImagePositionPatient - the source
  images a SEG references, frame by frame.
* `read_seg(path, ...)`: a SEG as the case's `labels`: every segment on the SEG's own grid
  (highdicom's volume of it), by number and by label; the case checks that grid against the CT's
  and reorders it exactly like any label map (`SegLabels`). Overlapping segments are allowed:
  each structure takes its own segment's mask.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from margins.core.exceptions import InputError
from margins.core.geometry import Grid

SEG_SOP_CLASSES = {"1.2.840.10008.5.1.4.1.1.66.4",      # Segmentation Storage
                   "1.2.840.10008.5.1.4.1.1.66.7"}      # Label Map Segmentation Storage


def is_dicom_seg(path: Path) -> bool:
    """Whether `path` is a DICOM file of the Segmentation storage class."""
    path = Path(path)
    if not path.is_file():
        return False
    with open(path, "rb") as fh:
        head = fh.read(132)
    if head[128:132] != b"DICM":
        return False
    import pydicom
    try:
        ds = pydicom.dcmread(str(path), stop_before_pixels=True, specific_tags=["SOPClassUID"])
    except Exception:
        return False
    return str(ds.get("SOPClassUID", "")) in SEG_SOP_CLASSES


def series_instances(folder: Path, grid: Grid, source: str = "",
                     field: str = "image") -> tuple[list[tuple[int, object]], list[str]]:
    """((slice index k on `grid`, dataset) of every instance of the CT series in `folder`, in k
    order; what had to be filled in). InputError when an instance's position is not one of the
    grid's slices. An anonymised series may lack the identifiers a SEG must copy or reference: an
    empty SOPClassUID / SOPInstanceUID is taken from the file's meta header (where the same UIDs
    are kept), an empty StudyInstanceUID / SeriesInstanceUID derived from the frame of reference
    (one for the whole series, the same every run); each is named in the list returned."""
    import pydicom
    import SimpleITK as sitk
    from pydicom.uid import generate_uid
    reader = sitk.ImageSeriesReader()
    files = reader.GetGDCMSeriesFileNames(str(folder))
    out, filled = [], set()
    for f in files:
        ds = pydicom.dcmread(f, stop_before_pixels=True)
        for key, meta in (("SOPClassUID", "MediaStorageSOPClassUID"), ("SOPInstanceUID", "MediaStorageSOPInstanceUID")):
            if not str(ds.get(key, "")) and str(ds.file_meta.get(meta, "")):
                setattr(ds, key, ds.file_meta[meta].value)
                filled.add(f"{key} (from the file meta header's {meta})")
        for key in ("StudyInstanceUID", "SeriesInstanceUID"):
            if not str(ds.get(key, "")):
                scan = str(ds.get("FrameOfReferenceUID", "")) or str(Path(folder).resolve())   # the scan, wherever kept
                setattr(ds, key, generate_uid(entropy_srcs=[scan, key]))
                filled.add(f"{key} (derived from the frame of reference)")
        idx = grid.physical_to_index(np.asarray(ds.ImagePositionPatient, dtype=float)[None])[0]
        k = int(np.rint(idx[2]))
        if not (np.allclose(idx[:2], 0, atol=1e-3) and abs(idx[2] - k) < 1e-3 and 0 <= k < grid.size[2]):
            raise InputError(source, f"instance {Path(f).name} of the series lies off the CT's slices "
                                     f"(index {np.round(idx, 3).tolist()})", field)
        out.append((k, ds))
    out.sort(key=lambda t: t[0])
    if [k for k, _ in out] != list(range(grid.size[2])):
        raise InputError(source, f"the series in {folder} does not hold one instance per slice of the CT", field)
    return out, sorted(filled)


def series_notes(folder: Path, grid: Grid, source: str) -> tuple[list[str], bool]:
    """(notes, whether margins.seg.dcm can reference the series): checked before planning. A
    series the SEG cannot reference (not one instance per slice, e.g. a tilted gantry; no frame of
    reference; instances without a UID) plans as before, without the SEG, and a note says why."""
    try:
        instances, filled = series_instances(folder, grid, source)
    except InputError as exc:
        return [f"margins.seg.dcm is not written: {exc.message}"], False
    missing = [k for k in ("FrameOfReferenceUID", "SOPInstanceUID", "SOPClassUID")
               if not all(str(ds.get(k, "")) for _, ds in instances)]
    if missing:
        return [f"margins.seg.dcm is not written: the series' instances lack {', '.join(missing)}"], False
    if not filled:
        return [], True
    return [f"the DICOM series lacks identifiers (anonymised?): margins.seg.dcm takes {'; '.join(filled)}"], True


@dataclass
class SegLabels:
    """A SEG's segments on the CT's grid (those the case uses)."""
    masks: dict[int, np.ndarray]        # segment number -> bool mask (Grid convention)
    labels: dict[str, list[int]]        # segment label -> numbers (a label may name several)
    path: Path

    def present(self) -> list[str]:
        return [f"{n} ({lab})" for lab, ns in sorted(self.labels.items(), key=lambda t: t[1][0]) for n in ns]


def frame_of_reference(folder: Path) -> str:
    """The FrameOfReferenceUID of a DICOM series (its first file), '' when it has none."""
    import pydicom
    import SimpleITK as sitk
    files = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder))
    return str(pydicom.dcmread(files[0], stop_before_pixels=True).get("FrameOfReferenceUID", "")) if files else ""


def read_seg(path: Path, source: str, field: str, wanted: set | None = None,
             ct_frame_of_reference: str = "") -> tuple[Grid, dict[int, np.ndarray], dict[str, list[int]]]:
    """(the SEG's own grid, segment number -> bool array on it in the Grid convention, segment
    label -> numbers) of the DICOM SEG at `path`, stacked into a volume by highdicom: only the
    segments `wanted` names (numbers, labels; None: all), one volume read. A fractional SEG is
    taken at >= 0.5. The grid spans only the slices the SEG holds (empty frames are omitted);
    `embed_on_grid` places it on the CT's. A SEG of another frame of reference than the CT
    series' is refused."""
    import highdicom as hd
    try:
        seg = hd.seg.segread(str(path))
    except Exception as exc:
        raise InputError(source, f"cannot read the DICOM SEG {path}: {str(exc)[:300]}", field) from None
    numbers = [int(n) for n in seg.get_segment_numbers()]
    labels: dict[str, list[int]] = {}
    for n in numbers:
        labels.setdefault(str(seg.get_segment_description(n).segment_label), []).append(n)
    for_uid = str(seg.get("FrameOfReferenceUID", ""))
    if ct_frame_of_reference and for_uid and for_uid != ct_frame_of_reference:
        raise InputError(source, f"the DICOM SEG {path} belongs to another frame of reference ({for_uid}) than "
                                 f"the CT series ({ct_frame_of_reference}): another scan or patient", field)
    keep = numbers if wanted is None else sorted(
        {n for n in numbers if n in wanted} | {n for w in wanted if isinstance(w, str) for n in labels.get(w, [])})
    if not keep:
        return Grid((1, 1, 1), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), (1, 0, 0, 0, 1, 0, 0, 0, 1)), {}, labels
    fractional = str(seg.get("SegmentationType", "")) == "FRACTIONAL"
    try:
        vol = seg.get_volume(segment_numbers=keep, dtype=np.float32 if fractional else np.uint8)
    except Exception as exc:          # highdicom's own checks: geometry it cannot stack
        raise InputError(source, f"cannot stack the DICOM SEG {path} into a volume: {str(exc)[:300]}", field) from None
    arr = np.asarray(vol.array)                        # (slices, rows, columns[, segments]): highdicom's order
    if arr.ndim == 3:
        arr = arr[..., None]
    aff = np.asarray(vol.affine, dtype=float)          # LPS, index (slice, row, column) -> mm
    m = aff[:3, :3][:, [2, 1, 0]]                      # to the Grid convention: i = column, j = row, k = slice
    spacing = np.linalg.norm(m, axis=0)
    grid = Grid.of((arr.shape[2], arr.shape[1], arr.shape[0]), spacing, aff[:3, 3], (m / spacing).reshape(-1))
    out = {n: np.transpose(arr[..., c] >= 0.5 if fractional else arr[..., c] != 0, (2, 1, 0))
           for c, n in enumerate(keep)}
    return grid, out, labels
