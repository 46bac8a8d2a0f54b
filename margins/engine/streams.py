"""Random streams: reproducible, order-free, and independent between decisions.

* Shared (per-trial) parameters come from numpy's Philox seeded by (seed, stream, source index).
* Per-point draws are a counter-based hash of (stream key, voxel id, trial, column key): any voxel's
  draws can be made in any order, on any thread, and are the same every time (common random
  numbers). The hash is splitmix64's finaliser chained over the counters; uniforms use its top
  53 bits and never hit 0 or 1.

Stream names: ``rank`` (A, orders the shell by risk), ``stop`` (B, decides stopping),
``certify`` round r (C_r, certification; fresh for each round), ``pilot`` (error reach),
``verify`` (`margin verify`: a plan made elsewhere, independent of every planning decision;
`margin trajectory` certifies tunnels on it), ``trajectory-rank`` (ranks a search's entries),
``trajectory-select`` (compares its finalists).
"""

from __future__ import annotations

import numpy as np

MASK = (1 << 64) - 1
GOLDEN = 0x9E3779B97F4A7C15
M1 = 0xBF58476D1CE4E5B9
M2 = 0x94D049BB133111EB

STREAM_CODES = {"rank": 1, "stop": 2, "pilot": 3, "verify": 4, "trajectory-rank": 5, "trajectory-select": 6,
                "certify": 1000}


def mix64(x: int) -> int:
    """splitmix64 finaliser on a Python int (the same function the kernel uses on uint64)."""
    x &= MASK
    x = ((x ^ (x >> 30)) * M1) & MASK
    x = ((x ^ (x >> 27)) * M2) & MASK
    return x ^ (x >> 31)


def stream_code(stream: str, round_: int = 0) -> int:
    return STREAM_CODES[stream] + (round_ if stream == "certify" else 0)


def stream_key(seed: int, stream: str, round_: int = 0) -> int:
    """Key of a per-point stream."""
    return mix64(mix64(int(seed) * GOLDEN + 0x1234567) ^ (stream_code(stream, round_) * M1))


def column_key(source_index: int, term_index: int, column: int) -> int:
    """Key of one column of one per-point term of one source (independent of the stream)."""
    return mix64(mix64(mix64(source_index + 1) + term_index * GOLDEN) + column * M2)


def shared_rng(seed: int, stream: str, source_index: int, round_: int = 0) -> np.random.Generator:
    """Generator of one source's per-trial parameters in one stream."""
    ss = np.random.SeedSequence([int(seed), stream_code(stream, round_), int(source_index)])
    return np.random.Generator(np.random.Philox(ss))
