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
from typing import Any

import numpy as np
from scipy import ndimage

from margins.case.settings import Settings
from margins.core.geometry import Grid

from . import shell as shell_mod
from . import uniform
from .errormodel import ErrorModel
from .montecarlo import Certification, MonteCarloScorer
from .region import Crop, prepare_structure
from .scorer import Scorer
from .trial import TrialModel


@dataclass
class LevelResult:
    """One preservation level of a structure's (possibly nested) margin.

    Parameters
    ----------
    level : float
        The wanted preservation of this level.
    margin : numpy.ndarray
        bool, crop-shaped: the margin up to this level.
    shell : numpy.ndarray
        (K, 3) crop indices of the level's final shell (the drillable voxels bounding it).
    iterations, converged, stop_reason
        How the growth of this level ended (`stop_reason`: 'certified', 'max_iterations', ...).
    in_sample_rank, in_sample_stop : float
        The preservation on the ranking and on the stopping stream (decided on; never certified).
    validation : Certification or None
        The last certification round (trials no decision has seen).
    certification_rounds : int
        Rounds it took; every round's bound holds at the case's confidence.
    rank_trials : int or None
        Trials the final shell was ranked on (None: the analytic engine).
    """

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
    """The grown margin of one structure: its levels (the last is the outer margin) and the run.

    Parameters
    ----------
    name : str
        The structure's name.
    levels : list of float
        The wanted preservation per level, ascending.
    crop : Crop
        The region around the structure all work happened in (index box on the CT's grid).
    structure, sdf : numpy.ndarray
        Crop-shaped: the structure (bool) and its signed distance (mm).
    level_results : list of LevelResult
        One per level grown (fewer when an inner level failed: the outer ones are not grown).
    iterations : int
        Growth iterations over all levels.
    history, reach_mm, region, method, timings, evaluations, culled, drawn, uniform
        The run: per-iteration figures, the error reach (mm), 'structure' or 'target', the
        engine, seconds per phase, voxel-trial pairs evaluated / culled / drawn, and the
        uniform-margin comparison of the outer level.
    """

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


def validation_band(scorer) -> int:
    """Voxels of the drillable band the certification evaluated."""
    return int(np.count_nonzero(scorer.band & ~scorer.occupied))


def _scorer(tm: TrialModel, settings: Settings, occupied: np.ndarray, band: np.ndarray) -> Scorer:
    if settings.method == "analytic":
        from .analytic import AnalyticScorer
        return AnalyticScorer(tm, settings, occupied, band)
    return MonteCarloScorer(tm, settings, occupied, band)


GrowJob = tuple[str, np.ndarray, Grid, ErrorModel, list[float], Settings, "np.ndarray | None"]
"""The positional arguments of `grow` for one structure (a job of `distribute.grow_all`)."""


def grow(name: str, mask: np.ndarray, grid: Grid, model: ErrorModel, levels: list[float], settings: Settings,
         target: np.ndarray | None = None, progress=None) -> StructureResult:
    """Plan the margin of one structure (`mask` on the image grid) for nested `levels` (inner =
    less strict; a list of one for a single level); each level is grown from the previous one and
    certified on its own. `settings.method` is the one engine switch: 'monte_carlo' or 'analytic'
    (margins.engine.analytic; certification stays Monte Carlo, sized by `Settings.validation_count`
    for that engine). `progress(name, iteration, preservation, level)` is called every iteration."""
    g = Growth(name, mask, grid, model, sorted(float(p) for p in levels), settings, target, progress)
    while len(g.results) < len(g.levels):
        if not g.grow_level(g.levels[len(g.results)]).converged:
            break          # an outer level cannot be grown from an inner one that failed
    g.timings["growth_s"] = time.perf_counter() - g.t1 - g.timings.get("certification_s", 0.0)
    uniform_cmp = g.uniform_comparison()
    g.timings["total_s"] = time.perf_counter() - g.t0
    g.stage("done")
    return StructureResult(name=name, levels=g.levels, crop=g.crop, structure=g.S, sdf=g.sdf,
                           level_results=g.results, iterations=g.iteration, history=g.history, reach_mm=g.reach,
                           region=g.region_note, method=g.scorer.method, timings=g.timings,
                           evaluations=g.scorer.evaluations, culled=g.tm.culled, drawn=g.tm.drawn, uniform=uniform_cmp)


