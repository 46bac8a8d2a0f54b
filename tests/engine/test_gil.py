"""The engine's numba kernels release the GIL while they run, so the progress display's refresh
thread (rich's Live, a Python thread) keeps its clocks moving during a long kernel call (issue 27,
item 4: a structure's elapsed time froze while numba held the GIL)."""

import importlib
import pkgutil
import threading
import time

import numpy as np
import pytest

import margins.engine
from margins.engine import kernel as K
from margins.engine import streams

numba = pytest.importorskip("numba")
from numba.core.registry import CPUDispatcher  # noqa: E402


def _dispatchers():
    for info in pkgutil.iter_modules(margins.engine.__path__):
        module = importlib.import_module(f"margins.engine.{info.name}")
        for name, value in vars(module).items():
            if isinstance(value, CPUDispatcher) and value.__module__ == module.__name__:
                yield f"{module.__name__}.{name}", value


def test_every_kernel_called_from_python_releases_the_gil():
    """Every compiled entry point has nogil; the helpers numba inlines into them need not."""
    entry = {n: d for n, d in _dispatchers() if d.targetoptions.get("inline", "never") != "always"}
    assert len(entry) >= 15                       # the damage kernel, culling, draws, cells, analytic, whitened
    assert "margins.engine.kernel._damage_numba" in entry
    assert sorted(n for n, d in entry.items() if not d.targetoptions.get("nogil")) == []


def test_a_python_thread_runs_while_a_kernel_computes():
    """A ticking thread keeps ticking through one long kernel call (with the GIL held it would
    tick at most once or twice: at the call's start and end)."""
    vids = np.arange(50, dtype=np.uint64) * np.uint64(977)
    fam = np.array([K.NORMAL, K.UNIFORM, K.SIGN, K.NORMAL, K.NORMAL])
    keys = np.array([streams.column_key(0, 0, c) for c in range(len(fam))], dtype=np.uint64)
    K.point_draws(vids[:2], np.arange(2), fam, keys, 99, kernel="numba")      # compiled before timing
    ticks: list[float] = []
    stop = threading.Event()

    def tick():
        while not stop.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.005)

    n = 4000
    while True:
        thread = threading.Thread(target=tick)
        thread.start()
        time.sleep(0.02)
        t0 = time.perf_counter()
        K.point_draws(vids, np.arange(n), fam, keys, 99, kernel="numba")
        t1 = time.perf_counter()
        stop.set()
        thread.join()
        if t1 - t0 >= 0.4 or n >= 256_000:      # (n, 50, 5) float64: at most 512 MB
            break
        n *= 4
        ticks.clear()
        stop.clear()
    during = [t for t in ticks if t0 < t < t1]
    assert t1 - t0 >= 0.4
    assert len(during) >= 0.25 * (t1 - t0) / 0.005, (len(during), t1 - t0)
