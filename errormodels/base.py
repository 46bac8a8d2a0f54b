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
* One term may be a 'mount' term: a force F(p) along the per-point unit vector xi (drawn as a
  'sphere' term) acting through a rigid arm r(p) = p - mount on a compliance S_k (6 x 6) that
  belongs to trial k (a bone-attached robot's frame with that trial's screws):

      L(p) xi + A(r)^T S_k A(r) F(p) xi,   A(r) = [I; [r]x]

  It is linear in xi but scaled by the trial, so every point of a trial with weak screws moves
  more. The source gives `mount_arms` (r, F per point), `mount_compliances` (S_k from its theta)
  and `envelope` (a compliance >= every S_k in the Loewner order, for the engine's bounds).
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
NORMAL, UNIFORM, SIGN, SPHERE, MOUNT = 0, 1, 2, 3, 4
FAMILIES = {"normal": NORMAL, "uniform": UNIFORM, "sign": SIGN, "sphere": SPHERE, "mount": MOUNT}
VECTOR_FAMILIES = (SPHERE, MOUNT)      # three columns, one unit vector


def mount_transfer(r: np.ndarray) -> np.ndarray:
    """A(r) (P, 6, 3) = [I; [r]x]: the wrench at the mount of a unit force at arm r (P, 3)."""
    r = np.atleast_2d(np.asarray(r, dtype=float))
    A = np.zeros((len(r), 6, 3))
    A[:, :3, :] = np.eye(3)
    A[:, 3:, :] = np.swapaxes(np.cross(r[:, None, :], np.eye(3)[None]), 1, 2)
    return A


@dataclass
class PointTerm:
    """One per-point random term: displacement = L @ xi, L of shape (P, 3, d).

    families 'sphere' and 'mount' need d == 3 (xi is a uniformly random unit vector; a 'mount'
    term adds the trial's mount compliance, see the module docstring)."""

    family: str
    L: np.ndarray

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f"unknown family {self.family}")
        if self.L.ndim != 3 or self.L.shape[1] != 3:
            raise ValueError("L must have shape (P, 3, d)")
        if self.family in ("sphere", "mount") and self.L.shape[2] != 3:
            raise ValueError(f"a '{self.family}' term needs d == 3")


@dataclass
class SourceContext:
    """What a source may know of the case: the CT grid, its voxels (HU), the budget's folder and
    the case's placement (its fiducials, LPS mm, the robot base pose, the direction of gravity,
    and where they came from)."""

    grid: Any  # margins.core.geometry.Grid
    image: np.ndarray | None = None
    base_dir: Path = field(default_factory=Path.cwd)
    fiducials: np.ndarray | None = None
    fiducials_from: str | None = None
    robot_base: tuple | None = None        # (R (3, 3), origin (3,)): the robot base pose in image space
    robot_base_from: str | None = None
    gravity: np.ndarray | None = None      # unit vector, image space: how the patient lies on the table
    gravity_from: str | None = None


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

    @property
    def ct_axes(self) -> np.ndarray | None:
        """The CT's axes in image space (its direction matrix), or None where they are the image
        axes. The scanner's distortion, FLE and the robot's following error and force direction
        are taken along them, so they turn with the patient's image (a rigidly moved case plans
        the same margins, tests/case/test_rigid_move.py). The generic gaussian / uniform sources keep
        the image (LPS) axes: their per-axis figures are the user's, given in LPS."""
        grid = getattr(self.context, "grid", None)
        if grid is None:
            return None
        d = np.asarray(grid.direction_matrix, dtype=float)
        return None if np.array_equal(d, np.eye(3)) else d

    def along_ct_axes(self, m: np.ndarray) -> np.ndarray:
        """D m: vectors or matrix columns (..., 3, k) given along the CT's axes, in image space."""
        d = self.ct_axes
        return m if d is None else np.einsum("ij,...jk->...ik", d, m)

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
    has_mount: bool = False          # one of the point terms is a 'mount' term

    def draw_shared(self, rng: np.random.Generator, n_trials: int) -> np.ndarray:
        """Per-trial parameters theta, shape (n_trials, shared_dim)."""
        return np.zeros((n_trials, 0))

    def shared_sensitivity(self, points: np.ndarray) -> np.ndarray:
        """G(p), shape (P, 3, shared_dim)."""
        return np.zeros((len(points), 3, 0))

    # --- per-point part -------------------------------------------------------------------
    def point_terms(self, points: np.ndarray) -> list[PointTerm]:
        return []

    def evaluable(self, points: np.ndarray) -> np.ndarray:
        """Bool (P,): where this source's model exists (a robot: inside its workspace)."""
        return np.ones(len(points), dtype=bool)

    def point_layout(self) -> list[tuple[str, int]]:
        """(family, columns) of each point term, without a point (a robot need not reach one)."""
        return [(t.family, t.L.shape[2]) for t in self.point_terms(np.zeros((1, 3)))]

    # --- a mount term (module docstring) --------------------------------------------------
    def mount_arms(self, points: np.ndarray) -> np.ndarray:
        """(P, 4): the arm r = p - mount (mm) and the force magnitude F (N) at each point."""
        raise NotImplementedError

    def mount_compliances(self, theta: np.ndarray) -> np.ndarray:
        """S_k (T, 6, 6) for this source's trial parameters theta (T, shared_dim)."""
        raise NotImplementedError

    def envelope(self) -> np.ndarray:
        """A 6 x 6 compliance >= every S_k this source can draw (Loewner order)."""
        raise NotImplementedError

    @property
    def mount_axes(self) -> np.ndarray | None:
        """The axes (columns, image space) the arms, compliances and unit vector are given along;
        None: the image axes."""
        return None

    # --- named parts, for reports (`margin errors`) ----------------------------------------
    def components(self) -> dict[str, tuple[np.ndarray, bool]]:
        """Named parts of this source's displacement: name -> (its shared columns, whether the
        mount term's trial compliance belongs to it). The robot reports its skull attachment."""
        return {}

    # --- boundary -------------------------------------------------------------------------
    def draw_boundary_shift(self, rng: np.random.Generator, n_trials: int) -> np.ndarray:
        return np.zeros(n_trials)

    # --- exact model (tests, linearisation check) -----------------------------------------
    def exact_displacement(self, points: np.ndarray, theta: np.ndarray, xi: list[np.ndarray]) -> np.ndarray:
        """Displacement (T, P, 3) for trial parameters theta (T, m) and per-point draws xi[j] of
        shape (T, P, d_j). The default is the linear form itself (exact for affine sources)."""
        points = np.asarray(points, dtype=float)
        out = np.einsum("pim,tm->tpi", self.shared_sensitivity(points), theta)
        for term, x in zip(self.point_terms(points), xi, strict=True):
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
