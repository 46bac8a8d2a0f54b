"""Plan a whole case: one margin per structure, then the combined maps and the trimmed target.

Structures are grown on their own crops (`grow`), one after another or side by side
(margins.engine.distribute). The full-grid arrays of the
outputs (each margin and thickness map on the CT grid, the combined label map, the trimmed target)
and the error statistics are derived on first use, so a study that only reads the figures
(`margin sensitivity`) pays nothing for them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from margins.case.model import Case, Structure
from margins.case.settings import Settings
from margins.core.geometry import Grid

from .distribute import grow_all
from .errormodel import DrawMemo, ErrorModel
from .errorstats import centre_point, source_stats
from .growth import StructureResult, thickness


def error_model(case: Case, keep: list[int] | None = None, settings: Settings | None = None,
                sources: list | None = None, draws: DrawMemo | None = None) -> ErrorModel:
    """The case's budget (or the sources at budget indices `keep`) as the engine's error model.
    `sources` stand in for the budget's, index for index (a what-if's scaled ones); `draws`
    shares the sources' stream draws with other models of the same case (DrawMemo)."""
    settings = settings or case.settings
    budget = list(case.budget.sources) if sources is None else list(sources)
    ids = list(range(len(budget))) if keep is None else list(keep)
    return ErrorModel([budget[i] for i in ids], settings.seed, settings.burr_radius_mm, source_ids=ids, draws=draws)


def _embed(crop_array: np.ndarray, crop, shape, dtype) -> np.ndarray:
    full = np.zeros(shape, dtype=dtype)
    full[crop.slices] = crop_array
    return full


@dataclass(eq=False)
class StructurePlan:
    """One structure's plan: the engine's result and the figures and maps derived from it
    (`margin`, `thickness_map`, `level_map` on the CT's grid; `error_sources`; `penalty`).

    Parameters
    ----------
    structure : Structure
        The case's structure.
    result : StructureResult
        What the engine grew.
    grid : Grid
        The CT's grid.
    model : ErrorModel
        The error model it grew under.
    structures : tuple of numpy.ndarray
        Every structure's mask (bool on the CT's grid). None of their voxels is any margin's in the
        maps and figures (`margin`, `thickness_map`, `level_map`, the margin volumes): the drill
        never cuts a structure, so its voxels are that structure's, not another's margin. The
        engine grows each margin on its own crop, blind to the other structures (the band it
        certifies is the same either way: those voxels are never drilled).
    """

    structure: Structure
    result: StructureResult
    grid: Grid                      # the CT's
    model: ErrorModel
    structures: tuple[np.ndarray, ...] = ()

    @cached_property
    def _in_crop(self) -> np.ndarray:
        """The structures' voxels in the crop (a margin voxel there is not shown as margin): read
        off each mask's crop, no whole-grid union."""
        inside = np.zeros(self.result.margin.shape, dtype=bool)
        for mask in self.structures:
            inside |= mask[self.result.crop.slices]
        return inside

    def level_margin_voxels(self, k: int) -> int:
        """Voxels of nested level k's margin (0 = inner) outside every structure."""
        return int(np.count_nonzero(self.result.level_results[k].margin & ~self._in_crop))

    @cached_property
    def _values_and_map(self) -> tuple:
        return thickness(self.result)

    @property
    def thickness_values(self) -> np.ndarray:
        """mm, at the final shell."""
        return self._values_and_map[0]

    @cached_property
    def margin(self) -> np.ndarray:
        """bool on the CT grid: the grown margin outside every structure."""
        return _embed(self.result.margin & ~self._in_crop, self.result.crop, self.grid.size, bool)

    @cached_property
    def thickness_map(self) -> np.ndarray:
        """float32 on the CT grid (0 off the margin)."""
        tmap = self._values_and_map[1].copy()
        tmap[self._in_crop] = 0.0
        return _embed(tmap, self.result.crop, self.grid.size, np.float32)

    @cached_property
    def error_sources(self) -> list[dict]:
        """Each source's and the total error at the structure's centre (pilot trials), or at its
        voxel nearest the centre that the budget can evaluate (a robot's workspace); [] if none."""
        centre = centre_point(self.structure.mask, self.grid, self.model)
        return source_stats(self.model, self.grid, centre) if len(centre) else []

    @cached_property
    def level_map(self) -> np.ndarray | None:
        """uint8 on the CT grid: each margin voxel's innermost nested level (1 = inner); None for one level."""
        if len(self.structure.levels) < 2:
            return None
        levels = np.zeros(self.result.margin.shape, dtype=np.uint8)
        for k, lv in reversed(list(enumerate(self.result.level_results, start=1))):
            levels[lv.margin] = k           # inner levels overwrite: each voxel gets its innermost level
        levels[self._in_crop] = 0
        return _embed(levels, self.result.crop, self.grid.size, np.uint8)

    @cached_property
    def level_thickness(self) -> list[np.ndarray]:
        """Thickness values at each grown level's final shell."""
        return [thickness(self.result, lv)[0] for lv in self.result.level_results]

    @property
    def penalty(self) -> float:
        """Haidegger's penalty eta = sum_k w_k P(level k violated), from the independent estimates.
        A level not grown (an inner level failed) has the margin of the last one grown, so it is
        violated at least as often: it counts with that level's estimate (eta then a lower bound;
        the report says so)."""
        est = [lv.validation.estimate if lv.validation else None for lv in self.result.level_results]
        last = next((e for e in reversed(est) if e is not None), None)
        eta = 0.0
        for k, w in enumerate(self.structure.weights):
            e = est[k] if k < len(est) and est[k] is not None else last
            if e is not None:
                eta += w * (1.0 - e)
        return float(eta)


