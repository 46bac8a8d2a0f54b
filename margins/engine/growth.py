"""The margin engine (docs/method.md section 2): grow, stop and certify on separate random streams.

    M := {}
    loop: shell := neighbours of S u M outside S u M (within the region)
          preservation on stream B (stop) high enough  ->  certify on a fresh stream C_r;
                                                           certified -> done, else keep growing
          risk of each shell voxel on stream A (rank); add the top `add_fraction` of the shell
          (at least one voxel; ties: closer to S first, then lower voxel index) to M

Every voxel's risk on A and failing trials on B are computed once (common random numbers), and
B's union is updated incrementally. Stopping and certification look at the drillable band: every
voxel of the region outside S u M within the error reach of S (the shell stands in for it only
while growth is far from the level). Certification evaluates that band on a stream no decision
has seen, round r at confidence 1 - alpha / 2^r. With nested levels, each level is grown from the
previous one and certified on its own streams.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from margins.case.settings import Settings

from . import shell as shell_mod
from . import uniform
from .errormodel import ErrorModel
from .errorstats import structure_points
from .montecarlo import Certification, MonteCarloScorer
from .region import Crop, make_crop
from .trial import TrialModel


@dataclass
class LevelResult:
    """One preservation level of a structure's (possibly nested) margin."""

    level: float                  # the wanted preservation of this level
    margin: np.ndarray            # bool, crop-shaped (everything up to this level)
    shell: np.ndarray             # (K, 3) crop indices of this level's final shell
    iterations: int
    converged: bool
    stop_reason: str
    in_sample_rank: float         # preservation of the final shell on stream A (ranked on it)
    in_sample_stop: float         # preservation of the final band on stream B (the stopping estimate)
    validation: Certification | None
    certification_rounds: int
    rank_trials: int | None = None  # the trials of stream A the final shell was ranked on (None: analytic)

    @property
    def certified(self) -> bool:
        return bool(self.validation and self.validation.certified)


@dataclass
class StructureResult:
    """The grown margin of one structure: its levels (the last is the outer margin) and the run."""

    name: str
    levels: list[float]           # wanted preservation per level, ascending
    crop: Crop
    structure: np.ndarray         # bool, crop-shaped
    sdf: np.ndarray               # crop-shaped signed distance (mm)
    level_results: list[LevelResult]   # one per level grown (fewer when an inner level failed)
    iterations: int
    history: list[dict] = field(default_factory=list)
    reach_mm: float = 0.0
    region: str = "structure"
    method: str = "monte_carlo"
    timings: dict = field(default_factory=dict)
    evaluations: int = 0          # voxel-trial pairs run through the kernel
    culled: int = 0               # voxel-trial pairs left out as provably safe (exact culling)
    drawn: int = 0                # voxel-trial pairs whose per-point part was drawn (the rest decided early)
    uniform: dict | None = None   # the uniform-margin comparison of the outer level (engine.uniform)

    @property
    def last(self) -> LevelResult:
        return self.level_results[-1]

    @property
    def margin(self) -> np.ndarray:
        return self.last.margin

    @property
    def shell(self) -> np.ndarray:
        return self.last.shell

    @property
    def validation(self) -> Certification | None:
        return self.last.validation

    @property
    def stop_reason(self) -> str:
        return self.last.stop_reason

    @property
    def in_sample_rank(self) -> float:
        return self.last.in_sample_rank

    @property
    def in_sample_stop(self) -> float:
        return self.last.in_sample_stop

    @property
    def complete(self) -> bool:
        """Every level was grown (an outer level is not grown from an inner one that failed)."""
        return len(self.level_results) == len(self.levels)

    @property
    def converged(self) -> bool:
        return self.last.converged and self.complete

    @property
    def certified(self) -> bool:
        """Every requested level certified."""
        return self.complete and all(lv.certified for lv in self.level_results)

    @property
    def certification_rounds(self) -> int:
        return sum(lv.certification_rounds for lv in self.level_results)


def structure_reach(mask: np.ndarray, grid, model: ErrorModel, settings: Settings,
                    drillable: np.ndarray | None = None) -> float:
    """Largest plausible error reach (mm) around a structure: the pilot reach at its bounding-box
    corners and centre (those the budget can evaluate - a robot's workspace - and the structure's
    evaluable voxels nearest its centre where some cannot), plus the burr radius and two voxels.
    Where none of the structure is (a robot that cannot reach it), the evaluable voxels of
    `drillable` (the target, with `region: target`) nearest it stand in. It sizes the crop."""
    idx = np.argwhere(mask)
    lo, hi = idx.min(0), idx.max(0)
    corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])],
                       dtype=float)
    probe = grid.index_to_physical(np.vstack([corners, idx.mean(0, keepdims=True)]))
    ok = model.evaluable(probe)
    if not ok.all():
        probe = np.vstack([probe[ok], structure_points(mask, grid, model=model)])
        if not len(probe) and drillable is not None and drillable.any():
            near = np.argwhere(drillable)
            pts = grid.index_to_physical(near.astype(float))
            pts = pts[model.evaluable(pts)]
            centre = grid.index_to_physical(idx.mean(0, keepdims=True))[0]
            probe = pts[np.argsort(np.linalg.norm(pts - centre, axis=1), kind="stable")[:16]]
        if not len(probe):
            raise ValueError("it lies wholly outside the workspace of the budget's robot, and so does every "
                             "drillable voxel near it (use region: target with a reachable target)")
    return model.reach_mm(probe) + settings.burr_radius_mm + 2 * max(grid.spacing)


