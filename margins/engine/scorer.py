"""What `growth.grow` asks of an engine: the `Scorer` protocol, met by the Monte Carlo scorer
(margins.engine.montecarlo) and the analytic one (margins.engine.analytic).

A scorer holds the drillable band around the structure and, for the voxels of the shell the
growth ranks, how often drilling each one destroys the structure. The growth tells it which
voxels enter the shell and which join the margin, asks for each shell voxel's risk and for the
preservation of the band as it stands, and has it certify the band on trials of its own.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from .montecarlo import Certification


@runtime_checkable
class Scorer(Protocol):
    method: str                      # 'monte_carlo' or 'analytic', as the report names it
    band: np.ndarray                 # crop-shaped bool: the voxels within the error reach
    occupied: np.ndarray             # crop-shaped bool: structure and margin (the growth updates it)
    level: float | None              # the wanted preservation being grown
    values: np.ndarray | None        # crop-shaped distance bins of the uniform comparison (or None)
    worst: np.ndarray | None         # per trial of the last certification round: its largest value

    def enter(self, rows: np.ndarray, flat: np.ndarray) -> None:
        """Voxels (crop rows and flat indices) enter the shell."""

    def leave(self, flat: np.ndarray) -> None:
        """Shell voxels join the margin: the drill no longer targets them."""

    def risk(self, flat: np.ndarray) -> np.ndarray:
        """Each shell voxel's estimated failure rate if it stays drillable (the ranking key)."""

    def sure(self, flat: np.ndarray, level: float) -> np.ndarray:
        """Shell voxels that surely fail too often for `level` (they join the margin at once)."""

    @property
    def preservation(self) -> float:
        """The estimated preservation of the drillable band now (the stop decision's figure)."""

    @property
    def stop_estimate(self) -> tuple[float, int | None]:
        """(preservation, trials it rests on; None for the analytic engine)."""

    @property
    def rank_trials(self) -> int | None:
        """Trials the ranking used (None: the analytic engine ranks on none)."""

    @property
    def evaluations(self) -> int:
        """Point-trial evaluations so far (the benchmarks' work figure)."""

    def in_sample_rank(self, shell: np.ndarray) -> float:
        """The ranking's own preservation of the final shell (reported, never decided on)."""

    def ready(self, level: float, n_valid: int) -> bool:
        """Whether the band is worth a certification round of `n_valid` trials for `level`."""

    def certify(self, n_valid: int, level: float, stream_round: int) -> Certification:
        """A certification round on trials no decision has seen."""

    def level_done(self) -> None:
        """A nested level is grown; the next starts its own certification rounds."""

    def finish(self) -> None:
        """Release what the growth no longer needs."""
