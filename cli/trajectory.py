"""`margin trajectory`: parse, call margins.studies.trajectory, print."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from . import views
from .console import err, guarded
from .planning import CASE, SEED, TRIALS, finish

POINT = "X,Y,Z in mm (LPS) or a name of --points"


def trajectory(case: Path = CASE,
               entry: str = typer.Option(..., "--entry", help="The entry point: " + POINT),
               target: str = typer.Option(..., "--target", help="The target point: " + POINT),
               diameter: float = typer.Option(..., "--diameter", metavar="MM", help="The drill's diameter (mm)."),
               points: Optional[Path] = typer.Option(None, "--points", help="Named points: a 3D Slicer markups "
                                                     "file (.mrk.json, .fcsv) or a CSV (name, x, y, z; LPS mm)."),
               search_mm: Optional[float] = typer.Option(None, "--search", metavar="RADIUS_MM",
                                                         help="Search entries on the bone surface within "
                                                              "RADIUS_MM of --entry; the target stays."),
               step: Optional[float] = typer.Option(None, "--step", metavar="MM",
                                                    help="Spacing of the searched entries across the axis "
                                                         "(default: 2 voxels, at least 0.25 mm)."),
               finalists: Optional[int] = typer.Option(None, "--finalists", min=1,
                                                       help="Best-ranked entries compared on fresh trials "
                                                            "(default 5)."),
               bone_hu: Optional[float] = typer.Option(None, "--bone-hu",
                                                       help="Bone threshold (HU) of the searched surface "
                                                            "(default 300)."),
               output: Optional[Path] = typer.Option(None, "--output", "-o",
                                                     help="Output folder (default: <case output>-trajectory)."),
               trials: Optional[int] = TRIALS,
               seed: Optional[int] = SEED,
               force: bool = typer.Option(False, "--force", help="Replace a non-empty output folder."),
               as_json: bool = typer.Option(False, "--json", help="Print the report as JSON.")):
    """Certify a straight drill path: per structure, the probability that drilling the tunnel
    (diameter MM from entry to target) preserves it, its lower bound and the wall's clearance; with
    --search, the entries around it ranked, the best few compared and the chosen one certified, each
    stage on trials of its own. Writes trajectory.json, tunnel.nii.gz, trajectory.mrk.json and risk
    maps. Exit 0 when the (chosen) trajectory preserves every structure as wanted, 3 when it does not."""
    from margins.studies.trajectory import run_trajectory

    def progress(i, n):
        if not as_json and (i == n or i % 25 == 0):
            err.print(f"ranked {i}/{n} entries")
    with guarded():
        report = run_trajectory(case, entry, target, diameter, points, search_mm, step, finalists, bone_hu,
                                output, {"trials": trials, "seed": seed}, force, progress)
    finish(report, as_json, views.trajectory_tables)
