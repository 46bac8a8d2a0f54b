"""`margin batch` and `margin sweep`.

Thin wrappers around `margins.studies.batch.run_batch` and `margins.studies.sweep.run_sweep`: parse, run, print
the table (rich). Exit status: 1 if any case errored, else 3 if any did not reach its
preservation, else 0; 1 also for bad options (one message); 130 / 143 when interrupted.
"""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape
from rich.text import Text

from . import tables
from .console import err, guarded, out
from .options import CASE, SCHEDULER, SEED, TRIALS

RESUME = "finished cases keep their complete outputs; run the same command to resume"

STATUS_STYLE = {"ok": Text("ok", style="green"), "skipped": Text("skipped", style="cyan"),
                "not_reached": Text("not_reached", style="bold red"), "error": Text("error", style="bold red")}


def _f(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def results_table(title: str, rows: list[dict], params: list[str] | None = None) -> None:
    """The cases' (or the variants', numbered, with their parameters') rows, compact (cli.tables)."""
    short = [p.rsplit(".", 1)[-1] for p in params or []]
    cols: list[tables.Col | str] = [
        tables.figure("#") if params is not None else tables.name("case"),
        *[tables.figure(h if short.count(h) == 1 else p, p) for p, h in zip(params or [], short, strict=True)],
        tables.name("status"), tables.name("structure"), "estimate", "lower bound", "ok", "margin mm³",
        "target spared mm³", "run s"]
    cells: list[list[tables.Cell]] = []
    for r in rows:
        cert = r.get("certified")
        cells.append([str(r["index"] if params is not None else r["case"]), *[str(r.get(p, "")) for p in params or []],
                      STATUS_STYLE.get(r["status"], r["status"]), r.get("structure") or "-",
                      _f(r.get("validation_estimate"), ".5f"), _f(r.get("lower_bound"), ".5f"),
                      "-" if cert is None else tables.verdict(cert),
                      _f(r.get("margin_volume_mm3"), ".2f"), _f(r.get("target_spared_mm3"), ".2f"),
                      _f(r.get("runtime_s"), ".1f")])
    tables.show(out, title, cols, cells, compact=True)


def print_results(title: str, rows: list[dict], params: list[str] | None = None) -> None:
    """The table, then each failed case's one-line message (the table's `message` column in CSV)."""
    results_table(title, rows, params)
    seen = set()
    for r in rows:
        name = str(r["index"] if params is not None else r["case"])
        if r.get("message") and name not in seen:
            seen.add(name)
            out.print(f"{'#' if params is not None else ''}{escape(name)}: [bold red]{r['status']}[/]: "
                      f"{escape(r['message'])}", soft_wrap=True)


def _progress(quiet: bool, total_of):
    count = {"n": 0}

    def on_result(task, res):
        count["n"] += 1
        if quiet:
            return
        extra = f": {res['message']}" if res.get("message") else ""
        wall = f" ({res['wall_s']:.1f} s)" if res.get("wall_s") is not None else ""
        err.print(f"[{count['n']}/{total_of()}] {task.name}: {res['status']}{wall}{extra}",
                  soft_wrap=True, markup=False)
    return on_result


def _jobs(jobs: int | None, scheduler: str | None, quiet: bool) -> int:
    if scheduler and jobs is not None and not quiet:
        err.print("note: --jobs is ignored with --scheduler (the cluster's workers run the cases)")
    return 2 if jobs is None else jobs

def _resumable(run):
    """Run a batch or sweep: bad input exits 1; an interruption exits 130/143 and says how to resume
    (finished cases keep their complete outputs)."""
    with guarded(interrupted=RESUME):
        return run()


# Options shared by `batch` and `sweep`.
JOBS = typer.Option(None, "--jobs", "-j", min=1, help="Worker processes (default 2; 1: in this process).")
QUIET = typer.Option(False, "--quiet", "-q", metavar="", help="No progress or table.")


def batch(cases: list[Path] = typer.Argument(..., metavar="CASE", help="Case files (YAML)."),
          jobs: int | None = JOBS,
          scheduler: str | None = SCHEDULER,
          output_root: Path | None = typer.Option(None, "--output-root",
                                                     help="Root of the outputs (default ./margin-batch)."),
          redo: bool = typer.Option(False, "--redo", metavar="", help="Plan again even cases whose outputs are complete."),
          trials: int | None = TRIALS,
          seed: int | None = SEED,
          quiet: bool = QUIET):
    """Plan many cases in parallel (processes or a Dask cluster); each into <output-root>/<case name>/."""
    from margins.studies.batch import run_batch, table_rows
    root = output_root if output_root is not None else Path.cwd() / "margin-batch"
    n = _jobs(jobs, scheduler, quiet)
    doc = _resumable(lambda: run_batch(list(cases), root, jobs=n, scheduler=scheduler, redo=redo, trials=trials,
                                       seed=seed, on_result=_progress(quiet, lambda: len(cases))))
    if not quiet:
        for note in doc["notes"]:
            err.print(f"note: {escape(note)}")
        print_results(f"margin batch: {len(doc['cases'])} cases, {doc['executor']}", table_rows(doc["cases"]))
        c = doc["counts"]
        out.print(f"{c['ok']} ok, {c['skipped']} skipped, {c['not_reached']} not reached, {c['error']} error "
                  f"in {doc['wall_s']:.1f} s")
        out.print(escape(f"table: {Path(doc['output_root']) / 'batch.csv'} and batch.json"), soft_wrap=True)
    raise typer.Exit(doc["exit_code"])


def sweep(case: Path = CASE,
          sets: list[str] = typer.Option(..., "--set",
                                         help="<source name or type>.<key>=v1,v2,... or simulation.<key>=..."),
          jobs: int | None = JOBS,
          scheduler: str | None = SCHEDULER,
          output_root: Path | None = typer.Option(None, "--output-root",
                                                     help="Root of the outputs (default ./margin-sweep)."),
          redo: bool = typer.Option(False, "--redo", metavar="", help="Plan again even variants already done."),
          trials: int | None = TRIALS,
          seed: int | None = SEED,
          quiet: bool = QUIET):
    """Plan the grid of variants of a case's error budget or simulation settings; tabulate and plot."""
    from margins.studies.batch import table_rows
    from margins.studies.sweep import run_sweep, value_text
    root = output_root if output_root is not None else Path.cwd() / "margin-sweep"
    n = _jobs(jobs, scheduler, quiet)
    total = {"n": 0}

    def on_variants(vs):
        total["n"] = len(vs)
        if not quiet:
            err.print(f"{len(vs)} variants written to {escape(str(Path(vs[0].path).parent))}", soft_wrap=True)

    doc = _resumable(lambda: run_sweep(case, list(sets), root, jobs=n, scheduler=scheduler, redo=redo,
                                       trials=trials, seed=seed, on_result=_progress(quiet, lambda: total["n"]),
                                       on_variants=on_variants))
    if not quiet:
        values = {v["name"]: (i + 1, v["values"]) for i, v in enumerate(doc["variants"])}
        rows = table_rows(doc["variants"], extra=lambda r: {
            "index": values[r["name"]][0], **{k: value_text(x) for k, x in values[r["name"]][1].items()}})
        print_results(f"margin sweep: {len(doc['variants'])} variants, {doc['executor']}", rows, doc["parameters"])
        r = Path(doc["output_root"])
        out.print(escape(f"variants (#): {r / 'variants'}/<name>.yaml, outputs {r}/<name>/; names in sweep.csv"),
                  soft_wrap=True)
        out.print(escape(f"table: {r / 'sweep.csv'} and sweep.json; plot: {r / 'sweep.png'}"), soft_wrap=True)
    raise typer.Exit(doc["exit_code"])
