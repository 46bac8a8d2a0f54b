"""Generate the synthetic temporal-bone phantom of this sample case.

Run ``python sample_cases/temporal_bone/make_phantom.py``. It writes, next to itself,

* ``ct.nii.gz``     - int16 CT in Hounsfield units,
* ``labels.nii.gz`` - uint8 label map on exactly the same grid,

and prints a summary. The output is deterministic (fixed seed, no time stamps): running the
script again rewrites the same bytes.

``--spacing 0.1 --dura --out DIR`` writes the same anatomy at 0.1 mm (400 x 420 x 380 voxels,
clinical temporal-bone CT resolution) into DIR, with the sigmoid sinus extended by a dura-like
sheet (label 4 as well) along the posterior fossa, so that one structure has a very large surface
(the benchmark's fine case; not committed: about 20 MB and a minute to build).

Grid
----
0.25 mm isotropic voxels (default; ``--spacing``), 160 x 168 x 152 voxels (40 x 42 x 38 mm),
origin (-20, -21, -19) mm (the first voxel centre), identity direction. The three axes deliberately have different sizes and
origins so that a swapped or transposed axis in a consumer shows up at once.

Frame and side
--------------
SimpleITK's physical frame (LPS, mm): +x = patient left, +y = posterior, +z = superior. The
phantom is a RIGHT ear, so lateral is -x and medial is +x; anterior is -y.

Anatomy (synthetic; shapes, sizes and HU values are plausible textbook values, not measured)
---------------------------------------------------------------------------------------------
Everything is defined in physical millimetres: tubes are smooth centrelines (cubic splines
through a few control points) swept with a radius, i.e. the set of points closer than the
radius to the centreline (rounded ends). The geometry is then sampled at the voxel centres.

* Bone: everything medial of a gently convex lateral cortex surface (x ~ -13 mm at the
  mastoid) is dense bone, ~1650 HU with a smooth +-50 HU texture (range ~1500-1800 HU).
  Lateral of the cortex is 4 mm of soft tissue (scalp, 40 HU), then air (-1000 HU).
* Middle cranial fossa (brain, 35 HU) above a tegmen at z = 14.5 mm; posterior fossa (brain)
  behind a plane posteromedial of the mastoid, forming the groove of the sigmoid sinus.
* Mastoid air cells: ~200 small polyhedral cells (seeds >= 1.8 mm apart, each cut to a random
  0.9-2.2 mm radius) in an ellipsoidal mastoid region behind the ear canal, filled with air and
  separated by thin (~0.35 mm) bony septa (Voronoi cells of random seeds), plus a larger round
  antrum (2.4 mm radius) above the second genu.
  The cortex, the tegmen and a thin wall around every structure stay solid bone.
* Label 2, facial nerve (30 HU), 1.3 mm diameter, ~23 mm long: a tympanic segment running
  posteriorly and slightly downward, the second genu, and a vertical mastoid segment down to
  the stylomastoid foramen. It runs in a bony canal (no air cells within 0.6 mm).
* Label 3, chorda tympani (30 HU), ~0.44 mm diameter (a hair over 0.4 mm so that it stays
  connected at 0.25 mm voxels), leaving the mastoid segment ~5.5 mm above the foramen and
  running forwards and upwards ~9 mm towards the posterosuperior edge of the ear drum. Where it
  leaves the nerve, the nerve label takes precedence.
* Label 4, sigmoid sinus (blood, 50 HU), 8 mm diameter, an S-shaped tube ~24 mm long behind
  the mastoid, from the transverse-sinus end (top) down and forwards towards the jugular bulb.
  With ``--dura``: plus the dura of the posterior fossa next to it, a sheet 0.6 mm thick just
  inside the fossa's bony surface, within 12 mm of the sinus centreline and below the tegmen.
* Label 5, external auditory canal (air), 8 mm diameter, roughly horizontal (lateral-medial),
  anterior of the mastoid, from the skin surface to a rounded medial end at the ear drum.
  In the CT the air continues out through the skin; the label stops at the skin.
  (The middle ear cavity is not modelled: medial of the canal end is bone.)
* Label 1, target: a canal-wall-up mastoidectomy cavity - the bone (mostly the air-cell region,
  including the lateral cortex and the antrum) inside a bowl-shaped ellipsoid behind the canal,
  carved so that it keeps >= 0.5 mm from the facial nerve, 0.4 mm from the sigmoid sinus,
  0.5 mm from the chorda tympani, 1.0 mm from the ear canal and 1.0 mm from the cranial fossae
  (distances between the analytic surfaces). Only its largest connected piece is kept.

The CT is the tissue-value image blurred with a 0.15 mm Gaussian (scanner point spread)
plus 5 HU Gaussian noise, rounded to int16. Only numpy, scipy and SimpleITK are used.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from scipy import ndimage
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree

HERE = Path(__file__).resolve().parent
SEED = 20240917

# ---------------------------------------------------------------------------------------------
# Grid (index i, j, k along physical x, y, z; identity direction); --spacing changes SPACING and SIZE
EXTENT_MM = (40.0, 42.0, 38.0)
SPACING = 0.25
SIZE = tuple(int(round(e / SPACING)) for e in EXTENT_MM)     # (160, 168, 152)
ORIGIN = (-20.0, -21.0, -19.0)
DURA = False                    # --dura: the sinus label includes the posterior fossa's dura
DURA_MM, DURA_REACH_MM = 0.6, 12.0

# ---------------------------------------------------------------------------------------------
# Tissue values (HU)
HU_AIR, HU_SOFT, HU_BRAIN, HU_BONE = -1000.0, 40.0, 35.0, 1650.0
HU_BONE_TEXTURE = 50.0          # standard deviation of the smooth bone texture
HU_NERVE, HU_BLOOD = 30.0, 50.0
PSF_SIGMA_MM = 0.15
NOISE_HU = 5.0

# Labels
TARGET, FACIAL_NERVE, CHORDA, SINUS, EAC = 1, 2, 3, 4, 5
LABEL_NAMES = {TARGET: "target (mastoidectomy)", FACIAL_NERVE: "facial nerve",
               CHORDA: "chorda tympani", SINUS: "sigmoid sinus", EAC: "external auditory canal"}

# ---------------------------------------------------------------------------------------------
# Anatomy in physical mm (LPS, right ear: lateral = -x, anterior = -y, superior = +z)
CORTEX_X0, CORTEX_CURVATURE, CORTEX_CENTRE_YZ = -13.0, 0.010, (2.0, 0.0)
SCALP_MM = 4.0
TEGMEN_Z = 14.5                 # middle cranial fossa above
SQUAMA_MM = 2.0                 # the fossae start this far medial of the cortex
POST_FOSSA_NORMAL = np.array([0.5, 1.0, 0.0]) / np.hypot(0.5, 1.0)  # posteromedial
POST_FOSSA_OFFSET = 8.0         # posterior fossa: POST_FOSSA_NORMAL . p > offset

FACIAL_NERVE_R = 0.65
FACIAL_NERVE_PTS = [            # geniculate end -> tympanic -> second genu -> mastoid -> foramen
    (-1.0, -9.0, 5.0), (-2.2, -5.0, 4.6), (-3.2, -1.5, 4.0), (-3.9, 0.6, 2.4),
    (-4.3, 1.2, 0.0), (-4.5, 1.5, -5.0), (-4.8, 1.8, -10.0)]
CHORDA_R = 0.22
CHORDA_BRANCH_Z = -4.5          # leaves the mastoid segment here
CHORDA_PTS = [(-5.2, -1.2, -1.2), (-4.5, -3.5, 2.5)]   # after the branch point
SINUS_R = 4.0
SINUS_PTS = [(-2.0, 12.0, 10.0), (-4.0, 11.0, 4.0), (-3.5, 10.0, -2.0), (-1.0, 8.5, -7.5),
             (2.5, 7.0, -11.0)]
EAC_R = 4.0
EAC_PTS = [(-22.0, -8.0, 0.0), (-15.0, -7.8, 1.2), (-9.0, -6.5, 1.0)]  # lateral (outside) -> drum

MASTOID_CENTRE, MASTOID_AXES = (-12.5, 4.5, 0.0), (10.5, 9.5, 11.0)   # air-cell region
CELL_MIN_SPACING, CELL_R_RANGE, SEPTUM_MM = 1.8, (0.9, 2.2), 0.35
CELL_CANDIDATES = 30000
ANTRUM_CENTRE, ANTRUM_R = (-7.0, 0.5, 6.5), 2.4
CELLS_KEEP_FROM = {"nerve": 0.6, "chorda": 0.5, "sinus": 0.6, "eac": 1.0, "fossa": 0.8,
                   "cortex": 1.2}

TARGET_CENTRE, TARGET_AXES = (-13.0, 4.0, 1.0), (10.0, 8.5, 10.0)
TARGET_KEEP_FROM = {"nerve": 0.5, "chorda": 0.5, "sinus": 0.4, "eac": 1.0, "fossa": 1.0}


# ---------------------------------------------------------------------------------------------
# Geometry helpers
def centreline(points, step: float = 0.1) -> np.ndarray:
    """Points ~`step` mm apart along a chord-length-parametrised cubic spline through `points`."""
    p = np.asarray(points, dtype=float)
    if len(p) == 2:
        n = max(2, int(np.ceil(np.linalg.norm(p[1] - p[0]) / step)) + 1)
        return p[0] + np.linspace(0.0, 1.0, n)[:, None] * (p[1] - p[0])
    t = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    spline = CubicSpline(t, p, axis=0, bc_type="natural")
    return spline(np.linspace(0.0, t[-1], int(np.ceil(t[-1] / step)) + 1))


def curve_length(curve: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(curve, axis=0), axis=1).sum())


class Field:
    """Voxel-centre coordinates of the grid (mm), as broadcastable axis vectors."""

    def __init__(self):
        self.axes = [ORIGIN[d] + SPACING * np.arange(SIZE[d], dtype=float) for d in range(3)]
        self.x = self.axes[0][:, None, None]
        self.y = self.axes[1][None, :, None]
        self.z = self.axes[2][None, None, :]

    def distance_to_curve(self, curve: np.ndarray, reach: float) -> np.ndarray:
        """Exact distance (mm) to the polyline `curve` where it is below `reach`; elsewhere a value
        >= reach (or +inf). Each segment is evaluated on its own box grown by `reach`."""
        out = np.full(SIZE, np.inf)
        for a, b in zip(curve[:-1], curve[1:], strict=True):
            box = []
            for d in range(3):
                lo = np.searchsorted(self.axes[d], min(a[d], b[d]) - reach)
                hi = np.searchsorted(self.axes[d], max(a[d], b[d]) + reach, side="right")
                box.append(slice(lo, hi))
            px, py, pz = (self.axes[d][box[d]] for d in range(3))
            px, py, pz = px[:, None, None], py[None, :, None], pz[None, None, :]
            ab = b - a
            t = ((px - a[0]) * ab[0] + (py - a[1]) * ab[1] + (pz - a[2]) * ab[2]) / (ab @ ab)
            t = np.clip(t, 0.0, 1.0)
            d2 = ((px - a[0] - t * ab[0]) ** 2 + (py - a[1] - t * ab[1]) ** 2
                  + (pz - a[2] - t * ab[2]) ** 2)
            view = out[tuple(box)]
            np.minimum(view, np.sqrt(d2), out=view)
        return out

    def ellipsoid(self, centre, axes) -> np.ndarray:
        return (((self.x - centre[0]) / axes[0]) ** 2 + ((self.y - centre[1]) / axes[1]) ** 2
                + ((self.z - centre[2]) / axes[2]) ** 2) <= 1.0


def cortex_x(y, z):
    """x of the lateral bone surface (convex laterally)."""
    cy, cz = CORTEX_CENTRE_YZ
    return CORTEX_X0 + CORTEX_CURVATURE * ((y - cy) ** 2 + (z - cz) ** 2)


def fossa_signed_distance(x, y, z):
    """Signed distance (mm, > 0 inside) to the nearer cranial fossa, ignoring their lateral limit."""
    middle = z - TEGMEN_Z
    posterior = (POST_FOSSA_NORMAL[0] * x + POST_FOSSA_NORMAL[1] * y + POST_FOSSA_NORMAL[2] * z
                 - POST_FOSSA_OFFSET)
    return np.maximum(middle, posterior)


# ---------------------------------------------------------------------------------------------
def build():
    rng = np.random.default_rng(SEED)
    f = Field()

    nerve_c = centreline(FACIAL_NERVE_PTS)
    branch = nerve_c[np.argmin(np.abs(nerve_c[:, 2] - CHORDA_BRANCH_Z))]
    chorda_c = centreline([tuple(branch)] + CHORDA_PTS)
    sinus_c = centreline(SINUS_PTS)
    eac_c = centreline(EAC_PTS)
    curves = {"facial nerve": nerve_c, "chorda tympani": chorda_c, "sigmoid sinus": sinus_c,
              "external auditory canal": eac_c}

    # signed distances to the structure surfaces (mm, < 0 inside); +inf far away
    reach = 8.0
    d_nerve = f.distance_to_curve(nerve_c, reach) - FACIAL_NERVE_R
    d_chorda = f.distance_to_curve(chorda_c, reach) - CHORDA_R
    d_sinus = f.distance_to_curve(sinus_c, reach) - SINUS_R
    d_eac = f.distance_to_curve(eac_c, reach) - EAC_R

    cortex = cortex_x(f.y, f.z)                                  # (1, ny, nz)
    depth = f.x - cortex                                         # mm medial of the cortex
    body = depth >= -SCALP_MM
    fossa_d = fossa_signed_distance(f.x, f.y, f.z)
    fossa = (fossa_d > 0) & (depth > SQUAMA_MM)
    # distance-to-fossa surrogate used for keeping clear of the fossae
    d_fossa = np.where(depth > SQUAMA_MM, -fossa_d, np.inf)
    bone = (depth >= 0) & ~fossa

    # --- labels -------------------------------------------------------------------------------
    nerve = d_nerve <= 0
    chorda = (d_chorda <= 0) & ~nerve
    sinus = d_sinus <= 0
    if DURA:    # the dura lining the posterior fossa next to the sinus, joined to it
        n = POST_FOSSA_NORMAL
        posterior = n[0] * f.x + n[1] * f.y + n[2] * f.z - POST_FOSSA_OFFSET   # > 0 in the fossa
        inner = np.zeros(SIZE, bool)          # clear of the volume border, as every label
        inner[tuple(slice(int(np.ceil(3.5 / SPACING)), n - int(np.ceil(3.5 / SPACING))) for n in SIZE)] = True
        sheet = ((posterior > 0) & (posterior <= DURA_MM) & (depth > SQUAMA_MM) & (f.z < TEGMEN_Z)
                 & (f.distance_to_curve(sinus_c, DURA_REACH_MM + 1.0) <= DURA_REACH_MM) & inner)
        sinus = sinus | sheet
        d_sinus = np.where(sheet, np.minimum(d_sinus, 0.0), d_sinus)
    eac = (d_eac <= 0) & body

    keep = TARGET_KEEP_FROM
    target = (f.ellipsoid(TARGET_CENTRE, TARGET_AXES) & bone
              & (d_nerve >= keep["nerve"]) & (d_chorda >= keep["chorda"])
              & (d_sinus >= keep["sinus"]) & (d_eac >= keep["eac"]) & (d_fossa >= keep["fossa"]))
    pieces, n = ndimage.label(target, structure=np.ones((3, 3, 3)))
    if n > 1:
        sizes = np.bincount(pieces.ravel())[1:]
        target = pieces == (1 + int(np.argmax(sizes)))

    labels = np.zeros(SIZE, dtype=np.uint8)
    for value, mask in ((TARGET, target), (FACIAL_NERVE, nerve), (CHORDA, chorda),
                        (SINUS, sinus), (EAC, eac)):
        assert not np.any(labels[mask]), f"label {value} overlaps an earlier one"
        labels[mask] = value

    # --- mastoid air cells --------------------------------------------------------------------
    k = CELLS_KEEP_FROM
    cell_region = (f.ellipsoid(MASTOID_CENTRE, MASTOID_AXES) & bone & (depth >= k["cortex"])
                   & (d_nerve >= k["nerve"]) & (d_chorda >= k["chorda"]) & (d_sinus >= k["sinus"])
                   & (d_eac >= k["eac"]) & (d_fossa >= k["fossa"]))
    region_idx = np.argwhere(cell_region)
    # seeds: dart throwing among region voxel centres (jittered), at least CELL_MIN_SPACING apart
    picks = region_idx[rng.integers(0, len(region_idx), CELL_CANDIDATES)]
    cand = (np.asarray(ORIGIN) + SPACING * picks
            + rng.uniform(-0.5 * SPACING, 0.5 * SPACING, (CELL_CANDIDATES, 3)))
    seeds = [np.asarray(ANTRUM_CENTRE)]
    for c in cand:
        if np.min(np.linalg.norm(np.asarray(seeds) - c, axis=1)) >= CELL_MIN_SPACING:
            seeds.append(c)
    seeds = np.asarray(seeds)
    radii = rng.uniform(*CELL_R_RANGE, len(seeds))
    radii[0] = ANTRUM_R
    # a voxel is air if it is well inside the Voronoi cell of its nearest seed (thin septa)
    # and within that seed's radius
    pts = np.asarray(ORIGIN) + SPACING * region_idx
    dist, nearest = cKDTree(seeds).query(pts, k=2)
    gap = np.linalg.norm(seeds[nearest[:, 1]] - seeds[nearest[:, 0]], axis=1)
    to_septum = (dist[:, 1] ** 2 - dist[:, 0] ** 2) / (2.0 * gap)    # distance to the bisector
    is_air = (to_septum >= 0.5 * SEPTUM_MM) & (dist[:, 0] <= radii[nearest[:, 0]])
    # the antrum is one big round cell, whatever its neighbours
    is_air |= np.linalg.norm(pts - np.asarray(ANTRUM_CENTRE), axis=1) <= ANTRUM_R
    air_cells = np.zeros(SIZE, dtype=bool)
    air_cells[tuple(region_idx[is_air].T)] = True

    # --- CT -----------------------------------------------------------------------------------
    texture = ndimage.gaussian_filter(rng.standard_normal(SIZE), sigma=1.5 / SPACING)
    texture *= HU_BONE_TEXTURE / texture.std()
    hu = np.full(SIZE, HU_AIR)
    hu[np.broadcast_to(body, SIZE)] = HU_SOFT
    hu[bone] = HU_BONE + texture[bone]
    hu[fossa] = HU_BRAIN
    hu[air_cells] = HU_AIR
    hu[d_eac <= 0] = HU_AIR            # the canal air continues out through the skin
    hu[sinus] = HU_BLOOD
    hu[nerve | chorda] = HU_NERVE
    hu = ndimage.gaussian_filter(hu, sigma=PSF_SIGMA_MM / SPACING)
    hu += NOISE_HU * rng.standard_normal(SIZE)
    ct = np.clip(np.rint(hu), -1024, 3071).astype(np.int16)

    info = {"curves": curves, "seeds": len(seeds), "air_cells": air_cells}
    return ct, labels, info


def check(labels: np.ndarray) -> None:
    """The promises of the docstring: every label present, in one piece, clear of the border."""
    for value, name in LABEL_NAMES.items():
        mask = labels == value
        assert mask.any(), f"{name} is empty"
        assert ndimage.label(mask)[1] == 1, f"{name} is not one 6-connected piece"
        idx = np.argwhere(mask)
        margin = SPACING * min(idx.min(), (np.asarray(SIZE) - 1 - idx.max(0)).min())
        assert margin >= 3.0, f"{name} comes within {margin} mm of the volume border"
    target = labels == TARGET
    for value in (FACIAL_NERVE, CHORDA, SINUS, EAC):
        touching = ndimage.binary_dilation(labels == value, structure=np.ones((3, 3, 3))) & target
        assert not touching.any(), f"the target touches {LABEL_NAMES[value]}"


def to_image(array: np.ndarray) -> sitk.Image:
    image = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(array, (2, 1, 0))))
    image.SetSpacing((SPACING,) * 3)
    image.SetOrigin(ORIGIN)
    image.SetDirection((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))
    return image


def write(array: np.ndarray, name: str, description: str) -> Path:
    image = to_image(array)
    image.SetMetaData("ITK_FileNotes", description)  # NIfTI "descrip"
    path = HERE / name
    tmp = HERE / f".{name}.tmp.nii.gz"
    sitk.WriteImage(image, os.fspath(tmp), useCompression=True)
    os.replace(tmp, path)
    return path


def summary(ct: np.ndarray, labels: np.ndarray, info: dict, paths: list[Path]) -> None:
    voxel_mm3 = SPACING ** 3
    print(f"grid {SIZE} voxels, spacing {SPACING} mm, origin {ORIGIN} mm (LPS, right ear)")
    print(f"CT range {ct.min()} .. {ct.max()} HU; {info['seeds']} air-cell seeds, "
          f"{int(info['air_cells'].sum())} air-cell voxels")
    print("label  voxels    mm^3   bounding box x, y, z (mm, voxel centres)          pieces")
    for value, name in LABEL_NAMES.items():
        mask = labels == value
        idx = np.argwhere(mask)
        lo = np.asarray(ORIGIN) + SPACING * idx.min(0)
        hi = np.asarray(ORIGIN) + SPACING * idx.max(0)
        box = ", ".join(f"[{a:6.2f}, {b:6.2f}]" for a, b in zip(lo, hi, strict=True))
        _, pieces = ndimage.label(mask, structure=np.ones((3, 3, 3)))
        print(f"{value:5d} {mask.sum():7d} {mask.sum() * voxel_mm3:7.1f}   {box}   {pieces}  {name}")
    for name, curve in info["curves"].items():
        if name != "external auditory canal":
            print(f"centreline length {name}: {curve_length(curve):.1f} mm")
    target = labels == TARGET
    print("nearest distance target -> structure (voxel centre to voxel centre):")
    for value in (FACIAL_NERVE, CHORDA, SINUS, EAC):
        dist = ndimage.distance_transform_edt(labels != value, sampling=SPACING)
        print(f"  {LABEL_NAMES[value]:25s} {dist[target].min():.2f} mm")
    for path in paths:
        print(f"{path.name}: {path.stat().st_size / 1e6:.2f} MB")


def configure(spacing: float, dura: bool, out: Path) -> None:
    """Set the grid spacing (the anatomy stays in mm), the dura sheet and the output folder."""
    global SPACING, SIZE, DURA, HERE
    SPACING, DURA, HERE = float(spacing), bool(dura), Path(out)
    SIZE = tuple(int(round(e / SPACING)) for e in EXTENT_MM)


def main(argv=None) -> None:
    import argparse
    ap = argparse.ArgumentParser(description="Write the synthetic temporal-bone phantom.")
    ap.add_argument("--spacing", type=float, default=0.25, help="voxel size, mm (default 0.25)")
    ap.add_argument("--dura", action="store_true", help="extend the sinus label by a dura sheet")
    ap.add_argument("--out", type=Path, default=HERE, help="output folder (default: beside this script)")
    args = ap.parse_args(argv)
    configure(args.spacing, args.dura, args.out)
    HERE.mkdir(parents=True, exist_ok=True)
    ct, labels, info = build()
    check(labels)
    paths = [write(ct, "ct.nii.gz", "synthetic temporal bone phantom CT (HU)"),
             write(labels, "labels.nii.gz",
                   "1 target 2 facial nerve 3 chorda 4 sigmoid sinus 5 EAC")]
    summary(ct, labels, info, paths)


if __name__ == "__main__":
    main()
