"""The linearisation checked at run time, for the user's own chain and poses.

The engine sees each source only through its linear form (errormodels.base); sources whose exact
model is nonlinear (the robot's kinematics and compliance, the navigation chain) keep that model
(`exact_displacement`). Before planning, at pilot points of each structure (its centre and up to
15 of its voxels) and on pilot trials, the exact and the linear displacement of every source are
compared: the RMS of their difference relative to the RMS displacement. Above WARN (2 %) the plan
says so (a note, also in the report); above REFUSE (10 %) the case is refused, since the margins
would rest on a model of the error that is not the error.
"""

from __future__ import annotations

import numpy as np

from errormodels.base import ErrorSource
from margins.case.model import Case
from margins.core.exceptions import InputError

from .errormodel import ErrorModel
from .errorstats import structure_points
from .kernel import point_draws

WARN, REFUSE = 0.02, 0.10
PILOT_TRIALS = 200


def source_differences(model: ErrorModel, grid, points: np.ndarray, n_trials: int = PILOT_TRIALS) -> list[float]:
    """Per source: RMS |exact - linear| / RMS |exact| at `points` (P, 3) mm on pilot trials (the
    source's own draws: those it has in the whole model)."""
    vids = grid.linear_ids(np.round(grid.physical_to_index(points)).astype(np.int64))
    out = []
    for sid, src in zip(model.source_ids, model.sources, strict=True):
        if type(src).exact_displacement is ErrorSource.exact_displacement:   # exactly linear
            out.append(0.0)
            continue
        one = ErrorModel([src], model.seed, model.burr, source_ids=[sid])
        stream = one.stream("pilot", n_trials)
        lin = one.displacements(points, stream, vids)
        xi = point_draws(vids, np.arange(n_trials), one.fam, one.colkey, stream.key)
        xis, col = [], 0
        for _, d in src.point_layout():
            xis.append(xi[:, :, col:col + d])
            col += d
        exact = src.exact_displacement(points, stream.theta, xis)
        scale = np.sqrt((exact ** 2).sum(-1).mean())
        out.append(float(np.sqrt(((exact - lin) ** 2).sum(-1).mean()) / scale) if scale > 0 else 0.0)
    return out


def check_case(case: Case, model: ErrorModel, source: str) -> list[str]:
    """Notes for sources above WARN; InputError for the first above REFUSE (naming the source and
    the structure)."""
    notes = []
    for s in case.structures:
        pts = structure_points(s.mask, case.grid, model=model)
        if not len(pts):
            notes.append(f"structure '{s.name}' lies outside the workspace of the budget's robot: the "
                         f"linearisation is not checked there (drillable voxels must be reachable)")
            continue
        for i, (src, rel) in enumerate(zip(model.sources, source_differences(model, case.grid, pts), strict=True)):
            where = f"errors.sources[{i}] ({src.name})"
            if rel > REFUSE:
                raise InputError(source, f"at structure '{s.name}' the linearised model differs from the exact "
                                         f"one by {100 * rel:.1f} % of the RMS error (more than "
                                         f"{100 * REFUSE:g} %): check the chain, its poses and the joint limits",
                                 where)
            if rel > WARN:
                notes.append(f"{where}: at structure '{s.name}' the linearised model differs from the exact one "
                             f"by {100 * rel:.1f} % of the RMS error (above {100 * WARN:g} %)")
    return notes
