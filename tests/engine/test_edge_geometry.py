"""Edge geometry: each awkward layout is planned (or refused) explicitly, and tested.

Border-touching structure, a structure inside another's margin, a target overlapping a structure,
anisotropic spacing (thickness in mm, not voxels), an oblique grid (outputs keep the CT's affine),
an anisotropic error along physical z on an oblique grid, and a single-voxel structure.
"""

from __future__ import annotations

import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from scipy import ndimage
from typer.testing import CliRunner

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
from cli.app import app

runner = CliRunner()
IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
FACES = ndimage.generate_binary_structure(3, 1)


# --- helpers ---------------------------------------------------------------------------------------

def rot_x(deg):
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


OBLIQUE = rot_z(30) @ rot_x(10)


def physical(size, spacing, origin, direction) -> np.ndarray:
    """Physical (LPS) position of every voxel centre, shape size + (3,): p = o + D (h * idx)."""
    idx = np.indices(size).transpose(1, 2, 3, 0).astype(float)
    d = np.asarray(direction, float).reshape(3, 3)
    return (idx * np.asarray(spacing)) @ d.T + np.asarray(origin)


def write_grid_case(folder: Path, labels: np.ndarray, *, structures, budget, simulation,
                    spacing=(0.5, 0.5, 0.5), origin=(0.0, 0.0, 0.0), direction=IDENTITY,
                    target=None, masks=None) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    geo = dict(spacing=spacing, origin=origin, direction=tuple(float(v) for v in np.ravel(direction)))
    ck.write_image(folder / "ct.nii.gz", np.where(labels > 0, 400, -700).astype(np.int16), **geo)
    ck.write_image(folder / "labels.nii.gz", labels.astype(np.uint8), **geo)
    for name, arr in (masks or {}).items():
        ck.write_image(folder / name, arr.astype(np.uint8), **geo)
    data = {"name": "edge", "image": "ct.nii.gz", "labels": "labels.nii.gz", "structures": structures,
            "errors": budget, "simulation": simulation}
    if target is not None:
        data["target"] = target
    return ck.write_yaml(folder / "case.yaml", data)


def plan(case: Path, expect=0):
    out = case.parent / "out"
    r = runner.invoke(app, ["plan", str(case), "-o", str(out), "-q"])
    assert "Traceback" not in r.stdout + r.stderr
    assert r.exit_code == expect, r.stdout + r.stderr
    return out, json.loads((out / "report.json").read_text())


def read(out: Path, name: str) -> np.ndarray:
    return ck.read_array(out / name)


def shared(sigma):
    return {"sources": [{"type": "gaussian", "sigma_mm": sigma, "coupling": "shared"}]}


SIM = {"trials": 500, "validation_trials": 1500, "seed": 1, "add_fraction": 0.15, "max_iterations": 80}


def axis_extent(union: np.ndarray, pts: np.ndarray, centre, u, radius: float) -> tuple[float, float]:
    """Largest +t and -t of voxels of `union` within `radius` mm of the line centre + t u."""
    u = np.asarray(u, float) / np.linalg.norm(u)
    rel = pts[union] - np.asarray(centre)
    t = rel @ u
    perp = np.linalg.norm(rel - t[:, None] * u, axis=1)
    near = perp <= radius
    return float(t[near].max()), float(-t[near].min())


# --- a structure touching the volume border ------------------------------------------------------------

