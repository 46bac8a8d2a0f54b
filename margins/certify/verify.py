"""`margin verify`: the certified risk of a plan `margin plan` did not make.

A plan is a 0/1 mask on the CT's grid of the voxels that will be drilled (a surgeon's segmented
cavity, another planner's output), a label of the case's label map, or the case's target trimmed
by a uniform margin of MM mm (`uniform_plan`: the structures dilated by a Euclidean distance in
physical space; without a target, every voxel within the structures' error reach beyond that
margin, as `margin plan` drills around a structure). For every structure, with the case's own
budget and engine:

* drilling every plan voxel preserves it in a trial when no plan voxel's displaced tip lands in it
  (the planner's hit test, docs/method.md section 3); over the fresh `verify` stream of as many
  trials as the structure's certification uses (`simulation.validation_trials`), independent of
  every decision of `margin plan`, so verifying the plan's own trimmed target is an independent
  check of it. The estimate, the trials, the one-sided Clopper-Pearson lower bound at the case's
  confidence, and pass when that bound reaches the structure's (strictest) preservation;
* plan voxels inside the structure drill it: preservation 0, fail, with their count;
* plan voxels beyond the structure's error reach (1.5 x the largest pilot displacement at the
  structure plus the burr and two voxels, docs/method.md 2.8) count as safe, the very assumption of
  the planner's own certification; within it, the exact culling leaves out only the pairs that
  provably cannot fail;
* the plan's closest voxel centre to the structure's voxels (mm);
* the risk map: per plan voxel, the share of the trials in which drilling that voxel alone damages
  the structure (`risk_<structure>.nii.gz`, float32 on the CT grid, 0 elsewhere).
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel
from scipy import ndimage

from margins.core.binomial import lower_bound
from margins.engine.plan import error_model
from margins.engine.region import case_structure_region
from margins.outputs.schema import SCHEMA_VERSION, VerifyReport

STREAM = "verify"


def _closest_mm(mask: np.ndarray, plan: np.ndarray, grid) -> float:
    """The smallest distance (mm) between a plan voxel centre and a structure voxel centre: a
    KD-tree over the structure's boundary voxels (no whole-grid distance transform)."""
    from scipy.spatial import cKDTree
    if not plan.any():
        return float("inf")
    edge = mask & ~ndimage.binary_erosion(mask)
    tree = cKDTree(grid.index_to_physical(np.argwhere(edge).astype(float)))
    d = np.inf
    idx = np.argwhere(plan)
    for a in range(0, len(idx), 1 << 20):
        d = min(d, float(tree.query(grid.index_to_physical(idx[a:a + (1 << 20)].astype(float)))[0].min()))
    return d


class StructureCheck:
    """One structure made ready to check plans against: its error reach, crop, trial model and the
    band of crop voxels (outside it) within the reach - built once for any number of plans (a
    trajectory search checks hundreds). `drillable` stands in for the structure's own voxels where
    a robot cannot reach them (`structure_reach`, with `region: target`)."""

    def __init__(self, case, model, structure, drillable: np.ndarray | None = None):
        self.structure = structure
        region = case_structure_region(case, structure, model, drillable)
        self.reach, self.crop, self.S, self.tm = region.reach, region.crop, region.S, region.tm
        self.band = region.within_reach              # the plan decides what is drilled, not the region

    def figures(self, idx: np.ndarray, stream, conf: float, risk: bool = True) -> tuple[dict, np.ndarray | None]:
        """Preservation figures of drilling the crop voxels `idx` (all in the band) on `stream`, and
        (with `risk`) the crop-shaped map of each voxel's own share of damaging trials."""
        n = stream.n_trials
        failed = self.tm.union_failures(idx, stream) if len(idx) else np.zeros(n, dtype=bool)
        preserved = int(n - np.count_nonzero(failed))
        row = preservation_row(preserved, n, self.structure.strictest, conf)
        row["evaluated_voxels"] = int(len(idx))
        if not risk:
            return row, None
        sub = np.zeros(self.S.shape, dtype=np.float32)
        if len(idx):
            sub[tuple(idx.T)] = self.tm.counts(idx, stream) / n
        row["max_voxel_risk"] = round(float(sub.max()) if len(idx) else 0.0, 6)
        return row, sub


def preservation_row(preserved: int, n: int, level: float, conf: float) -> dict:
    """Estimate, one-sided lower bound at `conf` and pass against `level` of `preserved` of `n`."""
    lb = lower_bound(preserved, n, conf)
    return {"preserved": preserved, "estimate": round(preserved / n, 6), "lower_bound": round(lb, 6),
            "passed": bool(lb >= level)}


