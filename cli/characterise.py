"""`margin tre`, `margin scanner`, `margin phantom` and `margin fiducials`: parse, call
margins.characterise, print (rich tables, or JSON with --json)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer
from rich.markup import escape

from margins.core.exceptions import InputError

from . import tables
from .console import err, guarded, out


def _num(v: float, digits: int = 4) -> str:
    return f"{v:.{digits}f}"


def tre(
    fiducials: Path = typer.Argument(..., help="Fiducial positions: CSV (x,y,z mm[, name]) or 3D Slicer markups "
                                                     "(.mrk.json, .fcsv)."),
    fle_rms: float = typer.Option(..., "--fle-rms", min=0.0, help="RMS fiducial localisation error, mm (isotropic)."),
    targets: Path = typer.Option(..., "--targets", help="Target points: CSV (x,y,z mm[, name]) or 3D Slicer markups "
                                                     "(.mrk.json, .fcsv)."),
    as_json: bool = typer.Option(False, "--json", metavar="", help="Print JSON instead of a table."),
    simulate: int = typer.Option(0, "--simulate", min=0, help="Also simulate N rigid registrations (Monte Carlo)."),
    seed: int = typer.Option(0, "--seed", help="Random seed of --simulate."),
    map_case: Path | None = typer.Option(None, "--map", help="Also write the predicted RMS TRE (mm) on this "
                                                                "case's CT grid, for a viewer."),
    map_output: Path = typer.Option(Path("tre_map.nii.gz"), "--map-output", help="File of --map."),
):
    """Predicted RMS target registration error (Fitzpatrick, West and Maurer 1998) at target points."""
    from margins.characterise.tre import check_map_output, tre_report, write_tre_map
    if not np.isfinite(fle_rms):
        raise typer.BadParameter("must be a finite number of mm", param_hint="--fle-rms")
    with guarded():
        if map_case is not None:
            check_map_output(map_output)          # before any work
        rep = tre_report(fiducials, fle_rms, targets, simulate, seed)
        if map_case is not None:
            write_tre_map(map_case, fiducials, fle_rms, map_output)
            err.print(f"TRE map written to {escape(str(map_output))} (RMS TRE in mm on the CT grid of {escape(str(map_case))})",
                      soft_wrap=True)
    if as_json:
        typer.echo(json.dumps(rep, indent=2))
        return
    rows = []
    for t in rep["targets"]:
        rows.append([t["name"], *(f"{v:.2f}" for v in t["point_mm"]), _num(t["tre_rms_mm"])])
        if simulate:
            rows[-1].append(_num(t["tre_rms_simulated_mm"]))
    tables.show(out, f"RMS TRE: {rep['fiducials']} fiducials, FLE {_num(fle_rms)} mm, "
                     f"expected FRE {_num(rep['fre_rms_expected_mm'])} mm",
                [tables.name("target"), "x mm", "y mm", "z mm", "TRE rms mm",
                 *([f"simulated ({simulate})"] if simulate else [])], rows)


def scanner(
    phantom: Path = typer.Argument(..., help="The phantom's known sphere centres: CSV or 3D Slicer markups."),
    scans: list[Path] = typer.Argument(..., help="The localised centres, one point file per scan (CSV or markups), same order."),
    as_json: bool = typer.Option(False, "--json", metavar="", help="Print JSON instead of tables."),
    budget_out: Path | None = typer.Option(None, "--budget-out", help="Write an image_distortion budget snippet (YAML)."),
):
    """Scanner geometric fidelity from phantom scans (Dillon et al. 2016, appendix A)."""
    from margins.characterise.scanner import scanner_report, write_budget_snippet
    from margins.core.points import read_points
    with guarded():
        _, x = read_points(phantom)
        ys = [read_points(p)[1] for p in scans]
        rep = scanner_report(x, ys, [str(p) for p in scans], str(phantom))
        if budget_out is not None:
            write_budget_snippet(rep, phantom, scans, budget_out)
    if as_json:
        typer.echo(json.dumps(rep, indent=2))
        return
    tables.show(out, f"Scanner fidelity: {len(scans)} scan(s), {len(x)} spheres",
                [tables.name("scan"), "p_d %", "FRE rms mm (rectified)"],
                [[str(p), f"{100 * s['p_d']:.4f}", _num(s["fre_rms_mm"])] for p, s in zip(scans, rep["scans"], strict=True)])
    spread = rep["A_std"] is not None
    tables.show(out, "characteristic A_c (mean) +- entrywise std" if spread else
                "characteristic A_c (one scan: no spread)", ["row", *(f"col {j + 1}" for j in range(3))],
                [[str(i + 1), *(f"{a:.6f}" + (f" +- {rep['A_std'][i][j]:.6f}" if spread else "") for j, a in enumerate(a_row))]
                 for i, a_row in enumerate(rep["characteristic_A"])])
    std = "-" if rep["p_d_std"] is None else f"{100 * rep['p_d_std']:.4f} %"
    out.print(f"p_d mean {100 * rep['p_d_mean']:.4f} %, std {std}; FLE {rep['fle_rms_mm']:.4f} mm RMS")
    if budget_out is not None:
        out.print(f"budget snippet written to {budget_out}")


def phantom(
    csv_out: Path = typer.Argument(..., metavar="OUT", help="File to write: .csv (name,x,y,z) or .mrk.json "
                                                             "(a 3D Slicer point list)."),
):
    """Write the sphere layout of Dillon et al.'s phantom (4 x 4 x 4 spheres, centred)."""
    from margins.characterise.scanner import phantom_points
    from margins.core.points import write_points
    names, pts = phantom_points()
    with guarded():
        try:
            write_points(csv_out, pts, names)
        except OSError as exc:
            raise InputError(csv_out, f"cannot write: {exc.strerror or exc}") from None
    typer.echo(f"{len(pts)} phantom points written to {csv_out}")


