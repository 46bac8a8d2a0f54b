"""The Monte Carlo scorer (rank on stream A, decide on stream B) and certification on stream C.

What is certified is the *drillable band*: every voxel of the region outside S u M within the
error reach of S (docs/method.md, section 2), not only the shell. Stream B decides on the same
band, so stopping and certifying look at the same event; the band beyond the shell joins B only
when B over the shell alone (an upper bound of B over the band: a union only grows) could pass.

One confidence for the whole growth: the r-th certification round of a level is at level
1 - alpha / 2^r (alpha = 1 - confidence), so the rounds' error rates add up to less than alpha and
"certified at 95 %" holds for the plan, however many rounds it took.

When to consult C is decided on B alone: when B's preservation reaches the level and, with
certification on, when an independent sample of N_C trials showing the same rate would certify
(its Clopper-Pearson bound, at the next round's confidence, reaches the level). Consulting at
B >= level alone fails almost surely (B sits at the level), and every failed round costs a band
evaluation on a new stream and a share of alpha.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from margins.case.settings import Settings
from margins.core.binomial import lower_bound

from .preservation import FailStore
from .trial import TrialModel


@dataclass
class Certification:
    trials: int
    preserved: int
    estimate: float
    lower_bound: float
    confidence: float            # the confidence of this round's bound (round r: 1 - alpha / 2^r)
    certified: bool
    round: int


def round_confidence(confidence: float, round_: int) -> float:
    """The confidence of certification round `round_` (1, 2, ...) of one level."""
    return 1.0 - (1.0 - confidence) / 2.0 ** round_


def certify(tm: TrialModel, band_idx: np.ndarray, n: int, stream_round: int, round_: int, level: float,
            confidence: float) -> Certification:
    """Preservation of the drillable band on the fresh stream C (`stream_round`), with the
    one-sided lower bound at the confidence of certification round `round_`."""
    stream = tm.model.stream("certify", n, stream_round)
    preserved = int(n - np.count_nonzero(tm.union_failures(band_idx, stream)))
    tm.forget(stream)
    c = round_confidence(confidence, round_)
    lb = lower_bound(preserved, n, c)
    return Certification(n, preserved, preserved / n, lb, c, lb >= level, round_)


def prefix_windows(n_trials: int, first: int) -> list[tuple[int, int]]:
    """[0, first), [first, 2 first), [2 first, 4 first), ... up to n_trials: B's growing prefix."""
    out, a, b = [], 0, min(n_trials, first)
    while a < n_trials:
        out.append((a, b))
        a, b = b, min(n_trials, 2 * b)
    return out


class BandScorer:
    """What both engines share: the drillable band and its certification rounds."""

    def __init__(self, tm: TrialModel, settings: Settings, occupied: np.ndarray, band: np.ndarray):
        self.tm, self.settings = tm, settings
        self.occupied, self.band = occupied, band           # S u M (updated by the engine), reach
        self.rounds = 0                                      # certification rounds of this level

    def drillable(self) -> np.ndarray:
        """Crop indices of the drillable band now: the band's voxels outside S u M."""
        return np.argwhere(self.band & ~self.occupied)

    def level_done(self) -> None:
        """A level is grown: the next one starts its own certification rounds."""
        self.rounds = 0

    def certify(self, n_valid: int, level: float, stream_round: int) -> Certification:
        self.rounds += 1
        return certify(self.tm, self.drillable(), n_valid, stream_round, self.rounds, level,
                       self.settings.confidence)

    @property
    def evaluations(self) -> int:
        return self.tm.evaluations

    def passes(self, preservation: float, level: float, n_valid: int) -> bool:
        """The consult rule: `preservation` reaches the level and, with certification on, an
        independent sample of C's size (`n_valid`) at that rate would certify at the next round's
        confidence."""
        if preservation < level:
            return False
        c = round_confidence(self.settings.confidence, self.rounds + 1)
        return not self.settings.certify or lower_bound(round(preservation * n_valid), n_valid, c) >= level


