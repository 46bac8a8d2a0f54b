"""`margin sensitivity`: re-plan with each error source removed and alone, rank the sources by
effect, name the dominant one, write sensitivity.html and sensitivity.json."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.markup import escape

from . import tables
from .console import err, guarded, out
from .options import CASE, FORCE, SEED


def _tables(result: dict) -> None:
    from margins.studies.sensitivity import percent, ranked_rows
    structures = [r["structure"] for r in result["variants"][0]["structures"]]
    for s in structures:
        tables.show(out, f"{s}: margin per error budget (dominant here: {result['dominant_per_structure'][s]})",
                    [tables.name("budget"), "margin mm³", "Δ mm³", "max thick", "ok", "LB"],
                    [[r["variant"], f"{r['margin_volume_mm3']:.2f}", f"{r['change_mm3']:+.2f}",
                      f"{r['thickness_max_mm']:.2f}", tables.verdict(r["certified"]),
                      "-" if r["lower_bound"] is None else f"{r['lower_bound']:.4f}"] for r in ranked_rows(result, s)],
                    caption="max thick: largest margin thickness, mm; LB: certification lower bound")
    rows = []
    for r in result["effects"]:
        share = "-" if r["drop_when_removed_share"] is None else percent(r["drop_when_removed_share"])
        rows.append([str(r["rank"]), r["source"], r["type"], f"{r['scale']:g}", f"{r['drop_when_removed_mm3']:.2f}",
                     share, f"{r['alone_margin_mm3']:.2f}"])
    tables.show(out, "error sources ranked by effect (total over structures)",
                ["#", tables.name("source"), tables.name("type"), "scale", "drop if removed mm³", "share",
                 "alone mm³"], rows)


def sensitivity(case: Path = CASE,
                as_json: bool = typer.Option(False, "--json", metavar="", help="Print JSON instead of tables."),
                output: Path | None = typer.Option(None, "--output", "-o",
                                                      help="Folder of sensitivity.html "
                                                           "(default: <case output>-sensitivity, beside the "
                                                           "plan's folder)."),
                trials: int | None = typer.Option(None, "--trials",
                                                     help="Decision trials per variant (default: the case's, "
                                                          "at most 5000)."),
                scales: list[str] | None = typer.Option(None, "--scale",
                                                          help="What-if SOURCE=FACTOR: multiply a source's "
                                                               "displacement (by name or type); repeatable."),
                seed: int | None = SEED,
                force: bool = FORCE,
                quiet: bool = typer.Option(False, "--quiet", "-q", metavar="", help="No progress.")):
    """Re-plan with each error source removed and alone; rank the sources by their effect on the margins."""
    from margins.studies.sensitivity import sensitivity_case

    def tick(k, n, label, dt):
        if quiet:
            return
        if dt is None:
            err.print(f"variant {k + 1}/{n}: {escape(label)} ...")
        else:
            err.print(f"variant {k + 1}/{n}: {escape(label)} done in {dt:.1f} s")

    with guarded():
        result, folder = sensitivity_case(case, scales, trials, seed, output, force, tick)
    if as_json:
        out.print_json(json.dumps(result))
        return
    _tables(result)
    from margins.studies.sensitivity import percent
    top = next(r for r in result["effects"] if r["source"] == result["dominant_source"])
    share = "" if top["drop_when_removed_share"] is None else f", {percent(top['drop_when_removed_share'])}"
    out.print(f"[bold]dominant error source: {escape(str(result['dominant_source']))}[/] (removing it shrinks "
              f"the margins by {top['drop_when_removed_mm3']:.2f} mm³{share}; "
              f"{result['trials']} trials per variant)")
    if result["dominant_alone"] != result["dominant_source"]:
        out.print(f"note: alone, {escape(str(result['dominant_alone']))} needs the largest margin")
    out.print(escape(f"written: {folder / 'sensitivity.html'}"), soft_wrap=True)
