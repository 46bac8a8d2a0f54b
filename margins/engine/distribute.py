"""Where a case's structures grow: in this process, in a pool of spawned processes, or on Dask.

Structures are planned independently (own crop, own streams), so one case's structures can grow
side by side: `margin plan --jobs N` (a local pool) or `--scheduler ADDRESS|local:N` (Dask). The
answer does not depend on where a structure grew: every random number is keyed by seed, stream,
source, voxel and trial, and the kernel's result by pair, not by thread (tests/test_distribute.py
compares the outputs bit for bit). A pool worker gets `cpus / workers` numba threads.

Progress: pool workers send their growth ticks through a queue; on Dask a structure's progress
shows when it is done. A worker's exception ends the plan (unlike a batch, where one case never
stops the others). Also the shared mechanics of `margins.studies.executors`.
"""

from __future__ import annotations

import os
from typing import Callable

from margins.core.exceptions import InputError, Interrupted

_threads: int | None = None             # numba threads per worker process (set by init_worker)
_in_task = False                        # a pool worker is inside a task (SIGTERM then cleans up)
_ticks = None                           # the pool worker's progress queue (set by init_worker)


def cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def init_worker(threads: int | None, ticks=None) -> None:
    """Process-pool initializer: numba threads per worker. Ctrl-C is the driver's business (it
    terminates the workers); SIGTERM inside a task raises, so the task can clean up."""
    import signal
    global _threads, _ticks
    _threads, _ticks = threads, ticks
    if threads:
        os.environ.setdefault("NUMBA_NUM_THREADS", str(threads))

    def on_term(signum, frame):
        if _in_task:
            raise Interrupted(143)
        os._exit(143)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, on_term)


def pool_task(worker, *args):
    """`worker(*args)` in a pool worker with its share of numba threads: an interrupted task
    cleans up and ends the process quietly."""
    global _in_task
    _in_task = True
    try:
        if _threads:
            import numba
            numba.set_num_threads(max(1, min(_threads, numba.config.NUMBA_NUM_THREADS)))
        return worker(*args)
    except Interrupted:
        os._exit(143)
    finally:
        _in_task = False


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


def dask_client(kind: str, arg):
    """(client, cluster or None) for 'local' (a LocalCluster of `arg` single-threaded worker
    processes, each with cpus / arg numba threads) or 'address'; InputError when unreachable."""
    try:
        import distributed
    except ImportError:
        raise InputError("--scheduler", "a Dask scheduler needs dask.distributed: "
                                        "pip install 'margin[cluster]'") from None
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
        raise InputError("--scheduler", f"cannot connect to the Dask scheduler at {arg}: "
                                        f"{' '.join(str(exc).split())}") from None


def _grow_in_worker(index: int, args: tuple):
    from .growth import grow
    ticks = _ticks

    def tick(*a):
        if ticks is not None:
            ticks.put(a)
    return index, grow(*args, progress=tick)


def grow_all(jobs: list[tuple], workers: int = 1, scheduler: str | None = None,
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
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool
    from queue import Empty
    ctx = multiprocessing.get_context("spawn")     # no fork of a process that may hold threads
    manager = ctx.Manager()
    ticks = manager.Queue()
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=init_worker,
                               initargs=(max(1, cpus() // workers), ticks))
    results = [None] * len(jobs)

    def drain():
        while True:
            try:
                a = ticks.get_nowait()
            except Empty:
                return
            if progress:
                progress(*a)
    try:
        pending = {pool.submit(pool_task, _grow_in_worker, i, jobs[i]) for i in order}
        while pending:
            done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
            drain()
            for fut in done:
                try:
                    i, res = fut.result()
                except BrokenProcessPool as exc:
                    raise RuntimeError(f"a worker process died (killed or out of memory): {exc}") from None
                results[i] = res
        drain()
    except BaseException:
        for p in list(getattr(pool, "_processes", {}).values()):
            p.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        manager.shutdown()
        raise
    pool.shutdown(wait=True)
    manager.shutdown()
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
    dask_run(kind, arg, [(f"margin-grow-{jobs[i][0]}", grow, jobs[i]) for i in order], done)
    return results
