"""The plan's summary tables, once: report.md, report.html and the terminal render the same
headings and cells (every level of nested margins and its penalty, one wording and one unit for
the target).

* **target spared mm³**: the target's bone a structure's margin (and the structure) keeps from the
  drill - the target volume inside them; "-" when the case has no target. The case's total (the
  target before and after the margins) is one line under the table.
* nested levels (`preservation: [0.9, 0.99]`): one row per level, then each structure's penalty
  eta = sum_k w_k P(level k violated) (Haidegger 2019, eq. 25).
* **thickness**: the distance to the structure of the drillable voxels that
  bound the margin (its final shell). The thickness map gives each margin voxel its nearest
  bounding voxel's figure, so its maximum can be lower (a bounding voxel nearest to no margin
  voxel): THICKNESS_NOTE says so under every table, with the map's own min / median / max.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .schema import PlanReport, Thickness, Validation

if TYPE_CHECKING:
    from .schema import TrajectorySearch, TunnelStructure, VerifiedStructure

SUMMARY = ["structure", "wanted", "in-sample", "independent (lower bound, trials)", "certified", "margin mm³",
           "thickness min / median / max mm", "target spared mm³", "iterations"]
LEVELS = ["structure", "level", "wanted", "in-sample", "independent (lower bound, trials)", "certified",
          "margin mm³", "thickness min / median / max mm", "iterations"]


def _independent(v: Validation | None) -> str:
    return f"{v.estimate:.5f} ({v.lower_bound:.5f}, {v.trials})" if v else "-"


def _thickness(t: Thickness) -> str:
    return f"{t.min:.2f} / {t.median:.2f} / {t.max:.2f}"


def summary_rows(rep: PlanReport) -> list[list[str]]:
    """One row per structure under SUMMARY (its strictest level)."""
    has_target = rep.target is not None

    def wanted(s):          # an inner level failed: the figures are of the last level grown
        shown = s.shown_level
        return f"{s.preservation_target}" + (f" (figures: {shown})" if shown not in (None, s.preservation_target)
                                             else "")
    return [[s.name, wanted(s), f"{s.preservation_estimate:.5f}",
             _independent(s.validation), "yes" if s.certified else "NO", f"{s.margin_volume_mm3:.2f}",
             _thickness(s.thickness_mm), f"{s.target_overlap_mm3:.2f}" if has_target else "-",
             f"{s.iterations}"] for s in rep.structures]


def level_rows(rep: PlanReport) -> list[list[str]]:
    """One row per level of every structure with nested levels, under LEVELS; [] without."""
    rows = []
    for s in rep.structures:
        for lv in s.levels or []:
            if not lv.grown:
                rows.append([s.name, f"{lv.level}", f"{lv.preservation_target}", "-", "not grown (an inner "
                             "level failed)", "NO", "-", "-", "-"])
                continue
            assert lv.thickness_mm is not None       # a grown level has every figure
            rows.append([s.name, f"{lv.level}", f"{lv.preservation_target}", f"{lv.preservation_estimate:.5f}",
                         _independent(lv.validation), "yes" if lv.certified else "NO",
                         f"{lv.margin_volume_mm3:.2f}", _thickness(lv.thickness_mm), f"{lv.iterations}"])
    return rows


def penalty_lines(rep: PlanReport) -> list[str]:
    """Each nested structure's penalty eta, in words."""
    out = []
    for s in rep.structures:
        pen = s.penalty
        if not pen:
            continue
        missing = pen.levels_not_grown
        out.append(f"{s.name}: penalty eta = {pen.eta:.4g}" + (" at least" if missing else "") +
                   f" (sum of weight x probability that a level is violated, weights "
                   f"{', '.join(f'{w:g}' for w in pen.weights)}; Haidegger 2019, eq. 25)" +
                   (f"; level {', '.join(map(str, missing))} not grown: counted at the last grown level's "
                    "estimate, which it is violated at least as often as" if missing else ""))
    return out


def target_line(rep: PlanReport) -> str | None:
    """The case's target before and after the margins, or None without a target."""
    t = rep.target
    if t is None:
        return None
    return (f"Target: {t.voxels_before} voxels before the margins, {t.voxels_after} after: "
            f"{t.removed_mm3:.2f} mm³ ({t.removed_voxels} voxels) spared by the structures and margins.")


THICKNESS_NOTE = ("Thickness: the distance to the structure of the drillable voxels that bound the margin. "
                  "thickness_<name>.nii.gz gives each margin voxel its nearest bounding voxel's figure, so its "
                  "range can be narrower: ")


def thickness_note(rep: PlanReport) -> str:
    """THICKNESS_NOTE with each structure's map range."""
    return THICKNESS_NOTE + "; ".join(f"{s.name} {_thickness(s.thickness_map_mm)} mm" for s in rep.structures) + "."


# verify.json and trajectory.json: the terminal and verify.html / trajectory.html print these cells.
PRESERVATION = ["structure", "wanted", "estimate", "lower bound", "pass", "trials"]
FINALISTS = ["rank", "entry (mm, LPS)", "risk share", "pass", "worst structure", "lower bound", "clearance mm"]


def preservation_cells(r: VerifiedStructure | TunnelStructure) -> list[str]:
    """A checked structure's figures under PRESERVATION."""
    return [r.name, f"{r.preservation_target}", f"{r.estimate:.5f}", f"{r.lower_bound:.5f}",
            "yes" if r.passed else "NO", f"{r.trials}"]


def xyz(p) -> str:
    """A point (mm) as the tables print it."""
    return ", ".join(f"{v:.2f}" for v in p)


def tunnel_inside(r: TunnelStructure) -> str:
    """The structure's voxels the tunnel cuts, and those its line meets beyond the entry."""
    return f"{r.tunnel_voxels_inside}" + (f" + {r.shaft_voxels_inside} on the line outside" if r.shaft_voxels_inside
                                          else "")


def finalist_rows(sr: TrajectorySearch) -> list[list[str]]:
    """The search's finalists under FINALISTS, in their order (rank 1: chosen)."""
    rows = []
    for d in sr.finalists_ranked:
        worst = next(r for r in d.structures if r.name == d.worst_structure)
        rows.append([str(d.rank), xyz(d.entry_mm) + (" (given)" if d.given_entry else ""), f"{d.risk_share:.3f}",
                     "yes" if d.all_passed else "NO", worst.name, f"{worst.lower_bound:.5f}",
                     f"{d.min_clearance_mm:.2f}"])
    return rows


def markdown_table(heads: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    out += ["| " + " | ".join(("**NO**" if c == "NO" else c) for c in r) + " |" for r in rows]
    return out
