"""The plan service: one case file in, its outputs written, the result back.

    prepare:   load and validate the case -> check the output folder -> memory guard
               -> the sources' linearisation at the structures (warn > 2 %, refuse > 10 %)
    plan_case: prepare (unless given a prepared case) -> run the engine -> write the outputs

Everything that can refuse a case happens in `prepare`, before any long work; `margin plan`,
the batch and sweep workers (margins.studies.batch) and Python users all go through here.
"""

from __future__ import annotations

from pathlib import Path

from margins.case.model import Case, load_case
from margins.case.placement import placement_report
from margins.engine import calibration, linearity, memory
from margins.engine.plan import PlanResult, error_model, run_plan
from margins.outputs.folder import check_output_folder
from margins.outputs.write import write_outputs


def prepare(path: Path, output: Path | None = None, overrides: dict | None = None, force: bool = False,
            workers: int = 1) -> Case:
    """Load and check a case for planning: its inputs, its settings with `overrides` (e.g.
    {'trials': 5000}), the output folder (`force` replaces a non-empty one) and the memory the
    plan needs (with `workers` structures growing at once). Raises InputError (nothing written);
    returns the loaded case."""
    case = load_case(path, output=output, overrides=overrides)
    check_output_folder(case.output, case.inputs, force, str(path))
    model = error_model(case)
    memory.guard(case, model, str(path), workers)
    case.notes.extend(linearity.check_case(case, model, str(path)))
    if Path(case.inputs["image"]).is_dir():          # a DICOM series: margins.seg.dcm will reference it
        from margins.io.dicomseg import series_notes
        notes, ok = series_notes(Path(case.inputs["image"]), case.grid, str(path))
        case.notes.extend(notes)
        case.dicom_series = Path(case.inputs["image"]) if ok else None
    case.calibration = calibration.calibration_rows(case, model)
    case.notes.extend(calibration.calibration_notes(case.calibration, case.budget.calibration, case.budget.source_file))
    return case


def check_case(path: Path) -> tuple[Case, dict, dict, dict | None]:
    """`margin check`: the loaded case, its work figures, its memory estimate and its placement
    (fiducials against the structures); simulates nothing."""
    case = load_case(path)
    mem = memory.estimate(case, error_model(case))
    mem["refusal"] = memory.refusal(mem)
    return case, memory.work_estimate(case), mem, placement_report(case)


def plan_case(case: Case | Path | str, output: Path | None = None, overrides: dict | None = None,
              force: bool = False, progress=None, workers: int = 1, scheduler: str | None = None) -> PlanResult:
    """Plan a case and write its outputs into its output folder: a case file's path (prepared
    here, with `output`, `overrides` and `force`), or a case that `prepare` returned (already
    checked; the other arguments are then ignored). The result carries the report
    (`result.report`). `progress(name, iteration,
    preservation, level)` is called every growth iteration. `workers` > 1 or `scheduler`
    ('local:N', a Dask address) grow the structures side by side (margins.engine.distribute)."""
    if not isinstance(case, Case):
        case = prepare(Path(case), output, overrides, force, workers)
    result = run_plan(case, progress=progress, workers=workers, scheduler=scheduler)
    write_outputs(result, case.output)
    return result

