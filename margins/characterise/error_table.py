"""`margin errors`: what each error source contributes at each structure of a case."""

from __future__ import annotations

from margins.engine.calibration import calibration_rows
from margins.engine.errorstats import source_stats, structure_points
from margins.engine.plan import error_model


def case_error_table(case, n_trials: int = 4000) -> list[dict]:
    """`margin errors`: per structure, each source's and the total error at the structure, and
    the budget's calibration check there (None when the budget states no calibration)."""
    model = error_model(case)
    cal = {r["structure"]: r for r in calibration_rows(case, model)}
    out = []
    for s in case.structures:
        pts = structure_points(s.mask, case.grid, model=model)
        out.append({"structure": s.name, "calibration": cal.get(s.name),
                    "sources": source_stats(model, case.grid, pts, n_trials) if len(pts) else []})
    return out
