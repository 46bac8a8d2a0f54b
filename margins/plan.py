"""Plan a whole case: one margin per structure, then the combined maps and the trimmed target."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .case import Case
from .engine import StructureResult, grow, thickness
from .errorstats import source_stats
from .trial import ErrorModel


@dataclass
class StructurePlan:
    structure: object               # margins.case.Structure
    result: StructureResult
    margin: np.ndarray              # bool on the CT grid
    thickness_values: np.ndarray    # mm, at the final shell
    thickness_map: np.ndarray       # float32 on the CT grid
    error_sources: list[dict] = field(default_factory=list)
    level_map: np.ndarray | None = None   # uint8 on the CT grid: nested level k (1 = inner) per voxel
    level_thickness: list = field(default_factory=list)   # thickness values per level

    @property
    def penalty(self) -> float:
        """Haidegger's penalty eta = sum_k w_k P(level k violated), from the independent estimates."""
        return float(sum(w * (1.0 - lv.validation.estimate)
                         for w, lv in zip(self.structure.weights, self.result.levels) if lv.validation))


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
        res = grow(s.name, s.mask, case.grid, model, s.levels, case.settings, case.target, progress,
                   method=case.settings.method)
        values, tmap = thickness(res)
        centre = case.grid.index_to_physical(np.argwhere(s.mask).mean(0, keepdims=True))
        plan = StructurePlan(s, res, _embed(res.margin, res.crop, shape, bool), values,
                             _embed(tmap, res.crop, shape, np.float32), source_stats(model, case.grid, centre))
        if len(s.levels) > 1:
            levels = np.zeros(res.margin.shape, dtype=np.uint8)
            for k, lv in reversed(list(enumerate(res.levels, start=1))):
                levels[lv.margin] = k           # inner levels overwrite: each voxel gets its innermost level
            plan.level_map = _embed(levels, res.crop, shape, np.uint8)
            plan.level_thickness = [thickness(res, lv)[0] for lv in res.levels]
        plans.append(plan)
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
