"""The pieces every HTML page (report.html, verify.html, trajectory.html) is built of, so the
pages look alike and say the same things the same way: the style sheet, the page's head, an
embedded figure, a colour swatch, a table of margins.outputs.tables rows (each structure with its
viewer colour, `NO` in red), the CT layers in viewer colours, and the Provenance section (when,
how long, which version and libraries, every input with its full path and content hash)."""

from __future__ import annotations

import html
from pathlib import Path
from typing import Any

from . import viewers
from .figures import img_tag, png_bytes

CSS = """body{font-family:sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse;font-size:0.9em}
td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}th{background:#eee}td:first-child{text-align:left}
img{max-width:100%;display:block;margin:0.4em 0}.swatch{display:inline-block;width:0.9em;height:0.9em;
border:1px solid #555;vertical-align:middle;margin-right:0.3em}.no{color:#b00;font-weight:bold}
.row{display:flex;flex-wrap:wrap;gap:1em}.note{color:#555;font-size:0.9em}section{margin-top:2em}"""


def page_head(title: str) -> str:
    """The page's doctype, head (title, style sheet) and first heading."""
    e = html.escape
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{e(title)}</title>"
            f"<style>{CSS}</style></head><body>\n<h1>{e(title)}</h1>")


def img(fig, structure: str, kind: str, alt: str) -> str:
    """A figure as an embedded PNG, tagged with its structure and kind (tests and scripts find it)."""
    return img_tag(png_bytes(fig), alt, f'data-structure="{html.escape(structure)}" data-kind="{kind}" ')


def swatch(rgb) -> str:
    r, g, b = viewers.rgb255(rgb)
    return f'<span class="swatch" style="background:rgb({r},{g},{b})"></span>'


def fmt(v, spec="{:.5f}") -> str:
    return "-" if v is None else spec.format(v)


def no(cell: str) -> str:
    """A cell of margins.outputs.tables in HTML: its `NO` in red."""
    return '<span class="no">NO</span>' if cell == "NO" else html.escape(cell)


def table(heads: list[str], rows: list[list[str]], colour: dict | None = None) -> str:
    """Rows of margins.outputs.tables under `heads`; a first cell named in `colour` gets its swatch."""
    e = html.escape
    out = ["<table><tr>" + "".join(f"<th>{e(h)}</th>" for h in heads) + "</tr>"]
    for r in rows:
        first = (swatch(colour[r[0]]) if colour and r[0] in colour else "") + e(r[0])
        out.append("<tr>" + "".join(f"<td>{c}</td>" for c in [first] + [no(c) for c in r[1:]]) + "</tr>")
    return "\n".join(out + ["</table>"])


def structure_layers(view, structures, alpha: float = 0.9) -> list:
    """Each structure's mask in view order with its viewer colour, for the slices (last on top)."""
    return [(view(s.mask), viewers.structure_colour(s.index), alpha, s.name) for s in structures[::-1]]


def provenance(report: Any, doing: str = "planning", file: str = "report.json") -> str:
    """Where a page's figures come from (`doing`: what the runtime was spent on; `file`: the JSON
    whose schema it is): when, how long, which version and libraries, every input with its full
    path and content hash, the error budget's sources. `report`: a PlanReport, VerifyReport or
    TrajectoryReport (each has these fields)."""
    e = html.escape
    rows = "".join(f"<tr><td>{e(role)}</td><td><code>{e(str(Path(v.path).resolve()))}</code></td>"
                   f"<td><code>{e(v.sha256)}</code></td></tr>" for role, v in report.inputs.items())
    sources = "".join(f"<li>{e(src.name)} ({e(src.type)}, {e(src.coupling)}): {e(src.detail)}</li>"
                      for src in report.error_budget.sources)
    libs = ", ".join(f"{e(k)} {e(v or '-')}" for k, v in report.libraries.items())
    return (f"<h2>Provenance</h2><p>Written {e(report.created_utc)} after {report.runtime_s:.1f} s of {e(doing)} "
            f"by margin {e(report.version)} ({e(file)} schema {e(report.schema_version)}); seed {report.seed}. "
            f"Libraries: {libs}.</p><table><tr><th>input</th><th>file</th><th>sha256</th></tr>{rows}</table>"
            f"<p>Error budget <code>{e(report.error_budget.file)}</code>:</p><ul>{sources}</ul>")


