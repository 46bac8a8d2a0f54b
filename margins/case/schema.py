"""Validation helpers: YAML with line numbers, pydantic errors as one message naming file and field.

Every message has the form ``<file>: <field path>: <what is wrong>``, e.g.
``case.yaml: structures[1].preservation: must be > 0 and < 1 (got 1.0)``. Unknown keys carry a
"did you mean" hint drawn from the fields allowed at that place.
"""

from __future__ import annotations

import re
import typing
from pathlib import Path

import yaml
from pydantic import BaseModel, ValidationError

from margins.core.exceptions import InputError, suggest


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys (a silent override is a wrong plan)."""


def _construct_mapping(loader, node, deep=False):
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key '{key}'", key_node.start_mark)
        seen.add(key)
    return yaml.SafeLoader.construct_mapping(loader, node, deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def load_yaml(path: Path, what: str = "file"):
    path = Path(path)
    if not path.exists():
        raise InputError(str(path), f"{what} not found")
    if path.is_dir():
        raise InputError(str(path), f"{what} is a folder, a YAML file is needed")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(str(path), f"cannot read {what}: {exc}") from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "unknown position"
        raise InputError(str(path), f"YAML syntax error at {where}: {problem}") from None


class FieldError(ValueError):
    """A model-level check that knows which field is wrong (loc relative to the model)."""

    def __init__(self, loc, message: str):
        self.loc = tuple(loc)
        super().__init__(message)


_UNION_TAG = re.compile(r"^(constrained-|function-|tagged-union|list\[|dict\[|tuple\[|set\[)|"
                        r"^(str|int|float|bool|dict|list|tuple|none)$")


def _is_union_tag(part) -> bool:
    """pydantic names the member of a Union that failed inside `loc`; it is not a field."""
    return isinstance(part, str) and bool(_UNION_TAG.match(part))


def field_path(loc) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _model_at(model: type[BaseModel], loc) -> type[BaseModel] | None:
    """The pydantic model class that owns the location `loc` (for the did-you-mean hint)."""
    current = model
    for part in loc:
        if isinstance(part, int) or current is None:
            continue
        fld = current.model_fields.get(part)
        if fld is None:
            return None
        current = _first_model(fld.annotation)
    return current


def _first_model(annotation):
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation) or ():
        found = _first_model(arg)
        if found is not None:
            return found
    return None


def _friendly(err: dict, model: type[BaseModel]) -> str:
    kind, msg = err["type"], err["msg"]
    loc = err["loc"]
    if kind == "extra_forbidden":
        owner = _model_at(model, loc[:-1])
        allowed = list(owner.model_fields) if owner else []
        return f"unknown key{suggest(loc[-1], allowed)}; allowed: {', '.join(allowed)}"
    if kind == "missing":
        return "required key is missing"
    if kind == "value_error" and "ctx" in err and isinstance(err["ctx"].get("error"), FieldError):
        return str(err["ctx"]["error"])
    got = err.get("input")
    msg = msg.replace("Value error, ", "")
    if isinstance(got, dict):  # a check of the whole mapping: the value itself says nothing
        return msg
    return f"{msg} (got {shown(got)})"


def shown(got, limit: int = 80) -> str:
    """`got` as the message shows it: its repr; a list longer than `limit` characters by its first
    values and its length (`[0.9, 0.8, ...] (40 values)`)."""
    text = repr(got)
    if not isinstance(got, list) or len(text) <= limit:
        return text
    head = ""
    for item in got:
        more = f"{head}, {item!r}" if head else repr(item)
        if len(more) > limit:
            break
        head = more
    return f"[{head + ', ' if head else ''}...] ({len(got)} values)"


def validate(model: type[BaseModel], data, source: str, prefix: str = ""):
    """Validate `data` against `model`; the first error becomes an InputError."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(source, f"expected a mapping of keys, got {type(data).__name__}", prefix or None)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        errors: list[dict[str, typing.Any]] = [{**e, "loc": tuple(p for p in e["loc"] if not _is_union_tag(p))}
                                               for e in exc.errors()]
        # An unknown key explains a "missing" one next to it (a misspelling): report it first.
        # Otherwise the first error, or a deeper one at the same field (the union member that fits).
        err = next((e for e in errors if e["type"] == "extra_forbidden"), None)
        if err is None:
            head = errors[0]["loc"]
            err = max((e for e in errors if e["loc"][:len(head)] == head), key=lambda e: len(e["loc"]))
        loc = list(err["loc"])
        ctx_err = err.get("ctx", {}).get("error")
        if isinstance(ctx_err, FieldError):
            loc = loc + list(ctx_err.loc)
        path = field_path(loc)
        if prefix:
            path = prefix + ("" if path.startswith("[") or not path else ".") + path
        raise InputError(source, _friendly({**err, "loc": tuple(loc)}, model), path or None) from None
