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
from .figures import img_tag, new_figure, png_bytes
from .paragraphs import structure_paragraphs
from .schema import PlanReport
from .structure_figures import convergence_figure, error_figure, thickness_figure, uniform_figure

VIEW_PAD_MM = 3.0


# --- CT window -------------------------------------------------------------------------------

BONE_SHARE = 0.001       # of a CT's voxels above 300 HU: it shows bone (ct_window)


def ct_window(ct: np.ndarray) -> tuple[float, float, str]:
    """(level, width, description) of the display window.

    HU-like data (the image holds air: minimum below -500) with bone (at least BONE_SHARE of its
    voxels above 300 HU: cortical bone; the 0.37 % of a 3 mm abdominal CT's voxels that are its
    vertebrae's cortex count, contrast-filled vessels stay below) gets the bone window W 4000 /
    L 700 (temporal bone, skull, spine); HU-like data without bone the soft-tissue window W 400 /
    L 40; anything else its 0.5th-99.5th percentile range."""
    sample = np.asarray(ct).ravel()
    if sample.size > 2_000_000:
        sample = sample[:: sample.size // 2_000_000]
    lo, hi = (float(v) for v in np.percentile(sample, [0.5, 99.5]))
    if float(sample.min()) < -500:
        if np.count_nonzero(sample > 300) >= BONE_SHARE * sample.size:
            return 700.0, 4000.0, "bone window (W 4000 HU, L 700 HU)"
        return 40.0, 400.0, "soft-tissue window (W 400 HU, L 40 HU)"
    width = max(hi - lo, 1e-6)
    return (lo + hi) / 2, width, f"0.5-99.5 percentile window ({lo:.4g} to {hi:.4g})"


# --- LPS view of a grid ------------------------------------------------------------------------

class LPSView:
    """Exact reordering of a grid's arrays onto axes along +L, +P, +S (nearest image axis each)."""

    def __init__(self, grid):
        d = grid.direction_matrix
        perm = [-1, -1, -1]              # physical axis b takes image axis perm[b]
        used = set()
        for b in np.argsort(-np.abs(d).max(1)):
            for a in np.argsort(-np.abs(d[b])):
                if int(a) not in used:
                    perm[int(b)] = int(a)
                    used.add(int(a))
                    break
        self.perm = perm
        self.signs = [1.0 if d[b, perm[b]] >= 0 else -1.0 for b in range(3)]
        self.oblique = bool(np.any(np.abs(np.abs(d[range(3), perm]) - 1.0) > 1e-3))
        self.spacing = np.array([grid.spacing[perm[b]] for b in range(3)])
        self.shape = tuple(int(grid.size[perm[b]]) for b in range(3))
        first = np.zeros(3)
        for b in range(3):
            if self.signs[b] < 0:
                first[perm[b]] = grid.size[perm[b]] - 1
        p0 = grid.index_to_physical(first[None, :])[0]
        self.start = np.array([p0[b] for b in range(3)])   # mm of the first voxel centre per axis

    def __call__(self, array: np.ndarray) -> np.ndarray:
        out = np.transpose(array, self.perm)
        for b in range(3):
            if self.signs[b] < 0:
                out = np.flip(out, axis=b)
        return out

    def coord(self, b: int, n) -> np.ndarray:
        return self.start[b] + np.asarray(n) * self.spacing[b]

    def edges(self, b: int, lo: int, hi: int) -> tuple[float, float]:
        """mm of the outer faces of voxels lo .. hi-1 along axis b."""
        return (self.coord(b, lo) - self.spacing[b] / 2, self.coord(b, hi - 1) + self.spacing[b] / 2)


# --- figures ---------------------------------------------------------------------------------

def _rgba_overlay(layers: list[tuple[np.ndarray, tuple, float]]) -> np.ndarray:
    """Compose (mask 2-D, rgb, alpha) layers, later ones on top, into one RGBA image."""
    shape = layers[0][0].shape
    out = np.zeros(shape + (4,))
    for m, rgb, a in layers:
        if not m.any():
            continue
        out[m, :3] = out[m, :3] * (1 - a) * out[m, 3:4] / np.maximum(1e-9, out[m, 3:4] * (1 - a) + a) \
            + np.asarray(rgb) * a / np.maximum(1e-9, out[m, 3:4] * (1 - a) + a)
        out[m, 3] = out[m, 3] * (1 - a) + a
    return out


def slices_figure(plan, sp, view: LPSView, ct_l: np.ndarray, masks_l: list, window):
    """Axial, coronal and sagittal slices through structure `sp` (arrays already in LPS order)."""
    s = sp.structure
    mine = view(s.mask)
    box = view(s.mask | sp.margin)
    idx = np.argwhere(mine)
    centroid = idx.mean(0)
    centre = idx[np.argmin(((idx - centroid) ** 2).sum(1))]
    bidx = np.argwhere(box)
    pad = np.ceil(VIEW_PAD_MM / view.spacing).astype(int)
    lo = np.maximum(bidx.min(0) - pad, 0)
    hi = np.minimum(bidx.max(0) + pad + 1, view.shape)
    level, width, _ = window
    vmin, vmax = level - width / 2, level + width / 2
    cx, cy, cz = (int(v) for v in centre)
    # (title, 2-D selector on an LPS volume, horizontal axis, vertical axis, vertical flipped)
    views = [("axial", lambda v: v[lo[0]:hi[0], lo[1]:hi[1], cz].T, 0, 1, True),
             ("coronal", lambda v: v[lo[0]:hi[0], cy, lo[2]:hi[2]].T, 0, 2, False),
             ("sagittal", lambda v: v[cx, lo[1]:hi[1], lo[2]:hi[2]].T, 1, 2, False)]
    letters = {0: ("R", "L"), 1: ("A", "P"), 2: ("I", "S")}
    names = {0: "x", 1: "y", 2: "z"}
    fig = new_figure(13.5, 5.0)
    shown: set[str] = {s.name, viewers.margin_name(s.name)}
    widths = [(hi[h] - lo[h]) * view.spacing[h] for _, _, h, _, _ in views]
    heights = [(hi[v] - lo[v]) * view.spacing[v] for _, _, _, v, _ in views]
    gs = fig.add_gridspec(1, 3, width_ratios=[w / max(hh, 1e-9) for w, hh in zip(widths, heights, strict=True)],
                          left=0.05, right=0.99, bottom=0.12, top=0.84, wspace=0.25)
    where = {"axial": f"z = {view.coord(2, cz):.2f} mm", "coronal": f"y = {view.coord(1, cy):.2f} mm",
             "sagittal": f"x = {view.coord(0, cx):.2f} mm"}
    for n, (title, sel, h, v, flip) in enumerate(views):
        ax = fig.add_subplot(gs[0, n])
        x0, x1 = view.edges(h, lo[h], hi[h])
        y0, y1 = view.edges(v, lo[v], hi[v])
        extent = [x0, x1, y1, y0] if flip else [x0, x1, y0, y1]
        origin = "upper" if flip else "lower"
        ax.imshow(sel(ct_l), cmap="gray", vmin=vmin, vmax=vmax, extent=extent, origin=origin,
                  interpolation="nearest", aspect="equal")
        layers = [(sel(m), rgb, a) for m, rgb, a, _ in masks_l]
        shown |= {name for (m2, _, _), (_, _, _, name) in zip(layers, masks_l, strict=True) if m2.any()}
        ax.imshow(_rgba_overlay(layers), extent=extent, origin=origin, interpolation="nearest", aspect="equal")
        outline = sel(box).astype(float)
        if outline.any() and outline.shape[0] > 1 and outline.shape[1] > 1:
            xs = view.coord(h, np.arange(lo[h], hi[h]))
            ys = view.coord(v, np.arange(lo[v], hi[v]))
            ax.contour(xs, ys, outline, levels=[0.5], colors="white", linewidths=0.6)
        if flip:
            ax.set_ylim(y1, y0)
        ax.set_title(f"{title} ({where[title]})", fontsize=10)
        ax.set_xlabel(f"{names[h]} mm  ({letters[h][0]} \u2192 {letters[h][1]})", fontsize=8)
        ax.set_ylabel(f"{names[v]} mm", fontsize=8)
        ax.tick_params(labelsize=7)
        lt, lb = (letters[v][0], letters[v][1]) if flip else (letters[v][1], letters[v][0])
        for txt, xy, ha, va in ((letters[h][0], (0.01, 0.5), "left", "center"),
                                (letters[h][1], (0.99, 0.5), "right", "center"),
                                (lt, (0.5, 0.99), "center", "top"), (lb, (0.5, 0.01), "center", "bottom")):
            ax.text(*xy, txt, transform=ax.transAxes, ha=ha, va=va, color="white", fontsize=9,
                    fontweight="bold")
    from matplotlib.patches import Patch
    handles = [Patch(color=rgb, label=name) for _, rgb, _, name in masks_l[::-1] if name in shown]
    fig.legend(handles=handles, loc="upper center", ncol=min(len(handles), 6), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 1.0))
    return fig


