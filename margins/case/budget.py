"""Error budgets: a YAML list of sources, validated and bound to the case's CT.

A budget is either its own file (``errors: budget.yaml``) or inline in the case file. Each
source block has a ``type`` naming a registered source (`errormodels.source_types()`); its keys are
validated by that source's own schema. Paths inside a budget resolve against the budget's folder.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, ConfigDict, field_validator

import errormodels
from errormodels.base import ErrorSource, SourceContext
from margins.core.exceptions import InputError, suggest

from .schema import load_yaml, validate


class Calibration(BaseModel):
    """What a budget preset was calibrated to (margins.engine.calibration): the simulated mean
    free-space tip error [low, high] mm its figures reproduce, the reference, and the geometry the
    calibration holds for (free text, printed when a case falls outside the range)."""

    model_config = ConfigDict(extra="forbid")
    mean_error_mm: tuple[float, float]
    reference: str = ""
    geometry: str = ""

    @field_validator("mean_error_mm")
    @classmethod
    def _range(cls, v):
        if not (0 <= v[0] <= v[1]):
            raise ValueError("mean_error_mm must be [low, high] with 0 <= low <= high")
        return v


@dataclass
class Budget:
    sources: list[ErrorSource]
    source_file: str            # the file the budget came from (the case file when inline)
    base_dir: Path
    raw: dict
    calibration: Calibration | None = None

    def describe(self) -> list[dict]:
        return [{"name": s.name, "type": s.type_name, "coupling": s.coupling, "detail": s.describe()}
                for s in self.sources]


def read_budget_data(spec, case_file: Path) -> tuple[dict, str, Path, str]:
    """(mapping, file the fields live in, its folder, field prefix) for a path or inline budget."""
    if isinstance(spec, (str, Path)):
        path = (case_file.parent / spec).resolve() if not Path(spec).is_absolute() else Path(spec)
        if not path.exists():
            raise InputError(str(case_file), f"error budget file not found: {path}", "errors")
        data = load_yaml(path, "error budget")
        return data, str(path), path.parent, ""
    return spec, str(case_file), case_file.parent, "errors"


def load_budget(spec, case_file: Path, context: SourceContext) -> Budget:
    data, source, base, prefix = read_budget_data(spec, case_file)
    pre = (prefix + ".") if prefix else ""
    if not isinstance(data, dict):
        raise InputError(source, "an error budget is a mapping with a 'sources' list", prefix or None)
    extra = [k for k in data if k not in ("sources", "name", "description", "calibration")]
    if extra:
        raise InputError(source, f"unknown key{suggest(extra[0], ['sources', 'name', 'description', 'calibration'])}",
                         pre + str(extra[0]))
    items = data.get("sources")
    if not isinstance(items, list) or not items:
        raise InputError(source, "a non-empty list of error sources is needed", pre + "sources")
    types = errormodels.source_types()
    ctx = dataclasses.replace(context, base_dir=base)
    sources = []
    for i, item in enumerate(items):
        where = f"{pre}sources[{i}]"
        if not isinstance(item, dict):
            raise InputError(source, "each source is a mapping with a 'type'", where)
        kind = item.get("type")
        if kind is None:
            raise InputError(source, f"missing 'type' (one of: {', '.join(sorted(types))})", where + ".type")
        if kind not in types:
            raise InputError(source, f"unknown source type '{kind}'{suggest(kind, types)}; "
                                     f"known: {', '.join(sorted(types))}", where + ".type")
        cls = types[kind]
        config = validate(cls.Config, item, source, where)
        try:
            sources.append(cls(config, ctx))
        except InputError:
            raise
        except (ValueError, OSError) as exc:
            raise InputError(source, str(exc), where) from None
    calibration = validate(Calibration, data["calibration"], source, pre + "calibration") \
        if data.get("calibration") is not None else None
    return Budget(sources, source, base, data, calibration)
