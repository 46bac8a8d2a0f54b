"""The `margin` command line: parse, call, print. All work lives in `margins/`.

Exit status: 0 every structure reached its preservation; 1 bad input or configuration;
2 command-line usage; 3 the plan ran but a structure did not reach its preservation;
130 interrupted (SIGINT), 143 terminated (SIGTERM).
"""

from __future__ import annotations

import signal
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape

from margins.errors import InputError, Interrupted

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Statistically safe margins around vital anatomy for image-guided robotic surgery.")
# Piped output (logs, batch scripts) gets a fixed readable width instead of rich's 80 columns.
out = Console(highlight=False, width=None if sys.stdout.isatty() else 140)
err = Console(stderr=True, highlight=False, soft_wrap=True)


@contextmanager
def guarded():
    """Turn InputError into exit 1 with one message, and SIGINT/SIGTERM into 130/143."""
    def on_term(signum, frame):
        raise Interrupted(143)
    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    except InputError as exc:
        err.print(f"[bold red]error:[/] {escape(exc.text)}", soft_wrap=True)
        raise typer.Exit(1)
    except OSError as exc:   # e.g. a full disk while writing: nothing was put in place
        err.print(f"[bold red]error:[/] cannot write outputs: {escape(str(exc))}")
        raise typer.Exit(1)
    except KeyboardInterrupt:
        err.print("interrupted: nothing was written")
        raise typer.Exit(130)
    except Interrupted as exc:
        err.print("terminated: nothing was written")
        raise typer.Exit(exc.code)
    finally:
        signal.signal(signal.SIGTERM, previous)


@app.command()
def plan(case: Path = typer.Argument(..., help="The case file (YAML)."),
         output: Optional[Path] = typer.Option(None, "--output", "-o", help="Output folder."),
         trials: Optional[int] = typer.Option(None, "--trials", min=100, help="Trials per decision stream."),
         seed: Optional[int] = typer.Option(None, "--seed", min=0, help="Random seed."),
         force: bool = typer.Option(False, "--force", help="Replace a non-empty output folder."),
         quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or summary."),
         method: Optional[str] = typer.Option(None, "--method", help="monte_carlo (default) or analytic.")):
    """Plan the margins of a case, write outputs and print a summary."""
    from . import views
    from margins.case import load_case
    from margins.outputs import check_output_folder, write_outputs
    from margins import memory
    from margins.plan import error_model, run_plan
    with guarded():
        if method not in (None, "monte_carlo", "analytic"):
            raise typer.BadParameter("use monte_carlo or analytic", param_hint="--method")
        c = load_case(case, output=output, trials=trials, seed=seed, method=method)
        check_output_folder(c.output, c.inputs, force, str(case))
        memory.guard(c, error_model(c), str(case))
        for note in c.notes:
            if not quiet:
                err.print(f"note: {escape(note)}")
        with views.progress(out, quiet) as tick:
            result = run_plan(c, progress=tick)
        report = write_outputs(result, c.output)
        if not quiet:
            views.summary(out, report, c.output)
    raise typer.Exit(0 if report["all_reached"] else 3)


@app.command()
def check(case: Path = typer.Argument(..., help="The case file (YAML).")):
    """Validate a case and its inputs; print geometry, structures, budget and estimated work."""
    from . import views
    from margins import memory
    from margins.case import load_case, work_estimate
    from margins.plan import error_model
    with guarded():
        c = load_case(case)
        views.check_summary(out, c, work_estimate(c), memory.estimate(c, error_model(c)))


@app.command()
def errors(case: Path = typer.Argument(..., help="The case file (YAML)."),
           trials: int = typer.Option(4000, "--trials", min=100, help="Pilot trials."),
           as_json: bool = typer.Option(False, "--json", help="Print JSON.")):
    """Print, per structure, each error source's and the total error: RMS, mean, principal axes."""
    import json
    from . import views
    from margins.case import load_case
    from margins.errorstats import case_error_table
    with guarded():
        table = case_error_table(load_case(case), trials)
    if as_json:
        out.print_json(json.dumps(table))
    else:
        views.error_table(out, table)


from . import tools  # noqa: E402,F401  (registers `tre`, `scanner`, `phantom`)
from . import review  # noqa: E402,F401  (registers `sensitivity`)
from . import batch  # noqa: E402,F401


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
