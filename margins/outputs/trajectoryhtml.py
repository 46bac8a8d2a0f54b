"""`trajectory.html`: a self-contained picture of `margin trajectory`'s certified drill path,
written beside trajectory.json (one page, figures embedded as PNG: margins.outputs.figures).

On top the verdict: the path (entry, target, length, drill), its risk share, and per structure
the certified preservation of drilling its tunnel - wanted level, estimate, lower bound, its
confidence, pass, trials, the wall's clearance and the voxels the tunnel cuts (trajectory.json's
figures, as the terminal prints them). With `--search`: the candidates across the axis coloured
by their ranked risk share, the finalists compared on fresh trials, and every candidate ranked.
Then per structure its closest approach (the structure voxel nearest the drill's axis, where on
the axis, the wall's clearance) and orthogonal slices (margins.outputs.slices) through that voxel,
with the tunnel, the structures, the axis projected onto each view, the closest approach and the
structure's risk map. The notes, and the Provenance section of report.html.
"""

from __future__ import annotations

import html

import numpy as np

from margins.core.tunnel import segment_distance

from . import tables
from .figures import new_figure
from .pageparts import CheckScene, img, provenance, table, verdict
from .schema import TrajectoryReport, TrajectorySearch, TunnelStructure
from .verifyhtml import risk_volume


def closest_approach(grid, mask: np.ndarray, entry, target) -> tuple[np.ndarray, np.ndarray, float]:
    """(the structure voxel centre nearest the axis, the axis point nearest it, their distance mm)."""
    a, b = np.asarray(entry, dtype=float), np.asarray(target, dtype=float)
    vox = grid.index_to_physical(np.argwhere(mask).astype(float))
    d = segment_distance(vox, a, b)
    q = vox[int(np.argmin(d))]
    u = b - a
    p = a + float(np.clip((q - a) @ u / (u @ u), 0.0, 1.0)) * u
    return q, p, float(d.min())


def approach_text(r: TunnelStructure, q, p, d: float, entry) -> str:
    """What trajectory.json says of one structure, and where its closest approach lies, in words."""
    cut = (f"; <span class=no>the tunnel cuts {tables.tunnel_inside(r)} of its voxels</span>: never preserved"
           if r.tunnel_voxels_inside or r.shaft_voxels_inside else "")
    risk = "" if r.max_voxel_risk is None else (f"; the highest share of trials one tunnel voxel alone damages it "
                                                f"in: {r.max_voxel_risk:.6f}")
    return (f"<p>wanted {r.preservation_target}; estimate {r.estimate:.5f} ({r.preserved} of {r.trials} trials "
            f"preserved), lower bound {r.lower_bound:.5f} at {r.confidence:g}: "
            f"{verdict(r.passed, 'passes', 'does NOT pass')}{cut}{risk}.</p>"
            f"<p>Closest approach: its voxel at ({tables.xyz(q)}) mm lies {d:.2f} mm from the drill's axis, at "
            f"({tables.xyz(p)}) mm, {float(np.linalg.norm(p - np.asarray(entry))):.2f} mm from the entry; the "
            f"tunnel's wall clears it by {r.wall_clearance_mm:.2f} mm.</p>")


