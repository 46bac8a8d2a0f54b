"""The region of interest around one structure, once for every user: its error reach, its crop,
the structure's cells and trial model in the crop, and the drillable band.

The crop is the structure's bounding box grown by the largest plausible error reach (plus the burr
radius and two voxels), clipped to the image. All work for the structure happens in the crop, so
a 512^3 label map with small structures plans in little memory.

`prepare_structure` builds a `StructureRegion` (growth); `case_structure_region` does it for a
structure of a loaded case and turns a structure beyond the robot's reach into the InputError
naming the case file and the structure (memory guard, `margin verify`, `margin trajectory`).
The trial model and the band are built on first use, so the memory guard pays for the reach and
the crop only.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Literal

import numpy as np
from scipy import ndimage

from margins.case.settings import Settings
from margins.core.exceptions import InputError
from margins.core.geometry import Grid

from .errormodel import ErrorModel
from .errorstats import structure_points

if TYPE_CHECKING:
    from margins.case.model import Case, Structure

    from .trial import TrialModel


@dataclass
class Crop:
    lo: np.ndarray          # index box [lo, hi) in the image
    hi: np.ndarray
    grid: Grid              # the crop's own grid (same physical frame)
    extrude: np.ndarray     # (3, 2): image faces the structure touches (it continues beyond them)

    @property
    def slices(self) -> tuple[slice, slice, slice]:
        (a0, a1, a2), (b0, b1, b2) = (int(v) for v in self.lo), (int(v) for v in self.hi)
        return slice(a0, b0), slice(a1, b1), slice(a2, b2)

    @property
    def shape(self) -> tuple[int, int, int]:
        n0, n1, n2 = (int(v) for v in self.hi - self.lo)
        return n0, n1, n2

    def at_image_border(self, image_size) -> np.ndarray:
        """(3, 2): which crop faces are image faces."""
        size = np.asarray(image_size)
        return np.stack([self.lo == 0, self.hi == size], axis=1)


def make_crop(mask: np.ndarray, grid: Grid, reach_mm: float) -> Crop:
    idx = np.argwhere(mask)
    size = np.asarray(grid.size)
    pad = np.ceil(reach_mm / np.asarray(grid.spacing)).astype(int) + 2
    lo = np.maximum(idx.min(0) - pad, 0)
    hi = np.minimum(idx.max(0) + 1 + pad, size)
    touches = np.stack([idx.min(0) == 0, idx.max(0) == size - 1], axis=1)
    crop = Crop(lo, hi, grid.sub_grid(lo, hi), np.zeros((3, 2), dtype=bool))
    # A structure touching an image face may continue beyond the field of view: it is taken to
    # continue straight out (extruded) across that face (documented in the README).
    crop.extrude = crop.at_image_border(size) & touches
    return crop


def structure_reach(mask: np.ndarray, grid, model: ErrorModel, settings: Settings,
                    drillable: np.ndarray | None = None) -> float:
    """Largest plausible error reach (mm) around a structure: the pilot reach at its bounding-box
    corners and centre (those the budget can evaluate - a robot's workspace - and the structure's
    evaluable voxels nearest its centre where some cannot), plus the burr radius and two voxels.
    Where none of the structure is (a robot that cannot reach it), the evaluable voxels of
    `drillable` (the target, with `region: target`) nearest it stand in. It sizes the crop."""
    idx = np.argwhere(mask)
    lo, hi = idx.min(0), idx.max(0)
    corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])],
                       dtype=float)
    probe = grid.index_to_physical(np.vstack([corners, idx.mean(0, keepdims=True)]))
    ok = model.evaluable(probe)
    if not ok.all():
        probe = np.vstack([probe[ok], structure_points(mask, grid, model=model)])
        if not len(probe) and drillable is not None and drillable.any():
            near = np.argwhere(drillable)
            pts = grid.index_to_physical(near.astype(float))
            pts = pts[model.evaluable(pts)]
            centre = grid.index_to_physical(idx.mean(0, keepdims=True))[0]
            probe = pts[np.argsort(np.linalg.norm(pts - centre, axis=1), kind="stable")[:16]]
        if not len(probe):
            raise OutOfReach("it lies wholly outside the workspace of the budget's robot, and so does every "
                             "drillable voxel near it (use region: target with a reachable target)")
    return model.reach_mm(probe) + settings.burr_radius_mm + 2 * max(grid.spacing)


class OutOfReach(ValueError):
    """No voxel of a structure, nor a drillable voxel near it, lies in the budget robot's workspace."""


class StructureRegion:
    """One structure's region: `reach` (mm), `crop`, `S` (the structure in the crop), `allowed`
    (where the drill may target in the crop: everywhere, or within the reach of the target with
    `region: target`), `region` ('structure' or 'target'); on first use the trial model `tm`
    (the structure's cells, its signed distance `tm.sd`), `within_reach` (outside the structure,
    within the reach) and `band` (`within_reach` and `allowed`: the drillable band)."""

    def __init__(self, mask: np.ndarray, grid: Grid, model: ErrorModel, reach: float,
                 target: np.ndarray | None = None) -> None:
        self.grid, self.model, self.reach = grid, model, reach
        self.crop = make_crop(mask, grid, reach)
        self.S = np.ascontiguousarray(mask[self.crop.slices])
        self._target = target

    @cached_property
    def tm(self) -> TrialModel:
        from .trial import TrialModel
        return TrialModel(self.model, self.crop, self.S, self.grid)

    @property
    def region(self) -> Literal["structure", "target"]:
        return "structure" if self._target is None else "target"

    @cached_property
    def allowed(self) -> np.ndarray:
        if self._target is None:
            return np.ones(self.S.shape, dtype=bool)
        tgt = self._target[self.crop.slices]
        if not tgt.any():
            return np.zeros_like(tgt)
        return ndimage.distance_transform_edt(~tgt, sampling=self.grid.spacing) <= self.reach

    @cached_property
    def within_reach(self) -> np.ndarray:
        return ~self.S & (self.tm.sd < self.reach)

    @cached_property
    def band(self) -> np.ndarray:
        return self.allowed & self.within_reach


def prepare_structure(mask: np.ndarray, grid: Grid, model: ErrorModel, settings: Settings,
                      target: np.ndarray | None = None) -> StructureRegion:
    """The region of the structure `mask` (image grid); `target` bounds the drill with `region:
    target` (and stands in for the reach where a robot cannot reach the structure). OutOfReach
    when neither can be evaluated."""
    target = target if settings.region == "target" else None
    return StructureRegion(mask, grid, model, structure_reach(mask, grid, model, settings, target), target)


def case_structure_region(case: Case, structure: Structure, model: ErrorModel,
                          target: np.ndarray | None = None) -> StructureRegion:
    """`prepare_structure` of a structure of a loaded case (`target`: what bounds the drill with
    `region: target`); a structure beyond the robot's reach is the InputError naming the case
    file and the structure."""
    try:
        return prepare_structure(structure.mask, case.grid, model, case.settings, target)
    except OutOfReach as exc:
        i = next(i for i, s in enumerate(case.structures) if s.name == structure.name)
        raise InputError(str(case.path), f"structure '{structure.name}': {exc}", f"structures[{i}]") from None