class Growth:
    """The state of one structure's growth: its crop, the drillable band, the shell, the margin
    (`occupied` minus the structure) and the scorer; `grow` runs it level by level."""

    def __init__(self, name: str, mask: np.ndarray, grid: Grid, model: ErrorModel, levels: list[float],
                 settings: Settings, target: np.ndarray | None, progress) -> None:
        self.name, self.grid, self.model, self.levels = name, grid, model, levels
        self.settings, self.target, self.progress = settings, target, progress
        self.t0 = time.perf_counter()
        self.timings: dict[str, float] = {}
        region = prepare_structure(mask, grid, model, settings, target)
        self.reach, self.crop, self.S = region.reach, region.crop, region.S
        self.tm = tm = region.tm
        S = self.S
        self.sdf = tm.sd
        self.timings["sdf_s"] = time.perf_counter() - self.t0
        self.allowed, self.region_note = region.allowed, region.region

        self.t1 = time.perf_counter()
        self.occupied = S.copy()
        self.band = region.band.copy()                              # drillable voxels within the error reach
        self.in_shell = shell_mod.initial_shell(self.occupied, self.allowed, settings.connectivity)
        self.band |= self.in_shell
        self.scorer = _scorer(tm, settings, self.occupied, self.band)
        self.scorer.level = levels[0]                               # the level the first shell is grown for
        if settings.compare_uniform:
            # the certification rounds also give each trial's outermost failing distance shell, so
            # the uniform-margin comparison re-evaluates only the margin's own voxels
            self.scorer.values = uniform.distance_bins(S, tm.crop.grid.spacing)
        self.shell_idx = np.argwhere(self.in_shell)                 # rows in flat order
        self.scorer.enter(self.shell_idx, np.asarray(np.ravel_multi_index(self.shell_idx.T, S.shape)))
        self.timings["first_shell_s"] = time.perf_counter() - self.t1
        self.history: list[dict] = []
        self.results: list[LevelResult] = []
        self.iteration = 0

    def add_to_margin(self, chosen: np.ndarray, chosen_flat: np.ndarray) -> np.ndarray:
        """Shell voxels `chosen` join the margin; the voxels that enter the shell (ranked)."""
        self.occupied[tuple(chosen.T)] = True
        self.in_shell[tuple(chosen.T)] = False
        self.scorer.leave(chosen_flat)
        new = shell_mod.new_neighbours(chosen, self.occupied, self.in_shell, self.allowed, self.settings.connectivity)
        if len(new):
            self.in_shell[tuple(new.T)] = True
            self.band[tuple(new.T)] = True
        self.scorer.enter(new, np.ravel_multi_index(new.T, self.S.shape) if len(new) else np.zeros(0, int))
        return new

    def stage(self, what: str, work: float = 0.0) -> None:
        """Tell a progress display that has a `stage(name, what, work)` method what the structure
        does now ('growing' after each iteration, 'certifying', 'comparing', 'done') and how many
        voxel-trial evaluations that takes (`work`: the shell's after an iteration, the band's
        before a certification round); cli.eta turns them into time. Displays without the method
        get the iteration ticks only."""
        stage = getattr(self.progress, "stage", None)
        if stage is not None:
            stage(self.name, what, float(work))

    def certify_band(self, round_: int, level: float) -> Certification:
        if getattr(self.progress, "stage", None) is not None:
            self.stage("certifying", validation_band(self.scorer) * self.settings.validation_count(level))
        tc = time.perf_counter()
        cert = self.scorer.certify(self.settings.validation_count(level), level, len(self.results) * 1000 + round_)
        self.timings["certification_s"] = self.timings.get("certification_s", 0.0) + time.perf_counter() - tc
        return cert

    def grow_level(self, level: float) -> LevelResult:
        """Grow the margin until it certifies `level` (or the region or the iterations run out),
        then report the final shell's independent estimate; the level's result is kept."""
        settings, scorer = self.settings, self.scorer
        level_start = self.iteration
        n_valid = settings.validation_count(level)
        validation: Certification | None = None
        rounds = 0
        validated_at = -1
        converged = False
        stop_reason = "max_iterations"
        while True:
            hist: dict[str, Any] = {"iteration": self.iteration, "level": len(self.results),
                                    "margin_voxels": int(self.occupied.sum() - self.S.sum()),
                                    "shell_voxels": int(len(self.shell_idx))}
            self.history.append(hist)
            ready = len(self.shell_idx) > 0 and scorer.ready(level, n_valid)
            hist["preservation_stop"], hist["stop_trials"] = scorer.stop_estimate
            if self.progress:
                self.progress(self.name, self.iteration, hist["preservation_stop"], level)
                self.stage("growing", hist["shell_voxels"] * settings.trials)
            if len(self.shell_idx) == 0:
                stop_reason = "region_exhausted"
                break
            if ready:
                if not settings.certify:
                    converged, stop_reason = True, "stop_estimate_reached_target"
                    break
                rounds += 1
                validation = self.certify_band(rounds, level)
                validated_at = self.iteration
                hist["certification"] = {"round": rounds, "estimate": validation.estimate,
                                         "lower_bound": validation.lower_bound,
                                         "confidence": validation.confidence, "band_voxels": validation_band(scorer)}
                if validation.certified:
                    converged, stop_reason = True, "certified"
                    break
            if self.iteration >= settings.max_iterations:
                break
            self.step(level)
            self.iteration += 1
        scorer.finish()
        self.history[-1]["preservation_stop"], self.history[-1]["stop_trials"] = scorer.stop_estimate
        if validated_at != self.iteration:
            # Growth ended without certifying this final shell (iteration cap, region exhausted,
            # or certification off): report its independent estimate anyway; nothing decides on it.
            rounds += 1
            validation = self.certify_band(rounds, level)
        result = LevelResult(level, self.occupied & ~self.S, self.shell_idx.copy(), self.iteration - level_start,
                             converged, stop_reason, scorer.in_sample_rank(self.shell_idx), scorer.preservation,
                             validation, rounds, scorer.rank_trials)
        self.results.append(result)
        scorer.level_done()
        return result

    def step(self, level: float) -> None:
        """One iteration: the riskiest shell voxels join the margin (with layered growth, also
        every voxel that surely fails too often, layer after layer); their neighbours enter."""
        settings, scorer, S = self.settings, self.scorer, self.S
        shell_idx = self.shell_idx
        # rank: risk desc, then distance to S asc, then flat index asc (deterministic ties)
        flat = np.asarray(np.ravel_multi_index(shell_idx.T, S.shape))
        order = np.lexsort((flat, self.sdf[tuple(shell_idx.T)], -scorer.risk(flat)))
        k = max(1, int(math.ceil(settings.add_fraction * len(shell_idx))))
        if settings.layered_growth:
            # every voxel that surely fails too often joins now (a prefix of the ranking)
            k = max(k, int(np.count_nonzero(scorer.sure(flat, level))))
        chosen, chosen_flat = shell_idx[order[:k]], flat[order[:k]]
        keep = np.ones(len(shell_idx), dtype=bool)
        keep[order[:k]] = False
        shell_idx = shell_idx[keep]
        while True:
            new = self.add_to_margin(chosen, chosen_flat)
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
        self.shell_idx = np.concatenate([shell_idx, new.reshape(-1, 3)])

    def uniform_comparison(self) -> dict | None:
        """The outer level against uniform margins, on the trials of its last certification round;
        None when it was not grown (an inner level that failed stops the growth) or not asked for."""
        last = self.results[-1] if self.results else None
        if self.scorer.values is None or last is None or len(self.results) < len(self.levels) \
                or last.validation is None:
            return None
        self.stage("comparing", int(np.count_nonzero(last.margin)) * last.validation.trials)
        tu = time.perf_counter()
        stream = self.model.stream("certify", last.validation.trials,
                                   (len(self.results) - 1) * 1000 + last.certification_rounds)
        out = uniform.comparison(self.tm, np.argwhere(self.scorer.band & ~self.S), last.margin, self.S,
                                 None if self.target is None else self.target[self.crop.slices], stream, last.level,
                                 last.validation.confidence, self.grid.voxel_volume_mm3, self.scorer.values,
                                 self.scorer.worst)
        self.tm.forget(stream)
        self.timings["uniform_s"] = time.perf_counter() - tu
        return out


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
