"""MkDocs hook: the page of the output files' schemas (report.json, verify.json, trajectory.json),
generated from the models each time the site is built (margins.outputs.schema), so it cannot drift
from what `margin plan`, `verify` and `trajectory` write and validate.

`render()` needs neither mkdocs nor a build: tests/project/test_docs_commands.py calls it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

PAGE = "reference/report-schema.md"
ROOT = Path(__file__).resolve().parents[2]
PIPE = "\\|"                    # a | inside a table cell


def _type(prop: dict, kind: str) -> str:
    if "$ref" in prop:
        name = prop["$ref"].rsplit("/", 1)[-1]
        return f"[{name}](#{kind}-{name.lower()})"
    if "anyOf" in prop:
        return " or ".join(_type(p, kind) for p in prop["anyOf"])
    if prop.get("type") == "array":
        if "prefixItems" in prop:
            return "[" + ", ".join(_type(p, kind) for p in prop["prefixItems"]) + "]"
        return f"list of {_type(prop.get('items', {}), kind)}"
    if prop.get("type") == "object" and "additionalProperties" in prop:
        return f"map of {_type(prop['additionalProperties'], kind)}"
    if "enum" in prop:
        return " or ".join(f"`{v}`" for v in prop["enum"])
    if "const" in prop:
        return f"`{prop['const']}`"
    return str(prop.get("type", "any"))


def _table(name: str, model: dict, kind: str) -> list[str]:
    lines = [f"### {name}", ""] if name != kind else []
    if model.get("description"):
        lines += [" ".join(model["description"].split()), ""]
    lines += ["| field | type | required | what |", "|---|---|---|---|"]
    required = set(model.get("required", []))
    for field, prop in model.get("properties", {}).items():
        what = " ".join(prop.get("description", "").split()).replace("|", PIPE)
        kind_ = _type(prop, kind).replace("|", PIPE)
        lines.append(f"| `{field}` | {kind_} | {'yes' if field in required else 'no'} | {what} |")
    return lines + [""]


def render() -> str:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from margins.outputs import schema

    doc = " ".join((schema.__doc__ or "").split("\n\n")[0].split())
    lines = ["# Output schemas", "", doc, "",
             f"Schema version **{schema.SCHEMA_VERSION}**: every report.json, verify.json and trajectory.json "
             "carries it as `schema_version`. The minor number grows when fields are added (old readers keep "
             "working), the major number when a field is removed, renamed or changes its meaning or type. The "
             "schemas ship in the package (`margins/outputs/schemas/<file>.schema.json`); validate a file with, "
             "for example, `python -m jsonschema` or any JSON Schema (draft 2020-12) validator.", ""]
    for kind in schema.MODELS:
        js = schema.json_schema(kind)
        lines += [f"## {kind}.json", "", f'<a id="{kind}"></a>', ""]
        lines += _table(kind, {k: v for k, v in js.items() if k != "$defs"}, kind)
        for name, model in sorted(js.get("$defs", {}).items()):
            lines += [f'<a id="{kind}-{name.lower()}"></a>', ""] + _table(name, model, kind)
        lines += [f"### The {kind}.json schema", "", "```json", json.dumps(js, indent=2, sort_keys=True), "```", ""]
    return "\n".join(lines)


def on_files(files, config, **kwargs):
    from mkdocs.structure.files import File

    files.append(File.generated(config, PAGE, content=render()))
    return files
