"""Per-structure paragraphs of report.html that say in words what report.json holds: the
uniform-margin comparison (margins.engine.uniform) and the budget's calibration check."""

from __future__ import annotations

from .schema import StructureReport


def structure_paragraphs(rs: StructureReport) -> str:
    """The structure's uniform-margin comparison and calibration check, as in report.md."""
    out = []
    u = rs.uniform_margin
    if u:
        same, eq = u.same_preservation, u.equal_volume
        first = (f"the thinnest uniform margin certifying {u.level} on the same {u.trials} trials is "
                 f"{same.thickness_mm:.2f} mm ({same.volume_mm3:.1f} mm³ against this margin's "
                 f"{u.variable_margin_mm3(rs):.1f} mm³; {same.target_removed_beyond_ours_mm3:.1f} mm³ more of the "
                 "target left undrilled)" if same else f"no uniform margin within the error reach certifies {u.level}")
        verdict = "reaches" if eq.reaches else "<span class=no>does not reach</span>"
        out.append(f"<p><b>Against a uniform margin</b>: {first}; a uniform margin of this margin's volume "
                   f"({eq.thickness_mm:.2f} mm) preserves {eq.estimate:.5f} (lower bound "
                   f"{eq.lower_bound:.5f}): {verdict} it.</p>")
    cal = rs.calibration
    if cal:
        lo, hi = cal.range_mm
        if cal.mean_error_mm is None:
            out.append(f"<p><span class=no>Calibration</span>: outside the robot's workspace, not covered by the "
                       f"budget's calibrated {lo:g}-{hi:g} mm.</p>")
        else:
            where = "within" if cal.within else "<span class=no>outside</span>"
            out.append(f"<p>Calibration: mean tip error {cal.mean_error_mm:.3f} mm, {where} the budget's "
                       f"calibrated {lo:g}-{hi:g} mm.</p>")
    return "".join(out)
