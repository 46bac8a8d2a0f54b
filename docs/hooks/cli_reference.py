"""MkDocs hook: the CLI reference page, generated from the Typer app each time the site is built.

`on_files` builds the click command of `cli.app.app` (`typer.main.get_command`) and writes, for
`margin` and every subcommand it lists, the usage, the help text and every option and argument
(names, type, default, help as `--help` gives it) into the generated page `reference/cli.md`. So
the page cannot drift from `--help`. The app is imported from this repository's tree (the folder
of mkdocs.yml goes first on sys.path), not from an installed copy.

`render()` needs neither mkdocs nor a build: tests/project/test_docs_commands.py calls it.
"""

from __future__ import annotations

import html
import re
import sys
import tempfile
from pathlib import Path

PAGE = "reference/cli.md"
ROOT = Path(__file__).resolve().parents[2]


def _escape(text: str) -> str:
    """Plain text (a help string) as Markdown that shows it literally, table cells included."""
    text = html.escape(text, quote=False)
    text = re.sub(r"([\\`*_\[\]{}#+!|])", r"\\\1", text)
    return text


def _paragraphs(text: str) -> str:
    """A help text's paragraphs (separated by blank lines), each as one escaped line."""
    paras = [" ".join(p.split()) for p in re.split(r"\n\s*\n", text or "") if p.strip()]
    return "\n\n".join(_escape(p) for p in paras)


def _type(param, ctx) -> str:
    shown = ""
    display = getattr(param, "display_type", None)         # typer's own click (typer >= 0.2x)
    if callable(display):
        try:
            shown = display(ctx)
        except TypeError:
            shown = ""
    if not shown:
        t = getattr(param, "type", None)
        shown = getattr(t, "name", "") or ""
    shown = str(shown).strip().strip("<>")
    metavar = getattr(param, "metavar", None)
    if metavar and metavar != shown:
        shown = f"{shown} ({metavar})" if shown else metavar
    if getattr(param, "multiple", False):
        shown += ", repeatable"
    return shown


def _default(param) -> str:
    if getattr(param, "required", False):
        return "required"
    value = getattr(param, "default", None)
    if value is None or value == () or value == []:
        return ""
    if callable(value):
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return ", ".join(map(str, value))
    return str(value)


def _names(param) -> str:
    if getattr(param, "param_type_name", "") == "argument":
        name = getattr(param, "metavar", None) or param.name
        if getattr(param, "nargs", 1) == -1:
            name += " ..."
        return f"`{name}`"
    opts = [*param.opts, *param.secondary_opts]
    opts.sort(key=lambda o: (o.startswith("--"), o))       # short names first, as --help shows them
    return ", ".join(f"`{o}`" for o in opts)


def _help(param, ctx) -> str:
    record = None
    try:
        record = param.get_help_record(ctx)
    except Exception:                                         # an argument under plain click
        record = None
    text = record[1] if record else (getattr(param, "help", None) or "")
    return " ".join(text.split())


def _params_table(cmd, ctx) -> str:
    rows = ["| option or argument | type | default | help |", "| --- | --- | --- | --- |"]
    for p in cmd.get_params(ctx):
        if getattr(p, "hidden", False):
            continue
        rows.append(f"| {_names(p)} | {_escape(_type(p, ctx))} | {_escape(_default(p))} | {_escape(_help(p, ctx))} |")
    return "\n".join(rows)


def _usage(cmd, ctx) -> str:
    usage = cmd.get_usage(ctx).strip()
    return f"```text\n{usage}\n```"


def commands(group, ctx) -> list[str]:
    """The subcommands `margin --help` lists (hidden ones left out), in its order."""
    return [n for n in group.list_commands(ctx) if not group.get_command(ctx, n).hidden]


def render() -> str:
    """The page: `margin`, then every subcommand, from the app itself."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    import typer.main

    from cli.app import app

    group = typer.main.get_command(app)
    ctx = group.context_class(group, info_name="margin")
    names = commands(group, ctx)
    out = ["# CLI reference", "",
           "Generated from the command line itself (`typer.main.get_command(cli.app.app)`) each time this "
           "site is built: the usage, help and options of `margin --help` and `margin COMMAND --help`. "
           "Exit status: see [the overview](../index.md#exit-status).", "",
           "## `margin`", "", _usage(group, ctx), "", _paragraphs(group.help), "", _params_table(group, ctx), "",
           "Commands:", ""]
    for name in names:
        cmd = group.get_command(ctx, name)
        first = (cmd.short_help or re.split(r"\n\s*\n", (cmd.help or "").strip())[0])   # as --help lists it
        out.append(f"- [`{name}`](#margin-{name}): {_escape(' '.join(first.split()))}")
    out.append("")
    for name in names:
        cmd = group.get_command(ctx, name)
        sub = cmd.context_class(cmd, info_name=name, parent=ctx)
        out += [f"## `margin {name}`", "", _usage(cmd, sub), "", _paragraphs(cmd.help), "",
                _params_table(cmd, sub), ""]
    return "\n".join(out)


def on_files(files, config, **kwargs):
    from mkdocs.structure.files import File

    content = render()
    if hasattr(File, "generated"):                            # mkdocs >= 1.6
        files.append(File.generated(config, PAGE, content=content))
        return files
    tmp = Path(tempfile.mkdtemp(prefix="margin-cli-reference-"))  # older mkdocs: a file of its own
    (tmp / PAGE).parent.mkdir(parents=True)
    (tmp / PAGE).write_text(content, encoding="utf-8")
    files.append(File(PAGE, str(tmp), config["site_dir"], config["use_directory_urls"]))
    return files
