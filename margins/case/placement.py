"""The case's placement: where the system sits on this patient, apart from the budget (which
describes the system). The fiducials, as a point file (CSV, 3D Slicer .mrk.json/.fcsv), inline
points, or the connected pieces of a label of the case's label map (the registration and
image_distortion sources read them when their own `fiducials:` is absent); and the robot base
pose (the robot source reads it; an attachment given in the base frame moves with it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from margins.core.exceptions import InputError
from margins.core.fiducials import label_centroids
from margins.core.points import read_points

from .spec import LabelFiducials, PlacementSpec


def placement_robot_base(spec: PlacementSpec | None, source: str) -> tuple[tuple | None, str | None]:
    """((R, origin), where from) of the case's robot base pose, or (None, None)."""
    base = spec.robot_base if spec is not None else None
    if base is None:
        return None, None
    from errormodels.robot_config import base_rotation
    try:
        rot = base_rotation(base.axes, base.rotation_deg)
    except ValueError as exc:
        raise InputError(source, str(exc), "placement.robot_base.axes") from None
    return (rot, np.asarray(base.origin_mm, dtype=float)), f"{source}: placement.robot_base"


def placement_fiducials(spec: PlacementSpec | None, base: Path, labels: np.ndarray | None, grid, source: str,
                        inputs: dict) -> tuple[np.ndarray | None, str | None]:
    """(fiducials (N, 3) LPS mm, a description of where they came from) of the case, or (None,
    None) when the case gives none. Point files resolve against the case file's folder and are
    recorded in `inputs`."""
    value = spec.fiducials if spec is not None else None
    if value is None:
        return None, None
    field = "placement.fiducials"
    if isinstance(value, LabelFiducials):
        if labels is None:
            raise InputError(source, "fiducials from a label need the case's 'labels' map", field)
        _, pts, _ = label_centroids(labels, grid, value.label, f"{source}: {field}", value.count, value.min_voxels)
        return pts, f"{source}: {field} (label {value.label}, {len(pts)} pieces)"
    if isinstance(value, str):
        path = Path(value).expanduser()
        path = path if path.is_absolute() else base / path
        pts = read_points(path)[1]
        inputs[field] = path
        return pts, str(path)
    return np.asarray(value, dtype=float), f"{source}: {field}"


def placement_report(case) -> dict | None:
    """What `margin check` prints of the placement: the registration fiducials (the case's, or a
    source's own), their centroid, and per structure its centroid's distance from it, the RMS TRE
    Fitzpatrick's formula predicts there (with the registration source's FLE) and whether it lies
    inside the fiducials' convex hull (outside, TRE grows fast: a warning). None without fiducials."""
    from scipy.spatial import Delaunay, QhullError

    from margins.core.pointreg import predict_tre_rms
    reg = next((s for s in case.budget.sources if getattr(s, "type_name", "") == "registration"), None)
    fid = case.fiducials if case.fiducials is not None else (reg.fiducials if reg is not None else None)
    if fid is None:
        return None
    fid = np.asarray(fid, dtype=float)
    centre = fid.mean(axis=0)
    try:
        hull = Delaunay(fid) if len(fid) >= 4 else None
    except QhullError:
        hull = None                                   # coplanar fiducials enclose no volume
    rows = []
    for s in case.structures:
        c = case.grid.index_to_physical(np.argwhere(s.mask).mean(axis=0, keepdims=True))
        tre = float(predict_tre_rms(fid, reg.fle_rms_mm, c)[0]) if reg is not None else None
        rows.append({"structure": s.name, "centroid_mm": c[0].tolist(),
                     "distance_mm": float(np.linalg.norm(c[0] - centre)), "tre_rms_mm": tre,
                     "inside_hull": bool(hull is not None and hull.find_simplex(c)[0] >= 0)})
    base = case.robot_base
    return {"fiducials": len(fid), "centroid_mm": centre.tolist(),
            "robot_base": None if base is None else {"origin_mm": base[1].tolist(), "axes": base[0].T.tolist()},
            "source": "the case's placement.fiducials" if case.fiducials is not None else f"budget source {reg.name}",
            "fle_rms_mm": reg.fle_rms_mm if reg is not None else None, "hull": hull is not None, "structures": rows}
