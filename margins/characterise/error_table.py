"""`margin errors`: what each error source contributes at each structure of a case."""

from __future__ import annotations

from margins.engine.errorstats import source_stats, structure_points
from margins.engine.plan import error_model


def case_error_table(case, n_trials: int = 4000) -> list[dict]:
    """`margin errors`: per structure, each source's and the total error at the structure."""
    model = error_model(case)
    return [{"structure": s.name, "sources": source_stats(model, case.grid, structure_points(s.mask, case.grid),
                                                          n_trials)}
            for s in case.structures]