def verify_structure(case, model, structure, plan: np.ndarray, n_trials: int) -> tuple[dict, tuple]:
    """(figures, risk map as (crop slices, crop-shaped float32 array)) of one structure."""
    level = structure.strictest
    conf = case.settings.confidence
    mask = structure.mask
    inside = int((plan & mask).sum())
    row = {"name": structure.name, "preservation_target": level, "trials": n_trials,
           "plan_voxels_inside": inside, "closest_mm": 0.0 if inside else round(_closest_mm(mask, plan, case.grid), 4),
           "confidence": conf}
    if inside:
        box = tuple(slice(int(a), int(b) + 1) for a, b in zip(np.argwhere(mask).min(0), np.argwhere(mask).max(0), strict=True))
        row.update(preserved=0, estimate=0.0, lower_bound=0.0, passed=False, evaluated_voxels=0, max_voxel_risk=1.0)
        return row, (box, (plan & mask)[box].astype(np.float32))
    check = StructureCheck(case, model, structure, plan)
    idx = np.argwhere(plan[check.crop.slices] & check.band)
    figures, sub = check.figures(idx, model.stream(STREAM, n_trials), conf)
    row.update(figures)
    return row, (check.crop.slices, sub)


def verify_case(case, plan: np.ndarray, plan_from: str, notes: list[str] | None = None, progress=None
                ) -> tuple[dict, dict[str, np.ndarray]]:
    """(report, risk maps by structure name: (slices, crop array)) of the plan against every
    structure; `notes`: the case's and what reading the plan found (default: the case's);
    `progress(name, i, n)` before each structure."""
    model = error_model(case)
    rows, maps = [], {}
    for i, s in enumerate(case.structures):
        if progress:
            progress(s.name, i + 1, len(case.structures))
        row, risk = verify_structure(case, model, s, plan, case.settings.validation_count(s.strictest))
        rows.append(row)
        maps[s.name] = risk
    report = {"case": case.name, "plan": plan_from, "plan_voxels": int(plan.sum()),
              "plan_volume_mm3": round(float(plan.sum() * case.grid.voxel_volume_mm3), 3),
              "seed": case.settings.seed, "stream": STREAM, "structures": rows,
              "all_passed": all(r["passed"] for r in rows),
              "notes": list(case.notes) if notes is None else notes}
    return report, maps


def uniform_plan(case, mm: float) -> np.ndarray:
    """The plan a uniform margin of `mm` gives: what may be drilled without every voxel whose centre
    lies within `mm` (Euclidean, physical) of a structure's voxel centres (the structures' own
    voxels among them). What may be drilled is the case's target; without one, as `margin plan`
    drills around a structure then (`region: structure`), every voxel within some structure's
    error reach: the union over the structures of their drillable band (`within_reach` of
    margins.engine.region: the crop voxels outside the structure whose signed distance to it is
    below its reach, the band `verify_structure` evaluates; beyond it a voxel counts as safe)."""
    if case.target is not None:
        keep = case.target.copy()
    else:
        model = error_model(case)
        keep = np.zeros(case.grid.size, dtype=bool)
        for s in case.structures:
            region = case_structure_region(case, s, model)
            keep[region.crop.slices] |= region.within_reach
    pad = np.ceil(mm / np.asarray(case.grid.spacing)).astype(int) + 1
    for s in case.structures:                       # each on its box grown by mm (no whole-grid transform)
        idx = np.argwhere(s.mask)
        lo, hi = np.maximum(idx.min(0) - pad, 0), np.minimum(idx.max(0) + 1 + pad, case.grid.size)
        box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))
        keep[box] &= ndimage.distance_transform_edt(~s.mask[box], sampling=case.grid.spacing) > mm
    return keep