# --- page ------------------------------------------------------------------------------------

CSS = """body{font-family:sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse;font-size:0.9em}
td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}th{background:#eee}td:first-child{text-align:left}
img{max-width:100%;display:block;margin:0.4em 0}.swatch{display:inline-block;width:0.9em;height:0.9em;
border:1px solid #555;vertical-align:middle;margin-right:0.3em}.no{color:#b00;font-weight:bold}
.row{display:flex;flex-wrap:wrap;gap:1em}.note{color:#555;font-size:0.9em}section{margin-top:2em}"""


def _img(fig, structure: str, kind: str, alt: str) -> str:
    return img_tag(png_bytes(fig), alt, f'data-structure="{html.escape(structure)}" data-kind="{kind}" ')


def _swatch(rgb) -> str:
    r, g, b = viewers.rgb255(rgb)
    return f'<span class="swatch" style="background:rgb({r},{g},{b})"></span>'


def _f(v, fmt="{:.5f}"):
    return "-" if v is None else fmt.format(v)


def summary_table(report: PlanReport, plan) -> str:
    """The summary (and the nested levels, with their penalties) of margins.outputs.tables, each
    structure with its viewer colour."""
    e = html.escape
    colour = {p.structure.name: viewers.structure_colour(p.structure.index) for p in plan.structures}

    def table(heads, rows):
        out = ["<table><tr>" + "".join(f"<th>{e(h)}</th>" for h in heads) + "</tr>"]
        for r in rows:
            cells = [f"{_swatch(colour[r[0]])}{e(r[0])}"] + [
                '<span class="no">NO</span>' if c == "NO" else e(c) for c in r[1:]]
            out.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
        return "\n".join(out + ["</table>"])
    out = table(tables.SUMMARY, tables.summary_rows(report)) + f"<p>{e(tables.thickness_note(report))}</p>"
    if tables.target_line(report):
        out += f"<p>{_swatch(viewers.TARGET_COLOUR)}{e(tables.target_line(report))}</p>"
    if tables.level_rows(report):
        out += "<h3>Nested levels</h3>" + table(tables.LEVELS, tables.level_rows(report))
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


