"""The Monte Carlo scorer (rank on stream A, decide on stream B) and certification on stream C.

When to consult C is decided on B alone: when B's preservation reaches the level and, with
certification on, when an independent sample of N_C trials showing the same rate would certify
(its Clopper-Pearson bound at B's rate reaches the level). Consulting at B >= level alone fails
almost surely (B sits at the level), and every failed round costs a full evaluation of the shell on
a new stream and adds a chance of a lucky pass; this rule makes the first consultation likely to certify.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from margins.case.settings import Settings
from margins.core.binomial import lower_bound

from .preservation import ShellUnion
from .trial import TrialModel


@dataclass
class Certification:
    trials: int
    preserved: int
    estimate: float
    lower_bound: float
    confidence: float
    certified: bool
    round: int


def certify(trial_model: TrialModel, shell_idx: np.ndarray, n: int, round_: int, level: float,
            confidence: float) -> Certification:
    """Preservation of the shell on the fresh stream C_round, with its one-sided lower bound."""
    stream = trial_model.model.stream("certify", n, round_)
    preserved = int(n - np.count_nonzero(trial_model.union_failures(shell_idx, stream)))
    lb = lower_bound(preserved, n, confidence)
    return Certification(n, preserved, preserved / n, lb, confidence, lb >= level, round_)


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

    def _passes(self, level: float, n_valid: int) -> bool:
        if self.preservation < level:
            return False
        return (not self.settings.certify
                or lower_bound(round(self.preservation * n_valid), n_valid, self.settings.confidence)
                >= level)

    def ready(self, level: float, n_valid: int) -> bool:
        """Consult C when B reaches P* and a sample of C's size at B's rate would certify.
        Both tests increase with B, so failing them at B's upper bound decides for all of B."""
        while self._passes(level, n_valid):
            if self.nB >= self.settings.trials:
                return True
            self.extend(2 * self.nB)
        return False

    def finish(self) -> None:
        """B on all trials (for the report when growth ends without consulting C)."""
        self.extend(self.settings.trials)
