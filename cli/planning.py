"""`margin plan`, `margin check`, `margin errors` and `margin verify`: parse, call the plan
service, print."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import typer
from rich.markup import escape

from . import views
from .console import err, guarded, out
from .options import AS_JSON, CASE, FORCE, SEED, TRIALS

if TYPE_CHECKING:
    from margins.outputs.schema import TrajectoryReport, VerifyReport


def plan(case: Path = CASE,
         output: Path | None = typer.Option(None, "--output", "-o", help="Output folder."),
         trials: int | None = TRIALS,
         seed: int | None = SEED,
         force: bool = FORCE,
         quiet: bool = typer.Option(False, "--quiet", "-q", metavar="", help="No progress or summary."),
         method: str | None = typer.Option(None, "--method", help="monte_carlo (default) or analytic "
                                                                     "(simulation.method)."),
         jobs: int = typer.Option(1, "--jobs", "-j", min=1, help="Structures grown side by side in worker "
                                                                 "processes (1: in this process)."),
         scheduler: str | None = typer.Option(None, "--scheduler", help="Grow the structures on Dask: "
                                                 "a scheduler address (tcp://host:8786) or local:N."),
         dicom_seg: bool = typer.Option(False, "--dicom-seg", metavar="", help="With a NIfTI/NRRD CT: also write it "
                                        "as a derived DICOM CT series (ct_dicom/) and margins.seg.dcm on it (a "
                                        "DICOM series CT always gets margins.seg.dcm).")):
    """Plan the margins of a case, write outputs and print a summary.

    Structures grow independently: --jobs or --scheduler spread them over processes or a Dask
    cluster with the very same result."""
    from margins.engine.distribute import parse_scheduler
    from margins.engine.memory import kernels_compiled
    from margins.service import plan_case, prepare
    with guarded():
        parse_scheduler(scheduler)                      # a bad local:N is refused before any work
        c = prepare(case, output, {"trials": trials, "seed": seed, "method": method}, force,
                    1 if scheduler else jobs)
        printed = list(c.notes)
        for note in printed:
            if not quiet:
                err.print(f"note: {escape(note)}")
        compiling = not kernels_compiled(c.settings.method)
        if compiling and not quiet and not out.is_terminal:      # no live progress line to say it
            err.print("note: compiling the engine's kernels (numba, first run only: minutes before the first "
                      "structure moves)")
        with views.progress(out, quiet, len(c.structures), jobs == 1 and not scheduler, jobs,
                            c.settings.compare_uniform, compiling) as tick:
            report = plan_case(c, progress=tick, workers=jobs, scheduler=scheduler, dicom_seg=dicom_seg).report
        if not quiet:
            for note in report.notes:               # what planning found (a structure at an image face)
                if note not in printed:
                    err.print(f"note: {escape(note)}")
            views.summary(out, report, c.output)
    raise typer.Exit(0 if report.success else 3)


def check(case: Path = CASE):
    """Validate a case and its inputs; print geometry, structures, budget and estimated work. Exit 1
    also when the plan would be refused for its memory."""
    from margins.service import check_case
    with guarded():
        checked = check_case(case)
    views.check_summary(out, *checked)
    if checked[2].get("refusal"):
        raise typer.Exit(1)


def errors(case: Path = CASE,
           trials: int = typer.Option(4000, "--trials", min=100, help="Pilot trials."),
           as_json: bool = typer.Option(False, "--json", metavar="", help="Print JSON.")):
    """Print, per structure, each error source's and the total error: RMS, mean, principal axes."""
    from margins.service import error_table
    with guarded():
        table = error_table(case, trials)
    if as_json:
        out.print_json(json.dumps(table))
    else:
        views.error_table(out, table)


def verify(case: Path = CASE,
           plan_file: Path | None = typer.Option(None, "--plan", help="The plan: a 0/1 mask on the CT's grid of "
                                                                        "the voxels that will be drilled."),
           plan_label: int | None = typer.Option(None, "--plan-label", min=1,
                                                    help="The plan as a label of the case's label map."),
           uniform_mm: float | None = typer.Option(None, "--uniform-margin", metavar="MM",
                                                         help="The plan: the case's target (without one: every "
                                                              "voxel within the structures' error reach) trimmed by "
                                                              "a uniform margin of MM mm around every structure."),
           output: Path | None = typer.Option(None, "--output", "-o",
                                                 help="Output folder (default: <case output>-verify)."),
           seed: int | None = SEED,
           force: bool = FORCE,
           as_json: bool = AS_JSON):
    """Certify a plan made elsewhere: per structure, the probability that drilling every plan voxel
    preserves it (estimate, trials, one-sided lower bound, pass/fail), the plan's closest approach
    and a risk map per structure. Exit 0 when every structure passes, 3 when one does not."""
    from margins.certify.verify import verify_plan
    with guarded():
        report = verify_plan(case, plan_file, plan_label, output, {"seed": seed}, force, uniform_mm,
                             None if as_json else lambda name, i, n: err.print(f"verifying {name} ({i}/{n})"))
    finish(report, as_json, views.verify_table)


def finish(report: VerifyReport | TrajectoryReport, as_json: bool, show) -> None:
    """Print a check's report (its file's JSON, or its notes and `show(console, report)`) and exit 0
    when every structure passed, 3 otherwise."""
    if as_json:
        from margins.outputs.schema import dumped
        out.print_json(dumped(report))
    else:
        for note in report.notes:
            err.print(f"note: {escape(note)}")
        show(out, report)
    raise typer.Exit(0 if report.all_passed else 3)
