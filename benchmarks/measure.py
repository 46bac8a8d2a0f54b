"""Machine facts, peak memory, and the attribution of a plan's wall time to its phases."""

from __future__ import annotations

import functools
import os
import platform
import resource
import sys
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

PHASES = ("load", "sdf", "sampling", "culling", "hits", "fail_sets", "growth", "certification", "maps",
          "writing")


# --- machine -------------------------------------------------------------------------------------
def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    mem_gb = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_gb = round(int(line.split()[1]) / 2 ** 20, 1)
    except OSError:
        pass
    import numba
    import numpy

    from margins.engine import kernel
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    return {"nproc": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "cpu": cpu, "memory_gb": mem_gb, "python": platform.python_version(),
            "numpy": numpy.__version__, "numba": numba.__version__,
            "numba_threads": numba.get_num_threads(), "kernel": kernel.backend(),
            "load_average": load, "platform": platform.platform()}


def rss_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 2 ** 20 if sys.platform == "darwin" else r / 1024


# --- phase attribution ---------------------------------------------------------------------------
class Phases:
    """Exclusive wall time per phase: wrapped functions push their phase, the innermost one counts."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self.stack: list[str] = []
        self.t = time.perf_counter()
        self.evaluations = 0
        self.kernel_calls = 0
        self._undo: list[tuple] = []

    def _switch(self):
        now = time.perf_counter()
        if self.stack:
            self.seconds[self.stack[-1]] += now - self.t
        self.t = now

    @contextmanager
    def phase(self, name: str):
        self._switch()
        self.stack.append(name)
        try:
            yield
        finally:
            self._switch()
            self.stack.pop()

    def _wrap(self, name, fn, count=False):
        @functools.wraps(fn)
        def timed(*args, **kwargs):
            if count:
                cands = kwargs["cands"] if "cands" in kwargs else args[14]
                self.evaluations += int(cands.pairs)
                self.kernel_calls += 1
            with self.phase(name):
                return fn(*args, **kwargs)
        return timed

    def patch(self, owner, attr: str, name: str, count=False, classmethod_=False):
        if not hasattr(owner, attr):
            return                       # the pipeline changed: that time stays with the caller
        original = owner.__dict__[attr] if isinstance(owner, type) else getattr(owner, attr)
        if classmethod_:
            new = classmethod(self._wrap(name, original.__func__))
        else:
            new = self._wrap(name, original, count)
        setattr(owner, attr, new)
        self._undo.append((owner, attr, original))

    def install(self):
        from margins.engine import cells, culling, errormodel, growth, montecarlo, plan, preservation, region, trial
        self.patch(region, "make_crop", "sdf")
        self.patch(cells, "signed_distance", "sdf")
        self.patch(region, "structure_reach", "sdf")
        self.patch(errormodel.ErrorModel, "reach_mm", "sdf")
        self.patch(errormodel.ErrorModel, "stream", "sampling")
        self.patch(errormodel.ErrorModel, "linear_form", "sampling")
        self.patch(errormodel, "point_draws", "sampling")
        self.patch(culling, "candidates", "culling")
        self.patch(culling, "_levels", "culling")          # each voxel's exceedance level (VoxelTerms)
        self.patch(trial, "damage_kernel", "hits", count=True)
        self.patch(culling.Candidates, "failing", "fail_sets")
        self.patch(preservation.FailStore, "add", "fail_sets")
        self.patch(preservation.FailStore, "drop", "fail_sets")
        self.patch(montecarlo, "certify", "certification")
        self.patch(growth, "grow", "growth")     # looked up by distribute.grow_all at each call
        self.patch(plan, "run_plan", "maps")

    def uninstall(self):
        for owner, attr, original in reversed(self._undo):
            setattr(owner, attr, original)
        self._undo.clear()
