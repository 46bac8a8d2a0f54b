"""Batches of cases: one plan per case, run in parallel processes or on a Dask cluster.

What travels to a worker is only a task: the case file's absolute path, the output folder, and
the small settings (trials, seed, redo). Each worker reads the CT, label map and budget itself,
so every worker needs the same view of the file system as the machine that starts the batch
(a shared file system on a cluster). A task returns a small summary dict (status, per-structure
certified figures, volumes, run time), never an image.

Resumable: when a case's outputs are complete, `batch_key.json` is written into its output
folder (after `write_outputs` has renamed the folder into place; itself via a temporary name
and `os.replace`). It holds a hash over the SHA-256 of every input file, the effective
settings and the tool version. A case whose folder holds a matching key and a report is
skipped; a missing, corrupt or mismatching key means "not done" and the case is planned again,
so the outputs of an interrupted batch are never mistaken for complete.

This module is imported by the workers: keep its top-level imports light (the engine, numba and
the image libraries are imported inside the functions that need them).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import socket
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterable

from . import __version__
from .errors import InputError

KEY_FILE = "batch_key.json"
DELAY_ENV = "MARGIN_BATCH_DELAY_S"      # testing aid: each task sleeps this long before it starts
RESERVED = {"batch.csv", "batch.json", "sweep.csv", "sweep.json", "sweep.png", "variants"}
STATUSES = ("ok", "not_reached", "skipped", "error")

_threads: int | None = None             # numba threads per worker process (set by _init_worker)
_in_task = False                        # a pool worker is inside a task (SIGTERM then cleans up)


# --- resumability ---------------------------------------------------------------------------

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
    from .case import sha256_of
    inputs = {role: sha256_of(p) for role, p in sorted(case.inputs.items())}
    known = {Path(p).resolve() for p in case.inputs.values()}
    for p in budget_files(case.budget):      # files a budget names that its sources did not declare
        if p.resolve() not in known:
            inputs[f"budget:{p.resolve()}"] = sha256_of(p)
    doc = {"version": __version__, "settings": asdict(case.settings), "inputs": inputs}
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


def completed_report(folder: Path, key: str) -> dict | None:
    """The report of a complete output folder whose key matches `key`, else None."""
    folder = Path(folder)
    if read_key(folder) != key:
        return None
    try:
        rep = json.loads((folder / "report.json").read_text())
    except (OSError, ValueError):
        return None
    needed = ["margins.nii.gz"] + [f"margin_{s['name']}.nii.gz" for s in rep.get("structures", [])]
    if not all((folder / n).is_file() for n in needed):
        return None
    return rep


# --- the worker function ----------------------------------------------------------------------

def _init_worker(threads: int | None) -> None:
    """Process-pool initializer: numba threads per worker. Ctrl-C is the driver's business (it
    terminates the workers); SIGTERM inside a task raises, so the temporary folder is removed."""
    import signal
    global _threads
    _threads = threads
    if threads:
        os.environ.setdefault("NUMBA_NUM_THREADS", str(threads))

    def on_term(signum, frame):
        if _in_task:
            from .errors import Interrupted
            raise Interrupted(143)
        os._exit(143)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, on_term)


def _pool_task(*args) -> dict:
    """plan_case in a pool worker: an interrupted task cleans up and ends the process quietly."""
    from .errors import Interrupted
    global _in_task
    _in_task = True
    try:
        return plan_case(*args)
    except Interrupted:
        os._exit(143)
    finally:
        _in_task = False


def _apply_threads() -> None:
    if _threads:
        import numba
        numba.set_num_threads(max(1, min(_threads, numba.config.NUMBA_NUM_THREADS)))


def one_line(text: str) -> str:
    return " ".join(str(text).split())


def summarise(report: dict) -> dict:
    """The small per-case figures of a report (what a task sends back)."""
    structures = []
    for s in report.get("structures", []):
        v = s.get("validation") or {}
        structures.append({"name": s["name"], "preservation_target": s["preservation_target"],
                           "estimate": v.get("estimate"), "lower_bound": v.get("lower_bound"),
                           "validation_trials": v.get("trials"), "certified": bool(s.get("certified")),
                           "margin_voxels": s["margin_voxels"], "margin_volume_mm3": s["margin_volume_mm3"],
                           "target_overlap_mm3": s.get("target_overlap_mm3")})
    target = report.get("target") or {}
    return {"case": report.get("case"), "reached": bool(report.get("all_reached")),
            "structures": structures, "target_removed_voxels": target.get("removed_voxels"),
            "target_removed_mm3": target.get("removed_mm3"), "runtime_s": report.get("runtime_s")}


def plan_case(case: str, output: str, trials: int | None = None, seed: int | None = None,
              redo: bool = False) -> dict:
    """Plan one case into `output` (or skip it when already done); return a small summary.

    Runs on a worker: reads the inputs itself. Bad input gives status "error" with the one-line
    message; any other exception propagates (so a cluster can retry the task).
    """
    delay = os.environ.get(DELAY_ENV)
    if delay:
        time.sleep(float(delay))
    _apply_threads()
    t0 = time.perf_counter()
    out = Path(output)
    info = {"case_file": str(case), "output": str(out), "host": socket.gethostname(), "pid": os.getpid()}
    from .case import load_case
    try:
        c = load_case(Path(case), output=out, trials=trials, seed=seed)
        key = case_key(c)
        if not redo:
            rep = completed_report(out, key["key"])
            if rep is not None:
                return {**info, **summarise(rep), "status": "skipped", "message": "",
                        "wall_s": round(time.perf_counter() - t0, 3)}
        from . import memory
        from .outputs import check_output_folder, write_outputs
        from .plan import error_model, run_plan
        check_output_folder(out, c.inputs, True, str(case))
        memory.guard(c, error_model(c), str(case))
        result = run_plan(c)
        report = write_outputs(result, out)
        write_key(out, key)
    except InputError as exc:
        return {**info, "case": None, "reached": False, "structures": [], "target_removed_voxels": None,
                "target_removed_mm3": None, "runtime_s": None, "status": "error",
                "message": one_line(exc.text), "wall_s": round(time.perf_counter() - t0, 3)}
    s = summarise(report)
    return {**info, **s, "status": "ok" if s["reached"] else "not_reached", "message": "",
            "wall_s": round(time.perf_counter() - t0, 3)}


# --- tasks, names, executors ------------------------------------------------------------------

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


def safe_name(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(name)).strip("_")
    if not s or s.startswith("."):
        s = "case" + s
    return s + "-case" if s in RESERVED else s


def declared_name(path: Path) -> str:
    """The case's name (its `name:` or the file stem), read without loading any image."""
    from .schema import load_yaml
    try:
        data = load_yaml(path, "case file")
    except InputError:
        data = None
    name = data.get("name") if isinstance(data, dict) else None
    return safe_name(name if isinstance(name, str) and name else Path(path).stem)


