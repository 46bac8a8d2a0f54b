"""Surface meshes of the plan for navigation systems and 3D printing: binary STL files.

Written by `plan` beside the NIfTI outputs (`write_meshes`):

* ``margin_<structure>.stl``  the surface of the structure's margin (`StructurePlan.margin`: with
  nested levels the outer level's margin, which holds the inner ones);
* ``target_trimmed.stl``      the surface of the trimmed target, when the case has a target.

A surface whose mask is empty writes no file (it has no surface): `write_meshes` returns the
names of the files it wrote, and only those.

Geometry. Vertices are physical points in mm in SimpleITK's LPS frame, mapped from the voxel
index through the CT grid's origin, spacing and direction (`Grid.index_to_physical`: oblique
grids included), so a mesh lies on the CT and on the NIfTI maps wherever they are shown. The
80-byte header starts ``SPACE=LPS``: 3D Slicer (4.11 and later) reads and writes models in LPS
and looks for that tag in a model file's header (its model storage node), so Slicer loads the
file in the right place without asking; other software takes the numbers as they are (mm, LPS).

Extraction. scikit-image's marching cubes (Lewiner) on the mask's bounding box padded by one
empty voxel on every side, so every surface is closed: every edge is shared by exactly two
triangles, wound counter-clockwise seen from outside (normals outward, also on a grid whose
direction is a reflection), one normal per triangle. The iso-level is a hair below one half
(`LEVEL`): the surface crosses each edge between an inside and an outside voxel centre 1/256 of
a voxel beyond its midpoint, and voxels that share a face or an edge are one body. At exactly one
half, voxels that share only an edge make ties in the algorithm's face test and the surface
touches itself there (edges of four triangles); just below one half it never does. The mesh is
the voxel map's own surface, not smoothed and not decimated. Memory stays bounded on 0.1 mm
grids: the box is meshed in slabs of at most `SLAB_VOXELS` voxels (consecutive slabs share one
plane of voxels, so each cube of voxels is meshed exactly once and the triangles are those of
the whole box), and the triangles go to the file slab by slab.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from margins.core.geometry import Grid

LEVEL = 0.5 - 1.0 / 256          # iso-level on the 0/1 map: just below one half (module docstring)
SLAB_VOXELS = 1 << 23            # voxels of float32 per marching-cubes slab (32 MiB)

STL_TRIANGLE = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])
assert STL_TRIANGLE.itemsize == 50   # the binary STL record: 12 float32 and a uint16, packed


def bounding_box(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The index box [lo, hi) of a mask's voxels, or None when it has none. Reads the mask three
    times along its axes; allocates nothing of the mask's size."""
    along0 = np.flatnonzero(mask.any(axis=(1, 2)))
    if along0.size == 0:
        return None
    sub = mask[along0[0]:along0[-1] + 1]
    along1 = np.flatnonzero(sub.any(axis=(0, 2)))
    along2 = np.flatnonzero(sub.any(axis=(0, 1)))
    lo = np.array([along0[0], along1[0], along2[0]])
    hi = np.array([along0[-1], along1[-1], along2[-1]]) + 1
    return lo, hi


