"""Point files: named 3-D points (mm, the CT's physical frame) read and written as CSV.

A CSV has a header row with columns x, y, z and optionally name (case-insensitive); every problem
is an `InputError` naming the file and, for a bad row, its line.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .exceptions import InputError


def read_points_csv(path) -> tuple[list[str], np.ndarray]:
    """Names and (N, 3) points (mm) of a CSV file with header columns x, y, z and optionally name.

    Column names are case-insensitive; blank lines are skipped; points without a name column are
    named by their row number ("1", "2", ...). Every problem is an InputError naming the file and,
    for a bad row, its line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None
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
        for axis, j in zip("xyz", idx):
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
        for name, p in zip(names, points):
            w.writerow([name] + [repr(float(v)) for v in p])
