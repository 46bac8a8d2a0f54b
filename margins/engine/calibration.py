"""Is a case inside what its budget was calibrated for?

A preset may say what it was calibrated to (`calibration:` in the budget file, margins.case.budget):
the simulated mean free-space tip error its figures reproduce (the bone-attached preset: 0.3-0.5 mm,
the published system's measured accuracy) and the geometry that holds for (targets below the robot
base, inside the fiducials' hull...). Before planning, the mean error |e| of the whole budget is
simulated at each structure (its centre and up to 15 of its voxels, pilot trials); where it falls
outside the range, the plan says so in a note and in the report: the margins still follow the
model, but the model's figures were not validated for this geometry.
"""

from __future__ import annotations

import numpy as np

from .errormodel import ErrorModel
from .errorstats import structure_points

PILOT_TRIALS = 2000


def calibration_rows(case, model: ErrorModel, n_trials: int = PILOT_TRIALS) -> list[dict]:
    """Per structure: the mean |e| (mm) of the whole budget there and whether it is in the budget's
    calibrated range; [] when the budget states none."""
    cal = case.budget.calibration
    if cal is None:
        return []
    stream = model.stream("pilot", n_trials)
    lo, hi = cal.mean_error_mm
    rows = []
    for s in case.structures:
        pts = structure_points(s.mask, case.grid, model=model)
        if not len(pts):                 # beyond the robot's reach: no figure, and not calibrated
            rows.append({"structure": s.name, "mean_error_mm": None, "range_mm": [lo, hi], "within": False})
            continue
        vids = case.grid.linear_ids(np.round(case.grid.physical_to_index(pts)).astype(np.int64))
        mean = float(np.linalg.norm(model.displacements(pts, stream, vids), axis=2).mean())
        rows.append({"structure": s.name, "mean_error_mm": round(mean, 4), "range_mm": [lo, hi],
                     "within": bool(lo <= mean <= hi)})
    return rows


def calibration_notes(rows: list[dict], cal, source: str) -> list[str]:
    """One note per structure outside the calibrated range, naming the range and its geometry."""
    notes = []
    for r in rows:
        if r["within"]:
            continue
        lo, hi = r["range_mm"]
        if r["mean_error_mm"] is None:
            notes.append(f"{source}: calibration: structure '{r['structure']}' lies outside the robot's workspace: "
                         f"no error figure there, and the budget's calibration ({lo:g}-{hi:g} mm) does not cover it")
            continue
        side = "above" if r["mean_error_mm"] > hi else "below"
        notes.append(f"{source}: calibration: at structure '{r['structure']}' the simulated mean tip error is "
                     f"{r['mean_error_mm']:.3f} mm, {side} the {lo:g}-{hi:g} mm the budget was calibrated for"
                     + (f" ({cal.reference})" if cal.reference else "")
                     + ": this geometry differs from the calibrated one"
                     + (f" ({cal.geometry})" if cal.geometry else "")
                     + "; the margins follow the model, whose figures were not validated here")
    return notes
