"""Small synthetic geometries and a budget builder shared by the engine tests."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
from scipy import ndimage

from errormodels.base import SourceContext
from errormodels.generic import Gaussian, GaussianConfig, Uniform, UniformConfig
from margins.core.geometry import Grid
from margins.engine.errormodel import ErrorModel

IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def cube_grid(n, h, direction=IDENTITY) -> Grid:
    n = (n, n, n) if np.isscalar(n) else tuple(n)
    h = (h, h, h) if np.isscalar(h) else tuple(h)
    origin = tuple(-0.5 * (ni - 1) * hi for ni, hi in zip(n, h, strict=True))
    return Grid(n, h, origin, direction)


def points_of(grid: Grid) -> np.ndarray:
    idx = np.indices(grid.size).transpose(1, 2, 3, 0).reshape(-1, 3)
    return grid.index_to_physical(idx).reshape(*grid.size, 3)


def sphere(grid: Grid, radius: float, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    return np.linalg.norm(points_of(grid) - np.asarray(centre), axis=-1) <= radius


def gaussian(sigma, coupling, grid) -> Gaussian:
    return Gaussian(GaussianConfig(type="gaussian", sigma_mm=sigma, coupling=coupling), SourceContext(grid))


def uniform(hw, coupling, grid) -> Uniform:
    return Uniform(UniformConfig(type="uniform", half_width_mm=hw, coupling=coupling), SourceContext(grid))


def model(sources, seed=0, burr=0.0) -> ErrorModel:
    return ErrorModel(sources, seed=seed, burr_radius=burr)


def cell_sdf(mask: np.ndarray, spacing) -> np.ndarray:
    """The documented signed distance, computed independently of margins.engine.cells: on a lattice
    of half voxels the closed union of labelled cells is the 3x3x3 dilation of their centres, and
    the nearest point of that union to a cell centre is a lattice point, so scipy's EDT of the
    lattice, read at the centres, is the exact distance. Negative inside."""
    spacing = np.asarray(spacing, float)

    def to_union(sites):
        n = np.asarray(sites.shape)
        up = np.zeros(tuple(2 * n + 1), bool)
        up[1::2, 1::2, 1::2] = sites
        up = ndimage.binary_dilation(up, structure=np.ones((3, 3, 3), bool))
        if not up.any():
            return np.full(sites.shape, np.inf)
        return ndimage.distance_transform_edt(~up, sampling=spacing / 2)[1::2, 1::2, 1::2]

    return np.where(mask, -to_union(~mask), to_union(mask))


def in_cells(S: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Whether continuous crop indices q (..., 3) lie in a labelled cell (nearest centre); points
    beyond the crop are outside (the crop's border cells are padding)."""
    i = np.rint(np.asarray(q)).astype(np.int64)
    ok = np.all((i >= 0) & (i < np.asarray(S.shape)), axis=-1)
    i = np.clip(i, 0, np.asarray(S.shape) - 1)
    return ok & S[i[..., 0], i[..., 1], i[..., 2]]


def drillable_shell(occupied: np.ndarray, connectivity: int = 26) -> np.ndarray:
    st = ndimage.generate_binary_structure(3, {6: 1, 18: 2, 26: 3}[connectivity])
    return ndimage.binary_dilation(occupied, structure=st) & ~occupied


@functools.lru_cache(maxsize=1)
def sample_placement() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sample case's robot base (R, origin), as its case file derives it from the CT, and its
    gravity direction."""
    import yaml

    from margins.case.placement import placement_robot_base
    from margins.case.spec import PlacementSpec
    from margins.io.images import read_image
    here = Path(__file__).resolve().parents[1] / "sample_cases" / "temporal_bone"
    place = PlacementSpec(**{k: v for k, v in yaml.safe_load((here / "case.yaml").read_text())["placement"].items()
                             if k != "fiducials"})
    ct, grid = read_image(here / "ct.nii.gz", "CT", "sample")
    labels, _ = read_image(here / "labels.nii.gz", "labels", "sample")
    (R, origin), _, _ = placement_robot_base(place, "sample", ct, grid, labels == 1)
    return R, origin, np.asarray(place.gravity_direction, float)


def preset_source(kind: str, preset: str = "bone_attached_mastoidectomy.yaml") -> dict:
    """The first source block of type `kind` in a budget preset of configs/; a robot gets the
    sample case's placement.robot_base and gravity_direction (presets hold no patient coordinates)
    as its own."""
    import yaml
    root = Path(__file__).resolve().parents[1]
    block = next(s for s in yaml.safe_load((root / "configs" / preset).read_text())["sources"] if s["type"] == kind)
    if kind == "robot" and "base_translation_mm" not in block:
        R, origin, gravity = sample_placement()
        block = {**block, "base_translation_mm": origin.tolist(), "base_axes": R.T.tolist()}
        if "attachment" in block:
            block["attachment"] = {**block["attachment"], "gravity_direction": gravity.tolist()}
    return block
