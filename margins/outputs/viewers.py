"""Files that let viewers show a plan with names and colours.

Written by `plan` beside the NIfTI outputs, all describing the CT's exact grid:

* ``margins.itksnap.txt``  ITK-SNAP label description file for ``margins.nii.gz``
  (``IDX R G B A VIS MSH "LABEL"``, colours 0-255, A 0-1, index 0 "Clear Label");
* ``margins.ctbl``         3D Slicer colour table for ``margins.nii.gz`` (``index name R G B A``,
  0-255, names without spaces);
* ``margins_labels.csv``   the same labels for any NIfTI viewer or script
  (``label,name,structure,preservation,r,g,b``);
* ``plan.seg.nrrd``        a 3D Slicer segmentation: one named, coloured segment per structure,
  per margin (``margin_<name>``) and the trimmed target (``target_trimmed``). Segments that
  overlap go into separate layers: with one layer the file is a 3-D labelmap, with more it is
  4-D with the layer as first (fastest) axis (``kinds: list domain domain domain``).
  Geometry is the CT's (``space: left-posterior-superior``, space directions = direction
  columns x spacing, space origin = CT origin); gzip encoding.

Colours are fixed per structure (its position in the case file), the margin a darker shade of
its structure's colour, the trimmed target green; the HTML report uses the same colours.
"""

from __future__ import annotations

import gzip
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Structure colours by position in the case file (no green: green is the target).
PALETTE = [(1.00, 0.85, 0.00), (0.90, 0.10, 0.15), (0.15, 0.45, 1.00), (0.80, 0.25, 0.90),
           (1.00, 0.50, 0.00), (0.00, 0.80, 0.85), (0.95, 0.45, 0.70), (0.60, 0.40, 0.20),
           (0.55, 0.55, 1.00), (0.70, 0.70, 0.70)]
TARGET_COLOUR = (0.20, 0.75, 0.30)
MARGIN_SHADE = 0.62          # margin colour = structure colour x this (a darker shade)


def structure_colour(index: int) -> tuple[float, float, float]:
    return PALETTE[index % len(PALETTE)]


def margin_colour(index: int) -> tuple[float, float, float]:
    return tuple(round(c * MARGIN_SHADE, 4) for c in structure_colour(index))


def rgb255(colour) -> tuple[int, int, int]:
    return tuple(int(round(255 * c)) for c in colour)


def margin_name(structure_name: str) -> str:
    return f"margin_{structure_name}"


@dataclass
class Segment:
    id: str
    name: str
    colour: tuple[float, float, float]
    mask: np.ndarray                 # bool on the CT grid
    kind: str                        # structure | margin | target
    structure: str | None = None


def segments(plan) -> list[Segment]:
    """The plan's segments in file order: per structure the structure and its margin, then the
    trimmed target (when the case has a target)."""
    out = []
    for p in plan.structures:
        s = p.structure
        out.append(Segment(s.name, s.name, structure_colour(s.index), s.mask, "structure", s.name))
        out.append(Segment(margin_name(s.name), margin_name(s.name), margin_colour(s.index), p.margin,
                           "margin", s.name))
        if p.level_map is not None:      # nested levels: one segment per level, lighter outwards
            n = len(s.levels)
            for k in range(1, n + 1):
                shade = tuple(c + (1.0 - c) * 0.6 * (k - 1) / max(1, n - 1) for c in margin_colour(s.index))
                name = f"{margin_name(s.name)}_level{k}"
                out.append(Segment(name, name, shade, p.level_map == k, "margin_level", s.name))
    if plan.target_trimmed is not None:
        out.append(Segment("target_trimmed", "target_trimmed", TARGET_COLOUR, plan.target_trimmed, "target"))
    return out


# --- label tables for margins.nii.gz --------------------------------------------------------

def label_rows(plan) -> list[dict]:
    """One row per label of margins.nii.gz: the structure's label -> its margin."""
    return [{"label": int(p.structure.label), "name": margin_name(p.structure.name),
             "structure": p.structure.name, "preservation": p.structure.strictest,
             "colour": margin_colour(p.structure.index)} for p in plan.structures]


def itksnap_text(rows: list[dict], title: str = "") -> str:
    lines = ["################################################",
             "# ITK-SnAP Label Description File",
             f"# margins.nii.gz of plan {title}".rstrip(),
             "# File format: ",
             "# IDX   -R-  -G-  -B-  -A--  VIS MSH  LABEL",
             "# Fields: ",
             "#    IDX:   Zero-based index ",
             "#    -R-:   Red color component (0..255)",
             "#    -G-:   Green color component (0..255)",
             "#    -B-:   Blue color component (0..255)",
             "#    -A-:   Label transparency (0.00 .. 1.00)",
             "#    VIS:   Label visibility (0 or 1)",
             "#    MSH:   Label mesh visibility (0 or 1)",
             "#  LABEL:   Label description ",
             "################################################",
             f'{0:5d} {0:5d} {0:4d} {0:4d} {0:8.2f} {0:2d} {0:2d}    "Clear Label"']
    for r in rows:
        R, G, B = rgb255(r["colour"])
        name = r["name"].replace('"', "'")
        lines.append(f'{r["label"]:5d} {R:5d} {G:4d} {B:4d} {1.0:8.2f} {1:2d} {1:2d}    "{name}"')
    return "\n".join(lines) + "\n"


def slicer_ctbl_text(rows: list[dict], title: str = "") -> str:
    n = len(rows) + 1
    lines = [f"# Color table file margins.ctbl (margins.nii.gz of plan {title})".replace("  ", " "),
             f"# {n} values", "0 Background 0 0 0 0"]
    for r in rows:
        R, G, B = rgb255(r["colour"])
        name = re.sub(r"\s+", "_", r["name"])
        lines.append(f"{r['label']} {name} {R} {G} {B} 255")
    return "\n".join(lines) + "\n"


