"""Preservation bookkeeping: the failing trials of many voxels, and their union.

A structure is preserved in a trial when no drillable voxel, targeted, damages it. `FailStore`
keeps, for the voxels of one stream that can still be drilled, their failing trials window by
window (a stream is evaluated on growing prefixes), and the union as a per-trial count of failing
kept voxels, so voxels can be dropped (when they join the margin) and the union stays exact
without re-simulating anything. Storage is flat: one append-only int32 array of trial numbers,
each voxel's trials of one window contiguous in it, located through a slot per crop voxel; dead
entries are compacted away when they are the majority.
"""

from __future__ import annotations

import numpy as np


def ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Concatenation of arange(s, s + n) for every (s, n)."""
    lengths = np.asarray(lengths, dtype=np.int64)
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    shift = np.repeat(np.asarray(starts, dtype=np.int64) - (np.cumsum(lengths) - lengths), lengths)
    return shift + np.arange(total, dtype=np.int64)


class FailStore:
    """Failing trials per voxel and window on one stream; `counts[k]` = kept voxels failing in k."""

    def __init__(self, n_voxels: int, n_trials: int, n_windows: int):
        self.slot = np.full(n_voxels, -1, dtype=np.int64)      # crop flat index -> slot
        self.counts = np.zeros(n_trials, dtype=np.int32)
        self.W = n_windows
        self.flat = np.zeros(0, dtype=np.int64)                 # slot -> crop flat index
        self.alive = np.zeros(0, dtype=bool)
        self.start = np.zeros((0, n_windows), dtype=np.int64)
        self.length = np.zeros((0, n_windows), dtype=np.int32)
        self.entries = np.zeros(0, dtype=np.int32)
        self.used = 0                                           # entries written
        self.dead = 0                                           # entries of dropped voxels
        self.n_slots = 0

    def _grow(self, slots: int, entries: int) -> None:
        if slots > len(self.flat):
            cap = max(slots, 2 * len(self.flat), 1024)
            for name in ("flat", "alive", "start", "length"):
                old = getattr(self, name)
                new = np.zeros((cap,) + old.shape[1:], dtype=old.dtype)
                new[:len(old)] = old
                setattr(self, name, new)
        if entries > len(self.entries):
            new = np.zeros(max(entries, 2 * len(self.entries), 1 << 16), dtype=np.int32)
            new[:self.used] = self.entries[:self.used]
            self.entries = new

    def kept(self, flat: np.ndarray) -> np.ndarray:
        """Which of these voxels are kept (added and not dropped)."""
        s = self.slot[np.asarray(flat, dtype=np.int64)]
        return s >= 0

    @property
    def n_kept(self) -> int:
        """Voxels kept (added and not dropped)."""
        return int(np.count_nonzero(self.alive[:self.n_slots]))

    def kept_flat(self) -> np.ndarray:
        """Crop flat indices of every kept voxel."""
        return self.flat[:self.n_slots][self.alive[:self.n_slots]]

    def add(self, flat: np.ndarray, window: int, ptr: np.ndarray, trials: np.ndarray) -> None:
        """Record window `window` of voxels `flat` (new ones get a slot): their failing trials as
        CSR (ptr, trials), trial numbers of the stream."""
        flat = np.asarray(flat, dtype=np.int64)
        if len(flat) == 0:
            return
        new = self.slot[flat] == -1                             # (-2: dropped, never again)
        n_new = int(new.sum())
        self._grow(self.n_slots + n_new, self.used + len(trials))
        if n_new:
            ids = np.arange(self.n_slots, self.n_slots + n_new)
            self.slot[flat[new]] = ids
            self.flat[ids] = flat[new]
            self.alive[ids] = True
            self.n_slots += n_new
        slots = self.slot[flat]
        self.start[slots, window] = self.used + np.asarray(ptr[:-1], dtype=np.int64)
        self.length[slots, window] = np.diff(ptr)
        self.entries[self.used:self.used + len(trials)] = trials
        self.used += len(trials)
        if len(trials):
            self.counts += np.bincount(trials, minlength=len(self.counts)).astype(np.int32)

    def trials_of(self, slots: np.ndarray) -> np.ndarray:
        """Every recorded failing trial of these slots (all windows), concatenated."""
        if len(slots) == 0:
            return np.zeros(0, dtype=np.int32)
        return self.entries[ranges(self.start[slots].ravel(), self.length[slots].ravel())]

    def drop(self, flat: np.ndarray) -> None:
        """Drop voxels (they joined the margin): their trials leave the union."""
        slots = self.slot[np.asarray(flat, dtype=np.int64)]
        slots = slots[slots >= 0]
        if len(slots) == 0:
            return
        trials = self.trials_of(slots)
        if len(trials):
            self.counts -= np.bincount(trials, minlength=len(self.counts)).astype(np.int32)
        self.dead += len(trials)
        self.alive[slots] = False
        self.slot[self.flat[slots]] = -2                        # dropped for good
        if self.dead > (1 << 20) and 2 * self.dead > self.used:
            self._compact()

    def _compact(self) -> None:
        live = np.flatnonzero(self.alive[:self.n_slots])
        lengths = self.length[live]
        entries = self.entries[ranges(self.start[live].ravel(), lengths.ravel())]
        starts = (np.cumsum(lengths.ravel()) - lengths.ravel()).reshape(lengths.shape)
        self.start[live] = starts
        self.entries = np.zeros(max(len(entries), 1 << 16), dtype=np.int32)
        self.entries[:len(entries)] = entries
        self.used, self.dead = len(entries), 0

    def failures_before(self, n: int) -> int:
        """Failing trials among the first n."""
        return int(np.count_nonzero(self.counts[:n]))

    @property
    def failures(self) -> int:
        return int(np.count_nonzero(self.counts))

    @property
    def estimate(self) -> float:
        return 1.0 - self.failures / len(self.counts)