def _across(entry, target) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors across the axis, the first towards the LPS axis least along it."""
    a = np.asarray(target, dtype=float) - np.asarray(entry, dtype=float)
    a /= np.linalg.norm(a)
    k = int(np.argmin(np.abs(a)))
    u = np.eye(3)[k] - a[k] * a
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def _towards(v) -> str:
    """The LPS direction nearest a vector: '+L', '-S' ..."""
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] >= 0 else "-") + "LPS"[k]


def search_figure(sr: TrajectorySearch, target):
    """The ranked candidates across the axis at the given entry, coloured by their ranked risk
    share; the given entry, the finalists and the chosen one marked."""
    given = np.asarray(next(d.entry_mm for d in sr.ranking if d.given_entry), dtype=float)
    u, v = _across(given, target)
    pts = np.array([d.entry_mm for d in sr.ranking], dtype=float) - given
    share = np.array([d.estimate_share for d in sr.ranking])
    fig = new_figure(6.4, 5.0)
    fig.subplots_adjust(left=0.13, right=0.86, bottom=0.2, top=0.92)      # fixed: the bar takes its share
    ax = fig.add_subplot(1, 1, 1)
    sc = ax.scatter(pts @ u, pts @ v, c=share, cmap="viridis_r", s=22, edgecolors="none")
    fin = np.array([d.entry_mm for d in sr.finalists_ranked], dtype=float) - given
    ax.scatter(fin @ u, fin @ v, s=90, facecolors="none", edgecolors="black", label="finalists")
    ax.plot([0], [0], "*", color="white", mec="black", ms=13, label="given entry", ls="")
    ax.plot([fin[0] @ u], [fin[0] @ v], "D", color="tab:red", mec="black", ms=8, ls="", label="chosen (rank 1)")
    ax.set_aspect("equal")
    ax.set_xlabel(f"mm across the axis from the given entry (towards {_towards(u)})", fontsize=9)
    ax.set_ylabel(f"mm across the axis (towards {_towards(v)})", fontsize=9)
    ax.set_title(f"{sr.candidates} candidate entries, ranked on {sr.rank_trials} trials", fontsize=10)
    ax.tick_params(labelsize=7)
    bar = fig.colorbar(sc, ax=ax, fraction=0.046, pad=0.04)
    bar.set_label("risk share (ranked estimates)", fontsize=8)
    bar.ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3, frameon=False)
    return fig


def search_section(sr: TrajectorySearch, target, names: list[str]) -> str:
    """The search: how the entry was chosen, its figure, the finalists and every candidate ranked."""
    every = [[str(n), str(d.candidate), tables.xyz(d.entry_mm) + (" (given)" if d.given_entry else ""),
              f"{d.estimate_share:.3f}", "-" if d.min_clearance_mm is None else f"{d.min_clearance_mm:.2f}",
              *(f"{d.estimates[s]:.5f}" for s in names)] for n, d in enumerate(sr.ranking, start=1)]
    return (f"<h2>Search</h2><p>{sr.candidates} entries ({sr.surface_candidates} on the bone surface, HU &ge; "
            f"{sr.bone_hu:g}, within {sr.radius_mm:g} mm of the given entry, step {sr.step_mm:g} mm, and the given "
            f"one) ranked on {sr.rank_trials} trials of <code>{html.escape(sr.rank_stream)}</code>; the "
            f"{sr.finalists} best compared on fresh trials of <code>{html.escape(sr.select_stream)}</code>; the "
            "one with the smallest risk share certified above, on trials none of these choices saw.</p>"
            + img(search_figure(sr, target), "search", "search", "the searched entries across the axis")
            + "<h3>Finalists</h3>" + table(tables.FINALISTS, tables.finalist_rows(sr))
            + f"<details><summary>every candidate ranked ({len(sr.ranking)})</summary>"
            + table(["order", "candidate", "entry (mm, LPS)", "risk share", "clearance mm",
                     *(f"{s} estimate" for s in names)], every) + "</details>")


def render_trajectory_html(case, tunnel: np.ndarray, report: TrajectoryReport, maps: dict) -> str:
    """The whole page as one string; `maps`: the risk maps by structure name (crop slices, crop array)."""
    t = report.trajectory
    scene = CheckScene(case, tunnel, "tunnel")
    view = scene.view
    parts = scene.opening(
        f"Trajectory: {report.case}",
        f"A {report.diameter_mm:g} mm drill from the entry ({tables.xyz(t.entry_mm)}) to the target "
        f"({tables.xyz(t.target_mm)}) mm (LPS), {t.length_mm:.1f} mm; its tunnel {report.tunnel_voxels} voxels "
        f"({report.tunnel_volume_mm3:.1f} mm³). Risk share {t.risk_share:.3f} (worst structure's 1 - lower bound "
        "over its allowed risk; &le; 1 passes).", "The trajectory preserves every structure as wanted", report,
        t.structures,
        {"clearance mm": lambda r: f"{r.wall_clearance_mm:.2f}", "voxels inside": tables.tunnel_inside},
        "clearance: the tunnel wall's smallest distance to the structure's voxel centres (mm; &le; 0: the tunnel "
        "cuts it).", "each structure's voxel nearest the drill's axis (its closest approach)", "outline of the tunnel",
        " The axis and the closest approach are projected onto each view.")
    if report.search is not None:
        parts.append(search_section(report.search, t.target_mm, [s.name for s in case.structures]))
    rows = {r.name: r for r in t.structures}
    for s in case.structures:
        r = rows[s.name]
        q, p, d = closest_approach(case.grid, s.mask, t.entry_mm, t.target_mm)
        centre, mine = view.index(q), view(s.mask)
        lo, hi = view.box(mine, [centre, view.index(p)])
        lines = [(t.entry_mm, t.target_mm, "magenta", "drill axis, entry to target"),
                 (p, q, "cyan", f"closest approach ({d:.2f} mm to the axis)")]
        fig = scene.slices(s, mine, centre, lo, hi, heat=(view(risk_volume(case.grid, *maps[s.name])),
                                                          f"risk to {s.name}"),
                           lines=lines, marks=[(q, "o", "cyan", "nearest structure voxel")])
        parts.append(scene.section(s, approach_text(r, q, p, d, t.entry_mm),
                                   img(fig, s.name, "slices", f"{s.name}: axial, coronal and sagittal slices")))
    parts.append(provenance(report, "certification", "trajectory.json"))
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
