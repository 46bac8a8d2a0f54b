"""`margins.seg.dcm`: the plan as a DICOM Segmentation on the CT series, written with
highdicom when the case's CT is a DICOM series, or on the derived series `ct_dicom/` of a NIfTI /
NRRD CT with `margin plan --dicom-seg` (margins.outputs.derived_ct).

One segment per structure, per margin (and nested level) and the trimmed target - the very
segments, names and colours of plan.seg.nrrd (`viewers.segments`), the colours as DICOM's CIELab
recommended display values - binary, referencing the CT series' instances frame by frame (the
frame of slice k references the series' instance at slice k; empty frames omitted).

Codes: a structure whose name the segment code table knows (margins.case.segment_codes: the shipped
table, the case's own merged over it) is coded by its concept there (the facial nerve SCT 56052001),
any other category "Anatomical Structure" (SCT 91723000), type "Body structure" (SCT 123037004, the
generic concept: the segment label names it); margins are category "Spatial and
Relational Concept" (SCT 309825002) with a local code of their own (99MARGIN "MARGIN": DICOM has
no concept of a safety margin around a structure); the trimmed target "Tissue" (SCT 85756007) /
"Bone" (SCT 272673000). Every segment is AUTOMATIC, its algorithm "margin" of family "Morphological
Operations" (the margin is grown voxel by voxel around the structure; the structure segments are
the case's labels as margin carried them; labels longer than DICOM's 64 characters are cut). UIDs
derive from the inputs' SHA-256 digests and the settings, so a re-run names the same series and a
changed input a new one; the content date and time are those of the writing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from margins import __version__
from margins.case.segment_codes import Entry, code_lookup, normalised
from margins.io.dicomseg_reader import series_instances

from .derived_ct import DerivedSeries
from .schema import PlanReport
from .viewers import rgb255

MARGIN_CODE = ("MARGIN", "99MARGIN", "Safety margin around a vital structure")


def _codes(segment, table: dict[str, Entry]):
    """(category, type) of a segment: a structure by the code table's entry for its name."""
    from pydicom.sr.codedict import codes
    from pydicom.sr.coding import Code
    if segment.kind == "structure":
        entry = table.get(normalised(segment.name))
        if entry is not None:
            return Code(*entry.category.triple()), Code(*entry.type.triple())
        return codes.SCT.AnatomicalStructure, codes.SCT.BodyStructure
    if segment.kind == "target":
        return codes.SCT.Tissue, codes.SCT.Bone
    return codes.SCT.SpatialAndRelationalConcept, Code(*MARGIN_CODE)


def seg_dataset(segs, grid, series_folder: Path, uid_seed: list[str], table: dict[str, Entry] | None = None):
    """The highdicom Segmentation of `segs` (viewers.Segment) on the series in `series_folder`."""
    return seg_of_instances(segs, grid, series_instances(series_folder, grid)[0], uid_seed, table)


def seg_of_instances(segs, grid, instances, uid_seed: list[str], table: dict[str, Entry] | None = None):
    """The highdicom Segmentation of `segs` on the CT instances given as (slice index k, dataset),
    in k order; structures coded by `table` (normalised name -> entry; default: the shipped one)."""
    import highdicom as hd
    from pydicom.sr.codedict import codes
    from pydicom.uid import generate_uid
    table = code_lookup() if table is None else table
    pixels = np.zeros((len(instances), grid.size[1], grid.size[0], len(segs)), dtype=bool)
    for f, (k, _) in enumerate(instances):
        for c, s in enumerate(segs):
            pixels[f, :, :, c] = s.mask[:, :, k].T          # rows = j, columns = i
    algorithm = hd.AlgorithmIdentificationSequence(name="margin", family=codes.cid7162.MorphologicalOperations,
                                                   version=__version__)
    descriptions = []
    for n, s in enumerate(segs, start=1):
        category, kind = _codes(s, table)
        descriptions.append(hd.seg.SegmentDescription(
            segment_number=n, segment_label=s.name[:64], segmented_property_category=category,   # LO: 64 chars
            segmented_property_type=kind, algorithm_type=hd.seg.SegmentAlgorithmTypeValues.AUTOMATIC,
            algorithm_identification=algorithm, tracking_id=s.id[:64], tracking_uid=generate_uid(entropy_srcs=uid_seed + [s.id]),
            display_color=hd.color.CIELabColor.from_rgb(*rgb255(s.colour))))
    return hd.seg.Segmentation(
        source_images=[ds for _, ds in instances], pixel_array=pixels,
        segmentation_type=hd.seg.SegmentationTypeValues.BINARY, segment_descriptions=descriptions,
        series_instance_uid=generate_uid(entropy_srcs=uid_seed + ["series"]), series_number=9001,
        sop_instance_uid=generate_uid(entropy_srcs=uid_seed + ["instance"]), instance_number=1,
        manufacturer="margin", manufacturer_model_name="margin", software_versions=__version__,
        device_serial_number="0", series_description="margin plan: structures, margins, trimmed target",
        content_label="MARGINPLAN", content_description="statistically safe margins around vital structures",
        content_creator_name="margin^")          # a person-name value: one component (the tool)


def dicom_seg_bytes(plan, report: PlanReport, derived: DerivedSeries | None = None) -> bytes | None:
    """margins.seg.dcm's bytes on the CT's DICOM series when `prepare` found one the SEG can
    reference (case.dicom_series), else on the `derived` series (ct_dicom/) when given, else None.
    UIDs from the inputs' digests and the settings: the same plan names the same series, a changed
    input a new one. Structures are coded by the code table, the case's own merged over the shipped."""
    import io
    import json

    from .viewers import segments
    case = plan.case
    if case.dicom_series is not None:
        instances = series_instances(case.dicom_series, case.grid)[0]
    elif derived is not None:
        instances = derived.instances()
    else:
        return None
    seed = [json.dumps(report.settings.model_dump(mode="json"), sort_keys=True), str(report.seed), report.case] + \
        [f"{role}:{v.sha256}" for role, v in sorted(report.inputs.items())]
    buf = io.BytesIO()
    table = code_lookup(case.inputs.get("segment_codes"))
    seg_of_instances(segments(plan), case.grid, instances, seed, table).save_as(buf)
    return buf.getvalue()
