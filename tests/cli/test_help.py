"""Every command's --help: flags show no `<bool>` value, the case argument reads CASE (the help
showed `{case}`, `<bool>` after every flag as if it took a value)."""

from __future__ import annotations

import pytest
from typer.main import get_command
from typer.testing import CliRunner

from cli.app import app

COMMANDS = sorted(get_command(app).commands)        # type: ignore[attr-defined]


@pytest.mark.parametrize("name", COMMANDS)
def test_help_shows_flags_without_a_value_and_the_case_by_its_name(name):
    r = CliRunner().invoke(app, [name, "--help"], env={"COLUMNS": "120"}, terminal_width=120)
    assert r.exit_code == 0, r.output
    flagged = [line for line in r.output.splitlines() if "<bool>" in line and "--help" not in line]
    assert not flagged, flagged
    assert "{case}" not in r.output


def test_every_command_is_checked():
    assert {"plan", "check", "verify", "trajectory", "batch", "sweep", "sensitivity", "errors"} <= set(COMMANDS)


def test_the_readme_command_table_lists_every_option_of_each_command():
    """The README's command table omitted options its sections (and --help) list."""
    import re

    from tests.casekit import ROOT
    rows = re.findall(r"^\| `margin (\w+) ([^`]*)` \|", (ROOT / "README.md").read_text(), flags=re.M)
    assert len(rows) >= 12
    commands = get_command(app).commands                 # type: ignore[attr-defined]
    for name, usage in rows:
        declared = {o for p in commands[name].params for o in p.opts if o.startswith("--")} - {"--help"}
        shown = set(re.findall(r"--[a-z][a-z-]*", usage))
        assert shown == declared, (name, sorted(declared - shown), sorted(shown - declared))
