"""Time left of a plan, for the progress display (minutes on fine CTs need an estimate per
structure and for the whole case), counting every stage a structure goes through.

A structure grows, is certified, is compared with uniform margins and is done; the engine says
which stage it is in and how many voxel-trial evaluations the stage takes (`Growth.stage`).

* **Growing.** The failure rate (1 - preservation on the stop stream) falls roughly geometrically
  with the iterations: from the last three iterations, the factor per iteration and the seconds
  per iteration give the iterations still needed to reach the wanted level.
* **Certifying, comparing.** A stage's seconds are its evaluations times a rate: the rate measured
  on an earlier round of the same stage in this plan (any structure), else the growth's seconds
  per evaluation times a prior measured on the sample (CERTIFY_PRIOR, COMPARE_PRIOR). Before a
  stage has begun its evaluations are unknown: it counts as STAGE_ITERATIONS iterations of growth
  (or as many as the same stage took, per iteration, for a structure already past it).
* **Writing.** The outputs after the last structure: WRITE_S_PER_STRUCTURE a structure until the
  case has been written once.

A rough figure, said as "about", refreshed at every tick and stage. The case: the structures still
going, plus each not yet started at the mean time of those finished (or, before any has finished,
of those going), shared among the workers growing them side by side.
"""

from __future__ import annotations

import math
import time

# Measured on the sample (sample_cases/temporal_bone, 2 vCPUs under load; the medians of its four
# structures, each stage timed by a progress object with a `stage` method): a certification
# round's seconds per evaluation over the growth's 0.42-1.31, the uniform comparison's 0.40-1.36;
# a certification took 4.9-7.0 iterations of growth, a comparison 1.1-1.9; writing the outputs
# 17.6 s for the four.
CERTIFY_PRIOR = 1.0
COMPARE_PRIOR = 0.7
STAGE_ITERATIONS = {"certifying": 5.0, "comparing": 1.5}   # a stage not yet begun, in iterations
WRITE_S_PER_STRUCTURE = 4.5
PRIORS = {"certifying": CERTIFY_PRIOR, "comparing": COMPARE_PRIOR}
STAGES = ("growing", "certifying", "comparing", "done")


class StructureEta:
    """Seconds left of one structure: its iterations' times and preservations and its stages.
    `rates` is shared by the structures of a case: what each stage took per evaluation and per
    iteration of growth, once one structure has been through it."""

    def __init__(self, clock=time.monotonic, rates: dict | None = None, compare: bool = True):
        self.clock = clock
        self.start = clock()
        self.rates = {} if rates is None else rates
        self.compare = compare
        self.points: list[tuple[float, float]] = []       # (time, failure rate) of each iteration
        self.steps: list[tuple[float, float]] = []        # (seconds, evaluations) of each step of growth
        self.step_work = 0.0                               # the evaluations of the iteration just ticked
        self.stage = "growing"
        self.stage_start = self.start
        self.stage_work = 0.0
        self.level = 1.0

    # -- what the engine says ------------------------------------------------------------------
    def update(self, preservation: float, level: float) -> float | None:
        """An iteration of growth (after a certification round that did not certify, growth goes
        on); the seconds left, or None while there is too little to go on."""
        now = self.clock()
        if self.stage == "growing" and self.points:         # the step since the last tick
            self.steps.append((now - self.stage_start, self.step_work))
        self._leave(now)
        self.stage, self.stage_start, self.level, self.step_work = "growing", now, level, 0.0
        self.points.append((now, max(1.0 - preservation, 0.0)))
        return self.left()

    def staged(self, what: str, work: float) -> float | None:
        """The engine's stage: 'growing' (the evaluations of the iteration just ticked),
        'certifying', 'comparing' (the evaluations the stage takes) or 'done'."""
        now = self.clock()
        if what == "growing":
            self.step_work = float(work)
            return self.left()
        self._leave(now)
        self.stage, self.stage_start, self.stage_work = what, now, float(work)
        return self.left()

    def _leave(self, now: float) -> None:
        """The stage in progress ends now: what it took is the case's measured rate for it."""
        if self.stage in PRIORS and self.stage_work > 0:
            took = now - self.stage_start
            self.rates[self.stage] = took / self.stage_work
            per = self.per_iteration()
            if per:
                self.rates[self.stage + "_iterations"] = took / per

    # -- figures -------------------------------------------------------------------------------
    def per_iteration(self) -> float | None:
        """Seconds per step of growth over the last three, None before one ended."""
        recent = [t for t, _ in self.steps[-3:]]
        mean = sum(recent) / len(recent) if recent else 0.0
        return mean if mean > 0 else None                   # ticks that arrived together: no rate

    def per_evaluation(self) -> float | None:
        """Growth's seconds per evaluation over the last three steps (None until known)."""
        recent = self.steps[-3:]
        seconds, work = sum(t for t, _ in recent), sum(w for _, w in recent)
        return seconds / work if seconds > 0 and work > 0 else None

    def stage_seconds(self, what: str, work: float | None) -> float | None:
        """Seconds a stage takes: its evaluations at the measured or prior rate; a stage not yet
        begun (work None) in iterations of growth."""
        if work is not None and work > 0:
            rate = self.rates.get(what)
            if rate is None:
                per_eval = self.per_evaluation()
                rate = None if per_eval is None else per_eval * PRIORS[what]
            return None if rate is None else work * rate
        per = self.per_iteration()
        if per is None:
            return None
        return per * self.rates.get(what + "_iterations", STAGE_ITERATIONS[what])

    def growth_left(self) -> float | None:
        """Seconds of growth left (0 once the stop stream reached the level)."""
        recent = self.points[-3:]
        per = self.per_iteration()
        if per is None or len(recent) < 2:
            return None
        (_, f0), (_, f1) = recent[0], recent[-1]
        target = 1.0 - self.level
        if f1 <= target:
            return 0.0
        if f0 <= 0 or f1 <= 0 or f1 >= f0:                  # not falling: no trend to extrapolate
            return None
        factor = (f1 / f0) ** (1.0 / (len(recent) - 1))
        return math.ceil(math.log(target / f1) / math.log(factor)) * per

    def left(self) -> float | None:
        """Seconds left of the structure, every stage counted; None when unknown."""
        if self.stage == "done":
            return 0.0
        now = self.clock()
        compare = self.stage_seconds("comparing", None) if self.compare else 0.0
        if self.stage == "comparing":
            took = self.stage_seconds("comparing", self.stage_work)
            return None if took is None else max(0.0, took - (now - self.stage_start))
        if self.stage == "certifying":
            took = self.stage_seconds("certifying", self.stage_work)
            if took is None or compare is None:
                return None
            return max(0.0, took - (now - self.stage_start)) + compare
        grow = self.growth_left()
        cert = self.stage_seconds("certifying", None)
        if grow is None or cert is None or compare is None:
            return None
        return grow + cert + compare

    def elapsed(self) -> float:
        return self.clock() - self.start


