"""3D Slicer markups: point lists read from `.mrk.json` (Slicer 4.11 and later) and `.fcsv` (the
older text format), and written as `.mrk.json`.

Slicer stores points in LPS or RAS (the file says which); margin's physical frame is LPS
(SimpleITK's), so RAS points are converted here, at the edge, by negating x and y. A point Slicer
marks as not placed (positionStatus other than "defined") is refused, not skipped: a fiducial set
with a hole in it is not the set the user meant. Every problem is an `InputError` naming the file
and the point.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from .exceptions import InputError

SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
          "Schema/markups-schema-v1.0.3.json#")
LPS_FROM_RAS = np.array([-1.0, -1.0, 1.0])


def read_text(path: Path) -> str:
    """A text file's contents (UTF-8, with or without BOM), or an InputError that says why not."""
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None


def _finite(path: Path, values, field: str) -> list[float]:
    if isinstance(values, (str, bytes, dict)):
        raise InputError(path, f"position {values!r} is not three numbers", field=field)
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise InputError(path, f"position {values!r} is not three numbers", field=field) from None
    if len(out) != 3 or not all(math.isfinite(v) for v in out):
        raise InputError(path, f"position {values!r} is not three finite numbers", field=field)
    return out


def _frame(path: Path, system, field: str) -> np.ndarray:
    """The factor that takes the file's coordinates to LPS."""
    key = str(system).strip().upper()
    if key in ("LPS", "1"):
        return np.ones(3)
    if key in ("RAS", "0"):
        return LPS_FROM_RAS
    raise InputError(path, f"coordinate system {system!r} is neither LPS nor RAS", field=field)


def read_mrk_json(path) -> tuple[list[str], np.ndarray]:
    """Names (control point labels) and (N, 3) LPS points (mm) of every markup in a `.mrk.json`."""
    path = Path(path)
    try:
        doc = json.loads(read_text(path))
    except json.JSONDecodeError as exc:
        raise InputError(path, f"not valid JSON: {exc}") from None
    markups = doc.get("markups") if isinstance(doc, dict) else None
    if not isinstance(markups, list) or not markups:
        raise InputError(path, "no 'markups' list: not a 3D Slicer markups file")
    names: list[str] = []
    pts: list[list[float]] = []
    for m, mk in enumerate(markups):
        if not isinstance(mk, dict):
            raise InputError(path, "a markup is not a JSON object", field=f"markups[{m}]")
        cps = mk.get("controlPoints") or []
        if not isinstance(cps, list):
            raise InputError(path, "controlPoints is not a list", field=f"markups[{m}].controlPoints")
        units = str(mk.get("coordinateUnits", "mm"))
        if units != "mm":
            raise InputError(path, f"coordinate units {units!r}: only mm are read", field=f"markups[{m}]")
        factor = _frame(path, mk.get("coordinateSystem", "LPS"), f"markups[{m}].coordinateSystem")
        for i, cp in enumerate(cps):
            if not isinstance(cp, dict):
                raise InputError(path, "a control point is not a JSON object", field=f"markups[{m}].controlPoints[{i}]")
            label = str(cp.get("label") or cp.get("id") or len(pts) + 1)
            field = f"markups[{m}].controlPoints[{i}] ({label})"
            status = cp.get("positionStatus", "defined")
            if status != "defined":
                raise InputError(path, f"point is not placed (positionStatus {status!r})", field=field)
            if "position" not in cp:
                raise InputError(path, "point has no position", field=field)
            pts.append(np.asarray(_finite(path, cp["position"], field)) * factor)
            names.append(label)
    if not pts:
        raise InputError(path, "no control points in the markups")
    return names, np.asarray(pts, dtype=float)


def read_fcsv(path) -> tuple[list[str], np.ndarray]:
    """Names and (N, 3) LPS points (mm) of a Slicer `.fcsv` (columns from its `# columns =` line;
    the frame from `# CoordinateSystem =`, RAS when the file does not say, as Slicer's older files)."""
    path = Path(path)
    factor, columns = LPS_FROM_RAS, ["id", "x", "y", "z", "ow", "ox", "oy", "oz", "vis", "sel", "lock",
                                     "label", "desc", "associatedNodeID"]
    names, pts = [], []
    for line_no, line in enumerate(read_text(path).splitlines(), start=1):
        if not line.strip():
            continue
        if line.startswith("#"):
            key, _, value = line[1:].partition("=")
            key = key.strip().lower()
            if key == "coordinatesystem":
                factor = _frame(path, value, f"line {line_no}")
            elif key == "columns":
                columns = [c.strip() for c in value.split(",")]
            continue
        row = next(csv.reader([line]))
        cols = {c.lower(): j for j, c in enumerate(columns)}
        if any(c not in cols for c in "xyz") or len(row) < max(cols[c] for c in "xyz") + 1:
            raise InputError(path, f"row has no x, y, z columns (columns: {', '.join(columns)})",
                             field=f"line {line_no}")
        label = row[cols["label"]].strip() if "label" in cols and cols["label"] < len(row) else ""
        pts.append(np.asarray(_finite(path, [row[cols[c]] for c in "xyz"], f"line {line_no}")) * factor)
        names.append(label or str(len(pts)))
    if not pts:
        raise InputError(path, "no points in the file")
    return names, np.asarray(pts, dtype=float)


def write_mrk_json(path, points, names=None, kind: str = "Fiducial") -> None:
    """Write LPS points (N, 3) as a 3D Slicer point list (`kind` 'Fiducial') or line ('Line', two
    points) that Slicer opens by drag and drop."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    names = list(names) if names is not None else [str(i + 1) for i in range(len(points))]
    cps = [{"id": str(i + 1), "label": str(n), "description": "", "associatedNodeID": "",
            "position": [float(v) for v in p], "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": False, "visibility": True, "positionStatus": "defined"}
           for i, (n, p) in enumerate(zip(names, points, strict=True))]
    doc = {"@schema": SCHEMA, "markups": [{"type": kind, "coordinateSystem": "LPS", "coordinateUnits": "mm",
                                           "locked": False, "labelFormat": "%N-%d",
                                           "lastUsedControlPointNumber": len(cps), "controlPoints": cps,
                                           "measurements": []}]}
    Path(path).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