@dataclass(eq=False)
class PlanResult:
    """The plan of a case: every structure's margin, before or after its outputs are written.

    Parameters
    ----------
    case : Case
        The case planned.
    settings : Settings
        The settings it ran with.
    structures : list of StructurePlan
        One per structure, in the case's order.
    runtime_s : float
        Seconds of planning.
    """

    case: Case
    settings: Settings
    structures: list[StructurePlan]
    runtime_s: float

    @property
    def all_certified(self) -> bool:
        return all(p.result.certified if self.settings.certify else p.result.converged
                   for p in self.structures)

    @cached_property
    def margins_label(self) -> np.ndarray:
        """Combined label map (uint16): the stricter preservation wins where margins overlap (ties:
        the structure listed first)."""
        label = np.zeros(self.case.grid.size, dtype=np.uint16)
        order = sorted(self.structures, key=lambda p: (p.structure.strictest, -p.structure.index))
        for p in order:  # least strict first, so stricter ones overwrite
            label[p.margin] = p.structure.label
        return label

    @cached_property
    def _taken(self) -> np.ndarray:
        taken = np.zeros(self.case.grid.size, dtype=bool)
        for p in self.structures:
            taken |= p.margin | p.structure.mask
        return taken

    @cached_property
    def target_trimmed(self) -> np.ndarray | None:
        """The target minus every structure and margin (None without a target)."""
        return None if self.case.target is None else self.case.target & ~self._taken

    @cached_property
    def removed(self) -> np.ndarray | None:
        """Target voxels the plan takes away (None without a target)."""
        return None if self.case.target is None else self.case.target & self._taken


def run_plan(case: Case, progress=None, model: ErrorModel | None = None,
             settings: Settings | None = None, workers: int = 1, scheduler: str | None = None) -> PlanResult:
    """Grow and certify every structure's margin; writes nothing.

    Parameters
    ----------
    case : Case
        A loaded (best: prepared) case.
    progress : callable, optional
        ``progress(name, iteration, preservation, level)``, called every growth iteration.
    model : ErrorModel, optional
        Default: the case's budget (a study passes a variant).
    settings : Settings, optional
        Default: the case's.
    workers : int
        > 1: structures grow side by side in worker processes.
    scheduler : str, optional
        'local:N' or a Dask scheduler's address: structures grow on Dask.

    Returns
    -------
    PlanResult
        The same wherever a structure grew (one process, a pool or a cluster).
    """
    t0 = time.perf_counter()
    settings = settings or case.settings
    model = model or error_model(case, settings=settings)
    jobs = [(s.name, s.mask, case.grid, model, s.levels, settings, case.target) for s in case.structures]
    apart = workers > 1 or scheduler is not None        # only then does the order of submission matter
    grown = grow_all(jobs, workers, scheduler, progress,
                     work=[float(s.voxels) for s in case.structures] if apart else None)
    masks = tuple(s.mask for s in case.structures)
    plans = [StructurePlan(s, r, case.grid, model, masks) for s, r in zip(case.structures, grown, strict=True)]
    return PlanResult(case, settings, plans, time.perf_counter() - t0)
