"""MkDocs hook: the page of report.json's schema, generated from the models each time the site is
built (margins.outputs.schema), so it cannot drift from what `margin plan` writes and validates.

`render()` needs neither mkdocs nor a build: tests/project/test_docs_commands.py calls it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

PAGE = "reference/report-schema.md"
ROOT = Path(__file__).resolve().parents[2]
PIPE = "\\|"                    # a | inside a table cell


def _type(prop: dict) -> str:
    if "$ref" in prop:
        name = prop["$ref"].rsplit("/", 1)[-1]
        return f"[{name}](#{name.lower()})"
    if "anyOf" in prop:
        return " or ".join(_type(p) for p in prop["anyOf"])
    if prop.get("type") == "array":
        if "prefixItems" in prop:
            return "[" + ", ".join(_type(p) for p in prop["prefixItems"]) + "]"
        return f"list of {_type(prop.get('items', {}))}"
    if prop.get("type") == "object" and "additionalProperties" in prop:
        return f"map of {_type(prop['additionalProperties'])}"
    if "enum" in prop:
        return " or ".join(f"`{v}`" for v in prop["enum"])
    if "const" in prop:
        return f"`{prop['const']}`"
    return str(prop.get("type", "any"))


def _table(name: str, model: dict) -> list[str]:
    lines = [f"### {name}", ""]
    if model.get("description"):
        lines += [" ".join(model["description"].split()), ""]
    lines += ["| field | type | required | what |", "|---|---|---|---|"]
    required = set(model.get("required", []))
    for field, prop in model.get("properties", {}).items():
        what = " ".join(prop.get("description", "").split()).replace("|", PIPE)
        kind = _type(prop).replace("|", PIPE)
        lines.append(f"| `{field}` | {kind} | {'yes' if field in required else 'no'} | {what} |")
    return lines + [""]


def render() -> str:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from margins.outputs import schema

    js = schema.json_schema("report")
    doc = " ".join((schema.__doc__ or "").split("\n\n")[0].split())
    lines = ["# report.json schema", "", doc, "",
             f"Schema version **{schema.SCHEMA_VERSION}**: every report.json carries it as `schema_version`. "
             "The minor number grows when fields are added (old readers keep working), the major number when "
             "a field is removed, renamed or changes its meaning or type. The schema ships in the package "
             "(`margins/outputs/schemas/report.schema.json`); validate a report with, for example, "
             "`python -m jsonschema` or any JSON Schema (draft 2020-12) validator.", "",
             "## Fields", ""]
    lines += _table("PlanReport", {k: v for k, v in js.items() if k != "$defs"})
    for name, model in sorted(js.get("$defs", {}).items()):
        lines += _table(name, model)
    lines += ["## The schema", "", "```json", json.dumps(js, indent=2, sort_keys=True), "```", ""]
    return "\n".join(lines)


def on_files(files, config, **kwargs):
    from mkdocs.structure.files import File

    files.append(File.generated(config, PAGE, content=render()))
    return files