def fiducials(
    labels: Path = typer.Argument(..., help="Label map (NIfTI, NRRD, ... or a DICOM series folder)."),
    label: int = typer.Option(..., "--label", help="Label value of the fiducials: each connected piece is one."),
    count: int | None = typer.Option(None, "--count", min=3, help="Refuse unless exactly this many are found (>= 3)."),
    min_voxels: int = typer.Option(1, "--min-voxels", min=1, help="Refuse a piece smaller than this (a speck)."),
    output: Path | None = typer.Option(None, "--output", "-o", help="Write the centroids: .mrk.json (a 3D "
                                                                        "Slicer point list) or .csv."),
    as_json: bool = typer.Option(False, "--json", metavar="", help="Print JSON instead of a table."),
):
    """Fiducial centroids (mm, LPS) from a label of a label map, each connected piece one fiducial."""
    from margins.core.fiducials import label_centroids
    from margins.core.points import write_points
    from margins.io.images import read_image
    with guarded():
        array, grid = read_image(labels, "label map", str(labels))
        names, pts, sizes = label_centroids(array, grid, label, str(labels), count, min_voxels)
        if output is not None:
            try:
                write_points(output, pts, names)
            except OSError as exc:
                raise InputError(output, f"cannot write: {exc.strerror or exc}") from None
    doc = {"labels": str(labels), "label": label, "fiducials": [
        {"name": n, "point_mm": p.tolist(), "voxels": s} for n, p, s in zip(names, pts, sizes, strict=True)],
        "output": None if output is None else str(output)}
    if as_json:
        typer.echo(json.dumps(doc, indent=2))
        return
    tables.show(out, f"{len(names)} fiducial(s), label {label} of {labels}",
                [tables.name("name"), "x mm", "y mm", "z mm", "voxels"],
                [[n, *(f"{v:.3f}" for v in p), str(s)] for n, p, s in zip(names, pts, sizes, strict=True)])
    if output is not None:
        out.print(f"written: {output}")
