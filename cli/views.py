"""What the commands print: rich tables and the progress display."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

if TYPE_CHECKING:
    from margins.outputs.schema import PlanReport, TrajectoryReport, VerifyReport


@contextmanager
def progress(console: Console, quiet: bool, n_structures: int = 1, sequential: bool = True, workers: int = 1):
    """Yield tick(name, iteration, preservation, level); shows one line per structure with the time
    it has taken and about how long it has left, and a line for the whole case
    (cli.eta)."""
    if quiet:
        yield None
        return
    from .eta import CaseEta, say
    eta = CaseEta(n_structures, sequential, workers=workers)
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[status]}"),
                  TimeElapsedColumn(), TextColumn("{task.fields[left]}"), console=console, transient=False) as prog:
        case = prog.add_task("case", total=n_structures, status=f"0 of {n_structures} structures done", left="")
        tasks = {}

        def tick(name, iteration, preservation, level):
            if name not in tasks:
                tasks[name] = prog.add_task(name, total=1.0, status="", left="")
            left, case_left = eta.update(name, preservation, level)
            for other, t in tasks.items():
                if other in eta.finished:
                    prog.update(t, completed=1.0, left="done")
            prog.update(tasks[name], completed=min(1.0, max(0.0, preservation / level)), left=say(left),
                        status=f"iteration {iteration}: preservation {preservation:.5f} / {level}")
            prog.update(case, completed=len(eta.finished), left=say(case_left),
                        status=f"{len(eta.finished)} of {n_structures} structures done")
        yield tick
        for name in tasks:
            eta.done(name)
            prog.update(tasks[name], completed=1.0, left="done")
        prog.update(case, completed=n_structures, left="done", status=f"{n_structures} of {n_structures} "
                    "structures done")


def figure_table(console: Console, title: str, heads: list[str], rows: list[list[str]]) -> None:
    """A table whose figures are never cut: side by side when it fits the console, else one
    stacked block per row (heading: value)."""
    widths = [max([len(w) for w in heads[i].split()] + [len(r[i]) for r in rows]) for i in range(len(heads))]
    if sum(w + 3 for w in widths) + 1 <= console.width:
        t = Table(title=title)
        for i, (h, w) in enumerate(zip(heads, widths, strict=True)):
            t.add_column(h, justify="left" if i == 0 else "right", overflow="fold", width=w)
        for r in rows:
            t.add_row(*[escape(c) if c != "NO" else "[bold red]NO[/]" for c in r])
        console.print(t)
        return
    console.print(f"[bold]{title}[/]")
    for r in rows:
        console.print(f"[bold]{escape(r[0])}[/]")
        for h, c in zip(heads[1:], r[1:], strict=True):
            console.print(f"  {escape(h)}: " + ("[bold red]NO[/]" if c == "NO" else escape(c)), soft_wrap=True)


def summary(console: Console, report: PlanReport, out: Path) -> None:
    from margins.outputs import tables
    figure_table(console, f"margin plan: {escape(report.case)}", tables.SUMMARY, tables.summary_rows(report))
    console.print(escape(tables.thickness_note(report)), soft_wrap=True)
    if tables.target_line(report):
        console.print(escape(tables.target_line(report)), soft_wrap=True)
    if tables.level_rows(report):
        figure_table(console, "nested levels", tables.LEVELS, tables.level_rows(report))
        for line in tables.penalty_lines(report):
            console.print(escape(line), soft_wrap=True)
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
    console.print(escape(f"open: itksnap -g {ct} -s {out / 'margins.nii.gz'}"), soft_wrap=True)
    console.print(escape(f"  or: Slicer --python-code \"slicer.util.loadVolume(r'{ct}'); "
                         f"slicer.util.loadLabelVolume(r'{out / 'margins.nii.gz'}')\""), soft_wrap=True)


def check_summary(console: Console, case, work: dict, mem: dict, place: dict | None) -> None:
    g = case.grid
    console.print(f"[bold]case[/] {case.name} ({case.path})")
    console.print(f"[bold]CT grid[/] {g.describe()}")
    for n in case.notes:
        console.print(f"note: {escape(n)}", soft_wrap=True)
    t = Table(title="structures")
    for col in ("structure", "label", "voxels", "mm³", "preservation", "first shell voxels",
                "validation trials"):
        t.add_column(col)
    for s in case.structures:
        w = work[s.name]
        t.add_row(s.name, str(s.label), str(s.voxels), f"{s.voxels * g.voxel_volume_mm3:.2f}",
                  str(s.strictest), str(w["first_shell_voxels"]), str(w["validation_trials"]))
    console.print(t)
    if case.target is not None:
        console.print(f"[bold]target[/] {int(case.target.sum())} voxels "
                      f"({case.target.sum() * g.voxel_volume_mm3:.2f} mm³)")
    b = Table(title=f"error budget ({case.budget.source_file})")
    for col in ("source", "type", "coupling", "detail"):
        b.add_column(col)
    for row in case.budget.describe():
        b.add_row(row["name"], row["type"], row["coupling"], row["detail"])
    console.print(b)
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
        p = Table(title="structures against the fiducials")
        for col in ("structure", "distance from centroid mm", "predicted TRE rms mm", "inside hull"):
            p.add_column(col, justify="left" if col == "structure" else "right")
        for r in place["structures"]:
            p.add_row(r["structure"], f"{r['distance_mm']:.1f}",
                      "-" if r["tre_rms_mm"] is None else f"{r['tre_rms_mm']:.3f}", "yes" if r["inside_hull"] else "no")
        console.print(p)
        for r in place["structures"]:
            if r["warning"]:
                console.print(f"[yellow]warning[/]: {escape(r['warning'])}", soft_wrap=True)
    st = case.settings
    per_layer = sum(w["evaluations_per_layer"] for w in work.values())
    console.print(f"[bold]work[/] {st.trials} trials per stream, seed {st.seed}; about {per_layer:.3g} "
                  "voxel-trial evaluations per margin layer of all structures (plus certification)")
    console.print(f"[bold]memory[/] about {mem['bytes'] / 2**30:.2f} GB at peak "
                  f"({mem['available'] / 2**30:.1f} GB available)")
    if mem.get("refusal"):
        console.print(f"[bold red]margin plan would refuse this case[/] (exit 1): {escape(mem['refusal'])}")
    for s in case.structures:
        w = work[s.name]
        if w["validation_trials"] < w["validation_trials_floor"]:
            console.print(f"[yellow]warning[/]: {s.name}: {w['validation_trials']} validation trials cannot "
                          f"certify {s.strictest} (at least {w['validation_trials_floor']} needed)")
    console.print("[green]case is valid[/]; nothing was simulated" if not mem.get("refusal") else
                  "[yellow]case is valid but too large for this machine's memory[/]; nothing was simulated")


def preservation_table(title: str, rows: list, near: tuple[str, str], inside: tuple[str, str | Callable]) -> Table:
    """Per structure (a verify.json or trajectory.json row): wanted, estimate, bound, pass, trials, a
    distance column and an inside count (`near`, `inside`: (column heading, field name or cell function))."""
    t = Table(title=title)
    t.add_column("structure", no_wrap=True)
    for col in ("wanted", "estimate", "lower bound", "pass", "trials", near[0], inside[0]):
        t.add_column(col, justify="right")
    cell = inside[1] if callable(inside[1]) else (lambda r, f=inside[1]: f"{getattr(r, f)}")
    for s in rows:
        t.add_row(escape(s.name), f"{s.preservation_target}", f"{s.estimate:.5f}",
                  f"{s.lower_bound:.5f}", "[green]yes[/]" if s.passed else "[bold red]NO[/]",
                  f"{s.trials}", f"{getattr(s, near[1]):.2f}", cell(s))
    return t


def verify_table(console: Console, report: VerifyReport) -> None:
    console.print(preservation_table(f"plan verified: {escape(report.case)} ({report.plan_voxels} voxels, "
                                     f"{report.plan_volume_mm3:.1f} mm³)", report.structures,
                                     ("closest mm", "closest_mm"), ("voxels inside", "plan_voxels_inside")))
    console.print("[green]every structure is preserved as wanted[/]" if report.all_passed else
                   "[bold red]at least one structure is NOT preserved as wanted (exit 3)[/]")
    console.print(f"outputs: {escape(report.output)} (verify.json, risk_<structure>.nii.gz)", soft_wrap=True)


def _xyz(p) -> str:
    return ", ".join(f"{v:.2f}" for v in p)


def trajectory_tables(console: Console, report: TrajectoryReport) -> None:
    """The search's finalists (if any), then the trajectory's figures per structure."""
    t0 = report.trajectory
    sr = report.search
    if sr:
        t = Table(title=f"search: {sr.candidates} entries within {sr.radius_mm:g} mm "
                        f"(step {sr.step_mm:g} mm) ranked on {sr.rank_trials} trials; the best compared "
                        "on fresh trials (below: the chosen one, certified on trials of its own)")
        for col in ("rank", "entry (mm, LPS)", "risk share", "pass", "worst structure", "lower bound",
                    "clearance mm"):
            t.add_column(col, justify="left" if col.startswith(("entry", "worst")) else "right", no_wrap=True)
        for d in sr.finalists_ranked:
            worst = next(r for r in d.structures if r.name == d.worst_structure)
            t.add_row(str(d.rank), _xyz(d.entry_mm) + (" (given)" if d.given_entry else ""),
                      f"{d.risk_share:.3f}", "[green]yes[/]" if d.all_passed else "[bold red]NO[/]",
                      escape(worst.name), f"{worst.lower_bound:.5f}", f"{d.min_clearance_mm:.2f}")
        console.print(t)
    console.print(preservation_table(
        f"trajectory: {escape(report.case)}, {report.diameter_mm:g} mm drill, {t0.length_mm:.1f} mm from "
        f"({_xyz(t0.entry_mm)}) to ({_xyz(t0.target_mm)})", t0.structures,
        ("clearance mm", "wall_clearance_mm"), ("voxels inside", _tunnel_inside)))
    console.print(f"risk share {t0.risk_share:.3f} (worst structure's 1 - lower bound over its allowed risk; "
                  "<= 1 passes)")
    console.print("[green]the trajectory preserves every structure as wanted[/]" if report.all_passed else
                   "[bold red]the trajectory does NOT preserve every structure as wanted (exit 3)[/]")
    console.print(f"outputs: {escape(report.output)} (trajectory.json, tunnel.nii.gz, trajectory.mrk.json, "
                  "risk_<structure>.nii.gz)", soft_wrap=True)


def _tunnel_inside(r) -> str:
    return f"{r.tunnel_voxels_inside}" + (f" + {r.shaft_voxels_inside} on the line outside" if r.shaft_voxels_inside
                                          else "")


def error_table(console: Console, table: list[dict]) -> None:
    for entry in table:
        t = Table(title=f"error at {entry['structure']} (pilot trials, mm)")
        t.add_column("source", no_wrap=True)
        t.add_column("coupling")
        for col in ("RMS", "mean |e|", "share", "principal std", "max/min", "first two"):
            t.add_column(col, justify="right", no_wrap=col == "principal std")
        for r in entry["sources"]:
            name = ("  " if r["type"] == "component" else "") + escape(r["name"])
            t.add_row(name, r["coupling"], f"{r['rms_mm']:.3f}", f"{r['mean_mm']:.3f}",
                      f"{100 * r['share']:.0f} %",
                      "/".join(f"{v:.3f}" for v in r["principal_std_mm"]), f"{r['anisotropy']:.2f}",
                      f"{100 * r['share_first_two']:.0f} %")
        console.print(t)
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
