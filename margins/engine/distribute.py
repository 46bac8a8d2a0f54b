"""Where a case's structures grow: in this process, in a pool of spawned processes, or on Dask.

Structures are planned independently (own crop, own streams), so one case's structures can grow
side by side: `margin plan --jobs N` (a local pool) or `--scheduler ADDRESS|local:N` (Dask). The
answer does not depend on where a structure grew: every random number is keyed by seed, stream,
source, voxel and trial, and the kernel's result by pair, not by thread (tests/engine/test_distribute.py
compares the outputs bit for bit). A pool worker gets `cpus / workers` numba threads.

Progress: pool workers send their growth ticks through their pipes (margins.engine.pool, where
one signal also ends every worker); on Dask a structure's progress shows when it is done. A
worker's exception ends the plan (unlike a batch, where one case never stops the others). Also
the Dask mechanics of `margins.studies.executors`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TYPE_CHECKING

from margins.core.exceptions import InputError

if TYPE_CHECKING:
    from .growth import GrowJob


def cpus() -> int:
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
            raise InputError("", f"'{scheduler}': local:N needs a positive number of workers", param="scheduler")
        return "local", int(n)
    return "address", s


def dask_client(kind: str, arg):
    """(client, cluster or None) for 'local' (a LocalCluster of `arg` single-threaded worker
    processes, each with cpus / arg numba threads) or 'address'; InputError when unreachable."""
    try:
        import distributed
    except ImportError:
        raise InputError("", "a Dask scheduler needs dask.distributed: pip install 'margin[cluster]'",
                         param="scheduler") from None
    if kind == "local":
        import signal
        # The workers inherit an ignored SIGINT: Ctrl-C is the driver's, which closes the cluster.
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            cluster = distributed.LocalCluster(n_workers=arg, threads_per_worker=1, processes=True,
                                               dashboard_address=":0",
                                               env={"NUMBA_NUM_THREADS": str(max(1, cpus() // arg))})
        finally:
            signal.signal(signal.SIGINT, previous)
        return distributed.Client(cluster), cluster
    try:
        return distributed.Client(arg, timeout="20s"), None
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError("", f"cannot connect to the Dask scheduler at {arg}: {' '.join(str(exc).split())}",
                         param="scheduler") from None


def _grow_in_worker(index: int, args: GrowJob):
    from .growth import grow
    from .pool import WorkerProgress
    return index, grow(*args, progress=WorkerProgress())


def grow_all(jobs: list[GrowJob], workers: int = 1, scheduler: str | None = None,
             progress: Callable | None = None, work: list[float] | None = None) -> list:
    """`growth.grow(*job)` for every job, in job order. workers 1 without a scheduler: in this
    process. `work` (one figure per job) orders the submissions, largest first, so the longest
    structure starts at once."""
    from .growth import grow
    kind, arg = parse_scheduler(scheduler)
    if kind == "pool" and (workers <= 1 or len(jobs) <= 1):
        return [grow(*job, progress=progress) for job in jobs]
    order = sorted(range(len(jobs)), key=lambda i: -(work[i] if work else 0.0))
    if kind == "pool":
        return _pool(jobs, order, min(workers, len(jobs)), progress)
    return _dask(jobs, order, kind, arg, progress)


def _pool(jobs, order, workers, progress) -> list:
    from .pool import WorkerDied, run_calls
    results = [None] * len(jobs)

    def done(k, ok, value):
        if isinstance(value, WorkerDied):
            raise RuntimeError(str(value)) from None
        if not ok:
            raise value                        # a worker's exception ends the plan
        i, res = value
        results[i] = res
    run_calls([(_grow_in_worker, (i, jobs[i])) for i in order], workers, max(1, cpus() // workers), done,
              on_tick=progress)
    return results


def dask_run(kind: str, arg, calls: list[tuple], on_done: Callable) -> None:
    """Submit `calls` [(name, function, args)] to Dask (`kind`, `arg` as parse_scheduler gives);
    `on_done(i, future)` as each completes; any exception cancels the rest."""
    import distributed
    client, cluster = dask_client(kind, arg)
    try:
        with client:
            token = os.urandom(4).hex()
            futures = {client.submit(fn, *args, key=f"{name}-{token}", pure=False, retries=2): i
                       for i, (name, fn, args) in enumerate(calls)}
            try:
                for fut in distributed.as_completed(list(futures)):
                    on_done(futures[fut], fut)
            except BaseException:
                client.cancel(list(futures))
                raise
    finally:
        if cluster is not None:
            cluster.close()


def _dask(jobs, order, kind, arg, progress) -> list:
    from .growth import grow
    results = [None] * len(jobs)

    def done(k, fut):
        res = results[order[k]] = fut.result()
        if progress and res.history:
            h = res.history[-1]
            progress(res.name, h["iteration"], h["preservation_stop"], res.levels[-1])
            stage = getattr(progress, "stage", None)
            if stage is not None:
                stage(res.name, "done", 0.0)
    dask_run(kind, arg, [(f"margin-grow-{jobs[i][0]}", grow, jobs[i]) for i in order], done)
    return results
