"""The preservation report: `report.json` (for scripts) and `report.md` (for people)."""

from __future__ import annotations

import platform
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

import numpy as np

from margins import __version__
from margins.engine.plan import PlanResult
from margins.engine.targetnotes import target_notes
from margins.io.digest import sha256_of

from . import tables
from .schema import SCHEMA_VERSION, PlanReport, dumped

LIBRARIES = ("numpy", "scipy", "SimpleITK", "nibabel", "numba", "pydantic", "typer", "PyYAML", "pydicom", "highdicom")


def library_versions() -> dict:
    out = {"python": platform.python_version()}
    for lib in LIBRARIES:
        try:
            out[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            out[lib] = None
    return out


def _r(x, nd=6):
    return None if x is None else float(round(float(x), nd))


def _rounded(value, nd=5):
    if isinstance(value, float):
        return _r(value, nd)
    if isinstance(value, dict):
        return {k: _rounded(v, nd) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v, nd) for v in value]
    return value


def structure_entry(plan, case, settings) -> dict:
    s, r = plan.structure, plan.result
    vv = case.grid.voxel_volume_mm3
    margin_voxels = int(plan.margin.sum())
    overlap = int(((plan.margin | s.mask) & case.target).sum()) if case.target is not None else 0
    val = _validation(r.validation)
    entry = {
        "name": s.name, "label": s.label, "preservation_target": s.strictest, "method": r.method,
        "preservation_estimate": _r(r.in_sample_stop),
        "in_sample": {"rank_stream": _r(r.in_sample_rank), "stop_stream": _r(r.in_sample_stop),
                      "trials": settings.trials, "rank_trials": r.last.rank_trials},
        "validation": val,
        "certified": r.certified,
        "certification_rounds": r.certification_rounds,
        "structure_voxels": s.voxels,
        "structure_volume_mm3": _r(s.voxels * vv, 3),
        "margin_voxels": margin_voxels,
        "margin_volume_mm3": _r(margin_voxels * vv, 3),
        "thickness_mm": _thickness(plan.thickness_values),
        "thickness_map_mm": _thickness(plan.thickness_map[plan.margin]),
        "target_overlap_voxels": overlap,
        "target_overlap_mm3": _r(overlap * vv, 3),
        "iterations": r.iterations,
        "converged": bool(r.converged),
        "stop_reason": r.stop_reason,
        "region": r.region,
        "reach_mm": _r(r.reach_mm, 4),
        "shell_voxels": int(len(r.shell)),
        "error_sources": [_rounded(row) for row in plan.error_sources],
        "calibration": next((c for c in case.calibration if c["structure"] == s.name), None),
        "uniform_margin": r.uniform,
        "extruded_faces": extruded_faces(s.mask, case.grid),
        "history": [_rounded(h, 6) for h in r.history],
    }
    if len(s.levels) > 1:
        grown = len(r.level_results)
        entry["levels"] = [_level_entry(lv, plan, k, vv) for k, lv in enumerate(r.level_results)] + [
            {"level": k + 1, "grown": False, "preservation_target": lvl, "certified": False}
            for k, lvl in enumerate(s.levels) if k >= grown]
        entry["shown_level"] = r.last.level            # the level the structure's summary figures are of
        entry["penalty"] = {"weights": list(s.weights), "eta": _r(plan.penalty, 8),
                            "definition": "sum_k w_k (1 - independent estimate of level k)  (Haidegger 2019, eq. 25)",
                            "levels_not_grown": [k + 1 for k in range(grown, len(s.levels))]}
    return entry


FACE_NAMES = {(0, 1): "left", (0, -1): "right", (1, 1): "posterior", (1, -1): "anterior", (2, 1): "superior",
              (2, -1): "inferior"}


def extruded_faces(mask: np.ndarray, grid) -> list[str]:
    """The image faces a structure touches: the planner takes it to continue
    straight beyond them (docs/method.md 2.9). Each named by its outward direction in the patient
    (LPS: +x left, +y posterior, +z superior) and its index plane."""
    out = []
    D = grid.direction_matrix
    for a, ax in enumerate("ijk"):
        for end, sign in ((0, -1), (mask.shape[a] - 1, 1)):
            if np.take(mask, end, axis=a).any():
                n = sign * D[:, a]
                b = int(np.argmax(np.abs(n)))
                out.append(f"{FACE_NAMES[(b, 1 if n[b] > 0 else -1)]} ({ax} = {end})")
    return out