class MonteCarloScorer(BandScorer):
    """Risk and preservation from Monte Carlo trials: rank on stream A, decide on stream B.

    A voxel's risk (its failing trials on A) is counted once, when it enters the shell. On B each
    kept voxel's failing trials are stored (FailStore); the union is a per-trial count updated as
    voxels join the margin.

    Stream B is evaluated on a prefix of its trials while that already proves B below the level:
    the failing trials among the first n are failing trials of all N, so 1 - failures(n) / N
    bounds B's preservation from above. Only when that bound (or the consult rule at it) could
    pass is the prefix doubled, for every kept voxel, up to all N trials; every decision is
    therefore the one the full stream gives."""

    method = "monte_carlo"
    FIRST_PREFIX = 1024

    def __init__(self, tm: TrialModel, settings: Settings, occupied: np.ndarray, band: np.ndarray):
        super().__init__(tm, settings, occupied, band)
        T = settings.trials
        self.sA = tm.model.stream("rank", T)
        self.sB = tm.model.stream("stop", T)
        self.windows = prefix_windows(T, self.FIRST_PREFIX)
        self.w = 1                                           # windows of B evaluated so far
        self.risk_count = np.zeros(occupied.size, dtype=np.int64)
        self.store = FailStore(occupied.size, T, len(self.windows))
        self.band_kept = False                               # the band beyond the shell is in B

    @property
    def nB(self) -> int:
        return self.windows[self.w - 1][1]

    def _rows(self, flat: np.ndarray) -> np.ndarray:
        return np.stack(np.unravel_index(np.asarray(flat, dtype=np.int64), self.occupied.shape), axis=1)

    def _keep(self, flat: np.ndarray) -> None:
        """Evaluate B on every window so far for voxels not yet kept."""
        flat = np.asarray(flat, dtype=np.int64)
        flat = flat[self.store.slot[flat] == -1]
        if len(flat) == 0:
            return
        for w, (ptr, trials) in enumerate(self.tm.failing_windows(self._rows(flat), self.sB, self.windows[:self.w])):
            self.store.add(flat, w, ptr, trials)

    def enter(self, rows: np.ndarray, flat: np.ndarray) -> None:
        if len(rows) == 0:
            return
        self.risk_count[flat] = self.tm.counts(rows, self.sA)
        self._keep(flat)

    def leave(self, flat: np.ndarray) -> None:
        self.store.drop(flat)

    def include_band(self) -> None:
        if not self.band_kept:
            self._keep(np.flatnonzero((self.band & ~self.occupied).ravel()))
            self.band_kept = True

    def extend(self) -> None:
        """Evaluate stream B on the next window for every kept voxel."""
        if self.w >= len(self.windows):
            return
        flat = self.store.kept_flat()
        ptr, trials = self.tm.failing(self._rows(flat), self.sB, self.windows[self.w])
        self.store.add(flat, self.w, ptr, trials)
        self.w += 1

    def risk(self, flat: np.ndarray) -> np.ndarray:
        return self.risk_count[np.asarray(flat, dtype=np.int64)].astype(np.float64)

    @property
    def preservation(self) -> float:
        """B's preservation over the kept voxels: exact once B runs on all trials, else an upper bound."""
        return self.store.estimate

    @property
    def stop_estimate(self) -> tuple[float, int]:
        """B's preservation estimated on the trials evaluated so far, and their number."""
        n = self.nB
        return 1.0 - self.store.failures_before(n) / n, n        # as FailStore.estimate

    def in_sample_rank(self, shell: np.ndarray) -> float:
        """A's preservation of the final shell, on the trials that ranked it (optimistic by
        construction: a diagnostic, decides nothing)."""
        return 1.0 - float(np.count_nonzero(self.tm.union_failures(shell, self.sA))) / self.sA.n_trials

    def ready(self, level: float, n_valid: int) -> bool:
        """Consult C when B over the band reaches the level and a sample of C's size at B's rate
        would certify. Both tests increase with B, so failing them at an upper bound of B (the
        shell alone, a prefix of the trials) decides for all of B."""
        while self.passes(self.preservation, level, n_valid):
            if not self.band_kept:
                self.include_band()
            elif self.w < len(self.windows):
                self.extend()
            else:
                return True
        return False

    def finish(self) -> None:
        """B over the whole band on all trials (for the report when growth ends without consulting C)."""
        self.include_band()
        while self.w < len(self.windows):
            self.extend()
