"""`margin trajectory`: parse, call margins.certify.trajectory, print."""

from __future__ import annotations

from pathlib import Path

import typer

from . import views
from .console import err, guarded
from .options import AS_JSON, CASE, FORCE, SEED, TRIALS
from .planning import finish

POINT = "X,Y,Z in mm (LPS) or a name of --points"


def trajectory(case: Path = CASE,
               entry: str = typer.Option(..., "--entry", help="The entry point: " + POINT),
               target: str = typer.Option(..., "--target", help="The target point: " + POINT),
               diameter: float = typer.Option(..., "--diameter", metavar="MM", help="The drill's diameter (mm)."),
               points_file: Path | None = typer.Option(None, "--points", help="Named points: a 3D Slicer markups "
                                                     "file (.mrk.json, .fcsv) or a CSV (name, x, y, z; LPS mm)."),
               search_mm: float | None = typer.Option(None, "--search", metavar="RADIUS_MM",
                                                         help="Search entries on the bone surface within "
                                                              "RADIUS_MM of --entry; the target stays."),
               step_mm: float | None = typer.Option(None, "--step", metavar="MM",
                                                    help="Spacing of the searched entries across the axis "
                                                         "(default: 2 voxels, at least 0.25 mm)."),
               finalists: int | None = typer.Option(None, "--finalists", min=1,
                                                       help="Best-ranked entries compared on fresh trials "
                                                            "(default 5)."),
               bone_hu: float | None = typer.Option(None, "--bone-hu",
                                                       help="Bone threshold (HU) of the searched surface "
                                                            "(default 300)."),
               output: Path | None = typer.Option(None, "--output", "-o",
                                                     help="Output folder (default: <case output>-trajectory)."),
               trials: int | None = TRIALS,
               seed: int | None = SEED,
               force: bool = FORCE,
               as_json: bool = AS_JSON):
    """Certify a straight drill path: per structure, the probability that drilling the tunnel
    (diameter MM from entry to target) preserves it, its lower bound and the wall's clearance; with
    --search, the entries around it ranked, the best few compared and the chosen one certified, each
    stage on trials of its own. Writes trajectory.json, trajectory.html, tunnel.nii.gz, trajectory.mrk.json
    and risk maps. Exit 0 when the (chosen) trajectory preserves every structure as wanted, 3 when it
    does not."""
    from margins.certify.trajectory import run_trajectory

    def progress(stage, i, n):
        if as_json:
            return
        if stage == "ranked" and (i == n or i % 25 == 0):
            err.print(f"ranked {i}/{n} entries")
        elif stage == "comparing":
            err.print(f"comparing finalist {i}/{n} on fresh trials")
        elif stage == "certifying":
            err.print("certifying the trajectory on trials of its own")
    with guarded():
        report = run_trajectory(case, entry, target, diameter, points_file, search_mm, step_mm, finalists, bone_hu,
                                output, {"trials": trials, "seed": seed}, force, progress)
    finish(report, as_json, views.trajectory_tables)
