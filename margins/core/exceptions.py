"""Exceptions that the command line turns into exit codes and one clear message, and the
"did you mean" hint those messages carry."""

from __future__ import annotations

import difflib
import os
import re
from collections.abc import Callable

PARAM = re.compile(r"\{param:(\w+)\}")     # a parameter a message mentions (InputError.located)


class InputError(Exception):
    """Bad input or configuration, found before any long work (the command line: exit 1).

    Parameters
    ----------
    source : str or PathLike
        The file at fault ("" when there is none).
    message : str
        What is wrong; ``{param:NAME}`` mentions a parameter (`located` renders it).
    field : str, optional
        The field path in the file (``structures[0].label``).
    param : str, optional
        The parameter of the call given the bad value (``entry``, ``scheduler``): the library
        names parameters, the command line shows each as its option (cli.console: ``--entry``).
    """

    def __init__(self, source: str | os.PathLike[str], message: str, field: str | None = None, *,
                 param: str | None = None):
        self.source = str(source)
        self.field = field
        self.param = param
        self.message = message
        super().__init__(self.text)

    def located(self, name: Callable[[str], str] = str) -> str:
        """`source: param: field: message`, the parameter, and every `{param:NAME}` the texts
        mention, shown as `name(NAME)`."""
        parts = [self.source] if self.source else []
        parts += [name(self.param)] if self.param else []
        parts += [self.field] if self.field else []
        return PARAM.sub(lambda m: name(m.group(1)), ": ".join([*parts, self.message]))

    @property
    def text(self) -> str:
        return self.located()


class Interrupted(Exception):
    """SIGINT or SIGTERM arrived while work ran; nothing partial is left.

    Parameters
    ----------
    code : int
        The exit status the command line gives: 130 (SIGINT) or 143 (SIGTERM).
    """

    def __init__(self, code: int = 130):
        self.code = code
        super().__init__(f"interrupted (exit {code})")


def suggest(word: str, choices) -> str:
    """' (did you mean 'x'?)' for the closest of `choices`, or '' when none is close."""
    close = difflib.get_close_matches(str(word), list(choices), n=1, cutoff=0.5)
    return f" (did you mean '{close[0]}'?)" if close else ""
