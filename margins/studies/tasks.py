"""The unit of work of batches and sweeps, and the worker function that runs it.

What travels to a worker is only a `Task`: the case file's absolute path, the output folder, and
the small settings (trials, seed, redo). Each worker reads the CT, label map and budget itself, so
every worker needs the same view of the file system as the machine that starts the batch (a
shared file system on a cluster). A task returns a small summary dict (status, per-structure
certified figures, volumes, run time), never an image.

This module is imported by the workers: keep its top-level imports light (the engine, numba and
the image libraries are imported inside `run_task`).
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from margins.core.exceptions import InputError

if TYPE_CHECKING:
    from margins.outputs.schema import PlanReport

DELAY_ENV = "MARGIN_BATCH_DELAY_S"      # testing aid: each task sleeps this long before it starts
STATUSES = ("ok", "not_reached", "skipped", "error")


@dataclass(frozen=True)
class Task:
    name: str            # the output folder's name under the output root
    case: str            # absolute path of the case file
    output: str          # absolute output folder
    trials: int | None = None
    seed: int | None = None
    redo: bool = False

    def args(self) -> tuple:
        return (self.case, self.output, self.trials, self.seed, self.redo)


def check_overrides(trials: int | None, seed: int | None) -> None:
    """Refuse bad --trials / --seed before any task starts, with the messages of the case file's
    `simulation:` keys (every case would refuse them)."""
    from margins.case.settings import Settings
    Settings().merged("command line", trials=trials, seed=seed)


def one_line(text: str) -> str:
    return " ".join(str(text).split())


def summarise(report: PlanReport) -> dict:
    """The small per-case figures of a report (what a task sends back)."""
    structures = []
    for s in report.structures:
        v = s.validation
        structures.append({"name": s.name, "preservation_target": s.preservation_target,
                           "estimate": v and v.estimate, "lower_bound": v and v.lower_bound,
                           "validation_trials": v and v.trials, "certified": s.certified,
                           "margin_voxels": s.margin_voxels, "margin_volume_mm3": s.margin_volume_mm3,
                           "target_spared_mm3": s.target_overlap_mm3 if report.target is not None else None})
    target = report.target
    return {"case": report.case, "reached": report.success,         # not_reached: what `plan` exits 3 for
            "structures": structures, "target_removed_voxels": target and target.removed_voxels,
            "target_removed_mm3": target and target.removed_mm3, "runtime_s": report.runtime_s}


def run_task(case: str, output: str, trials: int | None = None, seed: int | None = None,
             redo: bool = False) -> dict:
    """Plan one case into `output` through the plan service (or skip it when its outputs are
    complete and current); return a small summary.

    Runs on a worker: reads the inputs itself. Bad input gives status "error" with the one-line
    message; any other exception propagates (so a cluster can retry the task).
    """
    from margins.service import plan_case, prepare

    from .resume import case_key, completed_report, write_key
    delay = os.environ.get(DELAY_ENV)
    if delay:
        time.sleep(float(delay))
    t0 = time.perf_counter()
    out = Path(output)
    info = {"case_file": str(case), "output": str(out), "host": socket.gethostname(), "pid": os.getpid()}
    try:
        c = prepare(Path(case), output=out, overrides={"trials": trials, "seed": seed}, force=True)
        key = case_key(c)
        if not redo:
            rep = completed_report(out, key["key"])
            if rep is not None:
                return {**info, **summarise(rep), "status": "skipped", "message": "",
                        "wall_s": round(time.perf_counter() - t0, 3)}
        report = plan_case(c).report
        write_key(out, key)
    except InputError as exc:
        return {**info, "case": None, "reached": False, "structures": [], "target_removed_voxels": None,
                "target_removed_mm3": None, "runtime_s": None, "status": "error",
                "message": one_line(exc.text), "wall_s": round(time.perf_counter() - t0, 3)}
    s = summarise(report)
    return {**info, **s, "status": "ok" if s["reached"] else "not_reached", "message": "",
            "wall_s": round(time.perf_counter() - t0, 3)}


def failure_result(task: Task, exc: BaseException, what: str = "") -> dict:
    msg = one_line(f"{what}{type(exc).__name__}: {exc}")
    return {"case_file": task.case, "output": task.output, "host": None, "pid": None, "case": None,
            "reached": False, "structures": [], "target_removed_voxels": None, "target_removed_mm3": None,
            "runtime_s": None, "status": "error", "message": msg, "wall_s": None}
