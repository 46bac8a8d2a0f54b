"""`report.html`: a self-contained picture of the plan, written beside report.md.

One page, no external files: every figure is a PNG embedded as base64, drawn by matplotlib's
Agg renderer (no pyplot, no display, no browser). On top, the case summary table; then per
structure:

* orthogonal slices (axial, coronal, sagittal) through the structure voxel nearest its centroid,
  in the LPS frame and in mm (so the physical aspect follows the spacing), radiological layout:
  axial with patient right on the viewer's left and anterior up, coronal with right on the left
  and superior up, sagittal with anterior on the left and superior up. The image axes are
  reordered and flipped exactly onto L, P, S (the nearest image axis for an oblique CT, noted on
  the page). The CT is shown in a window chosen from its HU range (`ct_window`); the structures,
  margins and trimmed target are overlaid in the colours of the viewer files
  (`margins.viewers`);
* a histogram of the margin thickness at the final shell (the report's thickness figures);
* the convergence curve: the stopping stream's preservation per iteration, the rank stream's
  over the final shell, the wanted preservation, and each certification's independent estimate
  and lower bound (logit axis, so 0.99 and 0.999 are far apart);
* the error at the structure's centre: principal standard deviations per source and in total,
  the total's 1-sigma ellipse projected onto the three view planes, and the principal axes as text.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from . import tables, viewers
from .pageparts import fmt as _f
from .pageparts import img as _img
from .pageparts import notes, page_head, provenance, slices_note, structure_layers, table
from .pageparts import swatch as _swatch
from .paragraphs import structure_paragraphs
from .schema import PlanReport
from .slices import LPSView, centre_voxel, ct_window, orthogonal_slices
from .structure_figures import convergence_figure, error_figure, thickness_figure, uniform_figure


def slices_figure(plan, sp, view: LPSView, ct_l: np.ndarray, masks_l: list, window):
    """Axial, coronal and sagittal slices through structure `sp`'s voxel nearest its centroid
    (arrays already in LPS order), over its box with its margin, that box's outline in white."""
    s = sp.structure
    box = view(s.mask | sp.margin)
    lo, hi = view.box(box)
    return orthogonal_slices(view, ct_l, masks_l, window, centre_voxel(view(s.mask)), lo, hi,
                             outlines=[(box, "white")], always={s.name, viewers.margin_name(s.name)})


# --- page ------------------------------------------------------------------------------------

def summary_table(report: PlanReport, plan) -> str:
    """The summary (and the nested levels, with their penalties) of margins.outputs.tables, each
    structure with its viewer colour."""
    e = html.escape
    colour = {p.structure.name: viewers.structure_colour(p.structure.index) for p in plan.structures}
    out = table(tables.SUMMARY, tables.summary_rows(report), colour) + f"<p>{e(tables.thickness_note(report))}</p>"
    if tables.target_line(report):
        out += f"<p>{_swatch(viewers.TARGET_COLOUR)}{e(tables.target_line(report))}</p>"
    if tables.level_rows(report):
        out += "<h3>Nested levels</h3>" + table(tables.LEVELS, tables.level_rows(report), colour)
        out += "".join(f"<p>{e(line)}</p>" for line in tables.penalty_lines(report))
    return out


