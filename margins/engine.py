"""The margin engine (method.md section 2): grow, stop and certify on separate random streams.

    M := {}
    loop: shell := neighbours of S u M outside S u M (within the region)
          preservation on stream B (stop) high enough  ->  certify on a fresh stream C_r;
                                                           certified -> done, else keep growing
          risk of each shell voxel on stream A (rank); add the top `add_fraction` of the shell
          (at least one voxel; ties: closer to S first, then lower voxel index) to M

Every voxel's failing trials on A and B are computed once, when it first enters the shell
(common random numbers), and the union over the shell is updated incrementally. Certification
evaluates the whole final shell on a stream no decision has seen.

When to consult C is decided on B alone: when B's preservation p_B reaches P* and, with
certification on, when an independent sample of N_C trials showing the same rate would certify
(its Clopper-Pearson bound at p_B reaches P*). Consulting at p_B >= P* alone fails almost surely
(B sits at the target), and every failed round costs a full evaluation of the shell on a new stream
and adds a chance of a lucky pass; this rule makes the first consultation likely to certify.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from . import shell as shell_mod
from .preservation import ShellUnion, lower_bound
from .region import Crop, make_crop, signed_distance
from .trial import ErrorModel, TrialModel


@dataclass
class Settings:
    trials: int = 20000
    validation_trials: int | None = None   # None: chosen per structure (see validation_count)
    seed: int = 0
    add_fraction: float = 0.05
    max_iterations: int = 500
    connectivity: int = 26
    burr_radius_mm: float = 0.0
    certify: bool = True                   # keep growing until the independent stream certifies
    confidence: float = 0.95
    region: str = "structure"              # or "target": shell limited to voxels within reach of the target
    method: str = "monte_carlo"            # or "analytic" (margins.analytic)

    def validation_count(self, p_target: float) -> int:
        """Independent trials for certification. Default: enough that a margin whose true failure
        rate is ~80 % of the allowed one certifies (50 / (1 - P*)), and for the Monte Carlo engine
        never fewer than the `trials` its decisions used. The analytic engine decides on no
        trials (`trials` only sets the sample of its error moments), so the target alone sizes its
        certification."""
        if self.validation_trials:
            return int(self.validation_trials)
        need = int(math.ceil(50.0 / (1.0 - p_target)))
        return need if self.method == "analytic" else int(max(self.trials, need))


@dataclass
class Certification:
    trials: int
    preserved: int
    estimate: float
    lower_bound: float
    confidence: float
    certified: bool
    round: int


@dataclass
class StructureResult:
    name: str
    p_target: float
    crop: Crop
    margin: np.ndarray            # bool, crop-shaped
    structure: np.ndarray         # bool, crop-shaped
    shell: np.ndarray             # (K, 3) crop indices of the final shell
    sdf: np.ndarray               # crop-shaped signed distance (mm)
    iterations: int
    converged: bool
    stop_reason: str
    in_sample_rank: float         # preservation on stream A at the end
    in_sample_stop: float         # preservation on stream B at the end (the stopping estimate)
    validation: Certification | None
    certification_rounds: int
    history: list[dict] = field(default_factory=list)
    reach_mm: float = 0.0
    region: str = "structure"
    levels: list = field(default_factory=list)     # Level per nested preservation (one when single)
    method: str = "monte_carlo"
    targets: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    evaluations: int = 0          # voxel-trial evaluations

    @property
    def certified(self) -> bool:
        """Every requested level certified."""
        return (len(self.levels) == len(self.targets)
                and all(lv.certified for lv in self.levels)) if self.levels else \
            bool(self.validation and self.validation.certified)


def structure_reach(mask: np.ndarray, grid, model: ErrorModel, settings: Settings) -> float:
    """Largest plausible error reach (mm) around a structure: the pilot reach at its bounding-box
    corners and centre, plus the burr radius and two voxels. It sizes the crop."""
    idx = np.argwhere(mask)
    lo, hi = idx.min(0), idx.max(0)
    corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])],
                       dtype=float)
    probe = np.vstack([corners, idx.mean(0, keepdims=True)])
    return model.reach_mm(grid.index_to_physical(probe)) + settings.burr_radius_mm + 2 * max(grid.spacing)


def certify(trial_model: TrialModel, shell_idx: np.ndarray, n: int, round_: int, p_target: float,
            confidence: float) -> Certification:
    """Preservation of the shell on the fresh stream C_round, with its one-sided lower bound."""
    stream = trial_model.model.stream("certify", n, round_)
    preserved = int(n - np.count_nonzero(trial_model.union_failures(shell_idx, stream)))
    lb = lower_bound(preserved, n, confidence)
    return Certification(n, preserved, preserved / n, lb, confidence, lb >= p_target, round_)


class MonteCarloScorer:
    """Risk and preservation from Monte Carlo trials: rank on stream A, decide on stream B.

    Each voxel's failing trials are computed once, when it enters the shell; the union over the
    shell is a per-trial count updated as voxels enter and leave.

    Stream B is evaluated on a prefix of its trials while that already proves B below the target:
    the failing trials among the first n are failing trials of all N, so 1 - failures(n) / N
    bounds B's preservation from above. Only when that bound (or the consult rule at it) could
    pass is the prefix doubled, for every shell voxel, up to all N trials; every decision is
    therefore the one the full stream gives, at a fraction of B's evaluations early in growth."""

    method = "monte_carlo"
    FIRST_PREFIX = 1024

    def __init__(self, tm: TrialModel, settings: Settings):
        self.tm, self.settings = tm, settings
        self.sA = tm.model.stream("rank", settings.trials)
        self.sB = tm.model.stream("stop", settings.trials)
        self.uA, self.uB = ShellUnion(settings.trials), ShellUnion(settings.trials)
        self.nB = min(settings.trials, self.FIRST_PREFIX)
        self.cache: dict[int, tuple] = {}
        self.evaluations = 0

    def enter(self, rows: np.ndarray, flat: np.ndarray) -> None:
        if len(rows) == 0:
            return
        fa, fb = self.tm.fail_sets(rows, self.sA, self.sB.window(0, self.nB))
        self.evaluations += len(rows) * (self.settings.trials + self.nB)
        for f, a, b in zip(flat, fa, fb):
            self.cache[int(f)] = (a, [b])
            self.uA.add(a)
            self.uB.add(b)

    def leave(self, flat: np.ndarray) -> None:
        for f in flat:
            a, bs = self.cache.pop(int(f))
            self.uA.remove(a)
            for b in bs:
                self.uB.remove(b)

    def extend(self, n: int) -> None:
        """Evaluate stream B on trials [nB, n) for every voxel in the shell."""
        n = min(int(n), self.settings.trials)
        if n <= self.nB:
            return
        keys = list(self.cache)
        if keys:
            rows = np.stack(np.unravel_index(np.asarray(keys), self.tm.sdf.shape), axis=1)
            for f, b in zip(keys, self.tm.fail_sets(rows, self.sB.window(self.nB, n))):
                self.cache[f][1].append(b)
                self.uB.add(b)
            self.evaluations += len(keys) * (n - self.nB)
        self.nB = n

    def risk(self, flat: np.ndarray) -> np.ndarray:
        return np.fromiter((self.cache[int(f)][0].count for f in flat), dtype=np.float64, count=len(flat))

    @property
    def preservation(self) -> float:
        """B's preservation: exact once B runs on all trials, else an upper bound."""
        return self.uB.estimate

    @property
    def stop_estimate(self) -> tuple[float, int]:
        """B's preservation estimated on the trials evaluated so far, and their number."""
        return (self.nB - self.uB.failures_before(self.nB)) / self.nB, self.nB   # as ShellUnion.estimate

    @property
    def in_sample_rank(self) -> float:
        return self.uA.estimate

    def _passes(self, p_target: float, n_valid: int) -> bool:
        if self.preservation < p_target:
            return False
        return (not self.settings.certify
                or lower_bound(round(self.preservation * n_valid), n_valid, self.settings.confidence)
                >= p_target)

    def ready(self, p_target: float, n_valid: int) -> bool:
        """Consult C when B reaches P* and a sample of C's size at B's rate would certify.
        Both tests increase with B, so failing them at B's upper bound decides for all of B."""
        while self._passes(p_target, n_valid):
            if self.nB >= self.settings.trials:
                return True
            self.extend(2 * self.nB)
        return False

    def finish(self) -> None:
        """B on all trials (for the report when growth ends without consulting C)."""
        self.extend(self.settings.trials)

