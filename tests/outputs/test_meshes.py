"""Surface meshes (margins/outputs/meshes.py): binary STL files read back by a reader written
here, on small oblique grids with anisotropic spacing."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from margins.core.geometry import Grid
from margins.outputs.meshes import bounding_box, surface_triangles, write_mask_stl, write_meshes
from tests.casekit import read_stl


def rotation(a: float, b: float, c: float) -> np.ndarray:
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rx = np.array([[1, 0, 0], [0, cc, -sc], [0, sc, cc]])
    return rz @ ry @ rx


OBLIQUE = rotation(0.5, -0.3, 0.8)
GRIDS = {"oblique": Grid.of((30, 26, 20), (0.4, 0.5, 0.7), (-31.2, 12.5, 88.1), OBLIQUE.ravel()),
         # the second axis reversed: a reflection, so the winding must turn
         "reflected": Grid.of((30, 26, 20), (0.4, 0.5, 0.7), (-31.2, 12.5, 88.1), (OBLIQUE * [1, -1, 1]).ravel())}
RADIUS = 4.5                                      # mm


def sphere(grid: Grid, centre_index=(14.3, 12.6, 9.2), radius: float = RADIUS):
    """Voxels whose centre lies within `radius` mm of the physical point of `centre_index`."""
    idx = np.indices(grid.size).reshape(3, -1).T
    centre = grid.index_to_physical(np.asarray([centre_index], float))[0]
    inside = np.linalg.norm(grid.index_to_physical(idx) - centre, axis=1) <= radius
    return inside.reshape(grid.size), centre


def weld(tri):
    """Triangles (n, 3, 3) -> unique vertices and faces (n, 3) indexing them (exact float32 equality)."""
    verts, inv = np.unique(tri.reshape(-1, 3), axis=0, return_inverse=True)
    return verts.astype(np.float64), inv.reshape(-1, 3)


def edge_counts(faces):
    """(undirected edge uses, directed edge uses) of a triangle mesh."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    _, undirected = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    _, once = np.unique(directed, axis=0, return_counts=True)
    return undirected, once


def components(faces, n_vertices):
    """Connected pieces of the mesh (union-find over its edges), as arrays of face indices."""
    parent = np.arange(n_vertices)

    def root(v):
        while parent[v] != v:
            parent[v] = parent[parent[v]]
            v = parent[v]
        return v

    for a, b, c in faces:
        ra, rb, rc = root(a), root(b), root(c)
        parent[rb] = ra
        parent[root(rc)] = ra
    roots = np.array([root(f[0]) for f in faces])
    return [np.flatnonzero(roots == r) for r in np.unique(roots)]


def enclosed_volume(verts, faces):
    """Divergence theorem: sum of signed tetrahedra (origin, triangle); positive when wound outward."""
    p = verts[faces]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


@pytest.fixture(params=sorted(GRIDS), scope="module")
def meshed(request, tmp_path_factory):
    grid = GRIDS[request.param]
    mask, centre = sphere(grid)
    path = tmp_path_factory.mktemp("stl") / "margin_ball.stl"
    count = write_mask_stl(path, mask, grid, "margin of ball")
    header, rec = read_stl(path)
    verts, faces = weld(rec["vertices"])
    return SimpleNamespace(grid=grid, mask=mask, centre=centre, count=count, header=header, rec=rec,
                           verts=verts, faces=faces, path=path)


def test_header_says_lps_and_the_count_matches_the_file(meshed):
    assert meshed.header.startswith(b"SPACE=LPS")
    assert meshed.count == len(meshed.rec) > 0
    assert not np.any(meshed.rec["attribute"])


def test_the_surface_is_closed(meshed):
    undirected, directed = edge_counts(meshed.faces)
    assert np.all(undirected == 2)                # every edge shared by exactly two triangles
    assert np.all(directed == 1)                  # ... run in opposite senses: consistent winding
    assert len(components(meshed.faces, len(meshed.verts))) == 1


def test_outward_winding_and_the_volume_of_the_voxels(meshed):
    volume = enclosed_volume(meshed.verts, meshed.faces)
    voxels = meshed.mask.sum() * meshed.grid.voxel_volume_mm3
    assert volume > 0
    assert volume == pytest.approx(voxels, rel=0.03)
    # the written normals: unit, along the winding's normal, pointing away from the centre
    p = meshed.verts[meshed.faces]
    n = meshed.rec["normal"].astype(float)
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", n, np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])) > 0)
    assert np.mean(np.einsum("ij,ij->i", n, p.mean(axis=1) - meshed.centre) > 0) > 0.95


def test_vertices_lie_on_the_physical_sphere(meshed):
    diagonal = float(np.linalg.norm(meshed.grid.spacing))
    off = np.abs(np.linalg.norm(meshed.verts - meshed.centre, axis=1) - RADIUS)
    assert off.max() <= diagonal


