"""The one internal geometry type of `margin`.

`Grid` describes a voxel grid in SimpleITK's physical frame (LPS, mm):

    p = origin + direction @ (spacing * index)

Arrays that live on a grid are indexed ``array[i, j, k]`` with i along the first image axis
(SimpleITK's x index), i.e. the transpose of ``sitk.GetArrayFromImage``. Every image is read and written through SimpleITK;
nibabel only checks NIfTI files on reading (margins.imageio), so its RAS frame never enters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    """A CT's voxel grid in SimpleITK's physical frame (LPS, mm): the one geometry type.

    Parameters
    ----------
    size : tuple of 3 int
        Voxels along i, j, k (SimpleITK's x, y, z index).
    spacing : tuple of 3 float
        mm between voxel centres along i, j, k.
    origin : tuple of 3 float
        The physical point (LPS, mm) of voxel (0, 0, 0)'s centre.
    direction : tuple of 9 float
        The index axes' directions, row-major, as SimpleITK's GetDirection().
    """

    size: tuple[int, int, int]
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float]
    direction: tuple[float, ...]  # 9 values, row-major, as SimpleITK's GetDirection()

    @classmethod
    def of(cls, size, spacing, origin, direction) -> Grid:
        """A grid from any sequences (numpy arrays, SimpleITK's tuples), as plain ints and floats."""
        n0, n1, n2 = (int(v) for v in size)
        s0, s1, s2 = (float(v) for v in spacing)
        o0, o1, o2 = (float(v) for v in origin)
        return cls((n0, n1, n2), (s0, s1, s2), (o0, o1, o2), tuple(float(v) for v in direction))

    @property
    def direction_matrix(self) -> np.ndarray:
        return np.asarray(self.direction, dtype=float).reshape(3, 3)

    @property
    def index_to_physical_matrix(self) -> np.ndarray:
        """3x3 matrix M with p = origin + M @ index."""
        return self.direction_matrix * np.asarray(self.spacing)[None, :]

    @property
    def voxel_volume_mm3(self) -> float:
        return float(np.prod(self.spacing))

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.size))

    def index_to_physical(self, index: np.ndarray) -> np.ndarray:
        index = np.asarray(index, dtype=float)
        return index @ self.index_to_physical_matrix.T + np.asarray(self.origin)

    def physical_to_index(self, points: np.ndarray) -> np.ndarray:
        """Continuous index coordinates of physical points (N, 3)."""
        minv = np.linalg.inv(self.index_to_physical_matrix)
        return (np.asarray(points, dtype=float) - np.asarray(self.origin)) @ minv.T

    def linear_ids(self, index: np.ndarray) -> np.ndarray:
        """Grid-wide voxel number i + nx*(j + ny*k): the identity of a voxel for random streams."""
        index = np.asarray(index, dtype=np.int64)
        nx, ny, _ = self.size
        return (index[..., 0] + nx * (index[..., 1] + ny * index[..., 2])).astype(np.uint64)

    def sub_grid(self, lo: np.ndarray, hi: np.ndarray) -> Grid:
        """The grid of the index box [lo, hi) (a crop), same physical frame."""
        lo = np.asarray(lo, dtype=int)
        hi = np.asarray(hi, dtype=int)
        origin = self.index_to_physical(lo[None, :].astype(float))[0]
        return Grid.of(hi - lo, self.spacing, origin, self.direction)

    def matches(self, other: Grid, tol: float = 1e-4) -> bool:
        """Same physical grid within `tol` (relative for spacing, mm for origin, absolute for direction)."""
        if tuple(self.size) != tuple(other.size):
            return False
        sp = np.asarray(self.spacing)
        if np.any(np.abs(sp - np.asarray(other.spacing)) > tol * sp):
            return False
        if np.any(np.abs(np.asarray(self.origin) - np.asarray(other.origin)) > tol * max(1.0, sp.min()) * 10):
            return False
        return bool(np.all(np.abs(self.direction_matrix - other.direction_matrix) < tol * 10))

    def describe(self) -> str:
        d = self.direction_matrix
        rows = "; ".join(" ".join(f"{v:+.4f}" for v in row) for row in d)
        return (f"size {self.size[0]} x {self.size[1]} x {self.size[2]}, "
                f"spacing {self.spacing[0]:.4g} x {self.spacing[1]:.4g} x {self.spacing[2]:.4g} mm, "
                f"origin ({self.origin[0]:.4f}, {self.origin[1]:.4f}, {self.origin[2]:.4f}) mm, "
                f"direction [{rows}]")

    def to_dict(self) -> dict:
        return {"size": list(self.size), "spacing_mm": list(self.spacing),
                "origin_mm": list(self.origin), "direction": list(self.direction)}


def reorient_to(array: np.ndarray, source: Grid, target: Grid, tol: float = 1e-4):
    """Exactly reorder `array` (on `source`) onto `target` when both are the same physical grid
    stored with permuted and/or flipped axes. Returns the reoriented array, or None when the grids
    are not such a pair. No interpolation: voxels are only moved.
    """
    ds, dt = source.direction_matrix, target.direction_matrix
    dots = dt.T @ ds  # dots[b, a] = <target axis b, source axis a>
    perm = np.zeros(3, dtype=int)  # target axis b takes source axis perm[b]
    signs = np.zeros(3)
    for b in range(3):
        a = int(np.argmax(np.abs(dots[b])))
        if abs(abs(dots[b, a]) - 1.0) > tol * 10:
            return None
        perm[b] = a
        signs[b] = np.sign(dots[b, a])
    if sorted(perm.tolist()) != [0, 1, 2]:
        return None
    out = np.transpose(array, perm)
    for b in range(3):
        if signs[b] < 0:
            out = np.flip(out, axis=b)
    out = np.ascontiguousarray(out)
    # Geometry of the reordered array: where its first voxel lies and how its axes step.
    n = np.asarray(source.size)
    first = np.zeros(3)
    for b in range(3):
        if signs[b] < 0:
            first[perm[b]] = n[perm[b]] - 1
    origin = source.index_to_physical(first[None, :])[0]
    new_dir = ds[:, perm] * signs[None, :]
    candidate = Grid.of([n[perm[b]] for b in range(3)], [source.spacing[perm[b]] for b in range(3)], origin,
                        new_dir.ravel())
    return out if candidate.matches(target, tol) else None


def embed_on_grid(array: np.ndarray, source: Grid, target: Grid, tol: float = 1e-4):
    """`array` on `source`, a box of `target`'s voxels stored in any axis order and direction (a
    DICOM SEG that holds only the slices with segment voxels), placed exactly on the whole
    `target` grid (zeros elsewhere); None when `source` is not such a box."""
    n = np.asarray(source.size)
    corners = np.array([[a, b, c] for a in (0, n[0] - 1) for b in (0, n[1] - 1) for c in (0, n[2] - 1)], float)
    idx = target.physical_to_index(source.index_to_physical(corners))
    if not np.allclose(idx, np.rint(idx), atol=tol * 10):
        return None
    idx = np.rint(idx).astype(int)
    lo, hi = idx.min(0), idx.max(0) + 1
    if np.any(lo < 0) or np.any(hi > np.asarray(target.size)):
        return None
    sub = target.sub_grid(lo, hi)
    moved = array if source.matches(sub, tol) else reorient_to(array, source, sub, tol)
    if moved is None:
        return None
    out = np.zeros(target.size, dtype=array.dtype)
    out[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = moved
    return out