@pytest.mark.slow
def test_structure_touching_the_border_plans_without_wrapping(tmp_path):
    n = 24
    pts = physical((n, n, n), (0.5,) * 3, (0, 0, 0), IDENTITY)
    centre = np.array([0.0, 11.5 * 0.5, 11.5 * 0.5])              # on the face i = 0
    lab = (np.linalg.norm(pts - centre, axis=-1) <= 2.0).astype(np.uint8) * 2
    assert lab[0].any()
    case = write_grid_case(tmp_path, lab, structures=[{"name": "edge", "label": 2, "preservation": 0.95}],
                           budget=shared(0.3), simulation=SIM)
    out, rep = plan(case)
    s = rep["structures"][0]
    assert s["converged"] is True and s["certified"] is True and s["stop_reason"] == "certified"
    S, M = lab == 2, read(out, "margin_edge.nii.gz") > 0
    assert M.any() and not (M & S).any()
    assert M[0].any()                                      # the margin reaches the border face too
    assert not M[n // 2:].any()                            # nothing wrapped to the far side
    dist = ndimage.distance_transform_edt(~S, sampling=(0.5,) * 3)
    assert dist[M].max() <= s["reach_mm"] + 1e-6           # every margin voxel is near the structure
    assert s["margin_voxels"] == int(M.sum())


# --- a structure lying inside another structure's margin ---------------------------------------------

@pytest.mark.slow
def test_structure_inside_another_margin_both_planned_stricter_label_wins(tmp_path):
    n = 28
    pts = physical((n, n, n), (0.5,) * 3, (0, 0, 0), IDENTITY)
    c = np.full(3, 13.5 * 0.5)
    lab = np.zeros((n, n, n), np.uint8)
    lab[np.linalg.norm(pts - c, axis=-1) <= 2.0] = 2                # A: sphere, less strict
    i0 = int(np.argwhere(lab == 2)[:, 0].max()) + 1                   # B touches A's face
    lab[i0:i0 + 2, 12:16, 12:16] = 3                                  # B: small block, stricter
    structures = [{"name": "a", "label": 2, "preservation": 0.9},
                  {"name": "b", "label": 3, "preservation": 0.99}]
    case = write_grid_case(tmp_path, lab, structures=structures, budget=shared(0.3), simulation=SIM)
    out, rep = plan(case)
    A, B = lab == 2, lab == 3
    MA, MB = read(out, "margin_a.nii.gz") > 0, read(out, "margin_b.nii.gz") > 0
    assert [s["name"] for s in rep["structures"]] == ["a", "b"]
    assert all(s["certified"] for s in rep["structures"])
    # every structure is excluded from every margin: its own and the other's (the engine grows
    # A's margin over B, blind to it; the outputs leave B's voxels B's: tests/outputs/test_margin_maps.py)
    assert MA.any() and MB.any() and not (MA & A).any() and not (MB & B).any()
    assert not (MA & B).any() and not (MB & A).any()
    assert (MA & MB).any()                                 # the margins overlap: the test is not void
    combined = read(out, "margins.nii.gz")
    assert set(np.unique(combined)) <= {0, 2, 3}
    assert np.array_equal(combined == 3, MB)               # b is stricter: its label wins everywhere
    assert np.array_equal(combined == 2, MA & ~MB)
    assert np.array_equal(combined == 0, ~(MA | MB))


@pytest.mark.slow
def test_stricter_label_wins_whatever_the_listing_order(tmp_path):
    """Same layout, the stricter structure listed first this time."""
    n = 28
    pts = physical((n, n, n), (0.5,) * 3, (0, 0, 0), IDENTITY)
    lab = np.zeros((n, n, n), np.uint8)
    lab[np.linalg.norm(pts - np.full(3, 13.5 * 0.5), axis=-1) <= 2.0] = 2
    i0 = int(np.argwhere(lab == 2)[:, 0].max()) + 1
    lab[i0:i0 + 2, 12:16, 12:16] = 3
    structures = [{"name": "b", "label": 3, "preservation": 0.9},
                  {"name": "a", "label": 2, "preservation": 0.99}]
    case = write_grid_case(tmp_path, lab, structures=structures, budget=shared(0.3), simulation=SIM)
    out, _ = plan(case)
    MA, MB = read(out, "margin_a.nii.gz") > 0, read(out, "margin_b.nii.gz") > 0
    combined = read(out, "margins.nii.gz")
    assert (MA & MB).any()
    assert np.array_equal(combined == 2, MA)
    assert np.array_equal(combined == 3, MB & ~MA)


# --- a target overlapping a structure ------------------------------------------------------------------

@pytest.mark.slow
def test_target_overlapping_a_structure_is_trimmed_of_structure_and_margin(tmp_path):
    lab = ck.label_array()
    S = lab == ck.SPHERE_LABEL
    target = np.zeros(ck.SIZE, bool)
    target[10:22, 6:18, 6:18] = True                       # covers part of the sphere
    assert (target & S).any()
    ck.write_case(tmp_path, target={"file": "target.nii.gz"})
    ck.write_image(tmp_path / "target.nii.gz", target.astype(np.uint8))
    out, rep = plan(tmp_path / "case.yaml")
    M = read(out, "margin_nerve.nii.gz") > 0
    trimmed = read(out, "target_trimmed.nii.gz") > 0
    removed = read(out, "removed_from_target.nii.gz") > 0
    taken = S | M
    assert np.array_equal(trimmed, target & ~taken)
    assert np.array_equal(removed, target & taken)
    assert not (trimmed & S).any() and not (trimmed & M).any()
    assert (removed & S).any() and (removed & M).any()     # both the structure and its margin go
    assert rep["target"] == {"voxels_before": int(target.sum()), "voxels_after": int(trimmed.sum()),
                             "removed_voxels": int(removed.sum()),
                             "removed_mm3": pytest.approx(removed.sum() * 0.125)}
    assert rep["structures"][0]["target_overlap_voxels"] == int(removed.sum())


# --- anisotropic spacing: thickness in mm -----------------------------------------------------------

@pytest.mark.slow
def test_anisotropic_spacing_margin_is_isotropic_in_mm(tmp_path):
    spacing = (0.3, 0.3, 0.9)
    size = (41, 41, 15)
    pts = physical(size, spacing, (0, 0, 0), IDENTITY)
    c = np.array([20 * 0.3, 20 * 0.3, 7 * 0.9])            # a voxel centre
    lab = (np.linalg.norm(pts - c, axis=-1) <= 1.5).astype(np.uint8) * 2
    case = write_grid_case(tmp_path, lab, structures=[{"name": "s", "label": 2, "preservation": 0.95}],
                           budget=shared(0.6), simulation=dict(SIM, add_fraction=0.1), spacing=spacing)
    out, rep = plan(case)
    assert rep["structures"][0]["certified"]
    S, M = lab == 2, read(out, "margin_s.nii.gz") > 0
    U = S | M
    reach = {}
    for name, u in (("x", (1, 0, 0)), ("y", (0, 1, 0)), ("z", (0, 0, 1))):
        reach[name] = axis_extent(U, pts, c, u, 0.05)
    thick_x = min(reach["x"]) - 1.5
    assert thick_x >= 1.0, reach                          # a real margin of several fine voxels
    for name in ("x", "y", "z"):
        for r in reach[name]:
            assert abs(r - reach["x"][0]) <= 0.9 + 1e-6, reach   # within one coarse voxel
    # in voxels it is clearly not the same: the coarse axis has far fewer margin voxels
    nx = round((reach["x"][0] - 1.5) / 0.3)
    nz = round((reach["z"][0] - 0.9) / 0.9)
    assert nz < nx, reach


# --- an oblique grid ------------------------------------------------------------------------------

OBL_SIZE = (28, 28, 28)
OBL_SPACING = (0.5, 0.5, 0.5)
OBL_ORIGIN = (12.5, -40.0, 7.25)


@pytest.mark.slow
def test_oblique_grid_outputs_keep_the_ct_affine_and_surround_the_structure(tmp_path):
    pts = physical(OBL_SIZE, OBL_SPACING, OBL_ORIGIN, OBLIQUE)
    c = pts[14, 14, 14]
    lab = (np.linalg.norm(pts - c, axis=-1) <= 2.0).astype(np.uint8) * 2
    lab[20:24, 4:8, 4:8] = 1                                          # a target block
    case = write_grid_case(tmp_path, lab, structures=[{"name": "nerve", "label": 2, "preservation": 0.95}],
                           budget=shared(0.3), simulation=SIM, spacing=OBL_SPACING, origin=OBL_ORIGIN,
                           direction=OBLIQUE, target={"label": 1})
    out, rep = plan(case)
    ct = nib.load(str(tmp_path / "ct.nii.gz"))
    assert not np.allclose(ct.affine[:3, :3], np.diag(np.diag(ct.affine[:3, :3])))   # really oblique
    for f in sorted(out.glob("*.nii.gz")):
        img = nib.load(str(f))
        assert img.shape == ct.shape, f.name
        assert np.allclose(img.affine, ct.affine, atol=1e-4), f.name
    S = np.asanyarray(nib.load(str(tmp_path / "labels.nii.gz")).dataobj) == 2
    M = np.asanyarray(nib.load(str(out / "margin_nerve.nii.gz")).dataobj) > 0
    assert not (M & S).any()
    assert np.all((S | M)[ndimage.binary_dilation(S, FACES)])          # every face neighbour: all round
    assert np.abs(np.argwhere(M).mean(0) - np.argwhere(S).mean(0)).max() < 0.5  # centred on it
    dist = ndimage.distance_transform_edt(~S, sampling=OBL_SPACING)
    assert dist[M].max() <= rep["structures"][0]["reach_mm"]


@pytest.mark.parametrize("direction", [OBLIQUE, rot_z(30) @ rot_x(80)],
                         ids=["rz30-rx10", "rz30-rx80 (index j ~ physical z)"])
@pytest.mark.slow
def test_anisotropic_shared_error_along_physical_z_thickens_the_margin_along_z(tmp_path, direction):
    size, spacing = (36, 36, 36), (0.4, 0.4, 0.4)
    origin = (-3.0, 8.0, 21.0)
    pts = physical(size, spacing, origin, direction)
    c = pts[18, 18, 18]
    lab = (np.linalg.norm(pts - c, axis=-1) <= 1.5).astype(np.uint8) * 2
    case = write_grid_case(tmp_path, lab, structures=[{"name": "s", "label": 2, "preservation": 0.95}],
                           budget=shared([0.1, 0.1, 0.6]), simulation=dict(SIM, add_fraction=0.1),
                           spacing=spacing, origin=origin, direction=direction)
    out, rep = plan(case)
    assert rep["structures"][0]["certified"]
    U = (lab == 2) | (read(out, "margin_s.nii.gz") > 0)
    ext = {name: axis_extent(U, pts, c, u, 0.35)
           for name, u in (("x", (1, 0, 0)), ("y", (0, 1, 0)), ("z", (0, 0, 1)))}
    for sign in (0, 1):
        assert ext["z"][sign] - 1.5 >= 2.0 * max(ext["x"][sign] - 1.5, 0.4), ext
        assert ext["z"][sign] - 1.5 >= 2.0 * max(ext["y"][sign] - 1.5, 0.4), ext
    assert ext["z"][0] - ext["x"][0] >= 2 * spacing[0], ext


# --- a single-voxel structure ----------------------------------------------------------------------

@pytest.mark.slow
def test_single_voxel_structure_is_planned_with_a_margin_around_it(tmp_path):
    n = 15
    lab = np.zeros((n, n, n), np.uint8)
    lab[7, 7, 7] = 2
    case = write_grid_case(tmp_path, lab, structures=[{"name": "dot", "label": 2, "preservation": 0.99}],
                           budget=shared(0.3), simulation=SIM)
    out, rep = plan(case)
    s = rep["structures"][0]
    assert s["structure_voxels"] == 1 and s["certified"] is True
    M = read(out, "margin_dot.nii.gz") > 0
    S = lab == 2
    assert not M[7, 7, 7]
    assert np.array_equal(M[6:9, 6:9, 6:9], ~S[6:9, 6:9, 6:9])   # all 26 neighbours are margin
    assert s["margin_voxels"] == int(M.sum()) and s["thickness_mm"]["min"] > 0
    dist = ndimage.distance_transform_edt(~S, sampling=(0.5,) * 3)
    assert dist[M].max() <= s["reach_mm"]
