"""Resumable batches: a key that says a case's outputs are complete and current.

When a case's outputs are complete, `batch_key.json` is written into its output folder (after
`write_outputs` has renamed the folder into place; itself via a temporary name and `os.replace`).
It holds a hash over the SHA-256 of every input file, the effective settings and the tool version.
A case whose folder holds a matching key and a report is skipped; a missing, corrupt or
mismatching key means "not done" and the case is planned again, so the outputs of an interrupted
batch are never mistaken for complete.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

from margins import __version__
from margins.io.digest import sha256_of

if TYPE_CHECKING:
    from margins.outputs.schema import PlanReport

KEY_FILE = "batch_key.json"


def budget_files(budget) -> list[Path]:
    """Files named inside the error budget (fiducial CSVs, scanner JSON ...): every string value
    of the budget mapping that names an existing file relative to the budget's folder."""
    found: list[Path] = []

    def walk(v):
        if isinstance(v, dict):
            for x in v.values():
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)
        elif isinstance(v, str) and v and len(v) < 4096:
            p = Path(v).expanduser()
            p = p if p.is_absolute() else Path(budget.base_dir) / p
            try:
                if p.is_file() and p not in found:
                    found.append(p)
            except OSError:
                pass

    walk(budget.raw)
    return found


def case_key(case) -> dict:
    """The resume key of a loaded case: hash of input contents, effective settings, version."""
    inputs = {role: sha256_of(p) for role, p in sorted(case.inputs.items())}
    known = {Path(p).resolve() for p in case.inputs.values()}
    for p in budget_files(case.budget):      # files a budget names that its sources did not declare
        if p.resolve() not in known:
            inputs[f"budget:{p.resolve()}"] = sha256_of(p)
    doc = {"version": __version__, "settings": case.settings.model_dump(), "inputs": inputs}
    key = hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()
    return {"key": key, **doc}


def read_key(folder: Path) -> str | None:
    """The key stored in an output folder, or None (missing or corrupt)."""
    try:
        data = json.loads((Path(folder) / KEY_FILE).read_text())
    except (OSError, ValueError):
        return None
    key = data.get("key") if isinstance(data, dict) else None
    return key if isinstance(key, str) else None


def write_key(folder: Path, key: dict) -> None:
    """Write batch_key.json atomically (temporary name, then os.replace)."""
    folder = Path(folder)
    tmp = folder / f".{KEY_FILE}.tmp-{os.getpid()}"
    with open(tmp, "w") as fh:
        fh.write(json.dumps(key, indent=2, sort_keys=True) + "\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, folder / KEY_FILE)


def completed_report(folder: Path, key: str) -> PlanReport | None:
    """The report of a complete output folder whose key matches `key`, else None (also for a
    report.json that is unreadable or not of the current schema: the case is planned again)."""
    from margins.outputs.schema import PlanReport
    folder = Path(folder)
    if read_key(folder) != key:
        return None
    try:
        rep = PlanReport.model_validate_json((folder / "report.json").read_text())
    except (OSError, ValueError):                 # pydantic's ValidationError is a ValueError
        return None
    needed = ["margins.nii.gz"] + [f"margin_{s.name}.nii.gz" for s in rep.structures]
    if not all((folder / n).is_file() for n in needed):
        return None
    return rep