def extrusion_notes(rep: dict) -> list[str]:
    """One note per structure that touches an image face."""
    return [f"{s['name']} touches the image's {' and '.join(s['extruded_faces'])} face"
            f"{'s' if len(s['extruded_faces']) > 1 else ''}: the plan takes it to continue straight beyond the field "
            "of view there (the label map extruded); check that the anatomy does" for s in rep["structures"]
            if s.get("extruded_faces")]


def _validation(v) -> dict | None:
    if v is None:
        return None
    return {"trials": v.trials, "preserved": v.preserved, "estimate": _r(v.estimate),
            "lower_bound": _r(v.lower_bound), "confidence": v.confidence, "certified": bool(v.certified),
            "round": v.round}


def _thickness(t) -> dict:
    return {"min": _r(t.min() if len(t) else 0.0, 4), "median": _r(np.median(t) if len(t) else 0.0, 4),
            "max": _r(t.max() if len(t) else 0.0, 4)}


def _level_entry(lv, plan, k: int, vv: float) -> dict:
    n = plan.level_margin_voxels(k)
    return {"level": k + 1, "grown": True, "preservation_target": lv.level, "preservation_estimate": _r(lv.in_sample_stop),
            "validation": _validation(lv.validation), "certified": lv.certified,
            "certification_rounds": lv.certification_rounds, "margin_voxels": n,
            "margin_volume_mm3": _r(n * vv, 3), "thickness_mm": _thickness(plan.level_thickness[k]),
            "iterations": lv.iterations, "converged": bool(lv.converged), "stop_reason": lv.stop_reason}


def build_report(plan: PlanResult) -> PlanReport:
    """report.json's content as its typed model (validated: a field the models do not know fails here)."""
    return PlanReport.model_validate(report_content(plan))


def report_content(plan: PlanResult) -> dict:
    """report.json's fields as built, in the order the file has them (`build_report` types them)."""
    case = plan.case
    vv = case.grid.voxel_volume_mm3
    st = plan.settings
    rep = {
        "schema_version": SCHEMA_VERSION, "case": case.name, "version": __version__, "seed": st.seed, "trials": st.trials,
        "settings": st.model_dump(exclude={"trials", "seed", "method"}),   # method: per structure
        "all_reached": plan.all_certified,
        "structures": [structure_entry(p, case, st) for p in plan.structures],
        "grid": case.grid.to_dict(),
        "error_budget": budget_content(case),
        "notes": list(case.notes),
        "inputs": input_files(case.inputs),
        "libraries": library_versions(),
        "runtime_s": round(plan.runtime_s, 3),
        "created_utc": utc_now(),
    }
    rep["notes"] += extrusion_notes(rep) + target_notes(plan)
    if plan.target_trimmed is not None:
        before = int(case.target.sum())
        after = int(plan.target_trimmed.sum())
        rep["target"] = {"voxels_before": before, "voxels_after": after, "removed_voxels": before - after,
                         "removed_mm3": _r((before - after) * vv, 3)}
    return rep


def budget_content(case) -> dict:
    return {"file": case.budget.source_file, "sources": case.budget.describe()}


def input_files(inputs: dict) -> dict:
    """Every input by role with its path and content hash (the reports' `inputs`)."""
    return {role: {"path": str(p), "sha256": sha256_of(p)} for role, p in inputs.items()}


def utc_now() -> str:
    """Now, ISO 8601 UTC to the second (the reports' `created_utc`)."""
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def provenance_content(case, inputs: dict, runtime_s: float) -> dict:
    """The provenance fields of verify.json and trajectory.json (schema `_Provenance`), as
    report.json has them: version, error budget, `inputs` (every file read, by role), libraries,
    runtime and date."""
    return {"version": __version__, "error_budget": budget_content(case), "inputs": input_files(inputs),
            "libraries": library_versions(), "runtime_s": round(runtime_s, 3), "created_utc": utc_now()}


def report_json(rep: PlanReport) -> str:
    """report.json's text: the fields as built (a field left out stays out), in the models' order."""
    return dumped(rep)


