"""What every command shares: the two consoles and the one error path.

`guarded()` turns an InputError into exit 1 with one message `error: <file>: <field>: <what>`,
SIGINT into 130 and SIGTERM into 143 (nothing partial is left: outputs are written atomically).
"""

from __future__ import annotations

import importlib
import os
import signal
import sys
from contextlib import contextmanager

import typer
from rich.console import Console
from rich.markup import escape

from margins.core.exceptions import InputError, Interrupted

# Piped output (logs, batch scripts) gets a fixed readable width instead of rich's 80 columns,
# unless COLUMNS gives one (as a terminal's width does; the tables fit either: cli.tables).
out = Console(highlight=False, width=None if sys.stdout.isatty() or os.environ.get("COLUMNS", "").isdigit() else 140)
err = Console(stderr=True, highlight=False, soft_wrap=True)


def _running_context():
    """The click context of the command being run (typer 0.2x runs its own copy of click)."""
    for module in ("typer._click.globals", "click.globals"):
        try:
            ctx = importlib.import_module(module).get_current_context(silent=True)
        except ImportError:
            continue
        if ctx is not None:
            return ctx
    return None


def flag(param: str) -> str:
    """The option the running command declares for the library parameter `param` (`uniform_mm`
    -> `--uniform-margin`); the parameter's own name where the command has none."""
    ctx = _running_context()
    for p in ctx.command.params if ctx is not None else ():
        if p.name == param and getattr(p, "param_type_name", "") == "option":
            return max(p.opts, key=len)
    return param


def fail(exc: InputError):
    """Print the one message of an InputError (parameters shown as options) and exit 1."""
    err.print(f"[bold red]error:[/] {escape(exc.located(flag))}", soft_wrap=True)
    raise typer.Exit(1)


def interruption(exc: BaseException) -> int | None:
    """130 / 143 when `exc` is, or was caused by, SIGINT / SIGTERM (a signal that lands while
    compiled code calls back into Python comes out wrapped in another exception), else None."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, KeyboardInterrupt):
            return 130
        if isinstance(exc, Interrupted):
            return exc.code
        exc = exc.__cause__ or exc.__context__
    return None


@contextmanager
def guarded(interrupted: str = "nothing was written"):
    """Turn InputError into exit 1 with one message, and SIGINT/SIGTERM into 130/143 with
    `interrupted` said on stderr."""
    def on_term(signum, frame):
        raise Interrupted(143)
    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    except InputError as exc:
        fail(exc)
    except OSError as exc:   # e.g. a full disk while writing: nothing was put in place
        err.print(f"[bold red]error:[/] cannot write outputs: {escape(str(exc))}")
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        err.print(f"interrupted: {interrupted}")
        raise typer.Exit(130) from None
    except Interrupted as exc:
        err.print(f"terminated: {interrupted}")
        raise typer.Exit(exc.code) from None
    except Exception as exc:          # noqa: BLE001 - only an interruption in disguise is handled
        code = interruption(exc)
        if code is None:
            raise
        err.print(f"{'interrupted' if code == 130 else 'terminated'}: {interrupted}")
        raise typer.Exit(code) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
