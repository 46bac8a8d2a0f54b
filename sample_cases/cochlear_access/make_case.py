"""Generate the cochlear-access phantom: a right temporal bone at 0.1 mm around one drill path.

Run ``python sample_cases/cochlear_access/make_case.py``. It writes next to itself, deterministically
(running it again rewrites the same bytes): ``ct.nii.gz`` (int16 HU), ``labels.nii.gz`` (uint8),
``points.mrk.json`` (the round window and two entries, a 3D Slicer point list) and
``fiducials.mrk.json`` (the drill guide's three bone markers). The case file is ``case.yaml``.

Minimally invasive cochlear access (Labadie et al.; Noble et al., Int J Med Robot 2010) drills one
straight tunnel from the lateral mastoid surface through the facial recess - the gap between the
facial nerve's mastoid segment and the chorda tympani - into the middle ear and to the round
window. The phantom is built around that path in an anatomical frame (lateral, posterior,
superior; origin at the round window) and stored in LPS with the round window at ROUND_WINDOW_LPS:

* facial nerve (label 2, 1.3 mm across): the tympanic segment above the oval window, the second
  genu, the mastoid segment descending behind the path and out of the image's lower face;
* chorda tympani (label 3, 0.5 mm): branching from the mastoid segment 5 mm below the recess,
  running up in front of the path through the recess, then to the tympanic membrane's rim;
* ossicles (label 4): the incus body above the recess (its buttress), its long process and the
  stapes down to the oval window;
* external auditory canal (label 5, 6.6 mm across): in front of and below the path, out of the
  lateral face, closed medially by the tympanic membrane;
* round window (label 6, 1.4 mm across): the target region on the middle ear's medial wall.

The facial recess is 2.5 mm wide where the centred path crosses it (nerve surface to chorda
surface across the path): a 1.5 mm drill on that path clears each by 0.5 mm. ``entry_centred``
in points.mrk.json is that path's entry on the bone surface; ``entry_planned`` is a hand-placed
entry 1.24 mm off it, whose tunnel passes 0.25 mm nearer the nerve at the recess (the one a
search should improve). The centred path is not the safest: the nerve is to be preserved at
0.999 and the chorda at 0.95, so the safest path runs nearer the chorda (README). The CT: air -1000, soft tissue 40, mastoid 900
with a 1.5 mm lateral cortex of 1600, the otic capsule 1900, the canal and the middle ear air; no
noise (the file stays small).
The field of view is the region around the path, as cropped from a scan that also holds the
markers (they lie outside it, about 50 mm apart).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from scipy.spatial import cKDTree

from margins.core.markups import write_mrk_json

HERE = Path(__file__).resolve().parent
H = 0.1                                          # mm
LO, HI = np.array([-3.0, -10.0, -7.0]), np.array([29.0, 13.0, 12.0])   # anatomical box (mm)
ROUND_WINDOW_LPS = np.array([-36.0, 10.0, -28.0])
DRILL_R = 0.75                                   # 1.5 mm drill
R_NERVE, R_CHORDA = 0.65, 0.25
CLEAR = 0.5                                      # each side, on the centred path
RECESS_S = 6.5                                   # mm from the round window along the path
U = np.array([1.0, 0.35, 0.30]) / np.linalg.norm([1.0, 0.35, 0.30])   # round window -> entry
TYMPANIC = np.array([-5.0, -8.8, 2.0])          # the tympanic segment: from the second genu, anterior
STAPES_HEAD, FOOTPLATE = np.array([1.3, -1.0, 2.3]), np.array([-0.3, -1.0, 2.3])


def to_lps(p):
    """Anatomical (lateral, posterior, superior; round window at 0) -> LPS mm (right ear: lateral = -x)."""
    p = np.asarray(p, dtype=float)
    return ROUND_WINDOW_LPS + p * np.array([-1.0, 1.0, 1.0])


def surface_x(y, z):
    """The lateral bone surface: x = 24 mm, gently convex."""
    return 24.0 + 0.03 * ((y - 6.0) ** 2 + (z - 4.0) ** 2)


def entry_on_surface(d: np.ndarray) -> np.ndarray:
    """Where the ray from the round window along d meets the lateral bone surface (bisection)."""
    a, b = 10.0, 60.0
    for _ in range(80):
        m = (a + b) / 2
        p = m * d
        a, b = (m, b) if p[0] < surface_x(p[1], p[2]) else (a, m)
    return a * d


def frame():
    """(Q, v1, v2): the recess point on the centred axis and the directions across it (v1 towards
    the nerve, posterior; v2 superior)."""
    y = np.array([0.0, 1.0, 0.0])
    v1 = y - (y @ U) * U
    v1 /= np.linalg.norm(v1)
    return RECESS_S * U, v1, np.cross(U, v1)


def polyline(points, step=0.02, round_mm=1.5):
    """Dense samples of a polyline with its corners rounded (quadratic Bezier over +-round_mm)."""
    P = [np.asarray(p, dtype=float) for p in points]
    out = []
    for i in range(len(P) - 1):
        a, b = P[i], P[i + 1]
        d = np.linalg.norm(b - a)
        ta = min(round_mm, d / 2) / d if i > 0 else 0.0
        tb = 1 - (min(round_mm, d / 2) / d if i < len(P) - 2 else 0.0)
        t = np.linspace(ta, tb, max(2, int(d * (tb - ta) / step)))
        out.append(a + t[:, None] * (b - a))
        if i < len(P) - 2:                      # the rounded corner at b
            c = P[i + 2]
            p0 = a + tb * (b - a)
            p2 = b + min(round_mm, np.linalg.norm(c - b) / 2) / np.linalg.norm(c - b) * (c - b)
            s = np.linspace(0, 1, 60)[:, None]
            out.append((1 - s) ** 2 * p0 + 2 * s * (1 - s) * b + s ** 2 * p2)
    return np.vstack(out)


def anatomy():
    """Centrelines and shapes in the anatomical frame (module docstring)."""
    Q, v1, v2 = frame()
    c_n, c_c = DRILL_R + CLEAR + R_NERVE, DRILL_R + CLEAR + R_CHORDA
    down = -v2                                                   # the mastoid segment descends
    nerve_at = lambda t: Q + c_n * v1 + t * down                  # noqa: E731
    genu = nerve_at(-2.5)
    nerve = polyline([genu + TYMPANIC, genu, nerve_at(4.0), nerve_at(12.0)])
    cq = Q - c_c * v1
    tm_rim = np.array([2.8, -1.4, 3.4])                           # tympanic membrane's posterior-superior rim
    chorda = polyline([nerve_at(5.0), cq - 1.6 * v2, cq + 1.4 * v2, tm_rim, np.array([2.9, -4.5, 3.6])],
                      round_mm=0.8)
    incus = Q + 3.3 * v2 - 0.9 * v1
    ossicle_lines = polyline([incus, STAPES_HEAD, FOOTPLATE], round_mm=0.4)
    return dict(Q=Q, v1=v1, v2=v2, nerve=nerve, chorda=chorda, incus=incus, ossicle_lines=ossicle_lines,
                eac=(np.array([4.0, -4.2, 0.5]), np.array([40.0, 4.6, 5.4]), 3.3))


def near_line(pts, line, radius):
    """Voxel centres within `radius` of a densely sampled centreline (only those in its box queried)."""
    box = np.all((pts >= line.min(0) - radius - H) & (pts <= line.max(0) + radius + H), axis=1)
    out = np.zeros(len(pts), dtype=bool)
    d, _ = cKDTree(line).query(pts[box], distance_upper_bound=radius + 0.05)
    out[box] = d <= radius
    return out


def segment_dist(pts, a, b):
    d = b - a
    t = np.clip((pts - a) @ d / (d @ d), 0, 1)
    return np.linalg.norm(pts - a - t[:, None] * d, axis=1)


def build():
    an = anatomy()
    n = np.round((HI - LO) / H).astype(int)
    idx = np.indices(n).reshape(3, -1).T
    pts = LO + (idx + 0.5) * H                                   # anatomical voxel centres
    x, y, z = pts.T
    ct = np.full(len(pts), -1000, np.int16)
    skin = surface_x(y, z) + 4.0
    ct[x <= skin] = 40
    bone = x <= surface_x(y, z)
    ct[bone] = 900
    ct[bone & (x > surface_x(y, z) - 1.5)] = 1600
    ct[(x < 0.6) & (np.linalg.norm(pts - np.array([-1.5, -1.0, 0.5]), axis=1) < 4.5)] = 1900   # otic capsule
    lab = np.zeros(len(pts), np.uint8)
    a, b, r = an["eac"]
    t = (pts - a) @ (b - a) / ((b - a) @ (b - a))
    canal = (segment_dist(pts, a, b) <= r) & (t >= 0)            # a cylinder: the membrane closes it flat
    ear = (((x - 2.0) / 2.0) ** 2 + ((y + 1.0) / 5.0) ** 2 + ((z - 1.5) / 4.0) ** 2 <= 1) & (x > 0.0)
    ct[canal | ear] = -1000
    lab[canal] = 5
    lab[np.linalg.norm(pts, axis=1) <= 0.7] = 6
    ct[lab == 6] = 100                                           # the membrane and the niche's fluid
    oss = near_line(pts, an["ossicle_lines"], 0.35) | (
        np.sum(((pts - an["incus"]) / np.array([1.2, 0.9, 1.4])) ** 2, axis=1) <= 1)
    lab[oss] = 4
    ct[oss] = 1400
    chorda = near_line(pts, an["chorda"], R_CHORDA)
    nerve = near_line(pts, an["nerve"], R_NERVE)
    overlap = [int(np.count_nonzero(m & (lab > 0))) for m in (chorda, nerve)]
    if any(overlap):
        raise SystemExit(f"error: the chorda / nerve overlap other structures by {overlap} voxels "
                         f"(labels {np.unique(lab[chorda & (lab > 0)]).tolist()} / {np.unique(lab[nerve & (lab > 0)]).tolist()})")
    lab[chorda] = 3
    lab[nerve] = 2
    ct[chorda | nerve] = 40
    return an, n, ct.reshape(n), lab.reshape(n)


def write(array, path, n):
    img = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(array, (2, 1, 0))))
    img.SetSpacing((H, H, H))
    # index i runs along LPS +x = medial for a right ear: the anatomical box's lateral end first
    corner = LO * np.array([1, 1, 1]) + 0.5 * H
    img.SetOrigin(tuple(float(v) for v in to_lps([HI[0] - 0.5 * H, corner[1], corner[2]])))
    img.SetDirection((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))
    tmp = path.with_suffix(".tmp.nii.gz")
    sitk.WriteImage(img, str(tmp), useCompression=True)
    os.replace(tmp, path)


def main() -> None:
    an, n, ct, lab = build()
    # the arrays are in anatomical index order (lateral first); LPS x runs the other way
    ct, lab = ct[::-1], lab[::-1]
    write(ct, HERE / "ct.nii.gz", n)
    write(lab, HERE / "labels.nii.gz", n)
    best = entry_on_surface(U)
    Q, v1 = an["Q"], an["v1"]
    planned_dir = Q + 0.25 * v1
    planned = entry_on_surface(planned_dir / np.linalg.norm(planned_dir))
    write_mrk_json(HERE / "points.mrk.json", [to_lps(np.zeros(3)), to_lps(best), to_lps(planned)],
                   ["round_window", "entry_centred", "entry_planned"])
    write_mrk_json(HERE / "fiducials.mrk.json",
                   [to_lps(p) for p in ([26.0, 14.0, 30.0], [24.0, 18.0, -22.0], [27.0, -32.0, 10.0])],
                   ["superior", "mastoid_tip", "zygoma"])
    for name, line, rad in (("facial nerve", an["nerve"], R_NERVE), ("chorda tympani", an["chorda"], R_CHORDA),
                            ("ossicles", an["ossicle_lines"], 0.35)):
        dd = segment_dist(line, np.zeros(3), best).min() - rad - DRILL_R
        print(f"{name}: centred tunnel wall clearance {dd:.3f} mm (centreline)")
    a, b, r = an["eac"]
    eac_axis = a + np.linspace(0, 1, 4000)[:, None] * (b - a)
    print(f"external auditory canal: clearance {segment_dist(eac_axis, np.zeros(3), best).min() - r - DRILL_R:.3f} mm")
    print(f"entries (LPS): centred {np.round(to_lps(best), 3).tolist()}, planned "
          f"{np.round(to_lps(planned), 3).tolist()} ({np.linalg.norm(planned - best):.2f} mm apart)")
    print(f"grid {n.tolist()} voxels of {H} mm")


if __name__ == "__main__":
    main()
