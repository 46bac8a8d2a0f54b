"""A pool of spawned worker processes that one signal ends, workers included.

`margin plan --jobs N` (structures side by side) and `margin batch --jobs N` (cases side by
side) run their calls here. Each worker is a spawned process with a pipe of its own; the driver
sends a call only to an idle worker and reads results and progress ticks from the pipes, so no
queue feeder thread, lock or manager process exists that an interruption could leave blocked
(concurrent.futures' pool could hang in its shutdown after a worker was terminated).

On any exit of the driver - the calls done, an exception, Ctrl-C (SIGINT) or SIGTERM - every
worker is told to stop (SIGTERM: a worker inside a call raises `Interrupted` there, so the call
cleans up its temporary files, then exits), and the driver waits for it at most `GRACE_S`
before it kills it (SIGKILL). Workers start with SIGINT ignored (inherited from the driver while
it spawns them): Ctrl-C reaches the whole terminal group, and only the driver acts on it.

A worker that dies (killed, out of memory) is replaced; its call is given again up to
`retries` times, then reported as failed with `WorkerDied`.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable

from margins.core.exceptions import Interrupted

GRACE_S = 5.0           # how long a worker may take to clean up after SIGTERM before SIGKILL
POLL_S = 0.25

_in_task = False        # the worker is inside a call (SIGTERM then raises there)
_stop = False           # the worker got SIGTERM: it ends after the call it is in
_conn = None            # the worker's end of its pipe (progress ticks go through it)


class WorkerDied(RuntimeError):
    """A worker process ended without answering (killed, out of memory)."""


def send_tick(*args) -> None:
    """In a worker: one progress tick to the driver (`on_tick(*args)` there); nothing elsewhere."""
    if _conn is not None:
        _conn.send(("tick", None, args))


def send_stage(*args) -> None:
    """In a worker: one stage of a structure to the driver (`on_tick.stage(*args)` there, when the
    driver's display has that method); nothing elsewhere."""
    if _conn is not None:
        _conn.send(("tick", "stage", args))


class WorkerProgress:
    """The progress a worker gives `grow`: its ticks and stages go to the driver through the pipe."""

    def __call__(self, *args) -> None:
        send_tick(*args)

    def stage(self, *args) -> None:
        send_stage(*args)


def _on_term(signum, frame):
    global _stop
    _stop = True
    if _in_task:
        raise Interrupted(143)
    os._exit(143)


def _unraisable(args) -> None:
    """A worker's `sys.unraisablehook`: SIGTERM's Interrupted raised inside a finaliser (a
    `__del__`, llvmlite's among them while numba loads or compiles a kernel) cannot unwind the
    call - Python would print "Exception ignored ... Traceback" and carry on - so the worker ends
    at once, as the handler meant; anything else is printed as usual."""
    if isinstance(args.exc_value, Interrupted):
        os._exit(143)
    sys.__unraisablehook__(args)


def _serve(conn, threads: int | None) -> None:
    """A worker's life: calls from the pipe until told to stop (None) or the pipe closes."""
    global _in_task, _conn
    sys.unraisablehook = _unraisable
    if threads:
        os.environ.setdefault("NUMBA_NUM_THREADS", str(threads))     # before numba is first imported
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_term)
    _conn = conn
    while not _stop:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        if msg is None:
            break
        index, fn, args = msg
        _in_task = True
        try:
            if threads:
                import numba
                numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]
            reply = ("done", index, fn(*args))
        except Interrupted:
            os._exit(143)
        except Exception as exc:  # noqa: BLE001 - the driver decides what a failure means
            reply = ("error", index, exc)
        finally:
            _in_task = False
        if _stop:
            os._exit(143)
        try:
            conn.send(reply)
        except Exception as exc:  # noqa: BLE001 - an answer that does not pickle
            conn.send(("error", index, RuntimeError(f"{type(exc).__name__}: {exc}")))
    os._exit(0)


