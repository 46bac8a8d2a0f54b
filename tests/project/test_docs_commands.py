"""The documentation cannot drift from the command line.

Every `margin ...` command line shown in README.md and in docs/**/*.md (code blocks, with lines
ending in `\\` joined, and inline code; `pip install . && margin plan ...` checks its `margin plan
...` part) names a command of the Typer app and only options that command has. The site's nav
names only pages that exist, every page is in it, and every section a page includes from another
file (pymdownx.snippets) is there. The generated CLI reference lists every command and option.
None of this runs mkdocs: CI builds the site on its own (`mkdocs build --strict`)."""

from __future__ import annotations

import importlib.util
import re
import shlex
from pathlib import Path

import typer.main
import yaml
from typer.testing import CliRunner

from cli.app import app
from tests import casekit

ROOT = casekit.ROOT
FENCE = re.compile(r"^\s*(```|~~~)")
INLINE = re.compile(r"(?<!`)`([^`\n]+(?:\n(?![ \t]*\n)[^`\n]*)*)`(?!`)")
OPTION = re.compile(r"(?<![\w./-])(--?[A-Za-z][\w-]*)")
SNIPPET = re.compile(r'^\s*-+8<-+\s+"([^"]+)"\s*$', re.M)


def doc_files() -> list[Path]:
    """README.md, every page of docs/ and benchmarks/README.md (a page of the site too)."""
    pages = sorted(p for p in (ROOT / "docs").rglob("*.md") if "hooks" not in p.parts)
    return [ROOT / "README.md", *pages, ROOT / "benchmarks" / "README.md"]


def _margin_commands(shell: str) -> list[str]:
    """The `margin ...` commands of one shell line (comments dropped; `&&`, `;`, `|` split it)."""
    shell = shell.replace("\\|", "|")                       # a pipe as a Markdown table writes it
    shell = re.sub(r"(^|\s)#.*$", "", shell)
    found = []
    for part in re.split(r"&&|\|\||;|\s\|\s", shell):
        part = re.sub(r"^\s*(\$\s+)?", "", part)
        part = re.sub(r"^(\w+=\S*\s+)+", "", part)          # VAR=value margin ...
        if re.match(r"margin(\s|$)", part):
            found.append(" ".join(part.split()))
    return found


def command_lines(text: str) -> list[tuple[int, str]]:
    """(line, command) for every `margin ...` command line of a Markdown text."""
    lines = text.split("\n")
    found: list[tuple[int, str]] = []
    prose = list(lines)                                     # code blocks blanked, line numbers kept
    in_code, i = False, 0
    while i < len(lines):
        line = lines[i]
        if FENCE.match(line):
            in_code = not in_code
            prose[i] = ""
            i += 1
            continue
        if not in_code:
            i += 1
            continue
        start, joined = i, line
        prose[i] = ""
        while joined.rstrip().endswith("\\") and i + 1 < len(lines) and not FENCE.match(lines[i + 1]):
            i += 1
            prose[i] = ""
            joined = joined.rstrip()[:-1] + " " + lines[i].strip()
        commands = _margin_commands(joined)
        if not commands:                                    # `margin ...` quoted in a comment (YAML)
            commands = [c for m in INLINE.finditer(joined) for c in _margin_commands(m.group(1))]
        found += [(start + 1, c) for c in commands]
        i += 1
    body = "\n".join(prose)
    for m in INLINE.finditer(body):
        line = body.count("\n", 0, m.start()) + 1
        found += [(line, c) for c in _margin_commands(" ".join(m.group(1).split()))]
    return sorted(found)


def _cli():
    group = typer.main.get_command(app)
    ctx = group.context_class(group, info_name="margin")

    def names(cmd, c):
        return {o for p in cmd.get_params(c) if p.param_type_name == "option" for o in (*p.opts, *p.secondary_opts)}

    subs = {}
    for name in group.list_commands(ctx):
        cmd = group.get_command(ctx, name)
        subs[name] = names(cmd, cmd.context_class(cmd, info_name=name, parent=ctx))
    return names(group, ctx), subs


def problems(text: str, where: str) -> list[str]:
    """What is wrong with the `margin ...` command lines of a text: unknown commands and options."""
    top, subs = _cli()
    out = []
    for line, command in command_lines(text):
        try:
            tokens = shlex.split(command)
        except ValueError:
            tokens = command.split()
        rest = tokens[1:]
        before = []
        while rest and rest[0].lstrip("[(").startswith("-"):
            before.append(rest.pop(0))
        for opt in OPTION.findall(" ".join(before)):
            if opt not in top:
                out.append(f"{where}:{line}: {command!r}: `margin` has no option {opt}")
        if not rest:
            continue
        name = rest[0].strip("[]()`,")
        if name in ("COMMAND", "..."):                      # `margin COMMAND --help`: every command
            allowed = set.intersection(*subs.values())
        elif name in subs:
            allowed = subs[name]
        else:
            out.append(f"{where}:{line}: {command!r}: no command {name!r}")
            continue
        for opt in OPTION.findall(" ".join(rest[1:])):
            if opt not in allowed:
                out.append(f"{where}:{line}: {command!r}: `margin {name}` has no option {opt}")
    return out


