"""Where tasks run: in this process, in a pool of spawned processes, or on a Dask cluster.

One failing task never stops the others. A pool worker gets `cpus / jobs` numba threads; a dead
worker process is replaced and its tasks run again (at most three times); on Dask, tasks are
submitted with `retries=2` and a lost worker's tasks are rescheduled by the scheduler.
"""

from __future__ import annotations

import os
from collections import Counter
from typing import Callable

from margins.core.exceptions import InputError, Interrupted

from .tasks import Task, failure_result, one_line, run_task

_threads: int | None = None             # numba threads per worker process (set by _init_worker)
_in_task = False                        # a pool worker is inside a task (SIGTERM then cleans up)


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
            raise Interrupted(143)
        os._exit(143)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, on_term)


def _pool_task(worker, *args) -> dict:
    """`worker(*args)` in a pool worker with its share of numba threads: an interrupted task
    cleans up and ends the process quietly."""
    global _in_task
    _in_task = True
    try:
        _apply_threads()
        return worker(*args)
    except Interrupted:
        os._exit(143)
    finally:
        _in_task = False


def _apply_threads() -> None:
    if _threads:
        import numba
        numba.set_num_threads(max(1, min(_threads, numba.config.NUMBA_NUM_THREADS)))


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
            futures = {pool.submit(_pool_task, worker, *tasks[i].args()): i for i in pending}
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    done(i, fut.result())
                except BrokenProcessPool as exc:   # a worker process died (killed, out of memory)
                    attempts[i] += 1
                    if attempts[i] >= 3:
                        done(i, failure_result(tasks[i], exc, "worker process died 3 times: "))
                    else:
                        broken.append(i)
                except Exception as exc:  # noqa: BLE001
                    done(i, failure_result(tasks[i], exc))
        except BaseException:
            for p in list(getattr(pool, "_processes", {}).values()):
                p.terminate()   # SIGTERM: the worker removes its temporary folder
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        pending = broken


def _run_dask(tasks: list[Task], kind: str, arg, done, worker) -> None:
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
                f = client.submit(worker, *t.args(), key=f"margin-plan-{t.name}-{token}",
                                  pure=False, retries=2)
                futures[f] = i
            try:
                for fut in distributed.as_completed(list(futures)):
                    i = futures[fut]
                    try:
                        done(i, fut.result())
                    except Exception as exc:  # noqa: BLE001 - KilledWorker, task exception after retries
                        done(i, failure_result(tasks[i], exc))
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
