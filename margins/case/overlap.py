"""The target against the structures: what of it can be drilled at all.

The target is the bone planned for removal; a plan never drills a structure (the trimmed target
is the target minus every structure and margin, margins.engine.plan). So:

* target voxels inside a structure are a warning note naming each structure, with its count and
  volume: they stay in the bone (out of target_trimmed.nii.gz) whatever the margins;
* a target lying wholly inside the structures leaves nothing to drill: the case is refused
  (InputError on the field `target`, naming the structures), before any long work. It is nearly
  always a case-file mistake (the target given a structure's label or mask).

`load_case` calls `target_overlap` right after it reads the target, so `margin check`, `margin
plan` (margins.service.prepare) and every other command that loads a case see the same note or
refusal. What only the plan can say - nothing left to drill once the margins are cut away, a
structure with no margin because the target is out of its error reach - is
margins.engine.plan.target_notes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from margins.core.exceptions import InputError
from margins.core.geometry import Grid


class _Structure(Protocol):
    name: str
    mask: np.ndarray


def _mm3(n: int, grid: Grid) -> str:
    return f"{n * grid.voxel_volume_mm3:.2f} mm³"


def target_overlap(target: np.ndarray, structures: Sequence[_Structure], grid: Grid, source: str) -> list[str]:
    """The note of a target that overlaps structures; refuses one that lies wholly inside them.

    Parameters
    ----------
    target : numpy.ndarray
        bool on the CT's grid: the case's target.
    structures : sequence of Structure
        The case's structures (name and mask on the same grid).
    grid : Grid
        The CT's grid (volumes).
    source : str
        The case file, as messages name it.

    Returns
    -------
    list of str
        One note (a WARNING) when some target voxels lie inside structures: how many, their
        volume, each structure with its share (and "the whole structure" when the target holds
        all of it), and what is left to plan; [] when none does.

    Raises
    ------
    InputError
        On the field `target`, when every target voxel lies inside a structure: nothing is left
        to drill.
    """
    total = int(np.count_nonzero(target))
    inside = np.zeros(target.shape, dtype=bool)
    shares = []
    for s in structures:
        both = target & s.mask
        n = int(np.count_nonzero(both))
        if n:
            inside |= both
            shares.append((s, n, n == int(np.count_nonzero(s.mask))))
    if not shares:
        return []
    n_inside = int(np.count_nonzero(inside))
    if len(shares) == 1:
        s, n, whole = shares[0]
        where = f"structure '{s.name}'" + (" (the whole structure)" if whole else "")
    else:
        where = "structures " + ", ".join(f"'{s.name}' ({n} voxels, {_mm3(n, grid)}"
                                          + (", the whole structure)" if whole else ")") for s, n, whole in shares)
    if n_inside == total:
        same = next((s for s, n, whole in shares if whole and n == total), None)
        what = (f"it is structure '{same.name}' itself (the same {total} voxels, {_mm3(total, grid)})" if same else
                f"all its {total} voxels ({_mm3(total, grid)}) lie inside {where}")
        raise InputError(source, f"{what}: nothing is left to drill, since a plan never drills a structure; the "
                                 "target is the bone planned for removal (is it given a structure's label or mask?)",
                         "target")
    return [f"{source}: target: WARNING: {n_inside} of its {total} voxels ({_mm3(n_inside, grid)}) lie inside "
            f"{where}; a plan never drills a structure, so they stay in the bone (out of target_trimmed.nii.gz) "
            f"and the plan works on the other {total - n_inside} ({_mm3(total - n_inside, grid)}); check that the target "
            "and the structures are segmented apart"]
