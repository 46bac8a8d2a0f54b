"""Output files of `plan`, all on the CT's exact grid, written atomically (margins.outputs.folder)."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from margins.engine.plan import PlanResult
from margins.io.images import write_image

from .derived_ct import FOLDER as DERIVED_FOLDER
from .derived_ct import DerivedSeries, derived_series
from .dicomseg_writer import dicom_seg_bytes
from .folder import atomic_folder
from .htmlreport import write_html_report
from .meshes import write_meshes
from .report import build_report, markdown, report_json
from .schema import PlanReport
from .viewers import write_viewer_files


@dataclass(eq=False)
class WrittenPlan(PlanResult):
    """A plan whose outputs are written: the `PlanResult` itself (every field and property) with its
    report and the folder that holds the files.

    Parameters
    ----------
    case, settings, structures, runtime_s
        As for `PlanResult`.
    report : PlanReport
        report.json's content, typed (margins.outputs.schema).
    output : Path
        The output folder.
    """

    report: PlanReport
    output: Path

    @classmethod
    def of(cls, plan: PlanResult, report: PlanReport, output: Path) -> WrittenPlan:
        written = cls(**{f.name: getattr(plan, f.name) for f in fields(plan)}, report=report, output=output)
        written.__dict__.update({k: v for k, v in vars(plan).items() if k not in written.__dict__})  # computed maps
        return written


def write_outputs(plan: PlanResult, out: Path, dicom_seg: bool = False) -> WrittenPlan:
    """Write every output file of the plan into `out`, atomically (all or nothing).

    Parameters
    ----------
    plan : PlanResult
        What `run_plan` returned.
    out : Path
        The output folder (replaced as a whole once every file is complete).
    dicom_seg : bool
        With a CT that is not a DICOM series: also write it as a derived DICOM CT series
        (`ct_dicom/`, margins.outputs.derived_ct) and margins.seg.dcm on it. A DICOM series CT
        always has its margins.seg.dcm (when the SEG can reference the series).

    Returns
    -------
    WrittenPlan
        The plan with its report (report.json's content, validated against its schema) and `out`.
    """
    case = plan.case
    grid = case.grid
    report = build_report(plan)
    derived = None
    try:                                          # before the reports: a failure is one of their notes
        derived = _derived_ct(plan, report) if dicom_seg and case.dicom_series is None else None
        seg = dicom_seg_bytes(plan, report, derived)
    except Exception as exc:                      # highdicom's checks of a series prepare could not foresee
        seg = derived = None
        report.notes.append(f"margins.seg.dcm is not written: {type(exc).__name__}: {str(exc)[:300]}")
    if derived is not None:
        report.notes.append(f"{DERIVED_FOLDER}/ is a DICOM CT series derived from {Path(case.inputs['image']).name} "
                            "for margins.seg.dcm to reference: not an acquired series, its patient and study "
                            "attributes placeholders")
    with atomic_folder(out) as tmp:
        for p in plan.structures:
            n = p.structure.name
            write_image(tmp / f"margin_{n}.nii.gz", p.margin.astype(np.uint8), grid, f"margin of {n}")
            write_image(tmp / f"thickness_{n}.nii.gz", p.thickness_map, grid,
                        f"mm: thickness at the nearest voxel bounding margin {n}")
            if p.level_map is not None:
                write_image(tmp / f"margin_{n}_levels.nii.gz", p.level_map, grid,
                            f"nested levels of {n}: 1 = inner (least strict)")
        write_image(tmp / "margins.nii.gz", plan.margins_label, grid, "margins: label of structure")
        if plan.target_trimmed is not None:
            write_image(tmp / "target_trimmed.nii.gz", plan.target_trimmed.astype(np.uint8), grid,
                        "target minus structures and margins")
            write_image(tmp / "removed_from_target.nii.gz", plan.removed.astype(np.uint8), grid,
                        "target voxels removed by the plan")
        (tmp / "report.json").write_text(report_json(report))
        (tmp / "report.md").write_text(markdown(report))
        write_html_report(plan, report, tmp / "report.html")
        write_viewer_files(plan, tmp)
        write_meshes(plan, tmp)                        # margin_<name>.stl, target_trimmed.stl
        if seg is not None:                             # the CT is a DICOM series, or --dicom-seg derived one
            (tmp / "margins.seg.dcm").write_bytes(seg)
        if derived is not None:
            derived.write(tmp / DERIVED_FOLDER, case.image)
    return WrittenPlan.of(plan, report, Path(out))


def _derived_ct(plan: PlanResult, report: PlanReport) -> DerivedSeries | None:
    """The derived DICOM series of a CT that is an image file (`--dicom-seg`)."""
    image = Path(plan.case.inputs["image"])
    if image.is_dir():                             # a DICOM series the SEG could not reference: noted already
        return None
    return derived_series(plan.case.image, plan.case.grid, image.name, report.inputs["image"].sha256)
