"""Plan a whole case: one margin per structure, then the combined maps and the trimmed target."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .case import Case
from .engine import StructureResult, grow, thickness
from .trial import ErrorModel


@dataclass
class StructurePlan:
    structure: object               # margins.case.Structure
    result: StructureResult
    margin: np.ndarray              # bool on the CT grid
    thickness_values: np.ndarray    # mm, at the final shell
    thickness_map: np.ndarray       # float32 on the CT grid
    source_rms: list[dict] = field(default_factory=list)


@dataclass
class PlanResult:
    case: Case
    structures: list[StructurePlan]
    margins_label: np.ndarray        # combined label map (uint16)
    target_trimmed: np.ndarray | None
    removed: np.ndarray | None
    runtime_s: float

    @property
    def all_certified(self) -> bool:
        return all(p.result.certified if self.case.settings.certify else p.result.converged
                   for p in self.structures)


def error_model(case: Case, keep: list[int] | None = None) -> ErrorModel:
    ids = list(range(len(case.budget.sources))) if keep is None else list(keep)
    return ErrorModel([case.budget.sources[i] for i in ids], case.settings.seed,
                      case.settings.burr_radius_mm, source_ids=ids)


def source_rms_at(case: Case, points: np.ndarray, n_trials: int = 4000) -> list[dict]:
    """RMS displacement (mm) of each source, and of all together, at `points` (physical)."""
    rows = []
    vids = case.grid.linear_ids(np.round(case.grid.physical_to_index(points)).astype(int))
    for i, src in enumerate(case.budget.sources):
        m = error_model(case, [i])
        e = m.displacements(points, m.stream("pilot", n_trials), vids)
        rows.append({"name": src.name, "type": src.type_name, "coupling": src.coupling,
                     "rms_mm": float(np.sqrt((e ** 2).sum(-1).mean()))})
    m = error_model(case)
    e = m.displacements(points, m.stream("pilot", n_trials), vids)
    rows.append({"name": "total", "type": "total", "coupling": "-",
                 "rms_mm": float(np.sqrt((e ** 2).sum(-1).mean()))})
    return rows


def _embed(crop_array: np.ndarray, crop, shape, dtype) -> np.ndarray:
    full = np.zeros(shape, dtype=dtype)
    full[crop.slices] = crop_array
    return full


def run_plan(case: Case, progress=None) -> PlanResult:
    t0 = time.perf_counter()
    model = error_model(case)
    plans = []
    shape = case.grid.size
    for s in case.structures:
        res = grow(s.name, s.mask, case.grid, model, s.preservation, case.settings, case.target, progress)
        values, tmap = thickness(res)
        centre = case.grid.index_to_physical(np.argwhere(s.mask).mean(0, keepdims=True))
        plans.append(StructurePlan(s, res, _embed(res.margin, res.crop, shape, bool), values,
                                   _embed(tmap, res.crop, shape, np.float32),
                                   source_rms_at(case, centre)))
    # Combined label map: the stricter preservation wins where margins overlap (ties: listed first).
    label = np.zeros(shape, dtype=np.uint16)
    order = sorted(plans, key=lambda p: (p.structure.preservation, -p.structure.index))
    for p in order:  # least strict first, so stricter ones overwrite
        label[p.margin] = p.structure.label
    trimmed = removed = None
    if case.target is not None:
        taken = np.zeros(shape, dtype=bool)
        for p in plans:
            taken |= p.margin | p.structure.mask
        trimmed = case.target & ~taken
        removed = case.target & taken
    return PlanResult(case, plans, label, trimmed, removed, time.perf_counter() - t0)