class _Worker:
    def __init__(self, ctx, threads):
        from multiprocessing import Pipe
        self.conn, child = Pipe(duplex=True)
        self.proc = ctx.Process(target=_serve, args=(child, threads), daemon=True)
        self.proc.start()
        child.close()
        self.call: int | None = None


def _start(ctx, threads) -> _Worker:
    import threading
    if threading.current_thread() is not threading.main_thread():    # signals are the main thread's
        return _Worker(ctx, threads)
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)     # inherited: Ctrl-C is the driver's
    try:
        return _Worker(ctx, threads)
    finally:
        signal.signal(signal.SIGINT, previous)


def _stop_all(workers: list[_Worker]) -> None:
    """Every worker ends: idle ones are told to, busy ones get SIGTERM; SIGKILL after GRACE_S.
    A second Ctrl-C or SIGTERM meanwhile is ignored: the first one is being acted on."""
    import threading
    import time
    main = threading.current_thread() is threading.main_thread()
    previous = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:
        for w in workers:
            if not w.proc.is_alive():
                continue
            if w.call is None:
                try:
                    w.conn.send(None)
                except OSError:
                    w.proc.terminate()
            else:
                w.proc.terminate()
        end = time.monotonic() + GRACE_S
        for w in workers:
            w.proc.join(max(0.0, end - time.monotonic()))
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join(1.0)
            w.conn.close()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_calls(calls: list[tuple[Callable, tuple]], workers: int, threads: int | None,
              on_done: Callable[[int, bool, object], None], on_tick: Callable | None = None,
              retries: int = 0) -> None:
    """`fn(*args)` for each (fn, args) of `calls`, given out in order to `workers` spawned
    processes with `threads` numba threads each. `on_done(i, ok, value)` as each ends: ok with
    its result, else with its exception (a `WorkerDied` once its worker died `retries` + 1
    times); `on_tick(*args)` for each `send_tick` of a worker. Any exception of the driver
    (on_done's, KeyboardInterrupt, Interrupted) ends every worker before it propagates."""
    import multiprocessing
    from multiprocessing.connection import wait
    ctx = multiprocessing.get_context("spawn")     # no fork of a process that may hold threads
    todo = list(range(len(calls)))[::-1]            # a stack: pop() gives the next in order
    attempts: dict[int, int] = {}
    pool: list[_Worker] = []
    left = len(calls)
    try:
        for _ in range(min(workers, len(calls))):
            pool.append(_start(ctx, threads))
        while left:
            for k, w in enumerate(pool):
                if w.call is None and todo:
                    if not w.proc.is_alive():                # died idle: a fresh one takes its place
                        w.conn.close()
                        pool[k] = w = _start(ctx, threads)
                    w.call = todo.pop()
                    fn, args = calls[w.call]
                    try:
                        w.conn.send((w.call, fn, args))
                    except OSError:                          # it died just now: counted below
                        w.proc.join(1.0)
            busy = [w for w in pool if w.call is not None]
            wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=POLL_S)
            for w in busy:
                while w.call is not None and w.conn.poll():
                    try:
                        kind, index, value = w.conn.recv()
                    except (EOFError, OSError):          # the worker is gone
                        break
                    if kind == "tick":
                        call = on_tick if index is None else getattr(on_tick, "stage", None)
                        if call is not None:
                            call(*value)
                        continue
                    w.call = None
                    left -= 1
                    on_done(index, kind == "done", value)
                if w.call is not None and not w.proc.is_alive():
                    i = w.call
                    attempts[i] = attempts.get(i, 0) + 1
                    pool.remove(w)
                    w.conn.close()
                    if attempts[i] <= retries:
                        todo.append(i)
                    else:
                        left -= 1
                        on_done(i, False, WorkerDied(f"a worker process died (exit {w.proc.exitcode}: killed or "
                                                     f"out of memory), {attempts[i]} time(s)"))
                    if todo and len(pool) < workers:
                        pool.append(_start(ctx, threads))
    finally:
        _stop_all(pool)
