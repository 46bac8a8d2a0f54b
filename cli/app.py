"""The `margin` command line: parse, call, print. All work lives in `margins/`.

Each command is a function of its own module (planning, characterise, sensitivity, studies);
this module only puts them on one Typer app. Exit status: 0 every structure reached its
preservation; 1 bad input or configuration; 2 command-line usage; 3 the plan ran but a structure
did not reach its preservation; 130 interrupted (SIGINT), 143 terminated (SIGTERM).
"""

from __future__ import annotations

import sys

import typer

from . import characterise, planning, sensitivity, studies, trajectory

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Statistically safe margins around vital anatomy for image-guided robotic surgery.")



def _version(value: bool) -> None:
    if value:
        from margins import __version__
        from margins.outputs.report import library_versions
        print(f"margin {__version__}")
        print(", ".join(f"{k} {v or 'not installed'}" for k, v in library_versions().items()))
        raise typer.Exit()


@app.callback()
def options(version: bool = typer.Option(False, "--version", metavar="", callback=_version, is_eager=True,
                                         help="Print margin's version and its libraries' and exit.")) -> None:
    pass


for command in (planning.plan, planning.check, planning.errors, planning.verify, trajectory.trajectory,
                characterise.tre, characterise.scanner,
                characterise.phantom, characterise.fiducials, sensitivity.sensitivity, studies.batch, studies.sweep):
    app.command()(command)


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
