"""Where tasks run: in this process, in a pool of spawned processes, or on a Dask cluster.

One failing task never stops the others. A pool worker gets `cpus / jobs` numba threads; a dead
worker process is replaced and its tasks run again (at most three times); on Dask, tasks are
submitted with `retries=2` and a lost worker's tasks are rescheduled by the scheduler.
"""

from __future__ import annotations

from collections.abc import Callable

from margins.engine.distribute import cpus, dask_run, parse_scheduler
from margins.engine.pool import run_calls

from .tasks import Task, failure_result, run_task

# The process and Dask mechanics are the engine's (margins.engine.distribute), shared with
# `margin plan --jobs/--scheduler`.


def run_tasks(tasks: list[Task], jobs: int = 2, scheduler: str | None = None,
              on_result: Callable[[Task, dict], None] | None = None, worker: Callable = run_task) -> list[dict]:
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
                    res = worker(*t.args())
                except (KeyboardInterrupt, SystemExit):
                    raise
                except Exception as exc:  # noqa: BLE001 - one case never stops the others
                    res = failure_result(t, exc)
                done(i, res)
        else:
            _run_pool(tasks, jobs, done, worker)
    else:
        _run_dask(tasks, kind, arg, done, worker)
    return [results[i] for i in range(len(tasks))]


def _run_pool(tasks: list[Task], jobs: int, done, worker) -> None:
    def finished(i: int, ok: bool, value) -> None:
        done(i, value if ok else failure_result(tasks[i], value))     # WorkerDied: after 3 deaths
    # SIGTERM reaches a busy worker as Interrupted: its task removes its temporary folder
    run_calls([(worker, t.args()) for t in tasks], jobs, max(1, cpus() // jobs), finished, retries=2)


def _run_dask(tasks: list[Task], kind: str, arg, done, worker) -> None:
    def finished(i, fut):
        try:
            done(i, fut.result())
        except Exception as exc:  # noqa: BLE001 - KilledWorker, task exception after retries
            done(i, failure_result(tasks[i], exc))
    dask_run(kind, arg, [(f"margin-plan-{t.name}", worker, t.args()) for t in tasks], finished)


def describe_executor(jobs: int, scheduler: str | None) -> str:
    kind, arg = parse_scheduler(scheduler)
    if kind == "pool":
        return "in process" if jobs <= 1 else f"process pool ({jobs} workers)"
    if kind == "local":
        return f"Dask LocalCluster ({arg} worker processes)"
    return f"Dask scheduler {arg}"