def validation_band(scorer) -> int:
    """Voxels of the drillable band the certification evaluated."""
    return int(np.count_nonzero(scorer.band & ~scorer.occupied))


def _scorer(tm: TrialModel, settings: Settings, occupied: np.ndarray, band: np.ndarray):
    if settings.method == "analytic":
        from .analytic import AnalyticScorer
        return AnalyticScorer(tm, settings, occupied, band)
    return MonteCarloScorer(tm, settings, occupied, band)


def grow(name: str, mask: np.ndarray, grid, model: ErrorModel, levels: list[float], settings: Settings,
         target: np.ndarray | None = None, progress=None) -> StructureResult:
    """Plan the margin of one structure (`mask` on the image grid) for nested `levels` (inner =
    less strict; a list of one for a single level); each level is grown from the previous one and
    certified on its own. `settings.method` is the one engine switch: 'monte_carlo' or 'analytic'
    (margins.engine.analytic; certification stays Monte Carlo, sized by `Settings.validation_count`
    for that engine). `progress(name, iteration, preservation, level)` is called every iteration."""
    levels = sorted(float(p) for p in levels)
    t0 = time.perf_counter()
    timings = {}
    reach = structure_reach(mask, grid, model, settings, target if settings.region == "target" else None)
    crop = make_crop(mask, grid, reach)
    S = np.ascontiguousarray(mask[crop.slices])
    tm = TrialModel(model, crop, S, grid)
    sdf = tm.sd
    timings["sdf_s"] = time.perf_counter() - t0
    allowed = np.ones(S.shape, dtype=bool)
    region_note = "structure"
    if settings.region == "target" and target is not None:
        tgt = target[crop.slices]
        allowed = ndimage.distance_transform_edt(~tgt, sampling=grid.spacing) <= reach if tgt.any() \
            else np.zeros_like(tgt)
        region_note = "target"

    t1 = time.perf_counter()
    occupied = S.copy()
    band = allowed & ~S & (sdf < reach)                   # drillable voxels within the error reach
    in_shell = shell_mod.initial_shell(occupied, allowed, settings.connectivity)
    band |= in_shell
    scorer = _scorer(tm, settings, occupied, band)
    scorer.level = levels[0]                              # the level the first shell is grown for
    if settings.compare_uniform:
        # the certification rounds also give each trial's outermost failing distance shell, so
        # the uniform-margin comparison re-evaluates only the margin's own voxels
        scorer.values = uniform.distance_bins(S, tm.crop.grid.spacing)
    shell_idx = np.argwhere(in_shell)                     # rows in flat order
    scorer.enter(shell_idx, np.ravel_multi_index(shell_idx.T, S.shape))
    timings["first_shell_s"] = time.perf_counter() - t1
    history: list[dict] = []
    results: list[LevelResult] = []
    iteration = 0
    level_start = 0

    def add_to_margin(chosen: np.ndarray, chosen_flat: np.ndarray) -> np.ndarray:
        """Shell voxels `chosen` join the margin; the voxels that enter the shell (ranked)."""
        occupied[tuple(chosen.T)] = True
        in_shell[tuple(chosen.T)] = False
        scorer.leave(chosen_flat)
        new = shell_mod.new_neighbours(chosen, occupied, in_shell, allowed, settings.connectivity)
        if len(new):
            in_shell[tuple(new.T)] = True
            band[tuple(new.T)] = True
        scorer.enter(new, np.ravel_multi_index(new.T, S.shape) if len(new) else np.zeros(0, int))
        return new

    def certify_band(round_: int, level: float) -> Certification:
        tc = time.perf_counter()
        cert = scorer.certify(settings.validation_count(level), level, len(results) * 1000 + round_)
        timings["certification_s"] = timings.get("certification_s", 0.0) + time.perf_counter() - tc
        return cert

    while len(results) < len(levels):
        level = levels[len(results)]
        n_valid = settings.validation_count(level)
        validation: Certification | None = None
        rounds = 0
        validated_at = -1
        converged = False
        stop_reason = "max_iterations"
        while True:
            hist = {"iteration": iteration, "level": len(results), "margin_voxels": int(occupied.sum() - S.sum()),
                    "shell_voxels": int(len(shell_idx))}
            history.append(hist)
            ready = len(shell_idx) > 0 and scorer.ready(level, n_valid)
            hist["preservation_stop"], hist["stop_trials"] = scorer.stop_estimate
            if progress:
                progress(name, iteration, hist["preservation_stop"], level)
            if len(shell_idx) == 0:
                stop_reason = "region_exhausted"
                break
            if ready:
                if not settings.certify:
                    converged, stop_reason = True, "stop_estimate_reached_target"
                    break
                rounds += 1
                validation = certify_band(rounds, level)
                validated_at = iteration
                hist["certification"] = {"round": rounds, "estimate": validation.estimate,
                                         "lower_bound": validation.lower_bound,
                                         "confidence": validation.confidence, "band_voxels": validation_band(scorer)}
                if validation.certified:
                    converged, stop_reason = True, "certified"
                    break
            if iteration >= settings.max_iterations:
                break
            # rank: risk desc, then distance to S asc, then flat index asc (deterministic ties)
            flat = np.ravel_multi_index(shell_idx.T, S.shape)
            order = np.lexsort((flat, sdf[tuple(shell_idx.T)], -scorer.risk(flat)))
            k = max(1, int(math.ceil(settings.add_fraction * len(shell_idx))))
            if settings.layered_growth:
                # every voxel that surely fails too often joins now (a prefix of the ranking)
                k = max(k, int(np.count_nonzero(scorer.sure(flat, level))))
            chosen, chosen_flat = shell_idx[order[:k]], flat[order[:k]]
            keep = np.ones(len(shell_idx), dtype=bool)
            keep[order[:k]] = False
            shell_idx = shell_idx[keep]
            while True:
                new = add_to_margin(chosen, chosen_flat)
                if not settings.layered_growth or not len(new):
                    break
                # several layers in one iteration: new shell voxels that surely fail too often
                new_flat = np.ravel_multi_index(new.T, S.shape)
                sure = scorer.sure(new_flat, level)
                shell_idx = np.concatenate([shell_idx, new[~sure]])
                if not sure.any():
                    new = np.zeros((0, 3), dtype=np.int64)
                    break
                chosen, chosen_flat = new[sure], new_flat[sure]
            # the shell's row order does not matter (ranking ties end on the flat index)
            shell_idx = np.concatenate([shell_idx, new.reshape(-1, 3)])
            iteration += 1
        scorer.finish()
        history[-1]["preservation_stop"], history[-1]["stop_trials"] = scorer.stop_estimate
        if validated_at != iteration:
            # Growth ended without certifying this final shell (iteration cap, region exhausted,
            # or certification off): report its independent estimate anyway; nothing decides on it.
            rounds += 1
            validation = certify_band(rounds, level)
        results.append(LevelResult(level, occupied & ~S, shell_idx.copy(), iteration - level_start, converged,
                                   stop_reason, scorer.in_sample_rank(shell_idx), scorer.preservation, validation, rounds,
                                   scorer.rank_trials))
        scorer.level_done()
        level_start = iteration
        if not converged:
            break          # an outer level cannot be grown from an inner one that failed
    timings["growth_s"] = time.perf_counter() - t1 - timings.get("certification_s", 0.0)
    uniform_cmp = None
    last = results[-1] if results else None
    if settings.compare_uniform and len(results) == len(levels) and last.validation is not None:
        # the outer level only, when it was grown (an inner level that failed stops the growth)
        tu = time.perf_counter()      # on the trials of the outer level's last certification round
        stream = model.stream("certify", last.validation.trials, (len(results) - 1) * 1000 + last.certification_rounds)
        uniform_cmp = uniform.comparison(tm, np.argwhere(scorer.band & ~S), last.margin, S,
                                         None if target is None else target[crop.slices], stream, last.level,
                                         last.validation.confidence, grid.voxel_volume_mm3, scorer.values,
                                         scorer.worst)
        tm.forget(stream)
        timings["uniform_s"] = time.perf_counter() - tu
    timings["total_s"] = time.perf_counter() - t0
    return StructureResult(name=name, levels=levels, crop=crop, structure=S, sdf=sdf, level_results=results,
                           iterations=iteration, history=history, reach_mm=reach, region=region_note,
                           method=scorer.method, timings=timings, evaluations=scorer.evaluations,
                           culled=tm.culled, drawn=tm.drawn, uniform=uniform_cmp)


def thickness(result: StructureResult, level: LevelResult | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Margin thickness: the distance (mm) to the structure of the drillable voxels that bound the
    margin (the final shell of the result, or of one nested level), and a crop-shaped map giving
    each margin voxel the thickness of its nearest shell voxel."""
    level = level or result.last
    shell, margin = level.shell, level.margin
    values = result.sdf[tuple(shell.T)] if len(shell) else np.zeros(0)
    tmap = np.zeros(margin.shape, dtype=np.float32)
    if len(shell) and margin.any():
        marker = np.ones(margin.shape, dtype=bool)
        marker[tuple(shell.T)] = False
        _, nearest = ndimage.distance_transform_edt(marker, sampling=result.crop.grid.spacing,
                                                   return_indices=True)
        near_sdf = result.sdf[tuple(nearest)]
        tmap[margin] = near_sdf[margin]
    return values, tmap