def labels_csv_text(rows: list[dict]) -> str:
    lines = ["label,name,structure,preservation,r,g,b"]
    for r in rows:
        R, G, B = rgb255(r["colour"])
        lines.append(f"{r['label']},{r['name']},{r['structure']},{r['preservation']},{R},{G},{B}")
    return "\n".join(lines) + "\n"


# --- 3D Slicer segmentation (.seg.nrrd) -----------------------------------------------------

def assign_layers(masks: list[np.ndarray]) -> list[int]:
    """Greedy: each segment goes into the first layer where it overlaps no segment already there."""
    layers: list[np.ndarray] = []
    out = []
    for m in masks:
        for i, occ in enumerate(layers):
            if not (occ & m).any():
                occ |= m
                out.append(i)
                break
        else:
            layers.append(m.copy())
            out.append(len(layers) - 1)
    return out


def _extent(mask: np.ndarray) -> str:
    if not mask.any():
        return "0 -1 0 -1 0 -1"            # Slicer's spelling of an empty extent
    idx = np.argwhere(mask)
    lo, hi = idx.min(0), idx.max(0)
    return " ".join(f"{int(a)} {int(b)}" for a, b in zip(lo, hi, strict=True))


def _vec(v) -> str:
    return "(" + ",".join(f"{float(x):.17g}" for x in v) + ")"


def seg_nrrd_bytes(segs: list[Segment], grid, compresslevel: int = 1) -> bytes:
    """The .seg.nrrd file of `segs` on `grid` (header + gzip data)."""
    if not segs:
        raise ValueError("a segmentation needs at least one segment")
    layer_of = assign_layers([s.mask for s in segs])
    n_layers = max(layer_of) + 1
    # Label values: unique over the file while they fit in one byte, else counted per layer.
    if len(segs) <= 255:
        values = list(range(1, len(segs) + 1))
    else:
        count: dict[int, int] = {}
        values = []
        for lay in layer_of:
            count[lay] = count.get(lay, 0) + 1
            values.append(count[lay])
        if max(values) > 255:
            raise ValueError("more than 255 segments in one layer")
    shape = tuple(grid.size)
    data = np.zeros((n_layers,) + shape, dtype=np.uint8)
    for s, lay, val in zip(segs, layer_of, values, strict=True):
        data[lay][s.mask] = val
    m = grid.index_to_physical_matrix
    dirs = " ".join(_vec(m[:, a]) for a in range(3))
    head = ["NRRD0004",
            "# Complete NRRD file format specification at:",
            "# http://teem.sourceforge.net/nrrd/format.html",
            "# 3D Slicer segmentation written by margin",
            "type: unsigned char"]
    if n_layers == 1:
        raw = np.ascontiguousarray(np.transpose(data[0], (2, 1, 0))).tobytes()
        head += ["dimension: 3", "space: left-posterior-superior",
                 f"sizes: {shape[0]} {shape[1]} {shape[2]}",
                 f"space directions: {dirs}", "kinds: domain domain domain"]
    else:
        # NRRD's first axis varies fastest: memory order (k, j, i, layer).
        raw = np.ascontiguousarray(np.transpose(data, (3, 2, 1, 0))).tobytes()
        head += ["dimension: 4", "space: left-posterior-superior",
                 f"sizes: {n_layers} {shape[0]} {shape[1]} {shape[2]}",
                 f"space directions: none {dirs}", "kinds: list domain domain domain"]
    head += ["encoding: gzip", f"space origin: {_vec(grid.origin)}"]
    for n, (s, lay, val) in enumerate(zip(segs, layer_of, values, strict=True)):
        tags = f"Segmentation.Status:completed|margin.kind:{s.kind}|"
        if s.structure:
            tags += f"margin.structure:{s.structure}|"
        head += [f"Segment{n}_Color:={s.colour[0]:.6g} {s.colour[1]:.6g} {s.colour[2]:.6g}",
                 f"Segment{n}_ColorAutoGenerated:=0",
                 f"Segment{n}_Extent:={_extent(s.mask)}",
                 f"Segment{n}_ID:={s.id}",
                 f"Segment{n}_LabelValue:={val}",
                 f"Segment{n}_Layer:={lay}",
                 f"Segment{n}_Name:={s.name}",
                 f"Segment{n}_NameAutoGenerated:=0",
                 f"Segment{n}_Tags:={tags}"]
    head += ["Segmentation_ContainedRepresentationNames:=Binary labelmap|",
             "Segmentation_MasterRepresentation:=Binary labelmap",
             "Segmentation_SourceRepresentation:=Binary labelmap",
             "Segmentation_ReferenceImageExtentOffset:=0 0 0"]
    return ("\n".join(head) + "\n\n").encode("ascii") + gzip.compress(raw, compresslevel=compresslevel, mtime=0)


def write_viewer_files(plan, folder: Path) -> list[str]:
    """Write every viewer file of `plan` into `folder` (the plan's temporary output folder)."""
    folder = Path(folder)
    rows = label_rows(plan)
    title = plan.case.name
    (folder / "margins.itksnap.txt").write_text(itksnap_text(rows, title))
    (folder / "margins.ctbl").write_text(slicer_ctbl_text(rows, title))
    (folder / "margins_labels.csv").write_text(labels_csv_text(rows))
    (folder / "plan.seg.nrrd").write_bytes(seg_nrrd_bytes(segments(plan), plan.case.grid))
    return ["margins.itksnap.txt", "margins.ctbl", "margins_labels.csv", "plan.seg.nrrd"]
