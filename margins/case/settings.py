"""The simulation settings: the case file's `simulation:` block, validated, and the engine's settings.

One type from the YAML to the engine: `Settings` is the pydantic model that validates the block,
and the object `margins.engine` reads. Command-line overrides (`--trials`, `--seed`, `--method`)
go through the same validation (`Settings.merged`), so they meet the same bounds and give the same
messages as the file.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from margins.core.binomial import trials_to_certify
from margins.core.exceptions import InputError

from .schema import validate


class Settings(BaseModel):
    """Validated simulation settings: the case file's `simulation:` block (every key optional).

    Parameters
    ----------
    trials : int
        Trials per decision stream (ranking and stopping).
    validation_trials : int, optional
        Trials of each certification round (default: sized to certify the wanted level).
    seed : int
        The seed of every random stream; the same seed gives bit-identical margins.
    add_fraction, max_iterations, connectivity, burr_radius_mm, certify, region, confidence, method
        The growth and certification options (docs/guide/case-file.md).
    compare_uniform, adaptive_ranking, layered_growth
        The uniform-margin comparison, ranking on a prefix of the trials, voxels that surely fail
        joining at once: on by default; every certified figure holds with or without them.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    trials: int = Field(default=20000, ge=100, le=10_000_000)
    validation_trials: int | None = Field(default=None, ge=100, le=100_000_000)
    seed: int = Field(default=0, ge=0, le=2**63 - 1)
    add_fraction: float = Field(default=0.05, gt=0.0, le=1.0)
    max_iterations: int = Field(default=500, ge=1)
    connectivity: Literal[6, 18, 26] = 26
    burr_radius_mm: float = Field(default=0.0, ge=0.0, le=50.0)
    certify: bool = True                   # keep growing until the independent stream certifies
    region: Literal["structure", "target"] = "structure"
    confidence: float = Field(default=0.95, ge=0.5, lt=1.0)   # of the certification's lower bound
    method: Literal["monte_carlo", "analytic"] = "monte_carlo"
    compare_uniform: bool = True           # the report's uniform-margin comparison (margins.engine.uniform)
    adaptive_ranking: bool = True          # rank on a prefix of stream A far from the level (montecarlo)
    layered_growth: bool = True            # voxels that surely fail too often join at once (growth)

    def validation_count(self, level: float) -> int:
        """Independent trials for certification. Default: 50 / (1 - P*), which certifies a margin
        whose true failure rate is 60 % of the allowed one with probability ~0.94 (80 %: ~0.42), and
        for the Monte Carlo engine never fewer than the `trials` its decisions used. The analytic engine decides on no
        trials (`trials` only sets the sample of its error moments), so the level alone sizes its
        certification."""
        if self.validation_trials:
            return int(self.validation_trials)
        need = int(math.ceil(50.0 / (1.0 - level)))
        return need if self.method == "analytic" else int(max(self.trials, need))

    def certifiable(self, level: float) -> bool:
        """Whether the validation trials for `level` can certify it at all (zero failures)."""
        return self.validation_count(level) >= trials_to_certify(level, self.confidence)

    def merged(self, source: str, **overrides) -> Settings:
        """These settings with `overrides` (None values ignored; command-line options), validated
        like the case file: a bad value is the file's message, naming the option it came from."""
        given = {k: v for k, v in overrides.items() if v is not None}
        if not given:
            return self
        try:
            return validate(Settings, {**self.model_dump(), **given}, source, "simulation")
        except InputError as exc:
            key = (exc.field or "").rsplit(".", 1)[-1]
            if key not in given:
                raise
            raise InputError(exc.source, exc.message, f"{exc.field} ({{param:{key}}})") from None
