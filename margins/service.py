"""The plan service: one case file in, its outputs written, the result back.

    prepare:     load and validate the case -> check the output folder -> memory guard
                 -> the sources' linearisation at the structures (warn > 2 %, refuse > 10 %)
                 -> a new PreparedCase (the loaded case is never changed)
    plan_case:   prepare (unless given a prepared case) -> run the engine -> write the outputs
    check_case:  `margin check` (simulates nothing); error_table: `margin errors` (writes nothing)

Everything that can refuse a case happens in `prepare`, before any long work, with the settings
that will run (command-line overrides go in): `margin plan`, `verify`, `trajectory`, `sensitivity`,
the batch and sweep workers (margins.studies.batch) and Python users all go through here.
"""

from __future__ import annotations

from pathlib import Path

from margins.case.model import Case, PreparedCase, load_case
from margins.case.placement import placement_report
from margins.case.segment_codes import case_table
from margins.engine import calibration, linearity, memory
from margins.engine.plan import error_model, run_plan
from margins.outputs.folder import check_output_folder
from margins.outputs.write import WrittenPlan, write_outputs


def prepare(path: Path, output: Path | None = None, overrides: dict | None = None, force: bool = False,
            workers: int = 1) -> PreparedCase:
    """Load and check a case for planning, before any long work; writes nothing.

    Parameters
    ----------
    path : Path
        The case file.
    output : Path, optional
        The output folder (default: the case's).
    overrides : dict, optional
        Settings given on the command line, e.g. ``{'trials': 5000}``.
    force : bool
        Replace a non-empty output folder.
    workers : int
        Structures that will grow at once (the memory guard counts them).

    Returns
    -------
    PreparedCase
        A new object: the loaded case with what the checks found (linearisation and calibration
        notes, the calibration rows, the DICOM series margins.seg.dcm can refer to).

    Raises
    ------
    InputError
        Bad input, an output folder that cannot be used, or more memory than the machine has.
    """
    case = load_case(path, output=output, overrides=overrides)
    inputs = _with_code_table(case)
    check_output_folder(case.output, inputs, force, str(path))
    model = error_model(case)
    memory.guard(case, model, str(path), workers)
    notes = list(case.notes) + linearity.check_case(case, model, str(path))
    series = None
    if Path(case.inputs["image"]).is_dir():          # a DICOM series: margins.seg.dcm will reference it
        from margins.io.dicomseg_reader import series_notes
        seg_notes, ok = series_notes(Path(case.inputs["image"]), case.grid, str(path))
        notes += seg_notes
        series = Path(case.inputs["image"]) if ok else None
    rows = tuple(calibration.calibration_rows(case, model))
    notes += calibration.calibration_notes(list(rows), case.budget.calibration, case.budget.source_file)
    return PreparedCase.of(case, notes=tuple(notes), calibration=rows, dicom_series=series, inputs=inputs)


def _with_code_table(case: Case) -> dict:
    """The case's inputs with its own segment code table (`segment_codes:`), validated here, before
    any long work: margins.seg.dcm codes its segments by it (margins.case.segment_codes)."""
    table = case_table(case.path, case.spec.segment_codes)
    return case.inputs | ({"segment_codes": table} if table is not None else {})


def error_table(path: Path, n_trials: int = 4000) -> list[dict]:
    """`margin errors`: per structure of the case file at `path`, each error source's and the
    total error there (pilot trials) and the budget's calibration check. Writes nothing, so the
    output folder is not checked; InputError on bad input."""
    from margins.characterise.error_table import case_error_table
    return case_error_table(load_case(path), n_trials)


def check_case(path: Path) -> tuple[Case, dict, dict, dict | None]:
    """`margin check`: the loaded case, its work figures, its memory estimate and its placement
    (fiducials against the structures); simulates nothing."""
    case = load_case(path)
    _with_code_table(case)
    mem = memory.estimate(case, error_model(case))
    mem["refusal"] = memory.refusal(mem)
    return case, memory.work_estimate(case), mem, placement_report(case)


def plan_case(case: PreparedCase | Path | str, output: Path | None = None, overrides: dict | None = None,
              force: bool = False, progress=None, workers: int = 1, scheduler: str | None = None,
              dicom_seg: bool = False) -> WrittenPlan:
    """Plan a case and write its outputs into its output folder.

    Parameters
    ----------
    case : PreparedCase, Path or str
        A case file (prepared here with `output`, `overrides` and `force`), or what `prepare`
        returned (already checked; those three are then ignored).
    output, overrides, force
        As for `prepare`.
    progress : callable, optional
        ``progress(name, iteration, preservation, level)``, called every growth iteration; if it
        has a ``stage(name, what, work)`` method, that is called at each structure's stages
        (`Growth.stage`) and with name None, 'writing' before the outputs are written.
    workers : int
        > 1: structures grow side by side in worker processes.
    scheduler : str, optional
        'local:N' or a Dask scheduler's address.
    dicom_seg : bool
        With a NIfTI / NRRD CT: also write it as a derived DICOM CT series (`ct_dicom/`) and
        margins.seg.dcm on it (`write_outputs`); a DICOM series CT has its SEG without it.

    Returns
    -------
    WrittenPlan
        The plan (a `PlanResult`) with its typed report (`result.report`: report.json's content)
        and its output folder.

    Raises
    ------
    InputError
        Bad input, found before any long work (nothing is written).
    """
    if isinstance(case, Case) and not isinstance(case, PreparedCase):
        raise TypeError("plan_case takes a case file or what prepare returned, not a case load_case read "
                        "(it has not been checked for planning)")
    if not isinstance(case, PreparedCase):
        case = prepare(Path(case), output, overrides, force, workers)
    result = run_plan(case, progress=progress, workers=workers, scheduler=scheduler)
    stage = getattr(progress, "stage", None)
    if stage is not None:                               # a display that shows stages (cli.views)
        stage(None, "writing", 0.0)
    return write_outputs(result, case.output, dicom_seg)