def provenance(report: PlanReport) -> str:
    """Where the plan comes from: when, how long, which version and libraries, every input with its
    full path and content hash, the error budget's sources."""
    e = html.escape
    rows = "".join(f"<tr><td>{e(role)}</td><td><code>{e(str(Path(v.path).resolve()))}</code></td>"
                   f"<td><code>{e(v.sha256)}</code></td></tr>" for role, v in report.inputs.items())
    sources = "".join(f"<li>{e(src.name)} ({e(src.type)}, {e(src.coupling)}): {e(src.detail)}</li>"
                      for src in report.error_budget.sources)
    libs = ", ".join(f"{e(k)} {e(v or '-')}" for k, v in report.libraries.items())
    return (f"<h2>Provenance</h2><p>Written {e(report.created_utc)} after {report.runtime_s:.1f} s of planning "
            f"by margin {e(report.version)} (report.json schema {e(report.schema_version)}); seed {report.seed}. "
            f"Libraries: {libs}.</p><table><tr><th>input</th><th>file</th><th>sha256</th></tr>{rows}</table>"
            f"<p>Error budget <code>{e(report.error_budget.file)}</code>:</p><ul>{sources}</ul>")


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
    for p in plan.structures[::-1]:
        masks_l.append((view(p.structure.mask), viewers.structure_colour(p.structure.index), 0.9,
                        p.structure.name))
    ok = report.all_reached
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>Margin plan: {e(case.name)}</title>"
             f"<style>{CSS}</style></head><body>",
             f"<h1>Margin plan: {e(case.name)}</h1>",
             f"<p>margin {e(report.version)}, seed {report.seed}, {report.trials} trials per "
             f"decision stream. Every structure reached its preservation: "
             f"<b>{'yes' if ok else '<span class=no>NO</span>'}</b>.</p>",
             summary_table(report, plan),
             f"<p class='note'>CT shown in a {e(window[2])}. Slices through the structure voxel nearest its "
             "centroid, in the LPS frame (x towards patient left, y posterior, z superior), in mm with the "
             "spacing's true aspect; radiological layout (patient right on the viewer's left, anterior up "
             "in axial views). White line: outline of structure plus margin. Colours are those of "
             "margins.itksnap.txt, margins.ctbl and plan.seg.nrrd."
             + (" The CT is oblique: views follow the image axes nearest to L, P, S." if view.oblique else "")
             + "</p>"]
    if report.notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{e(n)}</li>" for n in report.notes) + "</ul>")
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