def slices_note(window, view, through: str, outline: str, colours: str = "") -> str:
    """What the slices show and how: the CT window, the frame, the layout, the white line."""
    return (f"<p class='note'>CT shown in a {html.escape(window[2])}. Slices through {through}, in the LPS "
            "frame (x towards patient left, y posterior, z superior), in mm with the spacing's true aspect; "
            "radiological layout (patient right on the viewer's left, anterior up in axial views). White line: "
            f"{outline}.{colours}"
            + (" The CT is oblique: views follow the image axes nearest to L, P, S." if view.oblique else "")
            + "</p>")


def verdict_table(rows, colour: dict, heads: list[str], extra) -> str:
    """verify.json's or trajectory.json's structures as the terminal prints them, with their
    confidence; `heads`, `extra(row)`: the check's own columns."""
    from .tables import PRESERVATION, preservation_cells
    cells = [[*c[:4], f"{r.confidence:g}", *c[4:], *extra(r)] for r in rows for c in [preservation_cells(r)]]
    return table([*PRESERVATION[:4], "confidence", *PRESERVATION[4:], *heads], cells, colour)


PASS_NOTE = "pass: the one-sided Clopper-Pearson lower bound at the confidence reaches the wanted preservation."
RISK_NOTE = (" Risk: the share of trials in which drilling that voxel alone damages the structure "
             "(risk_&lt;structure&gt;.nii.gz).")


class CheckScene:
    """What a check's page (verify.html, trajectory.html) draws its slices on: the CT in LPS view
    order and its window, the drilled mask (the plan, the tunnel) under the structures, each
    structure's viewer colour."""

    def __init__(self, case, drilled, drilled_name: str):
        from .slices import LPSView, ct_window
        self.view = LPSView(case.grid)
        self.window = ct_window(case.image)
        self.ct = self.view(case.image)
        self.drilled = self.view(drilled)
        self.masks = [(self.drilled, viewers.TARGET_COLOUR, 0.35, drilled_name)] + structure_layers(self.view,
                                                                                                    case.structures)
        self.colour = {s.name: viewers.structure_colour(s.index) for s in case.structures}

    def opening(self, title: str, intro: str, question: str, report, rows, columns: dict, note: str, through: str,
                outline: str, more: str = "") -> list[str]:
        """The page's top: its head; `intro`, the stream, and the `question` `report.all_passed`
        answers; the verdict table of `rows` with the check's `columns` (heading: cell of a row);
        the notes on the table and on the slices (through what, the white outline's, `more`); the
        report's notes."""
        return [page_head(title), f"<p>{intro} Certified on the trials of the <code>{html.escape(report.stream)}"
                f"</code> stream (seed {report.seed}), which no planning decision has seen. {question}: "
                f"{verdict(report.all_passed, 'yes', 'NO')}.</p>",
                verdict_table(rows, self.colour, list(columns), lambda r: [cell(r) for cell in columns.values()]),
                f"<p class='note'>{PASS_NOTE} {note}</p>",
                slices_note(self.window, self.view, through, outline, more + RISK_NOTE), notes(report.notes)]

    def slices(self, s, mine, centre, lo, hi, **overlays):
        """Structure `s`'s slices (its mask `mine` in view order): the drilled mask's outline in
        white, the structure's in its colour; `overlays`: orthogonal_slices' heat, lines, marks."""
        from .slices import orthogonal_slices
        return orthogonal_slices(self.view, self.ct, self.masks, self.window, centre, lo, hi, always={s.name},
                                 outlines=[(self.drilled, "white"), (mine, self.colour[s.name])], **overlays)

    def section(self, s, *body: str) -> str:
        """One structure's section of the page."""
        e = html.escape
        return "\n".join([f"<section id='structure-{e(s.name)}'><h2>{swatch(self.colour[s.name])}{e(s.name)}</h2>",
                          *body, "</section>"])


def verdict(ok: bool, yes: str, no_: str) -> str:
    return f"<b>{html.escape(yes)}</b>" if ok else f"<span class=no>{html.escape(no_)}</span>"


def notes(items: list[str]) -> str:
    """The report's notes and warnings as a list ('' without any)."""
    return ("<h2>Notes</h2><ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in items) + "</ul>") if items else ""
