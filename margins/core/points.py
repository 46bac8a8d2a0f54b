"""Point files: named 3-D points (mm, the CT's physical frame, LPS) read and written as CSV or as
3D Slicer markups (`.mrk.json`, `.fcsv`; margins.core.markups), chosen by the file's suffix.

A CSV has a header row with columns x, y, z and optionally name (case-insensitive); every problem
is an `InputError` naming the file and, for a bad row, its line.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .exceptions import InputError
from .markups import read_fcsv, read_mrk_json, read_text, write_mrk_json

SUFFIXES = (".csv", ".mrk.json", ".fcsv")


def read_points_csv(path) -> tuple[list[str], np.ndarray]:
    """Names and (N, 3) points (mm) of a CSV file with header columns x, y, z and optionally name.

    Column names are case-insensitive; blank lines are skipped; points without a name column are
    named by their row number ("1", "2", ...). Every problem is an InputError naming the file and,
    for a bad row, its line."""
    path = Path(path)
    text = read_text(path)
    rows = [(i, row) for i, row in enumerate(csv.reader(text.splitlines()), start=1)
            if any(cell.strip() for cell in row)]
    if not rows:
        raise InputError(path, "empty file: expected a header row with columns x, y, z")
    header_line, header = rows[0]
    cols = [c.strip().lower() for c in header]
    missing = [c for c in ("x", "y", "z") if c not in cols]
    if missing:
        raise InputError(path, f"missing column(s) {', '.join(missing)} in the header "
                               f"(line {header_line}: {', '.join(header)}); expected x, y, z "
                               f"and optionally name")
    idx = [cols.index(c) for c in ("x", "y", "z")]
    name_idx = cols.index("name") if "name" in cols else None
    names, pts = [], []
    for line, row in rows[1:]:
        if len(row) != len(cols):
            raise InputError(path, f"has {len(row)} fields, the header has {len(cols)}",
                             field=f"line {line}")
        point = []
        for axis, j in zip("xyz", idx, strict=True):
            cell = row[j].strip()
            try:
                value = float(cell)
            except ValueError:
                raise InputError(path, f"'{cell}' is not a number", field=f"line {line}, column {axis}") from None
            if not math.isfinite(value):
                raise InputError(path, f"'{cell}' is not finite", field=f"line {line}, column {axis}")
            point.append(value)
        pts.append(point)
        names.append(row[name_idx].strip() if name_idx is not None else str(len(pts)))
    if not pts:
        raise InputError(path, "no points below the header")
    return names, np.asarray(pts, dtype=float)


def write_points_csv(path, points, names=None) -> None:
    """Write points (N, 3) as a CSV with columns name, x, y, z (the format `read_points_csv` reads)."""
    points = np.asarray(points, dtype=float)
    names = names if names is not None else [str(i + 1) for i in range(len(points))]
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["name", "x", "y", "z"])
        for name, p in zip(names, points, strict=True):
            w.writerow([name] + [repr(float(v)) for v in p])


def _kind(path: Path) -> str:
    name = path.name.lower()
    for suffix in SUFFIXES:
        if name.endswith(suffix):
            return suffix
    raise InputError(path, f"unknown point file type: expected {', '.join(SUFFIXES)}")


def read_points(path) -> tuple[list[str], np.ndarray]:
    """Names and (N, 3) LPS points (mm) of a point file: CSV (`read_points_csv`), 3D Slicer
    markups `.mrk.json` or `.fcsv` (RAS files converted)."""
    path = Path(path)
    return {".csv": read_points_csv, ".mrk.json": read_mrk_json, ".fcsv": read_fcsv}[_kind(path)](path)


def write_points(path, points, names=None) -> None:
    """Write points as CSV or as a 3D Slicer `.mrk.json` point list, by the file's suffix."""
    path = Path(path)
    kind = _kind(path)
    if kind == ".fcsv":
        raise InputError(path, "points are written as .csv or .mrk.json (Slicer reads both)")
    (write_points_csv if kind == ".csv" else write_mrk_json)(path, points, names)
