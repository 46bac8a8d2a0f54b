"""Exceptions that the command line turns into exit codes and one clear message, and the
"did you mean" hint those messages carry."""

from __future__ import annotations

import difflib


class InputError(Exception):
    """Bad input or configuration (exit 1). `source` names the file, `field` the field path."""

    def __init__(self, source: str, message: str, field: str | None = None):
        self.source = str(source)
        self.field = field
        self.message = message
        super().__init__(self.text)

    @property
    def text(self) -> str:
        where = self.source if not self.field else f"{self.source}: {self.field}"
        return f"{where}: {self.message}"


class Interrupted(Exception):
    """SIGINT / SIGTERM arrived; `code` is the exit status (130 or 143)."""

    def __init__(self, code: int = 130):
        self.code = code
        super().__init__(f"interrupted (exit {code})")


def suggest(word: str, choices) -> str:
    """' (did you mean 'x'?)' for the closest of `choices`, or '' when none is close."""
    close = difflib.get_close_matches(str(word), list(choices), n=1, cutoff=0.5)
    return f" (did you mean '{close[0]}'?)" if close else ""
