"""What only a finished plan can say about its target (the case's own checks are margins.case.overlap).

* Nothing left to drill: the structures and their margins cover the whole target, so
  target_trimmed.nii.gz is empty. Every structure may be certified, but the plan removes no bone:
  a WARNING note, and the plan is not a success (`nothing_to_drill`; `margin plan` exits 3, as for
  a structure not certified).
* A structure out of reach: with `region: target` a structure no voxel of the drillable target
  (the target outside every structure) comes within its error reach of gets a margin of 0 voxels.
  That is right, not an error - drilling the target cannot touch it - and a note says so, so a
  0-voxel margin is never left unexplained.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .plan import PlanResult


def nothing_to_drill(plan: PlanResult) -> bool:
    """The case has a target and the plan's structures and margins cover all of it."""
    trimmed = plan.target_trimmed
    return trimmed is not None and not trimmed.any()


def target_notes(plan: PlanResult) -> list[str]:
    """The notes of a plan's target: nothing left to drill (a WARNING), and one per structure whose
    margin is 0 voxels because the drillable target lies beyond its error reach (`region: target`).
    [] without a target."""
    case = plan.case
    if case.target is None:
        return []
    vv = case.grid.voxel_volume_mm3
    notes = []
    if nothing_to_drill(plan):
        n = int(np.count_nonzero(case.target))
        notes.append(f"target: WARNING: nothing is left to drill: the structures and their margins cover all "
                     f"{n} voxels ({n * vv:.2f} mm³) of the target (target_trimmed.nii.gz is empty); the plan removes "
                     "no bone")
    structures = np.zeros(case.grid.size, dtype=bool)
    for p in plan.structures:
        structures |= p.structure.mask
    drillable = case.target & ~structures
    for p in plan.structures:
        r = p.result
        if r.region != "target" or r.margin.any():
            continue
        near = drillable[r.crop.slices] & (r.sdf < r.reach_mm)      # the engine's band, on the drillable target
        if near.any():
            continue                                               # in reach: it needed no margin
        inside = drillable[r.crop.slices]
        where = (f"the nearest lies {float(r.sdf[inside].min()):.2f} mm from it" if inside.any() else
                 "none even within the crop planned around it")
        notes.append(f"{p.structure.name}: margin of 0 voxels: out of reach - no voxel of the target outside the "
                     f"structures lies within its error reach ({r.reach_mm:.2f} mm; {where}), so drilling the target "
                     "cannot touch it (region: target); it needs no margin, which is not an error")
    return notes