def output_names(paths: list[Path]) -> list[str]:
    """Folder name per case: its name, or name-<8 hex of its path's hash> where names collide."""
    names = [declared_name(p) for p in paths]
    counts = Counter(names)
    return [n if counts[n] == 1 else f"{n}-{hashlib.sha256(str(Path(p).resolve()).encode()).hexdigest()[:8]}"
            for n, p in zip(names, paths)]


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
    return [Task(n, str(p), str(root / n), trials, seed, redo) for n, p in zip(names, paths)], notes


def _failure(task: Task, exc: BaseException, what: str = "") -> dict:
    msg = one_line(f"{what}{type(exc).__name__}: {exc}")
    return {"case_file": task.case, "output": task.output, "host": None, "pid": None, "case": None,
            "reached": False, "structures": [], "target_removed_voxels": None, "target_removed_mm3": None,
            "runtime_s": None, "status": "error", "message": msg, "wall_s": None}


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def parse_scheduler(scheduler: str | None) -> tuple[str, int | str | None]:
    """('pool', None) | ('local', n_workers) | ('address', address)."""
    if not scheduler:
        return "pool", None
    s = scheduler.strip()
    if s == "local" or s.startswith("local:"):
        n = s.partition(":")[2] or "2"
        if not n.isdigit() or int(n) < 1:
            raise InputError("--scheduler", f"'{scheduler}': local:N needs a positive number of workers")
        return "local", int(n)
    return "address", s


def _dask():
    try:
        import distributed
    except ImportError:
        raise InputError("--scheduler", "a Dask scheduler needs dask.distributed: "
                                        "pip install 'margin[cluster]'") from None
    return distributed


def run_tasks(tasks: list[Task], jobs: int = 2, scheduler: str | None = None,
              on_result: Callable[[Task, dict], None] | None = None) -> list[dict]:
    """Run every task; results in task order, each with the task's `name`. One failing task never
    stops the others. `scheduler`: None (process pool of `jobs` workers, or in process with
    jobs 1), 'local:N' (a LocalCluster of N single-threaded worker processes) or a Dask
    scheduler address ('tcp://host:8786')."""
    results: dict[int, dict] = {}

    def done(i: int, res: dict):
        res = {"name": tasks[i].name, **res}
        results[i] = res
        if on_result is not None:
            on_result(tasks[i], res)

    kind, arg = parse_scheduler(scheduler)
    if kind == "pool":
        if jobs <= 1:
            for i, t in enumerate(tasks):
                try:
                    res = plan_case(*t.args())
                except (KeyboardInterrupt, SystemExit):
                    raise
                except Exception as exc:  # noqa: BLE001 - one case never stops the others
                    res = _failure(t, exc)
                done(i, res)
        else:
            _run_pool(tasks, jobs, done)
    else:
        _run_dask(tasks, kind, arg, done)
    return [results[i] for i in range(len(tasks))]


