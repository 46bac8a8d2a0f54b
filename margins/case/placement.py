"""The case's placement: where the system sits on this patient, apart from the budget (which
describes the system). The fiducials, as a point file (CSV, 3D Slicer .mrk.json/.fcsv), inline
points, or the connected pieces of a label of the case's label map (the registration and
image_distortion sources read them when their own `fiducials:` is absent); and the robot base
pose (the robot source reads it; an attachment given in the base frame moves with it) and the
direction of gravity in this CT (the robot's weight on its attachment).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from margins.core.exceptions import InputError
from margins.core.fiducials import label_centroids
from margins.core.points import read_points

from .spec import LabelFiducials, PlacementSpec

TRE_GROWTH_WARN = 1.5   # `margin check` warns where the predicted TRE exceeds this times its minimum


def tre_growth(fiducials, points) -> np.ndarray:
    """Fitzpatrick's predicted RMS TRE at each point (M, 3) over its minimum, FLE / sqrt(N) at the
    fiducials' centroid: sqrt(1 + 1/3 sum_k d_k^2 / f_k^2) (margins.core.pointreg.predict_tre_rms).
    The fiducials' geometry alone sets it, whatever the FLE; inf where it is undefined (collinear
    fiducials)."""
    from margins.core.pointreg import predict_tre_rms
    fid = np.asarray(fiducials, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = predict_tre_rms(fid, 1.0, points) * np.sqrt(len(fid))
    return np.where(np.isfinite(g), g, np.inf)


def tre_growth_warning(name: str, ratio: float, tre: float | None, fle: float | None, n: int) -> str | None:
    """`margin check`'s warning for a structure whose predicted TRE is more than TRE_GROWTH_WARN
    times its minimum (None within it). Without a registration source's FLE the ratio (geometry
    alone) is still judged, and the message says so."""
    if ratio <= TRE_GROWTH_WARN:
        return None
    if not np.isfinite(ratio):
        return f"{name}: the fiducials are collinear: the registration error there is undefined"
    at = (f"the predicted registration error there, {tre:.3f} mm RMS, is {ratio:.2f}x its minimum "
          f"({fle / np.sqrt(n):.3f} mm at the fiducials' centroid)" if tre is not None and fle is not None else
          f"the predicted registration error there is {ratio:.2f}x its minimum at the fiducials' centroid "
          "(their geometry alone: no registration source gives an FLE)")
    return (f"{name}: {at}, more than {TRE_GROWTH_WARN:g}x: it grows with the distance from the fiducials' "
            "centroid relative to their spread; add a fiducial nearer the structure or spread them around it")


def placement_robot_base(spec: PlacementSpec | None, source: str, ct=None, grid=None, target=None,
                         structures=()) -> tuple[tuple | None, str | None, dict | None]:
    """((R, origin), where from, what the anatomy gave or None) of the case's robot base pose, or
    (None, None, None). An anchored base is found on the CT's bone surface (margins.core.bone_surface);
    its anchor is 'target' (the target's centroid), a structure's name (its centroid) or a point."""
    base = spec.robot_base if spec is not None else None
    if base is None:
        return None, None, None
    field = "placement.robot_base"
    if base.anchor is None:
        from errormodels.robot_config import base_rotation
        try:
            rot = base_rotation(base.axes, base.rotation_deg)
        except ValueError as exc:
            raise InputError(source, str(exc), f"{field}.axes") from None
        return (rot, np.asarray(base.origin_mm, dtype=float)), f"{source}: {field}", None
    from margins.core.bone_surface import surface_pose
    anchor = base.anchor
    if isinstance(anchor, str):
        masks = {s.name: s.mask for s in structures}
        if anchor == "target":
            mask = target
            if mask is None:
                raise InputError(source, "anchor 'target' needs the case's target", f"{field}.anchor")
        elif anchor in masks:
            mask = masks[anchor]
        else:
            raise InputError(source, f"anchor '{anchor}' is neither 'target' nor a structure "
                                     f"({', '.join(masks) or 'none'})", f"{field}.anchor")
        point = grid.index_to_physical(np.argwhere(mask).mean(axis=0, keepdims=True))[0]
    else:
        point = np.asarray(anchor, dtype=float)
    standoff = base.standoff_mm
    assert standoff is not None         # RobotBaseSpec's validator asks for it with an anchor
    R, origin, info = surface_pose(ct, grid, point, standoff, base.bone_hu, base.normal_radius_mm,
                                   base.search_mm, base.outward, base.x_axis, source, field, base.normal_from)
    info["anchor"] = anchor if isinstance(anchor, str) else "point"
    info["standoff_mm"] = base.standoff_mm
    return (R, origin), f"{source}: {field} (anchored on the bone surface)", info


def placement_gravity(spec: PlacementSpec | None, source: str) -> tuple[np.ndarray | None, str | None]:
    """(gravity direction in image space, as given - the attachment normalises it -, where from)
    of the case, or (None, None)."""
    g = spec.gravity_direction if spec is not None else None
    if g is None:
        return None, None
    return np.asarray(g, dtype=float), f"{source}: placement.gravity_direction"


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
        if not path.is_file():
            raise InputError(source, f"point file {'is a folder' if path.is_dir() else 'not found'}: {path}", field)
        pts = read_points(path)[1]
        inputs[field] = path
        return pts, str(path)
    return np.asarray(value, dtype=float), f"{source}: {field}"


def placement_report(case) -> dict | None:
    """What `margin check` prints of the placement: the registration fiducials (the case's, or a
    source's own), their centroid, and per structure its centroid's distance from it, the RMS TRE
    Fitzpatrick's formula predicts there (with the registration source's FLE), its ratio to the
    minimum FLE / sqrt(N) at the centroid (`tre_ratio`, from the fiducials' geometry alone, so also
    without an FLE), `warning` (a str beyond TRE_GROWTH_WARN, else None) and, as information,
    whether it lies inside the fiducials' convex hull (bone screws on the skull's surface enclose
    a shallow cap: deep structures lie outside it however well the screws are placed). None
    without fiducials."""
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
        ratio = float(tre_growth(fid, c)[0])
        rows.append({"structure": s.name, "centroid_mm": c[0].tolist(),
                     "distance_mm": float(np.linalg.norm(c[0] - centre)), "tre_rms_mm": tre, "tre_ratio": ratio,
                     "inside_hull": bool(hull is not None and hull.find_simplex(c)[0] >= 0),
                     "warning": tre_growth_warning(s.name, ratio, tre, reg.fle_rms_mm if reg is not None else None,
                                                   len(fid))})
    base = case.robot_base
    return {"fiducials": len(fid), "centroid_mm": centre.tolist(),
            "robot_base": None if base is None else {"origin_mm": base[1].tolist(), "axes": base[0].T.tolist(),
                                                     "anatomy": case.robot_base_info},
            "gravity": None if case.gravity is None else (case.gravity / np.linalg.norm(case.gravity)).tolist(),
            "source": "the case's placement.fiducials" if reg is None or case.fiducials is not None
            else f"budget source {reg.name}",
            "fle_rms_mm": reg.fle_rms_mm if reg is not None else None, "hull": hull is not None, "structures": rows}
