"""What the commands print: rich tables and the progress display."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from . import tables

if TYPE_CHECKING:
    from margins.outputs.schema import PlanReport, TrajectoryReport, VerifyReport


class _Ticks:
    """What `progress` yields: called every iteration, `stage(...)` at every stage (the engine's
    Growth.stage; name None: the case is writing its outputs)."""

    def __init__(self, prog, eta, n_structures: int, compiling: bool):
        from .eta import say
        self.prog, self.eta, self.n, self.say = prog, eta, n_structures, say
        self.tasks: dict[str, object] = {}
        waiting = ("compiling the engine's kernels (numba, first run only: minutes)" if compiling else
                   "preparing the first structure")
        self.case = prog.add_task("case", total=n_structures, status=waiting, left="")

    def _task(self, name: str):
        if name not in self.tasks:
            self.tasks[name] = self.prog.add_task(name, total=1.0, status="", left="")
        return self.tasks[name]

    def _show_case(self, case_left, status: str | None = None) -> None:
        for other, t in self.tasks.items():
            if other in self.eta.finished:
                self.prog.update(t, completed=1.0, left="done", status="done")
        done = len(self.eta.finished)
        self.prog.update(self.case, completed=done, left=self.say(case_left),
                         status=status or f"{done} of {self.n} structures done")

    def __call__(self, name, iteration, preservation, level):
        task = self._task(name)
        left, case_left = self.eta.update(name, preservation, level)
        self.prog.update(task, completed=min(1.0, max(0.0, preservation / level)), left=self.say(left),
                         status=f"iteration {iteration}: {preservation:.5f} of {level}")
        self._show_case(case_left)

    def stage(self, name, what, work=0.0):
        left, case_left = self.eta.staged(name, what, work)
        if name is None:                                    # the case: its outputs
            self._show_case(case_left, "writing the outputs")
            return
        task = self._task(name)
        if what == "certifying":
            self.prog.update(task, left=self.say(left), status="certifying on fresh trials")
        elif what == "comparing":
            self.prog.update(task, left=self.say(left), status="comparing with uniform margins")
        elif what == "done":
            self.prog.update(task, completed=1.0, left="done", status="done")
        self._show_case(case_left)


@contextmanager
def progress(console: Console, quiet: bool, n_structures: int = 1, sequential: bool = True, workers: int = 1,
             compare: bool = True, compiling: bool = False):
    """Yield the ticks (`_Ticks`): one line per structure with its stage, the time it has taken
    and about how long it has left (every stage counted: cli.eta), and a line for the whole case;
    `compiling`: say that the first run compiles the kernels until the first tick. Figures are
    never cut: the status column wraps."""
    if quiet:
        yield None
        return
    from rich.table import Column

    from .eta import CaseEta
    eta = CaseEta(n_structures, sequential, workers=workers, compare=compare)
    with Progress(TextColumn("{task.description}", table_column=Column(no_wrap=True)), BarColumn(bar_width=12),
                  TimeElapsedColumn(table_column=Column(no_wrap=True)),
                  TextColumn("{task.fields[left]}", table_column=Column(no_wrap=True)),
                  TextColumn("{task.fields[status]}", table_column=Column(overflow="fold")),
                  console=console, transient=False) as prog:
        ticks = _Ticks(prog, eta, n_structures, compiling)
        yield ticks
        for name, task in ticks.tasks.items():
            eta.done(name)
            prog.update(task, completed=1.0, left="done", status="done")
        prog.update(ticks.case, completed=n_structures, left="done", status=f"{n_structures} of {n_structures} "
                    "structures done")


# The plan summary's headings in the terminal, shorter than report.md's and report.html's
# (margins.outputs.tables) so that a real case's summary fits 120 columns; the stacked layout,
# a line per figure, keeps theirs.
TERMINAL_HEADS = {"in-sample": "in sample", "certified": "ok", "iterations": "iter."}


def figure_table(console: Console, title: str, heads: list[str], rows: list[list[str]]) -> None:
    """A table of margins.outputs.tables (its first column the structure's name, the rest figures)
    in the terminal's shorter headings; its `NO` in bold red."""
    cols = [tables.name(heads[0])] + [tables.figure(TERMINAL_HEADS.get(h, h), h) for h in heads[1:]]
    tables.show(console, title, cols, [[tables.marked(c) for c in r] for r in rows])


def summary(console: Console, report: PlanReport, out: Path) -> None:
    from margins.outputs import tables as lib
    figure_table(console, f"margin plan: {report.case}", lib.SUMMARY, lib.summary_rows(report))
    console.print(escape(lib.thickness_note(report)))
    target = lib.target_line(report)
    if target:
        console.print(escape(target))
    if lib.level_rows(report):
        figure_table(console, "nested levels", lib.LEVELS, lib.level_rows(report))
        for line in lib.penalty_lines(report):
            console.print(escape(line))
    for s in report.structures:
        u = s.uniform_margin
        if u and not u.same_preservation:
            console.print(f"{escape(s.name)}: no uniform margin within the error reach certifies {u.level}")
        if u and u.same_preservation:
            same, eq = u.same_preservation, u.equal_volume
            console.print(f"{escape(s.name)}: a uniform margin needs {same.thickness_mm:.2f} mm "
                          f"({same.volume_mm3:.1f} mm³, {same.target_removed_beyond_ours_mm3:.1f} mm³ more of the "
                          f"target left undrilled); one of this margin's volume ({eq.thickness_mm:.2f} mm) gives "
                          f"{eq.estimate:.5f}")
    if not report.all_reached:
        console.print("[bold red]at least one structure did NOT reach its preservation (exit 3)[/]")
    elif report.nothing_to_drill:
        console.print("[bold red]nothing is left to drill: the structures and margins cover the whole target "
                      "(exit 3)[/]")
    else:
        console.print("[green]every structure reached its preservation[/]")
    console.print(f"outputs: {escape(str(out))}  ({report.runtime_s:.1f} s)", soft_wrap=True)
    image = report.inputs.get("image")
    ct = image.path if image else "ct"
    series = Path(ct).is_dir()           # a DICOM series: the viewers take one of its files
    if series:
        import SimpleITK as sitk
        ct = next(iter(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(ct)), ct)
    console.print(escape(f"open: itksnap -g {ct} -s {out / 'margins.nii.gz'} -l {out / 'margins.itksnap.txt'}"),
                  soft_wrap=True)
    console.print(escape(f"  or: Slicer --python-code \"slicer.util.loadVolume(r'{ct}'); "
                         f"slicer.util.loadSegmentation(r'{out / 'plan.seg.nrrd'}')\""), soft_wrap=True)
    derived = out / "ct_dicom"                # margin plan --dicom-seg: the CT as a derived series
    if series or derived.is_dir():
        seg = f" and {out / 'margins.seg.dcm'}" if (out / "margins.seg.dcm").exists() else ""
        console.print(escape(f"  or: 3D Slicer reads a DICOM series best through its DICOM module: import "
                             f"{derived if not series else image.path if image else ct}{seg} there"), soft_wrap=True)


def check_summary(console: Console, case, work: dict, mem: dict, place: dict | None) -> None:
    g = case.grid
    console.print(f"[bold]case[/] {case.name} ({case.path})")
    console.print(f"[bold]CT grid[/] {g.describe()}")
    for n in case.notes:
        console.print(f"note: {escape(n)}", soft_wrap=True)
    tables.show(console, "structures", [tables.name("structure"), "label", "voxels", "mm³", "preservation",
                                        "first shell voxels", "validation trials"],
                [[s.name, str(s.label), str(s.voxels), f"{s.voxels * g.voxel_volume_mm3:.2f}", str(s.strictest),
                  str(work[s.name]["first_shell_voxels"]), str(work[s.name]["validation_trials"])]
                 for s in case.structures])
    if case.target is not None:
        console.print(f"[bold]target[/] {int(case.target.sum())} voxels "
                      f"({case.target.sum() * g.voxel_volume_mm3:.2f} mm³)")
    tables.show(console, f"error budget ({case.budget.source_file})",
                [tables.name("source"), tables.name("type"), tables.name("coupling"), tables.prose("detail")],
                [[row["name"], row["type"], row["coupling"], row["detail"]] for row in case.budget.describe()])
    if place is not None:
        c = ", ".join(f"{v:.2f}" for v in place["centroid_mm"])
        console.print(f"[bold]placement[/] {place['fiducials']} fiducials ({place['source']}), centroid {c} mm"
                      + (f", FLE {place['fle_rms_mm']:.3f} mm RMS" if place["fle_rms_mm"] is not None else ""))
        if place["robot_base"] is not None:
            rb = place["robot_base"]
            axes = "; ".join(f"{n} [{', '.join(f'{v:+.3f}' for v in ax)}]" for n, ax in zip("xyz", rb["axes"], strict=True))
            console.print(f"[bold]robot base[/] origin {', '.join(f'{v:.2f}' for v in rb['origin_mm'])} mm, axes {axes}")
            an = rb.get("anatomy")
            if an is not None:
                sp = ", ".join(f"{v:.2f}" for v in an["surface_point_mm"])
                console.print(f"  anchored on the bone surface: anchor {an['anchor']}, surface point {sp} mm "
                              f"({an['depth_mm']:.1f} mm from the anchor), stand-off {an['standoff_mm']:g} mm, "
                              f"surface flatness {an['flatness_mm']:.2f} mm RMS over {an['surface_voxels']} voxels")
        if place.get("gravity") is not None:
            console.print(f"[bold]gravity[/] [{', '.join(f'{v:+.3f}' for v in place['gravity'])}] (image space)")
        tables.show(console, "structures against the fiducials",
                    [tables.name("structure"), "distance from centroid mm", "predicted TRE rms mm", "inside hull"],
                    [[r["structure"], f"{r['distance_mm']:.1f}", "-" if r["tre_rms_mm"] is None else
                      f"{r['tre_rms_mm']:.3f}", "yes" if r["inside_hull"] else "no"] for r in place["structures"]])
        for r in place["structures"]:
            if r["warning"]:
                console.print(f"[yellow]warning[/]: {escape(r['warning'])}", soft_wrap=True)
    st = case.settings
    per_layer = sum(w["evaluations_per_layer"] for w in work.values())
    console.print(f"[bold]work[/] {st.trials} trials per stream, seed {st.seed}; about {per_layer:.3g} "
                  "voxel-trial evaluations per margin layer of all structures (plus certification)")
    console.print(f"[bold]memory[/] about {mem['bytes'] / 2**30:.2f} GB at peak "
                  + (f"({mem['compile'] / 2**30:.2f} GB of it numba compiling its kernels: a first run) "
                     if mem.get("compile") else "")
                  + f"({mem['available'] / 2**30:.1f} GB available)")
    if mem.get("refusal"):
        console.print(f"[bold red]margin plan would refuse this case[/] (exit 1): {escape(mem['refusal'])}")
    for s in case.structures:
        w = work[s.name]
        if w["validation_trials"] < w["validation_trials_floor"]:
            console.print(f"[yellow]warning[/]: {s.name}: {w['validation_trials']} validation trials cannot "
                          f"certify {s.strictest} (at least {w['validation_trials_floor']} needed)")
    console.print("[green]case is valid[/]; nothing was simulated" if not mem.get("refusal") else
                  "[yellow]case is valid but too large for this machine's memory[/]; nothing was simulated")


def preservation_table(console: Console, title: str, rows: list, near: tuple[str, str],
                       inside: tuple[str, str | Callable]) -> None:
    """Per structure (a verify.json or trajectory.json row): wanted, estimate, bound, pass, trials, a
    distance column and an inside count (`near`, `inside`: (column heading, field name or cell function))."""
    from margins.outputs import tables as lib
    cell = inside[1] if callable(inside[1]) else (lambda r, f=inside[1]: f"{getattr(r, f)}")
    tables.show(console, title, [tables.name(lib.PRESERVATION[0]), *lib.PRESERVATION[1:], near[0], inside[0]],
                [[*lib.preservation_cells(s)[:4], tables.verdict(s.passed), f"{s.trials}",
                  f"{getattr(s, near[1]):.2f}", cell(s)] for s in rows])


def verify_table(console: Console, report: VerifyReport) -> None:
    preservation_table(console, f"plan verified: {report.case} ({report.plan_voxels} voxels, "
                       f"{report.plan_volume_mm3:.1f} mm³)", report.structures,
                       ("closest mm", "closest_mm"), ("voxels inside", "plan_voxels_inside"))
    console.print("[green]every structure is preserved as wanted[/]" if report.all_passed else
                   "[bold red]at least one structure is NOT preserved as wanted (exit 3)[/]")
    console.print(f"outputs: {escape(report.output)} (verify.html, verify.json, risk_<structure>.nii.gz)",
                  soft_wrap=True)
    console.print(escape(f"open: {Path(report.output) / 'verify.html'}"), soft_wrap=True)


def trajectory_tables(console: Console, report: TrajectoryReport) -> None:
    """The search's finalists (if any), then the trajectory's figures per structure."""
    from margins.outputs import tables as lib
    t0 = report.trajectory
    sr = report.search
    if sr:
        rows: list[list[tables.Cell]] = [[*r[:3], tables.verdict(r[3] == "yes"), *r[4:]] for r in lib.finalist_rows(sr)]
        tables.show(console, f"search: {sr.candidates} entries within {sr.radius_mm:g} mm (step {sr.step_mm:g} mm) "
                             f"ranked on {sr.rank_trials} trials; the best compared on fresh trials (below: the "
                             "chosen one, certified on trials of its own)",
                    [lib.FINALISTS[0], tables.name(lib.FINALISTS[1]), *lib.FINALISTS[2:4],
                     tables.name(lib.FINALISTS[4]), *lib.FINALISTS[5:]], rows)
    preservation_table(
        console, f"trajectory: {report.case}, {report.diameter_mm:g} mm drill, {t0.length_mm:.1f} mm from "
        f"({lib.xyz(t0.entry_mm)}) to ({lib.xyz(t0.target_mm)})", t0.structures,
        ("clearance mm", "wall_clearance_mm"), ("voxels inside", lib.tunnel_inside))
    console.print(f"risk share {t0.risk_share:.3f} (worst structure's 1 - lower bound over its allowed risk; "
                  "<= 1 passes)")
    console.print("[green]the trajectory preserves every structure as wanted[/]" if report.all_passed else
                   "[bold red]the trajectory does NOT preserve every structure as wanted (exit 3)[/]")
    console.print(f"outputs: {escape(report.output)} (trajectory.html, trajectory.json, tunnel.nii.gz, "
                  "trajectory.mrk.json, risk_<structure>.nii.gz)", soft_wrap=True)
    console.print(escape(f"open: {Path(report.output) / 'trajectory.html'}"), soft_wrap=True)


def error_table(console: Console, table: list[dict]) -> None:
    for entry in table:
        tables.show(console, f"error at {entry['structure']} (pilot trials, mm)",
                    [tables.name("source"), tables.name("coupling"), "RMS", "mean |e|", "share", "principal std",
                     "max/min", "first two"],
                    [[("  " if r["type"] == "component" else "") + r["name"], r["coupling"], f"{r['rms_mm']:.3f}",
                      f"{r['mean_mm']:.3f}", f"{100 * r['share']:.0f} %",
                      "/".join(f"{v:.3f}" for v in r["principal_std_mm"]), f"{r['anisotropy']:.2f}",
                      f"{100 * r['share_first_two']:.0f} %"] for r in entry["sources"]])
        console.print("share: the row's mean squared error over the total's (correlated parts need not add "
                      "up to 100 %)")
        cal = entry.get("calibration")
        if not entry["sources"]:
            console.print(f"[yellow]{escape(entry['structure'])}[/]: outside the robot's workspace: no error figure")
        if cal is not None:
            lo, hi = cal["range_mm"]
            if cal["mean_error_mm"] is None:
                console.print(f"[yellow]calibration[/]: not evaluable (outside the workspace); calibrated {lo:g}-{hi:g} mm")
            elif cal["within"]:
                console.print(f"calibration: mean tip error {cal['mean_error_mm']:.3f} mm, within the budget's "
                              f"calibrated {lo:g}-{hi:g} mm")
            else:
                console.print(f"[yellow]calibration[/]: mean tip error {cal['mean_error_mm']:.3f} mm, OUTSIDE the "
                              f"budget's calibrated {lo:g}-{hi:g} mm: this geometry differs from the calibrated one")