def test_the_sphere_check_catches_a_wrong_frame(tmp_path):
    """The same mask meshed through a transposed direction or a shifted origin misses the sphere."""
    grid = GRIDS["oblique"]
    mask, centre = sphere(grid)
    wrong = [Grid.of(grid.size, grid.spacing, grid.origin, OBLIQUE.T.ravel()),
             Grid.of(grid.size, grid.spacing, np.asarray(grid.origin) + [2.0, 0, 0], grid.direction)]
    for g in wrong:
        write_mask_stl(tmp_path / "m.stl", mask, g, "wrong")
        verts, _ = weld(read_stl(tmp_path / "m.stl")[1]["vertices"])
        off = np.abs(np.linalg.norm(verts - centre, axis=1) - RADIUS)
        assert off.max() > np.linalg.norm(grid.spacing)


def two_blobs(grid):
    a, _ = sphere(grid, (7.0, 8.0, 8.0), 2.2)
    b, _ = sphere(grid, (22.0, 16.0, 11.0), 2.8)
    return a, b


@pytest.mark.parametrize("shape", ["sphere", "two blobs"])
def test_slabs_give_the_very_triangles_of_one_pass(tmp_path, shape):
    """Meshed two cube layers at a time (empty slabs between the blobs), the triangles are those of one pass."""
    grid = GRIDS["oblique"]
    mask = sphere(grid)[0] if shape == "sphere" else np.logical_or(*two_blobs(grid))
    lo, hi = bounding_box(mask)
    plane = int((hi[1] - lo[1] + 2) * (hi[2] - lo[2] + 2))
    assert len(list(surface_triangles(mask, grid, slab_voxels=3 * plane))) > 3
    write_mask_stl(tmp_path / "one.stl", mask, grid, "one")
    write_mask_stl(tmp_path / "slabs.stl", mask, grid, "slabs", slab_voxels=3 * plane)
    one, slabs = (read_stl(tmp_path / n)[1]["vertices"] for n in ("one.stl", "slabs.stl"))
    verts, faces = weld(np.concatenate([one, slabs]))   # one vertex table for both
    first = np.argmin(faces, axis=1)                       # each triangle from its smallest vertex,
    faces = np.stack([faces[np.arange(len(faces)), (first + r) % 3] for r in range(3)], axis=1)   # winding kept
    a, b = faces[:len(one)], faces[len(one):]
    assert len(one) == len(slabs)
    assert np.array_equal(np.unique(a, axis=0), np.unique(b, axis=0))
    undirected, directed = edge_counts(b)
    assert np.all(undirected == 2) and np.all(directed == 1)


def test_two_blobs_give_two_closed_surfaces_and_an_empty_margin_no_file(tmp_path):
    grid = GRIDS["oblique"]
    a, b = two_blobs(grid)
    assert not (a & b).any()
    empty = np.zeros(grid.size, bool)
    plan = SimpleNamespace(case=SimpleNamespace(grid=grid), target_trimmed=a | b,
                           structures=[SimpleNamespace(structure=SimpleNamespace(name="nerve"), margin=a),
                                       SimpleNamespace(structure=SimpleNamespace(name="sinus"), margin=empty)])
    names = write_meshes(plan, tmp_path)
    assert names == ["margin_nerve.stl", "target_trimmed.stl"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)      # the empty margin: no file
    verts, faces = weld(read_stl(tmp_path / "target_trimmed.stl")[1]["vertices"])
    pieces = components(faces, len(verts))
    assert len(pieces) == 2
    volumes = sorted(enclosed_volume(verts, faces[p]) for p in pieces)
    expected = sorted(m.sum() * grid.voxel_volume_mm3 for m in (a, b))
    for piece in pieces:
        undirected, directed = edge_counts(faces[piece])
        assert np.all(undirected == 2) and np.all(directed == 1)
    assert volumes == pytest.approx(expected, rel=0.08)
    nothing = SimpleNamespace(case=plan.case, target_trimmed=None, structures=plan.structures[1:])
    (tmp_path / "none").mkdir()
    assert write_meshes(nothing, tmp_path / "none") == []
    assert list((tmp_path / "none").iterdir()) == []


def test_voxels_touching_at_an_edge_or_a_corner_still_close():
    """Speckle (margins have it): the surface never touches itself, and edge neighbours are one body."""
    grid = GRIDS["reflected"]
    rng = np.random.default_rng(7)
    speckle = rng.random(grid.size) < 0.3
    verts, faces = weld(np.concatenate(list(surface_triangles(speckle, grid))).astype(np.float32))
    undirected, directed = edge_counts(faces)
    assert np.all(undirected == 2) and np.all(directed == 1)
    assert enclosed_volume(verts, faces) > 0
    pair = np.zeros(grid.size, bool)
    pair[5, 5, 5] = pair[6, 6, 5] = True                    # two voxels sharing an edge only
    verts, faces = weld(np.concatenate(list(surface_triangles(pair, grid))).astype(np.float32))
    assert len(components(faces, len(verts))) == 1