def _run_pool(tasks: list[Task], jobs: int, done) -> None:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool
    ctx = multiprocessing.get_context("spawn")     # no fork of a process that may hold threads
    threads = max(1, _cpus() // jobs)
    attempts = Counter()
    pending = list(range(len(tasks)))
    while pending:
        pool = ProcessPoolExecutor(max_workers=min(jobs, len(pending)), mp_context=ctx,
                                   initializer=_init_worker, initargs=(threads,))
        broken = []
        try:
            futures = {pool.submit(_pool_task, *tasks[i].args()): i for i in pending}
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    done(i, fut.result())
                except BrokenProcessPool as exc:   # a worker process died (killed, out of memory)
                    attempts[i] += 1
                    if attempts[i] >= 3:
                        done(i, _failure(tasks[i], exc, "worker process died 3 times: "))
                    else:
                        broken.append(i)
                except Exception as exc:  # noqa: BLE001
                    done(i, _failure(tasks[i], exc))
        except BaseException:
            for p in list(getattr(pool, "_processes", {}).values()):
                p.terminate()   # SIGTERM: the worker removes its temporary folder
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        pending = broken


def _run_dask(tasks: list[Task], kind: str, arg, done) -> None:
    distributed = _dask()
    cluster = None
    try:
        if kind == "local":
            import signal
            threads = max(1, _cpus() // arg)
            # The workers inherit an ignored SIGINT: Ctrl-C is the driver's, which closes the cluster.
            previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
            try:
                cluster = distributed.LocalCluster(n_workers=arg, threads_per_worker=1, processes=True,
                                                   dashboard_address=":0",
                                                   env={"NUMBA_NUM_THREADS": str(threads)})
            finally:
                signal.signal(signal.SIGINT, previous)
            client = distributed.Client(cluster)
        else:
            try:
                client = distributed.Client(arg, timeout="20s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise InputError("--scheduler", f"cannot connect to the Dask scheduler at {arg}: "
                                                f"{one_line(exc)}") from None
        with client:
            token = os.urandom(4).hex()
            futures = {}
            for i, t in enumerate(tasks):
                f = client.submit(plan_case, *t.args(), key=f"margin-plan-{t.name}-{token}",
                                  pure=False, retries=2)
                futures[f] = i
            try:
                for fut in distributed.as_completed(list(futures)):
                    i = futures[fut]
                    try:
                        done(i, fut.result())
                    except Exception as exc:  # noqa: BLE001 - KilledWorker, task exception after retries
                        done(i, _failure(tasks[i], exc))
            except BaseException:
                client.cancel(list(futures))
                raise
    finally:
        if cluster is not None:
            cluster.close()


def describe_executor(jobs: int, scheduler: str | None) -> str:
    kind, arg = parse_scheduler(scheduler)
    if kind == "pool":
        return "in process" if jobs <= 1 else f"process pool ({jobs} workers)"
    if kind == "local":
        return f"Dask LocalCluster ({arg} worker processes)"
    return f"Dask scheduler {arg}"


def exit_code(results: list[dict]) -> int:
    """1 if any case errored, else 3 if any did not reach its preservation, else 0."""
    if any(r["status"] == "error" for r in results):
        return 1
    if any(not r.get("reached") for r in results):
        return 3
    return 0


# --- tables -----------------------------------------------------------------------------------

BATCH_COLUMNS = ["case", "status", "structure", "preservation_target", "validation_estimate", "lower_bound",
                 "certified", "margin_voxels", "margin_volume_mm3", "target_removed_mm3", "runtime_s",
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
                    "margin_volume_mm3": s["margin_volume_mm3"]} if s else
                   {k: None for k in ("structure", "preservation_target", "validation_estimate", "lower_bound",
                                      "certified", "margin_voxels", "margin_volume_mm3")})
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


def check_root(root: Path) -> Path:
    root = Path(root).expanduser().resolve()
    if root.exists() and not root.is_dir():
        raise InputError("--output-root", f"{root} exists and is not a folder")
    return root                  # created by the first output written into it


def run_batch(cases: list[Path], output_root: Path, jobs: int = 2, scheduler: str | None = None,
              redo: bool = False, trials: int | None = None, seed: int | None = None,
              on_result: Callable[[Task, dict], None] | None = None) -> dict:
    """Plan every case into <output_root>/<case name>/; write batch.csv and batch.json there.
    Returns the batch document (also written as batch.json)."""
    parse_scheduler(scheduler)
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
