"""Output files of `plan`, all on the CT's exact grid, written atomically (margins.outputs.folder)."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from margins.engine.plan import PlanResult
from margins.io.images import write_image

from .dicomseg_writer import dicom_seg_bytes
from .folder import atomic_folder
from .htmlreport import write_html_report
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


def write_outputs(plan: PlanResult, out: Path) -> WrittenPlan:
    """Write every output file of the plan into `out`, atomically (all or nothing).

    Parameters
    ----------
    plan : PlanResult
        What `run_plan` returned.
    out : Path
        The output folder (replaced as a whole once every file is complete).

    Returns
    -------
    WrittenPlan
        The plan with its report (report.json's content, validated against its schema) and `out`.
    """
    case = plan.case
    grid = case.grid
    report = build_report(plan)
    try:                                          # before the reports: a failure is one of their notes
        seg = dicom_seg_bytes(plan, report)
    except Exception as exc:                      # highdicom's checks of a series prepare could not foresee
        seg = None
        report.notes.append(f"margins.seg.dcm is not written: {type(exc).__name__}: {str(exc)[:300]}")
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
        if seg is not None:                             # the CT is a DICOM series
            (tmp / "margins.seg.dcm").write_bytes(seg)
    return WrittenPlan.of(plan, report, Path(out))
