"""Output files of `plan`, all on the CT's exact grid, written atomically.

Everything goes into a temporary folder beside the output folder, which is renamed into place
only when every file is complete; an existing output is replaced only then (with --force), so a
failed or interrupted run never leaves half a result nor destroys a good one.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import uuid
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .errors import InputError
from .imageio import write_image
from .plan import PlanResult
from .report import build_report, markdown


def check_output_folder(out: Path, inputs: dict, force: bool, source: str) -> None:
    """Refuse an output folder that is an input's folder, or non-empty without --force."""
    out = Path(out).resolve()
    for role, p in inputs.items():
        p = Path(p).resolve()
        if out == p or out in p.parents:  # replacing the output folder would remove this input
            raise InputError(source, f"output folder {out} holds input '{role}' ({p}); choose another",
                             "output")
    if out.exists() and not out.is_dir():
        raise InputError(source, f"output {out} exists and is not a folder", "output")
    if out.exists() and any(out.iterdir()) and not force:
        raise InputError(source, f"output folder {out} is not empty (use --force to replace it)", "output")


def temp_folder(out: Path) -> Path:
    return out.parent / f".{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"


@contextmanager
def atomic_folder(out: Path):
    """Yield a temporary folder; on success it replaces `out`, on any exception it is removed."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_folder(out)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    # The swap: signals are held back between moving the old output aside and moving the new one
    # in, so an interruption can never leave neither in place.
    old = None
    mask = getattr(signal, "pthread_sigmask", None)          # POSIX; elsewhere the rollback remains
    blocked = mask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM}) if mask else None
    try:
        if out.exists():
            old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(out, old)
        os.rename(tmp, out)
    except BaseException:
        if old is not None and old.exists() and not out.exists():
            os.rename(old, out)          # roll back: the good output stays in place
            old = None
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if mask:
            mask(signal.SIG_SETMASK, blocked)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def write_outputs(plan: PlanResult, out: Path) -> dict:
    """Write every output file of the plan into `out` (atomically); returns the report."""
    case = plan.case
    grid = case.grid
    report = build_report(plan)
    with atomic_folder(out) as tmp:
        for p in plan.structures:
            n = p.structure.name
            write_image(tmp / f"margin_{n}.nii.gz", p.margin.astype(np.uint8), grid, f"margin of {n}")
            write_image(tmp / f"thickness_{n}.nii.gz", p.thickness_map, grid, f"margin thickness mm {n}")
            if p.level_map is not None:
                write_image(tmp / f"margin_{n}_levels.nii.gz", p.level_map, grid,
                            f"nested levels of {n}: 1 = inner (least strict)")
        write_image(tmp / "margins.nii.gz", plan.margins_label, grid, "margins: label of structure")
        if plan.target_trimmed is not None:
            write_image(tmp / "target_trimmed.nii.gz", plan.target_trimmed.astype(np.uint8), grid,
                        "target minus structures and margins")
            write_image(tmp / "removed_from_target.nii.gz", plan.removed.astype(np.uint8), grid,
                        "target voxels removed by the plan")
        (tmp / "report.json").write_text(json.dumps(report, indent=2) + "\n")
        (tmp / "report.md").write_text(markdown(report))
        from .htmlreport import write_html_report   # issue 8: report.html and viewer files
        from .viewers import write_viewer_files
        write_html_report(plan, report, tmp / "report.html")
        write_viewer_files(plan, tmp)
    return report