@dataclass
class Level:
    """One preservation level of a structure's (possibly nested) margin."""

    p_target: float
    margin: np.ndarray            # bool, crop-shaped (everything up to this level)
    shell: np.ndarray
    iterations: int
    converged: bool
    stop_reason: str
    in_sample_rank: float
    in_sample_stop: float
    validation: Certification | None
    certification_rounds: int

    @property
    def certified(self) -> bool:
        return bool(self.validation and self.validation.certified)


def grow(name: str, mask: np.ndarray, grid, model: ErrorModel, p_target, settings: Settings,
         target: np.ndarray | None = None, progress=None, method: str | None = None) -> StructureResult:
    """Plan the margin of one structure (`mask` on the image grid).

    `p_target` is one preservation or a list of nested levels (inner = less strict); each level
    is grown from the previous one and certified on its own. `method` (default: settings.method):
    'monte_carlo' or 'analytic' (margins.analytic: covariance propagation; certification stays
    Monte Carlo, sized as `Settings.validation_count` says for that engine)."""
    method = method or settings.method
    if method != settings.method:       # one switch: the engine also sizes its certification
        settings = replace(settings, method=method)
    targets = sorted(float(p) for p in np.atleast_1d(p_target))
    t0 = time.perf_counter()
    timings = {}
    reach = structure_reach(mask, grid, model, settings)
    crop = make_crop(mask, grid, reach)
    S = np.ascontiguousarray(mask[crop.slices])
    sdf = signed_distance(S, grid.spacing)
    timings["sdf_s"] = time.perf_counter() - t0
    allowed = np.ones(S.shape, dtype=bool)
    region_note = "structure"
    if settings.region == "target" and target is not None:
        from scipy import ndimage
        tgt = target[crop.slices]
        near = ndimage.distance_transform_edt(~tgt, sampling=grid.spacing) <= reach if tgt.any() \
            else np.zeros_like(tgt)
        allowed = near
        region_note = "target"
    tm = TrialModel(model, crop, sdf, grid)

    t1 = time.perf_counter()
    if method == "analytic":
        from .analytic import AnalyticScorer
        scorer = AnalyticScorer(tm, settings, S, sdf)
    else:
        scorer = MonteCarloScorer(tm, settings)
    occupied = S.copy()
    in_shell = shell_mod.initial_shell(occupied, allowed, settings.connectivity)
    shell_idx = np.argwhere(in_shell)                     # rows in flat order
    scorer.enter(shell_idx, np.ravel_multi_index(shell_idx.T, S.shape))
    timings["first_shell_s"] = time.perf_counter() - t1
    history: list[dict] = []
    levels: list[Level] = []
    evaluations = 0
    iteration = 0
    level_start = 0
    while len(levels) < len(targets):
        p_now = targets[len(levels)]
        n_valid = settings.validation_count(p_now)
        validation: Certification | None = None
        rounds = 0
        validated_at = -1
        converged = False
        stop_reason = "max_iterations"
        while True:
            hist = {"iteration": iteration, "level": len(levels), "margin_voxels": int(occupied.sum() - S.sum()),
                    "shell_voxels": int(len(shell_idx)), "preservation_rank": scorer.in_sample_rank}
            history.append(hist)
            ready = len(shell_idx) > 0 and scorer.ready(p_now, n_valid)
            hist["preservation_stop"], hist["stop_trials"] = scorer.stop_estimate
            if progress:
                progress(name, iteration, hist["preservation_stop"], p_now)
            if len(shell_idx) == 0:
                stop_reason = "region_exhausted"
                break
            if ready:
                if not settings.certify:
                    converged, stop_reason = True, "stop_estimate_reached_target"
                    break
                rounds += 1
                tc = time.perf_counter()
                validation = certify(tm, shell_idx, n_valid, len(levels) * 1000 + rounds, p_now,
                                     settings.confidence)
                validated_at = iteration
                timings["certification_s"] = timings.get("certification_s", 0.0) + time.perf_counter() - tc
                evaluations += len(shell_idx) * n_valid
                hist["certification"] = {"round": rounds, "estimate": validation.estimate,
                                         "lower_bound": validation.lower_bound}
                if validation.certified:
                    converged, stop_reason = True, "certified"
                    break
            if iteration >= settings.max_iterations:
                break
            # rank: risk desc, then distance to S asc, then flat index asc (deterministic ties)
            flat = np.ravel_multi_index(shell_idx.T, S.shape)
            order = np.lexsort((flat, sdf[tuple(shell_idx.T)], -scorer.risk(flat)))
            k = max(1, int(math.ceil(settings.add_fraction * len(shell_idx))))
            chosen = shell_idx[order[:k]]
            occupied[tuple(chosen.T)] = True
            in_shell[tuple(chosen.T)] = False
            scorer.leave(flat[order[:k]])
            new = shell_mod.new_neighbours(chosen, occupied, in_shell, allowed, settings.connectivity)
            if len(new):
                in_shell[tuple(new.T)] = True
            scorer.enter(new, np.ravel_multi_index(new.T, S.shape) if len(new) else np.zeros(0, int))
            # the shell's row order does not matter (ranking ties end on the flat index)
            shell_idx = np.concatenate([np.delete(shell_idx, order[:k], axis=0), new.reshape(-1, 3)])
            iteration += 1
        scorer.finish()
        history[-1]["preservation_stop"], history[-1]["stop_trials"] = scorer.stop_estimate
        if validated_at != iteration:
            # Growth ended without certifying this final shell (iteration cap, region exhausted,
            # or certification off): report its independent estimate anyway; nothing decides on it.
            rounds += 1
            tc = time.perf_counter()
            validation = certify(tm, shell_idx, n_valid, len(levels) * 1000 + rounds, p_now,
                                 settings.confidence)
            timings["certification_s"] = timings.get("certification_s", 0.0) + time.perf_counter() - tc
            evaluations += len(shell_idx) * n_valid
        levels.append(Level(p_now, occupied & ~S, shell_idx.copy(), iteration - level_start, converged,
                            stop_reason, scorer.in_sample_rank, scorer.preservation, validation, rounds))
        level_start = iteration
        if not converged:
            break          # an outer level cannot be grown from an inner one that failed
    timings["growth_s"] = time.perf_counter() - t1 - timings.get("certification_s", 0.0)
    last = levels[-1]
    return StructureResult(
        name=name, p_target=targets[-1], crop=crop, margin=last.margin, structure=S, shell=last.shell,
        sdf=sdf, iterations=iteration, converged=last.converged and len(levels) == len(targets),
        stop_reason=last.stop_reason, region=region_note, in_sample_rank=last.in_sample_rank,
        in_sample_stop=last.in_sample_stop, validation=last.validation,
        certification_rounds=sum(lv.certification_rounds for lv in levels), history=history, reach_mm=reach,
        timings=timings, evaluations=evaluations + scorer.evaluations, levels=levels, method=scorer.method,
        targets=targets)


def thickness(result: StructureResult, level: "Level | None" = None) -> tuple[np.ndarray, np.ndarray]:
    """Margin thickness: the distance (mm) to the structure of the drillable voxels that bound the
    margin (the final shell of the result, or of one nested level), and a crop-shaped map giving
    each margin voxel the thickness of its nearest shell voxel."""
    from scipy import ndimage
    shell = result.shell if level is None else level.shell
    margin = result.margin if level is None else level.margin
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
