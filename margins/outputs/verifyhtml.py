"""`verify.html`: a self-contained picture of `margin verify`'s check of a plan, written beside
verify.json (one page, figures embedded as PNG: margins.outputs.figures).

On top the verdict: the plan, and per structure the certified preservation of drilling every
plan voxel - wanted level, estimate, lower bound, its confidence, pass, trials, the plan's
closest approach and its voxels inside the structure (verify.json's figures, as the terminal
prints them). Then per structure orthogonal slices (margins.outputs.slices) through the plan
voxel of highest risk to it (its risk map's maximum: where the plan most needs trimming; a
structure no plan voxel can damage: its voxel nearest its centroid), the plan and the
structures overlaid, the risk map on a colour scale, the plan's outline in white. The notes,
and the Provenance section of report.html.
"""

from __future__ import annotations

import html

import numpy as np

from .pageparts import CheckScene, img, provenance, verdict
from .schema import VerifiedStructure, VerifyReport
from .slices import LPSView, centre_voxel


def risk_volume(grid, box, sub) -> np.ndarray:
    """A risk map (crop slices, crop array, as verify returns it) on the whole grid."""
    out = np.zeros(grid.size, dtype=np.float32)
    out[box] = sub
    return out


def risk_centre(view: LPSView, mask_l: np.ndarray, risk_l: np.ndarray) -> tuple[np.ndarray, bool]:
    """(view voxel, is it the highest-risk one): the risk map's maximum (of voxels tied there, the
    one nearest their centroid: a plan through the structure ties all it cuts at 1), else the
    structure's voxel nearest its centroid."""
    top = float(risk_l.max())
    if top > 0:
        return centre_voxel(risk_l >= top), True
    return centre_voxel(mask_l), False


def structure_text(r: VerifiedStructure) -> str:
    """What verify.json says of one structure, in words."""
    inside = (f"; <span class=no>{r.plan_voxels_inside} plan voxels lie inside it</span>: drilled in every "
              "trial, it is never preserved" if r.plan_voxels_inside else "")
    return (f"<p>wanted {r.preservation_target}; estimate {r.estimate:.5f} ({r.preserved} of {r.trials} trials "
            f"preserved), lower bound {r.lower_bound:.5f} at {r.confidence:g}: "
            f"{verdict(r.passed, 'passes', 'does NOT pass')}; {r.evaluated_voxels} plan voxels within its error "
            f"reach evaluated (beyond it a voxel counts as safe); the plan's closest voxel centre "
            f"{r.closest_mm:.2f} mm from its voxels{inside}; the highest share of trials one plan voxel alone "
            f"damages it in: {r.max_voxel_risk:.6f}.</p>")


def render_verify_html(case, plan: np.ndarray, report: VerifyReport, maps: dict) -> str:
    """The whole page as one string; `maps`: the risk maps by structure name (crop slices, crop array)."""
    scene = CheckScene(case, plan, "plan")
    view = scene.view
    parts = scene.opening(
        f"Plan verified: {report.case}",
        f"The plan: {html.escape(report.plan)}; {report.plan_voxels} voxels ({report.plan_volume_mm3:.1f} mm³), each "
        "drilled in every trial.", "Every structure is preserved as wanted", report, report.structures,
        {"closest mm": lambda r: f"{r.closest_mm:.2f}", "voxels inside": lambda r: f"{r.plan_voxels_inside}"},
        "closest: the plan's closest voxel centre to the structure's (mm).",
        "the plan voxel of highest risk to the structure (without one: the structure voxel nearest its centroid)",
        "outline of the plan")
    rows = {r.name: r for r in report.structures}
    for s in case.structures:
        r = rows[s.name]
        mine = view(s.mask)
        risk_l = view(risk_volume(case.grid, *maps[s.name]))
        centre, risky = risk_centre(view, mine, risk_l)
        lo, hi = view.box(mine, [centre])
        marks = [(view.point(centre), "X", "cyan", f"plan voxel of highest risk ({r.max_voxel_risk:.6f})")] \
            if risky else []
        fig = scene.slices(s, mine, centre, lo, hi, heat=(risk_l, f"risk to {s.name}"), marks=marks)
        parts.append(scene.section(s, structure_text(r),
                                   img(fig, s.name, "slices", f"{s.name}: axial, coronal and sagittal slices")))
    parts.append(provenance(report, "verification", "verify.json"))
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
