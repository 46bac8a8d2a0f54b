"""`margin tre`, `margin scanner` and `margin phantom` (registered on `cli.app.app`).

Thin wrappers: parse, call `margins.pointreg` / `margins.scanner`, print (rich tables, or JSON
with --json). Bad input -> `error: <file>: <what>` on stderr, exit 1.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from margins import pointreg, scanner as scan_mod
from margins.errors import InputError

from .app import app


def _fail(exc: InputError):
    typer.echo(f"error: {exc.text}", err=True)
    raise typer.Exit(1)


def _num(v: float, digits: int = 4) -> str:
    return f"{v:.{digits}f}"


def _matrix_yaml(m, indent: str) -> str:
    return "\n".join(f"{indent}- [{', '.join(f'{v:.8f}' for v in row)}]" for row in m)


# --- tre --------------------------------------------------------------------------------------

def tre_report(fid_path: Path, fle_rms: float, targets_path: Path, simulate: int = 0,
               seed: int = 0) -> dict:
    """The JSON document of `margin tre`."""
    _, fid = pointreg.read_points_csv(fid_path)
    fid = pointreg.check_fiducials(fid, str(fid_path))
    names, tg = pointreg.read_points_csv(targets_path)
    pred = pointreg.predict_tre_rms(fid, fle_rms, tg)
    sim = (pointreg.simulate_tre_rms(fid, fle_rms, tg, simulate, np.random.default_rng(seed))
           if simulate else [None] * len(tg))
    return {
        "fiducials": len(fid),
        "fle_rms_mm": fle_rms,
        "fre_rms_expected_mm": pointreg.expected_fre_rms(len(fid), fle_rms),
        "targets": [{"name": n, "point_mm": p.tolist(), "tre_rms_mm": float(e),
                     "tre_rms_simulated_mm": None if s is None else float(s)}
                    for n, p, e, s in zip(names, tg, pred, sim)],
    }


@app.command()
def tre(
    fiducials: Path = typer.Argument(..., help="CSV of fiducial positions (x,y,z mm[, name])."),
    fle_rms: float = typer.Option(..., "--fle-rms", min=0.0, help="RMS fiducial localisation error, mm (isotropic)."),
    targets: Path = typer.Option(..., "--targets", help="CSV of target points (x,y,z mm[, name])."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
    simulate: int = typer.Option(0, "--simulate", min=0, help="Also simulate N rigid registrations (Monte Carlo)."),
    seed: int = typer.Option(0, "--seed", help="Random seed of --simulate."),
    map_case: Optional[Path] = typer.Option(None, "--map", help="Also write the predicted RMS TRE (mm) on this "
                                                                "case's CT grid, for a viewer."),
    map_output: Path = typer.Option(Path("tre_map.nii.gz"), "--map-output", help="File of --map."),
):
    """Predicted RMS target registration error (Fitzpatrick, H 9) at target points."""
    if not np.isfinite(fle_rms):
        raise typer.BadParameter("must be a finite number of mm", param_hint="--fle-rms")
    try:
        rep = tre_report(fiducials, fle_rms, targets, simulate, seed)
        if map_case is not None:
            from margins.tremap import write_tre_map
            write_tre_map(map_case, fiducials, fle_rms, map_output)
    except InputError as exc:
        _fail(exc)
    if as_json:
        typer.echo(json.dumps(rep, indent=2))
        return
    table = Table(title=f"RMS TRE: {rep['fiducials']} fiducials, FLE {_num(fle_rms)} mm, "
                        f"expected FRE {_num(rep['fre_rms_expected_mm'])} mm")
    for col in ("target", "x mm", "y mm", "z mm", "TRE rms mm"):
        table.add_column(col, justify="left" if col == "target" else "right")
    if simulate:
        table.add_column(f"simulated ({simulate})", justify="right")
    for t in rep["targets"]:
        row = [t["name"], *(f"{v:.2f}" for v in t["point_mm"]), _num(t["tre_rms_mm"])]
        if simulate:
            row.append(_num(t["tre_rms_simulated_mm"]))
        table.add_row(*row)
    Console().print(table)


# --- scanner ----------------------------------------------------------------------------------

def budget_snippet(rep: dict, phantom: Path, scans: list[Path]) -> str:
    """A budget `sources:` list with the `image_distortion` block of a scanner report."""
    return "\n".join([
        f"# image distortion measured by `margin scanner` on {len(scans)} scan(s) of {phantom.name}",
        f"# localisation error of the spheres: FLE {rep['fle_rms_mm']:.4f} mm RMS "
        f"(use as fle_rms_mm of the registration source)",
        "sources:",
        "  - type: image_distortion",
        "    mode: rectified",
        "    characteristic_A:",
        _matrix_yaml(rep["characteristic_A"], "      "),
        "    A_std:",
        _matrix_yaml(rep["A_std"], "      "),
        "    fiducials: fiducials.csv        # EDIT: the registration fiducials (or centre_mm: [x, y, z])",
        f"    # fle_rms_mm: {rep['fle_rms_mm']:.4f}          # for the registration source",
        "",
    ])


@app.command()
def scanner(
    phantom: Path = typer.Argument(..., help="CSV of the phantom's known sphere centres."),
    scans: List[Path] = typer.Argument(..., help="CSVs of the localised centres, one per scan, same row order."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of tables."),
    budget_out: Optional[Path] = typer.Option(None, "--budget-out", help="Write an image_distortion budget snippet (YAML)."),
):
    """Scanner geometric fidelity from phantom scans (D Appendix A)."""
    try:
        _, x = pointreg.read_points_csv(phantom)
        ys = [pointreg.read_points_csv(p)[1] for p in scans]
        rep = scan_mod.scanner_report(x, ys, [str(p) for p in scans], str(phantom))
        if budget_out is not None:
            try:
                budget_out.write_text(budget_snippet(rep, phantom, scans), encoding="utf-8")
            except OSError as exc:
                raise InputError(budget_out, f"cannot write: {exc.strerror or exc}") from None
    except InputError as exc:
        _fail(exc)
    if as_json:
        typer.echo(json.dumps(rep, indent=2))
        return
    con = Console()
    t = Table(title=f"Scanner fidelity: {len(scans)} scan(s), {len(x)} spheres")
    for col in ("scan", "p_d %", "FRE rms mm (rectified)"):
        t.add_column(col, justify="left" if col == "scan" else "right")
    for p, s in zip(scans, rep["scans"]):
        t.add_row(str(p), f"{100 * s['p_d']:.4f}", _num(s["fre_rms_mm"]))
    con.print(t)
    m = Table(title="characteristic A_c (mean) +- entrywise std")
    for j in range(3):
        m.add_column(f"col {j + 1}", justify="right")
    for a_row, s_row in zip(rep["characteristic_A"], rep["A_std"]):
        m.add_row(*(f"{a:.6f} +- {s:.6f}" for a, s in zip(a_row, s_row)))
    con.print(m)
    con.print(f"p_d mean {100 * rep['p_d_mean']:.4f} %, std {100 * rep['p_d_std']:.4f} %; "
              f"FLE {rep['fle_rms_mm']:.4f} mm RMS")
    if budget_out is not None:
        con.print(f"budget snippet written to {budget_out}")


@app.command()
def phantom(
    out: Path = typer.Argument(..., help="CSV to write (name,x,y,z)."),
):
    """Write the sphere layout of the seed's grid phantom (4x4x4, 59.27/59.27/50.8 mm apart, centred)."""
    names, pts = scan_mod.phantom_points()
    try:
        pointreg.write_points_csv(out, pts, names)
    except OSError as exc:
        _fail(InputError(out, f"cannot write: {exc.strerror or exc}"))
    typer.echo(f"{len(pts)} phantom points written to {out}")
