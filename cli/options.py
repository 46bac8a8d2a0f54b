"""Options more than one command declares, declared once.

Options that override the case's `simulation:` settings are validated like the file's keys
(margins.case.settings.Settings.merged): same bounds, same messages, exit 1. The names of the
parameters are the library's (`uniform_mm`, `points_file`): the library's errors name a parameter
and cli.console shows the option the running command declares for it.
"""

from __future__ import annotations

import typer

CASE = typer.Argument(..., metavar="CASE", help="The case file (YAML).")
TRIALS = typer.Option(None, "--trials", metavar="N", help="Trials per decision stream (simulation.trials).")
SEED = typer.Option(None, "--seed", metavar="N", help="Random seed (simulation.seed).")
FORCE = typer.Option(False, "--force", metavar="", help="Replace a non-empty output folder.")
AS_JSON = typer.Option(False, "--json", metavar="", help="Print the report as JSON.")
SCHEDULER = typer.Option(None, "--scheduler", help="Dask scheduler address (tcp://host:8786) or local:N.")
