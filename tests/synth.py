"""Small synthetic geometries and a budget builder shared by the engine tests."""

from __future__ import annotations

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
    origin = tuple(-0.5 * (ni - 1) * hi for ni, hi in zip(n, h))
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


def test_sdf(mask: np.ndarray, spacing) -> np.ndarray:
    """The documented signed distance, written independently: EDT to voxel centres minus half the
    smallest spacing, negative inside."""
    spacing = np.asarray(spacing, float)
    out = ndimage.distance_transform_edt(~mask, sampling=spacing)
    ins = ndimage.distance_transform_edt(mask, sampling=spacing)
    half = spacing.min() / 2
    return np.where(mask, half - ins, out - half)


test_sdf.__test__ = False  # a helper, not a test


def drillable_shell(occupied: np.ndarray, connectivity: int = 26) -> np.ndarray:
    st = ndimage.generate_binary_structure(3, {6: 1, 18: 2, 26: 3}[connectivity])
    return ndimage.binary_dilation(occupied, structure=st) & ~occupied


def preset_source(kind: str, preset: str = "bone_attached_mastoidectomy.yaml") -> dict:
    """The first source block of type `kind` in a budget preset of configs/."""
    import yaml
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "configs" / preset
    return next(s for s in yaml.safe_load(path.read_text())["sources"] if s["type"] == kind)
