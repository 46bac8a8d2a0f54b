"""Batches of cases: one plan per case, each exactly as `margin plan` would, run by an executor
(margins.studies.executors) and tabulated in batch.csv / batch.json. Resumable
(margins.studies.resume): a case whose outputs are complete and current is skipped.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from margins import __version__
from margins.case.schema import load_yaml
from margins.core.exceptions import InputError

from .executors import describe_executor, parse_scheduler, run_tasks
from .tasks import STATUSES, Task, check_overrides

RESERVED = {"batch.csv", "batch.json", "sweep.csv", "sweep.json", "sweep.png", "variants"}


def safe_name(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(name)).strip("_")
    if not s or s.startswith("."):
        s = "case" + s
    return s + "-case" if s in RESERVED else s


def declared_name(path: Path) -> str:
    """The case's folder name in a batch, read without loading any image: its `name:`, else its
    file stem - for a file named case.yaml (several */case.yaml) its folder's name."""
    try:
        data = load_yaml(path, "case file")
    except InputError:
        data = None
    name = data.get("name") if isinstance(data, dict) else None
    if isinstance(name, str) and name:
        return safe_name(name)
    p = Path(path)
    return safe_name(p.parent.name if p.stem.lower() == "case" and p.parent.name else p.stem)


def output_names(paths: list[Path]) -> list[str]:
    """Folder name per case, a function of the case alone (never of what else is in
    the batch, and the same wherever the tree is moved): `declared_name`. Two cases whose
    names differ only in letter case or not at all are refused (InputError naming both; case-
    insensitive file systems), before any work."""
    out, seen = [], {}
    for p in paths:
        name = declared_name(p)
        key = name.casefold()
        if key in seen:
            raise InputError(str(p), f"its output folder '{name}' is also {seen[key]}'s: cases of one batch need "
                                     "names of their own (give one a `name:`)", "name")
        seen[key] = str(p)
        out.append(name)
    return out


def make_tasks(cases: Iterable[Path], root: Path, trials=None, seed=None, redo=False) -> tuple[list[Task], list[str]]:
    """Tasks for the case files (duplicates dropped, with a note); (tasks, notes)."""
    root = Path(root).resolve()
    paths, notes, seen = [], [], set()
    for c in cases:
        p = Path(c).expanduser().resolve()
        if p in seen:
            notes.append(f"{c}: listed more than once; planned once")
            continue
        seen.add(p)
        paths.append(p)
    names = output_names(paths)
    return [Task(n, str(p), str(root / n), trials, seed, redo) for n, p in zip(names, paths, strict=True)], notes


def exit_code(results: list[dict]) -> int:
    """1 if any case errored, else 3 if any did not reach its preservation, else 0."""
    if any(r["status"] == "error" for r in results):
        return 1
    if any(not r.get("reached") for r in results):
        return 3
    return 0


# --- tables -----------------------------------------------------------------------------------

BATCH_COLUMNS = ["case", "status", "structure", "preservation_target", "validation_estimate", "lower_bound",
                 "certified", "margin_voxels", "margin_volume_mm3", "target_spared_mm3", "target_removed_mm3", "runtime_s",
                 "wall_s", "output", "case_file", "message"]


def table_rows(results: list[dict], extra: Callable[[dict], dict] | None = None) -> list[dict]:
    """One row per (case, structure); a case without structures (error) gets one row."""
    rows = []
    for r in results:
        head = {"case": r["name"], "status": r["status"]}
        if extra is not None:
            head.update(extra(r))
        tail = {"target_removed_mm3": r.get("target_removed_mm3"), "runtime_s": r.get("runtime_s"),
                "wall_s": r.get("wall_s"), "output": r.get("output"), "case_file": r.get("case_file"),
                "message": r.get("message", "")}
        structures = r.get("structures") or [None]
        for s in structures:
            mid = ({"structure": s["name"], "preservation_target": s["preservation_target"],
                    "validation_estimate": s["estimate"], "lower_bound": s["lower_bound"],
                    "certified": s["certified"], "margin_voxels": s["margin_voxels"],
                    "margin_volume_mm3": s["margin_volume_mm3"], "target_spared_mm3": s.get("target_spared_mm3")}
                   if s else {k: None for k in ("structure", "preservation_target", "validation_estimate", "lower_bound",
                                                "certified", "margin_voxels", "margin_volume_mm3", "target_spared_mm3")})
            rows.append({**head, **mid, **tail})
    return rows


def write_table(rows: list[dict], columns: list[str], path: Path) -> None:
    import csv
    tmp = Path(path).with_name(f".{Path(path).name}.tmp-{os.getpid()}")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
    os.replace(tmp, path)


def write_json(doc: dict, path: Path) -> None:
    tmp = Path(path).with_name(f".{Path(path).name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    os.replace(tmp, path)


def check_root(output_root: Path) -> Path:
    root = Path(output_root).expanduser().resolve()
    if root.exists() and not root.is_dir():
        raise InputError("", f"{root} exists and is not a folder", param="output_root")
    check_writable_root(root)
    return root                  # created by the first output written into it


def check_writable_root(root: Path) -> None:
    """Refuse, before any case, an output root that cannot be written: its nearest existing
    folder (the root itself, once made) is a file, or a probe folder cannot be made in it
    (permissions, a read-only file system), as `plan` refuses its output folder."""
    import tempfile
    anc = root
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise InputError(str(root), f"cannot write the outputs there: {anc} is a file, not a folder",
                         param="output_root")
    try:
        probe = Path(tempfile.mkdtemp(prefix=".margin-probe-", dir=anc))
    except OSError as exc:
        raise InputError(str(root), f"cannot write the outputs there: {anc} is not writable ({exc.strerror or exc})",
                         param="output_root") from None
    probe.rmdir()


def run_batch(cases: list[Path], output_root: Path, jobs: int = 2, scheduler: str | None = None,
              redo: bool = False, trials: int | None = None, seed: int | None = None,
              on_result: Callable[[Task, dict], None] | None = None) -> dict:
    """Plan every case into <output_root>/<case name>/; write batch.csv and batch.json there.
    Returns the batch document (also written as batch.json)."""
    parse_scheduler(scheduler)
    check_overrides(trials, seed)
    root = check_root(output_root)
    tasks, notes = make_tasks(cases, root, trials, seed, redo)
    t0 = time.perf_counter()
    results = run_tasks(tasks, jobs, scheduler, on_result)
    wall = time.perf_counter() - t0
    code = exit_code(results)
    doc = {"version": __version__, "output_root": str(root), "executor": describe_executor(jobs, scheduler),
           "wall_s": round(wall, 3), "exit_code": code, "notes": notes,
           "counts": {s: sum(r["status"] == s for r in results) for s in STATUSES},
           "cases": results}
    root.mkdir(parents=True, exist_ok=True)
    write_table(table_rows(results), BATCH_COLUMNS, root / "batch.csv")
    write_json(doc, root / "batch.json")
    return doc