def read_plan(case, plan_file, plan_label, source: str, uniform_mm: float | None = None,
              notes: list[str] | None = None) -> tuple[np.ndarray, str]:
    """The plan mask on the CT's grid and where it came from: a 0/1 mask file, a label of the
    case's label map, or the target (without one: the structures' error reach) trimmed by a
    uniform margin (`uniform_plan`). InputError (file, field, what)
    before any work; what reading a mask file notes joins `notes`."""
    from pathlib import Path

    from margins.case.model import read_labels, read_mask
    from margins.core.exceptions import InputError
    if sum(v is not None for v in (plan_file, plan_label, uniform_mm)) != 1:
        raise InputError(source, "give the plan as {param:plan_file} FILE (a 0/1 mask on the CT's grid), "
                                 "{param:plan_label} N (a label of the case's label map) or {param:uniform_mm} MM, "
                                 "one of them", param="plan_file")
    if uniform_mm is not None:
        if not (np.isfinite(uniform_mm) and uniform_mm >= 0):
            raise InputError(source, f"must be a distance >= 0 mm, not {uniform_mm}", param="uniform_mm")
        plan = uniform_plan(case, uniform_mm)
        what = "of the target" if case.target is not None else "to drill within the structures' error reach"
        if not plan.any():
            raise InputError(source, f"a uniform margin of {uniform_mm:g} mm leaves nothing {what}",
                             param="uniform_mm")
        if case.target is None:
            return plan, f"every voxel within the structures' error reach beyond a uniform margin of {uniform_mm:g} mm"
        return plan, f"the target trimmed by a uniform margin of {uniform_mm:g} mm"
    if plan_file is not None:
        path = Path(plan_file)
        if not path.exists():
            raise InputError(str(path), "plan file not found", param="plan_file")
        found = notes if notes is not None else []
        return read_mask(path, case.grid, "plan", str(path), "{param:plan_file}", found), str(path.resolve())
    labels = case.inputs.get("labels")
    if labels is None:
        raise InputError(source, "needs the case's 'labels' map", param="plan_label")
    arr, seg = read_labels(labels, case.grid, source, [], {plan_label})
    plan = seg.masks.get(plan_label, np.zeros(case.grid.size, bool)) if seg is not None else arr == plan_label
    if not plan.any():
        raise InputError(source, f"label {plan_label} does not occur in the label map {labels}",
                         param="plan_label")
    return plan, f"label {plan_label} of {labels}"


def write_verification(report: BaseModel, maps: dict, out, grid, report_name: str = "verify.json", extra=None) -> None:
    """The report (`report_name`) and one risk map per structure into `out` (atomically, as the plan's
    outputs); `extra(folder)` writes more files into the same folder first."""
    from margins.io.images import write_image
    from margins.outputs.folder import atomic_folder
    from margins.outputs.schema import dumped
    with atomic_folder(out) as tmp:
        for name, (box, sub) in maps.items():            # one whole-grid map at a time
            risk = np.zeros(grid.size, dtype=np.float32)
            risk[box] = sub
            write_image(tmp / f"risk_{name}.nii.gz", risk, grid,
                        f"share of trials drilling the voxel alone damages {name}")
        if extra is not None:
            extra(tmp)
        (tmp / report_name).write_text(dumped(report))


def verify_plan(path, plan_file=None, plan_label: int | None = None, output=None, overrides: dict | None = None,
                force: bool = False, uniform_mm: float | None = None, progress=None) -> VerifyReport:
    """`margin verify`: the case checked as for planning (its output folder: `output`, default
    `<case output>-verify`), the plan read and checked, every structure verified, verify.json and
    the risk maps written; returns the report (typed: margins.outputs.schema). `progress(name,
    i, n)` before each structure is verified. verify.html beside verify.json shows it
    (margins.outputs.verifyhtml)."""
    import time
    from pathlib import Path

    from margins.case.model import beside_output, case_output
    from margins.outputs.folder import check_output_folder
    from margins.outputs.report import provenance_content
    from margins.outputs.verifyhtml import render_verify_html
    from margins.service import prepare
    start = time.perf_counter()
    path = Path(path)
    if output is None:
        output = beside_output(case_output(path), "verify")
    if plan_file is not None:            # --force must not replace the folder that holds the plan
        check_output_folder(Path(output), {"plan": Path(plan_file)}, True, str(path))
    case = prepare(path, Path(output), overrides, force)
    notes = list(case.notes)
    plan, plan_from = read_plan(case, plan_file, plan_label, str(path), uniform_mm, notes)
    content, maps = verify_case(case, plan, plan_from, notes, progress)
    inputs = {**case.inputs, **({"plan": Path(plan_file).resolve()} if plan_file is not None else {})}
    report = VerifyReport.model_validate({"schema_version": SCHEMA_VERSION, **content, "output": str(case.output),
                                          **provenance_content(case, inputs, time.perf_counter() - start)})

    def page(folder):
        (folder / "verify.html").write_text(render_verify_html(case, plan, report, maps), encoding="utf-8")
    write_verification(report, maps, case.output, case.grid, extra=page)
    return report