class CaseEta:
    """Seconds left of the whole case: its structures' estimates, their number and the writing."""

    def __init__(self, n_structures: int, sequential: bool = True, clock=time.monotonic, workers: int = 1,
                 compare: bool = True):
        self.n, self.sequential, self.clock, self.compare = n_structures, sequential, clock, compare
        self.workers = 1 if sequential else max(1, min(int(workers), n_structures))
        self.rates: dict[str, float] = {}
        self.running: dict[str, StructureEta] = {}
        self.left: dict[str, float | None] = {}
        self.finished: dict[str, float] = {}
        self.writing: float | None = None                   # when the outputs began to be written

    def _eta(self, name: str) -> StructureEta:
        if self.sequential and name not in self.running:
            for other in self.running:                       # one after another: a new one means
                self.done(other)                             # the earlier ones are done
        if name not in self.running:
            self.running[name] = StructureEta(self.clock, self.rates, self.compare)
        return self.running[name]

    def update(self, name: str, preservation: float, level: float) -> tuple[float | None, float | None]:
        """An iteration of `name`: (its seconds left, the case's), each None when unknown."""
        self.left[name] = self._eta(name).update(preservation, level)
        return self.left[name], self.case_left()

    def staged(self, name: str | None, what: str, work: float = 0.0) -> tuple[float | None, float | None]:
        """A stage of `name` (Growth.stage), or of the case (name None, 'writing')."""
        if name is None:
            for other in list(self.running):
                self.done(other)
            self.writing = self.clock()
            return 0.0, self.case_left()
        eta = self._eta(name)
        self.left[name] = eta.staged(what, work)
        if what == "done":
            self.done(name)
        return self.left[name], self.case_left()

    def done(self, name: str) -> None:
        if name in self.running and name not in self.finished:
            self.running[name].stage = "done"
            self.finished[name] = self.running[name].elapsed()
            self.left[name] = 0.0

    def refresh(self) -> None:
        """Re-estimate every structure still going (time passes between ticks)."""
        for name, eta in self.running.items():
            if name not in self.finished:
                self.left[name] = eta.left()

    def case_left(self) -> float | None:
        write = WRITE_S_PER_STRUCTURE * self.n
        if self.writing is not None:
            return max(0.0, write - (self.clock() - self.writing))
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
        return (sum(left) + waiting * mean) / self.workers + write   # side by side: shared


def say(seconds: float | None) -> str:
    """'about 40 s left', 'about 3 min left', or '' when unknown."""
    if seconds is None:
        return ""
    if seconds < 90:
        return f"about {max(1, round(seconds))} s left"
    return f"about {round(seconds / 60)} min left"
