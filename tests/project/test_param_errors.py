"""The library's errors name its parameters; the command line shows each as the option the running
command declares for it (cli.console.flag), so neither speaks the other's language."""

import ast
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli.app import app
from margins.core.exceptions import InputError
from tests import casekit

ROOT = casekit.ROOT


def test_a_parameter_is_named_by_the_library_and_shown_as_an_option_by_the_cli():
    e = InputError("case.yaml", "must be a distance >= 0 mm, not -1 ({param:uniform_mm} MM)", "target",
                   param="uniform_mm")
    assert e.text == str(e) == "case.yaml: uniform_mm: target: must be a distance >= 0 mm, not -1 (uniform_mm MM)"
    assert e.located(lambda p: "--" + p) == ("case.yaml: --uniform_mm: target: must be a distance >= 0 mm, "
                                             "not -1 (--uniform_mm MM)")
    assert InputError("", "cannot connect", param="scheduler").text == "scheduler: cannot connect"
    assert InputError("a.yaml", "{x} stays").text == "a.yaml: {x} stays"      # other braces are text


FLAG = re.compile(r"(?<![\w-])--[a-z]")
COMMAND = re.compile(r"`margin [^`]*`")          # a command quoted as such may show its options


def flags_in(root: Path) -> list[str]:
    """Literal strings that start a flag (`--x`) in the InputError calls under root's margins/ and
    errormodels/."""
    found = []
    for folder in ("margins", "errormodels"):
        for path in (root / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "InputError":
                    for arg in [*node.args, *(k.value for k in node.keywords)]:
                        texts = [c.value for c in ast.walk(arg) if isinstance(c, ast.Constant) and isinstance(c.value, str)]
                        found += [f"{path.relative_to(root)}:{node.lineno}: {t!r}" for t in texts
                                  if FLAG.search(COMMAND.sub("", t))]
    return found


def test_no_library_error_names_a_command_line_flag(tmp_path):
    """The library names parameters; the cli/ layer shows the flags. The checker sees a planted one."""
    assert flags_in(ROOT) == []
    (tmp_path / "margins").mkdir()
    (tmp_path / "margins" / "bad.py").write_text('raise InputError("x", f"use --force {1}", "f")\n')
    assert flags_in(tmp_path) == ["margins/bad.py:1: 'use --force '"]


@pytest.mark.parametrize("command,args,shown,library", [
    ("verify", ["--uniform-margin", "-1"], ": --uniform-margin: must be a distance >= 0 mm, not -1.0",
     "uniform_mm: must be a distance >= 0 mm"),
    ("verify", [], "give the plan as --plan FILE", "give the plan as plan_file FILE"),
    ("plan", ["--scheduler", "local:zero"], "error: --scheduler: 'local:zero': local:N needs a positive number",
     "scheduler: 'local:zero'"),
])
def test_the_cli_shows_the_option_the_library_names(tmp_path, case_file, command, args, shown, library):
    case = case_file
    r = CliRunner().invoke(app, [command, str(case), *args, "-o", str(tmp_path / "out")], env={"COLUMNS": "250"})
    assert r.exit_code == 1 and shown in casekit.flat(r.stderr), r.output
    from margins.certify.verify import verify_plan
    from margins.engine.distribute import parse_scheduler
    with pytest.raises(InputError) as e:
        if command == "verify":
            verify_plan(case, uniform_mm=-1.0 if args else None, output=tmp_path / "lib")
        else:
            parse_scheduler("local:zero")
    assert library in e.value.text and "--" not in e.value.text
    assert not (tmp_path / "out").exists()