def markdown(rep: PlanReport) -> str:
    """report.md: the same bytes for the same inputs and seed (diff two plans' reports); when and
    how long are in report.json (`created_utc`, `runtime_s`) and report.html's provenance."""
    lines = [f"# Margin plan: {rep.case}", "",
             f"margin {rep.version}, seed {rep.seed}, {rep.trials} trials per decision stream. "
             f"Every structure reached its preservation: **{'yes' if rep.all_reached else 'NO'}**.", ""]
    lines += tables.markdown_table(tables.SUMMARY, tables.summary_rows(rep))
    lines += ["", tables.thickness_note(rep)]
    if tables.target_line(rep):
        lines += ["", tables.target_line(rep)]
    if tables.level_rows(rep):
        lines += ["", "## Nested levels", ""] + tables.markdown_table(tables.LEVELS, tables.level_rows(rep))
        lines += [""] + [f"- {line}" for line in tables.penalty_lines(rep)]
    lines += ["", "## Error sources at each structure (RMS displacement, mm)", ""]
    for s in rep.structures:
        cells = ", ".join(f"{e.name} {e.rms_mm:.3f}" for e in s.error_sources) or \
            "not evaluated: the structure lies outside the robot's workspace"
        cal = s.calibration
        if cal is not None and cal.mean_error_mm is not None:
            lo, hi = cal.range_mm
            cells += (f"; mean tip error {cal.mean_error_mm:.3f} mm, "
                      + (f"within the budget's calibrated {lo:g}-{hi:g} mm" if cal.within else
                         f"**outside the budget's calibrated {lo:g}-{hi:g} mm** (see the notes)"))
        lines.append(f"- **{s.name}**: {cells}")
    if any(s.uniform_margin for s in rep.structures):
        lines += ["", "## Against a uniform margin", "",
                  "The same certification trials, a uniform margin (every drillable voxel within a Euclidean "
                  "distance of the structure kept); both margins counted as grown, with the voxels of other "
                  "structures they reach (the margin maps and margin volumes above leave those out):", "",
                  "| structure | this margin mm³ | uniform margin for the same certified preservation | "
                  "target it spares (leaves undrilled) beyond this margin mm³ | a uniform margin of this margin's volume |",
                  "|---|---|---|---|---|"]
        for s in rep.structures:
            u = s.uniform_margin
            if not u:
                continue
            same, eq = u.same_preservation, u.equal_volume
            same_txt = (f"{same.thickness_mm:.2f} mm, {same.volume_mm3:.1f} mm³ (lower bound "
                        f"{same.lower_bound:.5f})" if same else "none within the error reach")
            beyond = f"{same.target_removed_beyond_ours_mm3:.1f}" if same else "-"
            lines.append(f"| {s.name} | {u.variable_margin_mm3(s):.1f} | {same_txt} | {beyond} | "
                         f"{eq.thickness_mm:.2f} mm: preservation {eq.estimate:.5f} (lower bound "
                         f"{eq.lower_bound:.5f}, {'reaches' if eq.reaches else 'does NOT reach'} "
                         f"{u.level}) |")
    lines += ["", "## Per structure", ""]
    for s in rep.structures:
        lines.append(f"- **{s.name}**: stopped because `{s.stop_reason}` after {s.iterations} iterations, "
                     f"{s.certification_rounds} certification round(s); region {s.region}, "
                     f"error reach {s.reach_mm:.2f} mm; structure {s.structure_voxels} voxels "
                     f"({s.structure_volume_mm3:.2f} mm³), margin {s.margin_voxels} voxels.")
    if rep.notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in rep.notes]
    lines += ["", "## Inputs", ""] + [f"- {k}: `{Path(v.path).resolve()}` sha256 `{v.sha256[:16]}…`"
                                       for k, v in rep.inputs.items()]
    c = rep.settings.confidence
    lines += ["", "Independent estimates come from trials no decision has seen, over every drillable voxel "
                  "within the error reach; a structure is certified when the one-sided Clopper-Pearson lower "
                  f"bound reaches the wanted preservation. Round r is at confidence 1 - {1 - c:g}/2^r, so every "
                  f"certified figure holds at {100 * c:g} % however many rounds it took.", ""]
    return "\n".join(lines)