def test_every_margin_command_line_of_the_readme_and_the_pages_exists():
    found, bad = 0, []
    for path in doc_files():
        text = path.read_text(encoding="utf-8")
        found += len(command_lines(text))
        bad += problems(text, str(path.relative_to(ROOT)))
    assert not bad, "\n".join(bad)
    assert found >= 20, found


def test_the_quick_start_and_a_continued_line_are_read_whole():
    readme = command_lines((ROOT / "README.md").read_text(encoding="utf-8"))
    assert any(c == "margin plan sample_cases/temporal_bone/case.yaml" for _, c in readme), readme
    search = [c for _, c in readme if "--search 2" in c]            # the second line of a continued command
    assert len(search) == 1 and "--points" in search[0] and "--diameter 1.5" in search[0], search
    text = "```bash\npip install . && margin plan a.yaml \\\n    --trials 10 --jobs 2\n```\n"
    assert command_lines(text) == [(2, "margin plan a.yaml --trials 10 --jobs 2")]


def test_an_unknown_option_or_command_is_reported_with_its_file_and_line():
    text = ("Intro.\n\n```bash\nmargin plan x.yaml --no-such-flag\n```\n\n"
            "Inline: `margin plann x.yaml`, and\n`margin verify c.yaml\n--plan p.nii.gz -Z`.\n\n"
            "```bash\npip install . && margin trajectory c.yaml --entry a \\\n  --target b --bogus 1\n```\n"
            "`margin --versions`, `margin COMMAND --help` and `margin check c.yaml` are fine but the first.\n")
    bad = problems(text, "fake.md")
    assert len(bad) == 5, bad
    assert bad[0].startswith("fake.md:4: ") and "`margin plan` has no option --no-such-flag" in bad[0]
    assert any(b.startswith("fake.md:7: ") and "no command 'plann'" in b for b in bad), bad
    assert any(b.startswith("fake.md:8: ") and "`margin verify` has no option -Z" in b for b in bad), bad
    assert any(b.startswith("fake.md:12: ") and "`margin trajectory` has no option --bogus" in b for b in bad), bad
    assert any(b.startswith("fake.md:15: ") and "`margin` has no option --versions" in b for b in bad), bad


def _mkdocs_yml() -> dict:
    class Loader(yaml.SafeLoader):
        pass

    def any_tag(loader, suffix, node):                      # !relative, !!python/name:... as plain values
        if isinstance(node, yaml.ScalarNode):
            return loader.construct_scalar(node)
        if isinstance(node, yaml.SequenceNode):
            return loader.construct_sequence(node)
        return loader.construct_mapping(node)

    Loader.add_multi_constructor("!", any_tag)
    Loader.add_multi_constructor("tag:yaml.org,2002:python/", any_tag)
    return yaml.load((ROOT / "mkdocs.yml").read_text(encoding="utf-8"), Loader=Loader)


def _hook(name: str):
    spec = importlib.util.spec_from_file_location(f"docs_hook_{name}", ROOT / "docs" / "hooks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _nav_files(nav) -> list[str]:
    if isinstance(nav, str):
        return [nav]
    if isinstance(nav, dict):
        return [f for v in nav.values() for f in _nav_files(v)]
    return [f for item in nav for f in _nav_files(item)]


def test_the_nav_names_only_pages_that_exist_and_every_page():
    config = _mkdocs_yml()
    docs = ROOT / config.get("docs_dir", "docs")
    generated = {_hook("cli_reference").PAGE, _hook("report_schema").PAGE}
    nav = _nav_files(config["nav"])
    missing = [f for f in nav if f not in generated and not (docs / f).is_file()]
    assert not missing, missing
    assert len(nav) == len(set(nav)), nav
    pages = {p.relative_to(docs).as_posix() for p in docs.rglob("*.md") if "hooks" not in p.parts}
    assert not pages - set(nav), sorted(pages - set(nav))
    assert generated <= set(nav)
    for hook in config["hooks"]:
        assert (ROOT / hook).is_file(), hook


def test_every_included_file_and_section_is_there():
    """pymdownx.snippets reads paths from the repository root (mkdocs.yml's folder)."""
    included = 0
    for path in doc_files():
        for target in SNIPPET.findall(path.read_text(encoding="utf-8")):
            file, _, section = target.partition(":")
            assert (ROOT / file).is_file(), (path, target)
            if section:
                text = (ROOT / file).read_text(encoding="utf-8")
                start = re.search(rf"-+8<-+ \[start:{re.escape(section)}\]", text)
                end = re.search(rf"-+8<-+ \[end:{re.escape(section)}\]", text)
                assert start and end and start.end() < end.start(), (path, target)
            included += 1
    assert included >= 8, included


def test_the_cli_reference_lists_every_command_of_margin_help_and_every_option():
    page = _hook("cli_reference").render()
    help_text = CliRunner().invoke(app, ["--help"], env={"COLUMNS": "250"}).output
    top, subs = _cli()
    assert len(subs) >= 12
    for name, options in subs.items():
        assert re.search(rf"^│ {name} ", help_text, re.M), name
        section = page.split(f"## `margin {name}`\n", 1)[1].split("\n## ", 1)[0]
        assert f"Usage: margin {name}" in section, name
        for opt in options:
            assert f"`{opt}`" in section, (name, opt)
    assert all(f"`{opt}`" in page.split("## `margin plan`")[0] for opt in top)
