"""The one small interface every error source implements.

A source gives, for trial k and drill point p (mm, CT physical frame, LPS), a displacement

    e_k(p) = G(p) @ theta_k  +  sum_j L_j(p) @ xi_j(k, p)

* `theta_k` (`shared_dim` numbers) is drawn once per trial and shared by every point
  (registration, distortion, calibration, homing, a shared Gaussian ...). `G(p)` is the source's
  3 x m sensitivity at p. Affine errors (rigid transforms, scanner stretch) are exactly of this form
  with G(p) = [p1 I, p2 I, p3 I, I]; nonlinear ones are linearised and keep `exact_displacement`
  for the agreement test.
* `xi_j(k, p)` is a fresh standard random vector for every (trial, point): one of the
  `FAMILIES` (standard normal, uniform on [-1, 1], random sign, unit vector). `L_j(p)` (3 x d) scales
  it. The engine draws xi from a counter-based hash of (seed, stream, source, term, trial, voxel), so
  each voxel's draws are a fixed function of its identity (common random numbers).
* Optionally a per-trial shift of the structure boundary (mm, positive = the structure is larger),
  for segmentation uncertainty.

Sources never see the engine; the engine never sees a source's parameters. New sources register
with `register` and slot in without changes elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict

# Families of per-point standard random vectors (the kernel knows these codes).
NORMAL, UNIFORM, SIGN, SPHERE = 0, 1, 2, 3
FAMILIES = {"normal": NORMAL, "uniform": UNIFORM, "sign": SIGN, "sphere": SPHERE}


@dataclass
class PointTerm:
    """One per-point random term: displacement = L @ xi, L of shape (P, 3, d).

    family 'sphere' needs d == 3 (xi is a uniformly random unit vector)."""

    family: str
    L: np.ndarray

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f"unknown family {self.family}")
        if self.L.ndim != 3 or self.L.shape[1] != 3:
            raise ValueError("L must have shape (P, 3, d)")
        if self.family == "sphere" and self.L.shape[2] != 3:
            raise ValueError("a 'sphere' term needs d == 3")


@dataclass
class SourceContext:
    """What a source may know of the case: the CT grid, its voxels (HU), the budget's folder and
    the case's placement (its fiducials, LPS mm, the robot base pose, and where they came from)."""

    grid: Any  # margins.core.geometry.Grid
    image: np.ndarray | None = None
    base_dir: Path = field(default_factory=Path.cwd)
    fiducials: np.ndarray | None = None
    fiducials_from: str | None = None
    robot_base: tuple | None = None        # (R (3, 3), origin (3,)): the robot base pose in image space
    robot_base_from: str | None = None


class SourceConfig(BaseModel):
    """Keys every source accepts. Subclasses add theirs; unknown keys are errors."""

    model_config = ConfigDict(extra="forbid")
    type: str
    name: str | None = None


class ErrorSource:
    """Base class. Subclasses set `type_name`, `Config`, and implement what applies."""

    type_name: ClassVar[str] = ""
    Config: ClassVar[type[SourceConfig]] = SourceConfig

    def __init__(self, config: SourceConfig, context: SourceContext):
        self.config = config
        self.context = context
        self.name = config.name or config.type
        self.input_files: list[Path] = []   # files the source read (hashed into the report)

    # --- coupling --------------------------------------------------------------------------
    @property
    def coupling(self) -> str:
        """'shared', 'per_point' or 'mixed' (for reports)."""
        shared = self.shared_dim > 0 or self.has_boundary_shift
        point = self.has_point_terms
        return "mixed" if shared and point else ("shared" if shared else "per_point")

    # --- shared part ----------------------------------------------------------------------
    shared_dim: int = 0
    # True where G(p) and L(p) cost real work per point (an inverse kinematics, a chain of
    # transforms): the engine then keeps each voxel's form instead of recomputing it per stream.
    costly_form: bool = False
    has_point_terms: bool = False
    has_boundary_shift: bool = False

    def draw_shared(self, rng: np.random.Generator, n_trials: int) -> np.ndarray:
        """Per-trial parameters theta, shape (n_trials, shared_dim)."""
        return np.zeros((n_trials, 0))

    def shared_sensitivity(self, points: np.ndarray) -> np.ndarray:
        """G(p), shape (P, 3, shared_dim)."""
        return np.zeros((len(points), 3, 0))

    # --- per-point part -------------------------------------------------------------------
    def point_terms(self, points: np.ndarray) -> list[PointTerm]:
        return []

    # --- boundary -------------------------------------------------------------------------
    def draw_boundary_shift(self, rng: np.random.Generator, n_trials: int) -> np.ndarray:
        return np.zeros(n_trials)

    # --- exact model (tests, linearisation check) -----------------------------------------
    def exact_displacement(self, points: np.ndarray, theta: np.ndarray, xi: list[np.ndarray]) -> np.ndarray:
        """Displacement (T, P, 3) for trial parameters theta (T, m) and per-point draws xi[j] of
        shape (T, P, d_j). The default is the linear form itself (exact for affine sources)."""
        points = np.asarray(points, dtype=float)
        out = np.einsum("pim,tm->tpi", self.shared_sensitivity(points), theta)
        for term, x in zip(self.point_terms(points), xi):
            out = out + np.einsum("pid,tpd->tpi", term.L, x)
        return out

    def describe(self) -> str:
        return self.type_name


_REGISTRY: dict[str, type[ErrorSource]] = {}


def register(cls: type[ErrorSource]) -> type[ErrorSource]:
    _REGISTRY[cls.type_name] = cls
    return cls


def source_types() -> dict[str, type[ErrorSource]]:
    return dict(_REGISTRY)