def error_axes_table(rows: list[dict]) -> str:
    e = html.escape
    out = ["<table><tr><th>source</th><th>coupling</th><th>RMS mm</th><th>σ1 / σ2 / σ3 mm</th>"
           "<th>axis 1 (x, y, z)</th><th>axis 2</th><th>axis 3</th><th>first two</th></tr>"]
    for r in rows:
        ax = ["(" + ", ".join(f"{c:+.3f}" for c in a) + ")" for a in r["principal_axes"]]
        out.append(f"<tr><td>{e(r['name'])}</td><td>{e(r['coupling'])}</td><td>{r['rms_mm']:.3f}</td>"
                   f"<td>{' / '.join(f'{v:.3f}' for v in r['principal_std_mm'])}</td>"
                   f"<td>{ax[0]}</td><td>{ax[1]}</td><td>{ax[2]}</td>"
                   f"<td>{100 * r['share_first_two']:.0f} %</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def render_html(plan, report: PlanReport) -> str:
    """The whole page as one string."""
    e = html.escape
    case = plan.case
    view = LPSView(case.grid)
    window = ct_window(case.image)
    ct_l = view(case.image)
    masks_l = []                       # drawn bottom to top: target, margins, structures
    if plan.target_trimmed is not None:
        masks_l.append((view(plan.target_trimmed), viewers.TARGET_COLOUR, 0.35, "target_trimmed"))
    for p in plan.structures[::-1]:
        masks_l.append((view(p.margin), viewers.margin_colour(p.structure.index), 0.6,
                        viewers.margin_name(p.structure.name)))
    masks_l += structure_layers(view, [p.structure for p in plan.structures])
    ok = report.all_reached
    parts = [page_head(f"Margin plan: {case.name}"),
             f"<p>margin {e(report.version)}, seed {report.seed}, {report.trials} trials per "
             f"decision stream. Every structure reached its preservation: "
             f"<b>{'yes' if ok else '<span class=no>NO</span>'}</b>.</p>",
             summary_table(report, plan),
             slices_note(window, view, "the structure voxel nearest its centroid", "outline of structure plus margin",
                         " Colours are those of margins.itksnap.txt, margins.ctbl and plan.seg.nrrd.")]
    parts.append(notes(report.notes))
    by_name = {s.name: s for s in report.structures}
    for p in plan.structures:
        s = p.structure
        rs = by_name[s.name]
        v = rs.validation
        parts.append(f"<section id='structure-{e(s.name)}'><h2>{_swatch(viewers.structure_colour(s.index))}"
                     f"{e(s.name)}</h2>")
        parts.append(f"<p>wanted {s.strictest}; independent estimate {_f(v and v.estimate)} "
                     f"(lower bound {_f(v and v.lower_bound)} at {_f(v and v.confidence, '{:.4g}')}, "
                     f"n = {v.trials if v else '-'}); "
                     f"{'certified' if rs.certified else '<span class=no>not certified</span>'}; "
                     f"stopped: {e(rs.stop_reason)} after {rs.iterations} iterations; margin "
                     f"{rs.margin_voxels} voxels ({rs.margin_volume_mm3:.2f} mm³).</p>")
        parts.append(structure_paragraphs(rs))
        parts.append(_img(slices_figure(plan, p, view, ct_l, masks_l, window), s.name, "slices",
                          f"{s.name}: axial, coronal and sagittal slices"))
        parts.append("<div class='row'>"
                     + _img(thickness_figure(p), s.name, "thickness", f"{s.name}: thickness histogram")
                     + _img(convergence_figure(p, plan.settings.trials), s.name, "convergence",
                            f"{s.name}: convergence")
                     + (_img(ufig, s.name, "uniform", f"{s.name}: against uniform margins")
                        if (ufig := uniform_figure(rs)) is not None else "") + "</div>")
        if p.error_sources:
            parts.append("<h3>Error at the structure's centre (pilot trials)</h3>")
            parts.append(_img(error_figure(p), s.name, "error", f"{s.name}: principal axes of the error"))
            parts.append(error_axes_table(p.error_sources))
        parts.append("</section>")
    parts.append(provenance(report))
    parts.append("<p class='note'>Independent estimates come from trials no decision has seen; a structure "
                 "is certified when the one-sided Clopper-Pearson lower bound (round r at 1 - alpha/2^r, so the "
                 f"plan holds at {100 * report.settings.confidence:g} %) reaches the wanted "
                 "preservation.</p></body></html>")
    return "\n".join(parts) + "\n"


def write_html_report(plan, report: PlanReport, path: Path) -> None:
    Path(path).write_text(render_html(plan, report), encoding="utf-8")
