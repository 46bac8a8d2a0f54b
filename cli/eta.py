"""Time left of a plan, for the progress display (minutes on fine CTs need an estimate per
structure and for the whole case).

A structure's failure rate (1 - preservation on the stop stream) falls roughly geometrically with
the iterations of its growth: from its last three iterations, the factor per iteration and the
seconds per iteration give the iterations still needed to reach the wanted level, plus one more
for the certification. A rough figure, said as "about": it is refreshed every iteration. The case:
the structures still growing, plus each not yet started at the mean time of those finished (or,
before any has finished, of those growing), shared among the workers growing them side by side.
"""

from __future__ import annotations

import math
import time


class StructureEta:
    """Seconds left of one structure's growth, from its iterations' times and preservations."""

    def __init__(self, clock=time.monotonic):
        self.clock = clock
        self.start = clock()
        self.points: list[tuple[float, float]] = []       # (time, failure rate)

    def update(self, preservation: float, level: float) -> float | None:
        """Record an iteration; the seconds left, or None while there is too little to go on."""
        now = self.clock()
        self.points.append((now, max(1.0 - preservation, 0.0)))
        target = 1.0 - level
        recent = self.points[-3:]
        if len(recent) < 2:
            return None
        (t0, f0), (t1, f1) = recent[0], recent[-1]
        k = len(recent) - 1
        per_iteration = (t1 - t0) / k
        if per_iteration <= 0:                             # ticks that arrived together (from workers)
            return None
        if f1 <= target:                                   # reached: the certification is left
            return per_iteration
        if f0 <= 0 or f1 <= 0 or f1 >= f0:                 # not falling: no trend to extrapolate
            return None
        factor = (f1 / f0) ** (1.0 / k)
        iterations = math.ceil(math.log(target / f1) / math.log(factor))
        return (iterations + 1) * per_iteration

    def elapsed(self) -> float:
        return self.clock() - self.start


class CaseEta:
    """Seconds left of the whole case: its structures' estimates and their number."""

    def __init__(self, n_structures: int, sequential: bool = True, clock=time.monotonic, workers: int = 1):
        self.n, self.sequential, self.clock = n_structures, sequential, clock
        self.workers = 1 if sequential else max(1, min(int(workers), n_structures))
        self.running: dict[str, StructureEta] = {}
        self.left: dict[str, float | None] = {}
        self.finished: dict[str, float] = {}

    def update(self, name: str, preservation: float, level: float) -> tuple[float | None, float | None]:
        """(this structure's seconds left, the case's), each None when unknown. Structures grown
        one after another (`sequential`): a new one means the earlier ones are done."""
        if self.sequential and name not in self.running:
            for other in self.running:
                self.done(other)
        eta = self.running.setdefault(name, StructureEta(self.clock))
        self.left[name] = eta.update(preservation, level)
        return self.left[name], self.case_left()

    def done(self, name: str) -> None:
        if name in self.running and name not in self.finished:
            self.finished[name] = self.running[name].elapsed()
            self.left[name] = 0.0

    def case_left(self) -> float | None:
        growing = [n for n in self.running if n not in self.finished]
        left = [v for v in (self.left.get(n) for n in growing) if v is not None]
        if len(left) < len(growing):
            return None
        waiting = self.n - len(self.running)
        if self.finished:
            mean = sum(self.finished.values()) / len(self.finished)
        elif growing:
            mean = sum(self.running[n].elapsed() + v for n, v in zip(growing, left, strict=True)) / len(growing)
        else:
            return None
        return (sum(left) + waiting * mean) / self.workers   # side by side: shared


def say(seconds: float | None) -> str:
    """'about 40 s left', 'about 3 min left', or '' when unknown."""
    if seconds is None:
        return ""
    if seconds < 90:
        return f"about {max(1, round(seconds))} s left"
    return f"about {round(seconds / 60)} min left"
