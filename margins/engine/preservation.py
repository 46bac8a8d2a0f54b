"""Preservation bookkeeping: failing-trial sets and their union over the shell.

A structure is preserved in a trial when no shell voxel, targeted, damages it. The union over
the shell is kept as a per-trial count of failing shell voxels, so voxels can enter and leave the
shell and the union stays exact without re-simulating anything.
"""

from __future__ import annotations

import numpy as np


class FailSet:
    """The failing trials of one voxel among trials [offset, offset + n): sorted int32 indices
    relative to `offset`, or a packed bitset when denser."""

    __slots__ = ("n", "offset", "_idx", "_bits", "count")

    def __init__(self, indices: np.ndarray, n: int, offset: int = 0):
        self.n = int(n)
        self.offset = int(offset)
        self.count = int(len(indices))
        if self.count * 32 > self.n:  # denser than 1 in 32: a bitset is smaller
            row = np.zeros(self.n, dtype=np.bool_)
            row[indices] = True
            self._bits, self._idx = np.packbits(row), None
        else:
            self._bits, self._idx = None, np.asarray(indices, dtype=np.int32)

    @classmethod
    def from_row(cls, row: np.ndarray, offset: int = 0) -> "FailSet":
        return cls(np.flatnonzero(row), len(row), offset)


class ShellUnion:
    """Per-trial number of failing shell voxels; a trial fails when its count is positive."""

    def __init__(self, n_trials: int):
        self.counts = np.zeros(n_trials, dtype=np.int32)

    def add(self, fs: FailSet) -> None:
        part = self.counts[fs.offset:fs.offset + fs.n]
        if fs._bits is not None:      # dense: add the unpacked row (no index list needed)
            part += np.unpackbits(fs._bits, count=fs.n)
        else:
            part[fs._idx] += 1

    def remove(self, fs: FailSet) -> None:
        part = self.counts[fs.offset:fs.offset + fs.n]
        if fs._bits is not None:
            part -= np.unpackbits(fs._bits, count=fs.n)
        else:
            part[fs._idx] -= 1

    def failures_before(self, n: int) -> int:
        """Failing trials among the first n."""
        return int(np.count_nonzero(self.counts[:n]))

    @property
    def failures(self) -> int:
        return int(np.count_nonzero(self.counts))

    @property
    def preserved(self) -> int:
        return len(self.counts) - self.failures

    @property
    def estimate(self) -> float:
        return self.preserved / len(self.counts)