def surface_triangles(mask: np.ndarray, grid: Grid, slab_voxels: int = SLAB_VOXELS,
                      box: tuple[np.ndarray, np.ndarray] | None = None) -> Iterator[np.ndarray]:
    """The closed surface of a 0/1 mask on `grid`, slab by slab.

    Parameters
    ----------
    mask : numpy.ndarray
        bool (or 0/1) on `grid`, indexed [i, j, k].
    grid : Grid
        The mask's grid.
    slab_voxels : int
        At most this many voxels of the padded box are meshed at once (at least two planes).
    box : tuple of numpy.ndarray, optional
        The mask's `bounding_box`, when the caller has it (found here otherwise).

    Yields
    ------
    numpy.ndarray
        float64 (n, 3, 3): n triangles, their three vertices in physical mm (LPS), counter-clockwise
        seen from outside the mask. Nothing for an empty mask.
    """
    from skimage.measure import marching_cubes

    box = bounding_box(mask) if box is None else box
    if box is None:
        return
    lo, hi = box
    n = hi - lo + 2                                     # the box padded by one voxel each side
    plane = int(n[1] * n[2])
    step = max(1, slab_voxels // plane - 1)             # cube layers per slab
    m = grid.index_to_physical_matrix
    flip = np.linalg.det(m) < 0                         # a reflection turns the winding
    inner = mask[:, lo[1]:hi[1], lo[2]:hi[2]]
    for a in range(0, int(n[0]) - 1, step):
        b = min(a + step, int(n[0]) - 1)                # padded planes a..b, both included
        first, last = max(lo[0], lo[0] - 1 + a), min(hi[0], lo[0] + b)   # mask planes in the slab
        if first >= last:
            continue
        slab = np.zeros((b - a + 1, n[1], n[2]), dtype=np.float32)
        slab[first - (lo[0] - 1 + a):last - (lo[0] - 1 + a), 1:-1, 1:-1] = inner[first:last]
        if not slab.any():
            continue
        verts, faces, _, _ = marching_cubes(slab, LEVEL, gradient_direction="ascent", allow_degenerate=True)
        index = verts.astype(np.float64) + (lo - 1 + np.array([a, 0, 0]))
        points = grid.index_to_physical(index)
        tri = points[faces[:, ::-1] if flip else faces]
        del slab, verts, index, points
        yield tri


def stl_records(triangles: np.ndarray) -> np.ndarray:
    """Binary STL records of triangles (n, 3, 3): per triangle its unit normal (from the winding,
    counter-clockwise seen from where it points; zero for a triangle of no area), its vertices as
    float32 and a zero attribute."""
    tri = np.asarray(triangles, dtype=np.float64)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    out = np.zeros(len(tri), dtype=STL_TRIANGLE)
    out["normal"] = normal
    out["vertices"] = tri
    return out


def stl_header(text: str) -> bytes:
    """The 80-byte header: `text` in ASCII (others as '?'), cut or padded with spaces. It must not
    start with "solid", which readers take for an ASCII STL."""
    raw = text.encode("ascii", errors="replace")[:80]
    if raw.lower().startswith(b"solid"):
        raise ValueError("a binary STL header must not start with 'solid'")
    return raw.ljust(80, b" ")


def write_stl(path: Path, chunks: Iterable[np.ndarray], header: str) -> int:
    """Write a binary STL file: the 80-byte header, the triangle count (uint32), then 50 bytes per
    triangle (normal, three vertices: 12 float32; a uint16 attribute, 0), all little-endian.

    Parameters
    ----------
    path : Path
        The file (replaced).
    chunks : iterable of numpy.ndarray
        Triangles (n, 3, 3), written one chunk at a time (the count goes in at the end).
    header : str
        The header's text (`stl_header`).

    Returns
    -------
    int
        Triangles written.
    """
    count = 0
    with open(path, "wb") as f:
        f.write(stl_header(header))
        f.write(np.uint32(0).tobytes())
        for tri in chunks:
            f.write(stl_records(tri).tobytes())
            count += len(tri)
        if count > np.iinfo(np.uint32).max:
            raise ValueError(f"{count} triangles do not fit a binary STL file")
        f.seek(80)
        f.write(np.asarray(count, dtype="<u4").tobytes())
    return count


def write_mask_stl(path: Path, mask: np.ndarray, grid: Grid, title: str,
                   slab_voxels: int = SLAB_VOXELS) -> int:
    """Mesh a mask on `grid` into the binary STL file `path` (vertices in mm, LPS). Returns the
    triangle count; an empty mask writes no file and returns 0."""
    box = bounding_box(mask)
    if box is None:
        return 0
    header = f"SPACE=LPS mm; {title}; marching cubes of its voxel map (margin)"
    return write_stl(Path(path), surface_triangles(mask, grid, slab_voxels, box), header)


def write_meshes(plan, folder: Path) -> list[str]:
    """Write the plan's surface meshes into `folder` (the plan's temporary output folder).

    Parameters
    ----------
    plan : PlanResult
        Its structures' margins (`margin_<name>.stl`) and trimmed target (`target_trimmed.stl`).
    folder : Path
        Where the files go.

    Returns
    -------
    list of str
        The names of the files written, in that order; an empty margin or trimmed target writes
        no file and is not named.
    """
    folder = Path(folder)
    grid = plan.case.grid
    surfaces = [(f"margin_{p.structure.name}.stl", p.margin, f"margin of {p.structure.name}")
                for p in plan.structures]
    if plan.target_trimmed is not None:
        surfaces.append(("target_trimmed.stl", plan.target_trimmed, "trimmed target"))
    written = []
    for name, mask, title in surfaces:
        if write_mask_stl(folder / name, mask, grid, title):
            written.append(name)
    return written
