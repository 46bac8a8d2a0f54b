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

import functools
import math
from dataclasses import dataclass

import numpy as np

from margins.case.settings import Settings
from margins.core.binomial import lower_bound

from .preservation import FailStore
from .trial import TrialModel


@dataclass
class Certification:
    """One certification round: the structure's preservation on trials no decision has seen.

    Parameters
    ----------
    trials, preserved : int
        Trials of the round, and those in which the structure stays intact.
    estimate : float
        preserved / trials.
    lower_bound : float
        One-sided Clopper-Pearson lower bound at `confidence`.
    confidence : float
        This round's confidence, 1 - alpha / 2^round, so every round's figure holds at the
        case's confidence however many rounds it took.
    certified : bool
        The lower bound reaches the wanted preservation.
    round : int
        The round's number (1 first).
    """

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
            confidence: float, values: np.ndarray | None = None) -> tuple[Certification, np.ndarray | None]:
    """Preservation of the drillable band on the fresh stream C (`stream_round`), with the
    one-sided lower bound at the confidence of certification round `round_`. With `values` (one
    positive number per band voxel), also each trial's largest value among its failing voxels (0
    where none fails), from the same evaluation (the uniform-margin comparison reads it)."""
    stream = tm.model.stream("certify", n, stream_round)
    if values is None:
        worst = None
        failed = int(np.count_nonzero(tm.union_failures(band_idx, stream)))
    else:
        worst = tm.worst(band_idx, stream, values)
        failed = int(np.count_nonzero(worst))
    tm.forget(stream)
    preserved = n - failed
    c = round_confidence(confidence, round_)
    lb = lower_bound(preserved, n, c)
    return Certification(n, preserved, preserved / n, lb, c, lb >= level, round_), worst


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
        self.values: np.ndarray | None = None                # crop-shaped, > 0 on the band: see certify
        self.worst: np.ndarray | None = None                 # per trial of the last round: its largest value
        self.level: float | None = None                      # the level being grown
    def drillable(self) -> np.ndarray:
        """Crop indices of the drillable band now: the band's voxels outside S u M."""
        return np.argwhere(self.band & ~self.occupied)

    def level_done(self) -> None:
        """A level is grown: the next one starts its own certification rounds."""
        self.rounds = 0

    def certify(self, n_valid: int, level: float, stream_round: int) -> Certification:
        """A certification round on the drillable band now; with `values` set, the round's
        per-trial largest value of a failing voxel is kept in `worst`."""
        self.rounds += 1
        band = self.drillable()
        cert, self.worst = certify(self.tm, band, n_valid, stream_round, self.rounds, level, self.settings.confidence,
                                   None if self.values is None else self.values[tuple(band.T)])
        return cert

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

    A voxel's risk (its failing trials on A) is counted when it enters the shell, on A's first
    n_A trials, the same for every shell voxel. While the band fails far more often than allowed,
    a precise ranking buys nothing (the voxels that fail in 20-40 % of the trials where 1 % is
    allowed end up in the margin whatever their exact rank), so with `adaptive_ranking` n_A starts
    at RANK_FIRST and doubles, every shell voxel extended, while it is below
    T min(1, RANK_FACTOR (1 - P*) / f_B), f_B the failure rate B shows on its evaluated trials:
    near the level A ranks on all T trials, as the plain algorithm does.

    On B each kept voxel's failing trials are stored (FailStore); the union is a per-trial count
    updated as voxels join the margin. Every decision on B is taken on an upper bound of B's
    preservation over the drillable band, made only as precise as the decision needs:

    * the failing trials among B's first n are failing trials of all N, so 1 - failures(n) / N
      bounds B from above: B runs on a prefix of its trials (from FIRST_PREFIX, doubling);
    * a union over fewer voxels fails no more often: B is kept for part of the band, the shell's
      riskiest voxels first (by A's count), then the band beyond the shell nearest first, in
      batches that double.

    Both bounds fall as the evaluation is completed, and the consult rule only rises with B, so
    when the rule fails at the bound it fails for B itself: B is completed (more voxels, then more
    trials) only while the rule could pass, and every decision is the one the whole band on all
    of B's trials gives (tests/engine/test_engine_reference.py)."""

    method = "monte_carlo"
    FIRST_PREFIX = 256
    RANK_FIRST = 256
    RANK_FACTOR = 2.0
    BATCH = 4096

    def __init__(self, tm: TrialModel, settings: Settings, occupied: np.ndarray, band: np.ndarray):
        super().__init__(tm, settings, occupied, band)
        T = settings.trials
        self.sA = tm.model.stream("rank", T)
        self.sB = tm.model.stream("stop", T)
        self.windows = prefix_windows(T, self.FIRST_PREFIX)            # B's
        self.windows_A = prefix_windows(T, self.RANK_FIRST)
        self.w = 1                                           # windows of B evaluated so far
        self.wA = 1 if settings.adaptive_ranking else len(self.windows_A)   # ... of A
        self.risk_count = np.zeros(occupied.size, dtype=np.int64)
        self.store = FailStore(occupied.size, T, len(self.windows))
        self.band_kept = False                               # the band beyond the shell is in B
        self.band_queue: np.ndarray | None = None            # ... its voxels still to keep, nearest first
        self.in_shell = np.zeros(occupied.size, dtype=bool)
        self.is_sure = np.zeros(occupied.size, dtype=bool)   # found sure on entry (layered growth)
        self.n_sure = 0                                      # ... and still in the shell
        self.pending: list[np.ndarray] = []                  # shell voxels not yet kept on B

    @property
    def nB(self) -> int:
        return self.windows[self.w - 1][1]

    @property
    def nA(self) -> int:
        """The trials of A every shell voxel is ranked on."""
        return self.windows_A[self.wA - 1][1]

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

    def _shell_queue(self, sure: bool = False) -> np.ndarray:
        """Shell voxels not yet kept on B, the riskiest first (then by flat index); those found
        sure on entry only with `sure` (they join the margin in this iteration)."""
        if not self.pending:
            return np.zeros(0, dtype=np.int64)
        flat = np.unique(np.concatenate(self.pending))
        flat = flat[self.in_shell[flat] & (self.store.slot[flat] == -1)]
        self.pending = [flat]
        if not sure:
            flat = flat[~self.is_sure[flat]]
        return flat[np.lexsort((flat, -self.risk_count[flat], ~self.is_sure[flat]))]

    def _keep_more(self, batch: int, queue: np.ndarray) -> tuple[bool, np.ndarray]:
        """Keep the next `batch` voxels of the band on B: of `queue` (shell voxels, `_shell_queue`),
        then of the band beyond the shell, nearest first. (whether any was kept, the queue left)."""
        if len(queue):
            self._keep(queue[:batch])
            return True, queue[batch:]
        if self.band_kept:
            return False, queue
        if self.band_queue is None:
            flat = np.flatnonzero((self.band & ~self.occupied).ravel())
            self.band_queue = flat[np.lexsort((flat, self.tm.sd.ravel()[flat]))]
        q = self.band_queue
        q = q[~self.occupied.ravel()[q] & (self.store.slot[q] == -1)]
        self._keep(q[:batch])
        self.band_queue = q[batch:]
        if not len(self.band_queue):
            self.band_kept = True
        return True, queue

    def enter(self, rows: np.ndarray, flat: np.ndarray) -> None:
        """Count the new shell voxels' failures on A's first n_A trials. With layered growth, a
        voxel that already surely fails too often on the first SURE_PREFIX trials is marked sure
        (it joins the margin whatever its rank) and is not counted further."""
        if len(rows) == 0:
            return
        flat = np.asarray(flat, dtype=np.int64)
        n = self.nA
        first = min(SURE_PREFIX, n) if self.settings.layered_growth and self.level is not None else n
        count = self.tm.counts(rows, self.sA, (0, first))
        if first < n:
            sure = count >= sure_count(first, self.level)
            rest = ~sure
            if rest.any():
                count[rest] += self.tm.counts(rows[rest], self.sA, (first, n))
            self.is_sure[flat] = sure
            self.n_sure += int(np.count_nonzero(sure))
        self.risk_count[flat] = count
        self.in_shell[flat] = True
        self.pending.append(flat)

    def leave(self, flat: np.ndarray) -> None:
        flat = np.asarray(flat, dtype=np.int64)
        self.in_shell[flat] = False
        self.n_sure -= int(np.count_nonzero(self.is_sure[flat]))
        self.is_sure[flat] = False
        self.store.drop(flat)

    def extend(self) -> None:
        """Evaluate stream B on the next window for every kept voxel."""
        if self.w >= len(self.windows):
            return
        flat = self.store.kept_flat()
        ptr, trials = self.tm.failing(self._rows(flat), self.sB, self.windows[self.w])
        self.store.add(flat, self.w, ptr, trials)
        self.w += 1

    def _rank_target(self) -> int:
        """The trials A should rank on now (class docstring)."""
        T = self.sA.n_trials
        if self.level is None or self.wA >= len(self.windows_A):
            return self.nA
        failures = self.store.failures_before(self.nB)
        if failures == 0:
            return T
        return int(math.ceil(T * min(1.0, self.RANK_FACTOR * (1.0 - self.level) * self.nB / failures)))

    def risk(self, flat: np.ndarray) -> np.ndarray:
        """Failing trials on A's first n_A trials (every shell voxel on the same trials), after
        extending every shell voxel to the trials A should rank on now; infinite for a voxel
        found sure on entry (it ranks first: it joins the margin now)."""
        target = self._rank_target()
        while self.nA < target and self.wA < len(self.windows_A):
            shell = np.flatnonzero(self.in_shell & ~self.is_sure)
            if len(shell):
                self.risk_count[shell] += self.tm.counts(self._rows(shell), self.sA, self.windows_A[self.wA])
            self.wA += 1
        flat = np.asarray(flat, dtype=np.int64)
        return np.where(self.is_sure[flat], np.inf, self.risk_count[flat].astype(np.float64))

    def sure(self, flat: np.ndarray, level: float) -> np.ndarray:
        """Shell voxels whose own failure rate surely exceeds SURE_FACTOR (1 - P*): a binomial test
        of their count on A's n_A trials (or on its first SURE_PREFIX, on entry) at SURE_ALPHA.
        Such a voxel cannot stay drillable in any band that reaches the level (alone it fails more
        often than allowed), so it joins the margin in the plain algorithm too, only later."""
        flat = np.asarray(flat, dtype=np.int64)
        return self.is_sure[flat] | (self.risk_count[flat] >= sure_count(self.nA, level))

    @property
    def preservation(self) -> float:
        """B's preservation over the kept voxels: exact once B runs on the whole band and all
        trials, else an upper bound."""
        return self.store.estimate

    @property
    def stop_estimate(self) -> tuple[float, int]:
        """B's preservation estimated on the trials evaluated so far (over the voxels kept so far:
        an upper bound until the band is complete), and their number."""
        n = self.nB
        return 1.0 - self.store.failures_before(n) / n, n        # as FailStore.estimate

    def in_sample_rank(self, shell: np.ndarray) -> float:
        """A's preservation of the final shell, on the first `rank_trials` of the trials that
        ranked it (optimistic by construction: a diagnostic, decides nothing)."""
        n = self.rank_trials
        return 1.0 - float(np.count_nonzero(self.tm.union_failures(shell, self.sA, (0, n)))) / n

    @property
    def rank_trials(self) -> int:
        """The trials of A the in-sample diagnostic is computed on: those the final shell was
        ranked on, at most IN_SAMPLE_TRIALS."""
        return min(self.nA, IN_SAMPLE_TRIALS)

    def ready(self, level: float, n_valid: int) -> bool:
        """Consult C when B over the band reaches the level and a sample of C's size at B's rate
        would certify. Both tests increase with B, so failing them at an upper bound of B (part of
        the band, a prefix of the trials) decides for all of B (class docstring)."""
        self.level = level
        if self.store.n_kept == 0:                       # a bound worth showing in the history
            self._keep_more(self.BATCH, self._shell_queue(sure=True))
        if self.n_sure:
            return False              # a voxel that surely fails too often cannot stay drillable
        batch = self.BATCH
        queue = None
        while self.passes(self.preservation, level, n_valid):
            if queue is None:
                queue = self._shell_queue()
            kept, queue = self._keep_more(batch, queue)
            if kept:
                batch *= 2
            elif self.w < len(self.windows):
                self.extend()
            else:
                return True
        return False

    def finish(self) -> None:
        """B over the whole band on all trials (for the report when growth ends without consulting C)."""
        queue = self._shell_queue()
        kept = True
        while kept:
            kept, queue = self._keep_more(1 << 62, queue)
        while self.w < len(self.windows):
            self.extend()


SURE_FACTOR = 4.0        # a voxel failing more than this many times the allowed rate ...
SURE_ALPHA = 1e-4        # ... at this significance joins the margin at once (layered growth)
SURE_PREFIX = 64         # the trials of A a new shell voxel is first tested on
IN_SAMPLE_TRIALS = 4096  # the in-sample diagnostic of stream A: on a prefix (it decides nothing)


@functools.lru_cache(maxsize=4096)
def sure_count(n: int, level: float) -> int:
    """The smallest count of failures on n trials that a voxel failing at SURE_FACTOR (1 - level)
    reaches with probability at most SURE_ALPHA."""
    from scipy.stats import binom
    q = min(1.0, SURE_FACTOR * (1.0 - level))
    if q >= 1.0:
        return n + 1
    return int(binom.isf(SURE_ALPHA, n, q)) + 1
