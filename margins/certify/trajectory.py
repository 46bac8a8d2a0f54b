"""`margin trajectory`: the certified risk of a straight drill path, and the search for the safest
one (Noble et al., Int J Med Robot 2010, score a cochlear-access path by Monte
Carlo over the drill's positioning error and search for the best).

* The tunnel is the voxelised capsule the burr (radius = diameter / 2) sweeps from the entry to
  the target (`margins.core.tunnel`), verified as a plan (`margins.certify.verify`): every tunnel
  voxel's tip displaced by its own error on each trial, the point-tip hit test. The drill's radius
  is in the tunnel, so the case's `burr_radius_mm` is not added again (a note says so). A drill
  thinner than the voxel diagonal is refused (its voxelised tunnel could miss what it crosses).
* Per structure: preservation on the `verify` stream with the structure's certification trial
  count (estimate, one-sided lower bound at the case's confidence, pass), the tunnel voxels inside
  it, the wall's clearance (smallest distance from the axis to a structure voxel centre, minus the
  radius; <= 0 when the tunnel cuts it) and the risk map. A structure on the drill's line beyond
  the entry (the shaft, out to the image's edge) is not preserved either. A trajectory's **risk
  share** is its worst structure's (1 - lower bound) / (1 - wanted preservation): <= 1 when every
  structure passes.
* `--search RADIUS`: entry candidates on the outer bone surface within RADIUS of the entry, one per
  `step` across the axis, plus the entry as given; the target stays. Three stages on three
  streams: every candidate ranked on `trajectory-rank` (`simulation.trials` trials, the risk share
  of its estimates, ties broken by the larger smallest clearance); the `finalists` best compared on
  `trajectory-select` with the certification's trial counts (risk share of their bounds); the
  chosen one certified on `verify`, which no choice saw - so its bound holds at the stated
  confidence, and its figures are exactly those of `margin trajectory` with its entry alone.
"""

from __future__ import annotations

import numpy as np

from margins.core.exceptions import InputError
from margins.core.tunnel import check_inside, segment_distance, surface_entries, tunnel_mask
from margins.engine.plan import error_model
from margins.outputs.schema import SCHEMA_VERSION, TrajectoryReport

from .verify import STREAM, StructureCheck

RANK_STREAM = "trajectory-rank"
SELECT_STREAM = "trajectory-select"


class TunnelChecker:
    """Every structure of a case made ready for tunnels (their checks, voxel centres, streams). The
    error reach of a structure a robot cannot reach is sized with the case's target as the
    drillable region (`StructureCheck`), the same for every tunnel."""

    def __init__(self, case, model, radius: float):
        self.case, self.model, self.radius = case, model, float(radius)
        self.within = within_radius(radius, case.grid)
        self.checks = [StructureCheck(case, model, s, case.target) for s in case.structures]
        g = case.grid
        self.voxel_idx = [np.argwhere(s.mask) for s in case.structures]
        self.voxels = [g.index_to_physical(i.astype(float)) for i in self.voxel_idx]
        self.band_idx = [np.argwhere(c.band) for c in self.checks]
        self.band_pts = [g.index_to_physical((i + c.crop.lo).astype(float))
                         for i, c in zip(self.band_idx, self.checks, strict=True)]
        self.reach_out = float(np.linalg.norm(np.asarray(g.size) * np.asarray(g.spacing)))
        self._streams: dict = {}

    def reseed(self, seed: int) -> None:
        """Draw every later stream from `seed` (a study of the streams' own spread,
        benchmarks/selection_bias.py); the earlier streams and their culling tables are dropped."""
        for stream in self._streams.values():
            for c in self.checks:
                c.tm.forget(stream)
        self._streams.clear()
        self.model.seed = int(seed)

    def stream(self, name: str, n: int):
        if (name, n) not in self._streams:
            self._streams[(name, n)] = self.model.stream(name, n)
        return self._streams[(name, n)]

    def check(self, entry, target, stream_name: str, trials_of, risk: bool = False) -> dict:
        """Figures of the tunnel entry -> target against every structure (module docstring);
        `trials_of(level)` the trials per structure; with `risk` the crop risk maps as well. A
        structure the drill's line meets beyond the entry (the shaft, out to the image's edge) is
        not preserved either."""
        entry, target = np.asarray(entry, dtype=float), np.asarray(target, dtype=float)
        out = entry + (entry - target) / np.linalg.norm(entry - target) * self.reach_out
        conf = self.case.settings.confidence
        rows, maps = [], {}
        for s, c, vidx, vox, bidx, bpts in zip(self.case.structures, self.checks, self.voxel_idx, self.voxels,
                                               self.band_idx, self.band_pts, strict=True):
            n = trials_of(s.strictest)
            d = segment_distance(vox, entry, target)
            cut = d <= self.within
            inside = int(np.count_nonzero(cut))
            shaft = int(np.count_nonzero(segment_distance(vox, entry, out) <= self.within))
            row = {"name": s.name, "preservation_target": s.strictest, "trials": n, "confidence": conf,
                   "tunnel_voxels_inside": inside, "shaft_voxels_inside": shaft,
                   "wall_clearance_mm": round(float(d.min()) - self.radius, 4)}
            if inside or shaft:
                row.update(preserved=0, estimate=0.0, lower_bound=0.0, passed=False, evaluated_voxels=0,
                           **({"max_voxel_risk": 1.0} if risk else {}))
                sub = np.zeros(c.S.shape, dtype=np.float32)
                sub[tuple((vidx[cut] - c.crop.lo).T)] = 1.0          # the structure's voxels the tunnel cuts
            else:
                idx = bidx[segment_distance(bpts, entry, target) <= self.within]
                figures, sub = c.figures(idx, self.stream(stream_name, n), conf, risk)
                row.update(figures)
            rows.append(row)
            maps[s.name] = (c.crop.slices, sub)
        share = risk_share(rows, "lower_bound")
        doc = {"entry_mm": [float(v) for v in entry], "target_mm": [float(v) for v in target],
               "length_mm": round(float(np.linalg.norm(target - entry)), 4), "stream": stream_name,
               "risk_share": round(float(share), 6), "all_passed": all(r["passed"] for r in rows),
               "worst_structure": max(rows, key=lambda r: risk_share([r], "lower_bound"))["name"] if rows else None,
               "min_clearance_mm": min((r["wall_clearance_mm"] for r in rows), default=None), "structures": rows}
        return (doc, maps) if risk else doc


def within_radius(radius: float, grid) -> float:
    """The radius a voxel centre's distance is compared with: a thousandth of a voxel more, so
    that centres exactly on the wall count whatever the rounding (a symmetric tunnel)."""
    return float(radius) + 1e-3 * min(grid.spacing)


def risk_share(rows: list[dict], key: str) -> float:
    """The worst structure's (1 - figure) / (1 - wanted preservation): <= 1 when every one passes."""
    return max(((1 - r[key]) / (1 - r["preservation_target"]) for r in rows), default=0.0)


def _rank_key(doc: dict, by: str) -> tuple:
    """Smaller risk share first (of the point estimates when ranking, of the bounds after), ties to
    the larger smallest clearance."""
    share = risk_share(doc["structures"], "estimate") if by == "estimate" else doc["risk_share"]
    return (share, -(doc["min_clearance_mm"] if doc["min_clearance_mm"] is not None else 0.0))


def search(checker: TunnelChecker, ct: np.ndarray, entry, target, radius_mm: float, step_mm: float,
           finalists: int, bone_hu: float, progress=None) -> tuple[np.ndarray, dict]:
    """(the chosen entry, the search's figures): every candidate ranked on `trajectory-rank`, the
    `finalists` best compared on `trajectory-select` with the certification's trial counts, the
    one with the smallest risk share chosen. Its certification (the caller's, on `verify`) saw
    none of these choices, so its bound holds at the stated confidence."""
    st = checker.case.settings
    g = checker.case.grid
    blocked = np.zeros(g.size, dtype=bool)
    for s in checker.case.structures:
        blocked |= s.mask
    cands = surface_entries(ct, g, entry, target, radius_mm, step_mm, bone_hu, blocked)
    entry = np.asarray(entry, dtype=float)
    cands = cands[np.linalg.norm(cands - entry, axis=1) >= 0.5 * min(g.spacing)]   # the given entry stands for it
    pts = np.vstack([entry[None], cands])
    ranked = []
    for i, e in enumerate(pts):
        doc = checker.check(e, target, RANK_STREAM, lambda level: st.trials)
        doc.update(candidate=i, given_entry=i == 0)
        ranked.append(doc)
        if progress:
            progress("ranked", i + 1, len(pts))
    ranked.sort(key=lambda d: _rank_key(d, "estimate"))
    final = []
    for k, d in enumerate(ranked[:finalists]):
        if progress:
            progress("comparing", k + 1, min(finalists, len(ranked)))
        doc = checker.check(pts[d["candidate"]], target, SELECT_STREAM, st.validation_count)
        doc.update(candidate=d["candidate"], given_entry=d["given_entry"],
                   rank_estimate_share=round(_rank_key(d, "estimate")[0], 6))
        final.append(doc)
    final.sort(key=lambda d: _rank_key(d, "selection"))
    for r, d in enumerate(final, start=1):
        d["rank"] = r
    info = {"radius_mm": radius_mm, "step_mm": step_mm, "bone_hu": bone_hu, "candidates": len(pts),
            "surface_candidates": len(cands), "rank_stream": RANK_STREAM, "rank_trials": st.trials,
            "select_stream": SELECT_STREAM, "finalists": len(final), "finalists_ranked": final,
            "ranking": [{"candidate": d["candidate"], "entry_mm": d["entry_mm"], "given_entry": d["given_entry"],
                         "estimate_share": round(_rank_key(d, "estimate")[0], 6),
                         "min_clearance_mm": d["min_clearance_mm"],
                         "estimates": {r["name"]: r["estimate"] for r in d["structures"]}} for d in ranked]}
    return pts[final[0]["candidate"]], info


def parse_point(text: str, names: dict | None, source: str, param: str) -> np.ndarray:
    """'X,Y,Z' (mm, LPS) or the name of a point of the points file; `param` names the argument."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) == 3:
        try:
            v = np.array([float(p) for p in parts])
        except ValueError:
            v = None
        if v is not None:
            if not np.all(np.isfinite(v)):
                raise InputError(source, f"{text!r} is not three finite numbers", param=param)
            return v
    if "," in str(text) and str(text) not in (names or {}):        # meant as coordinates, not a name
        given = (f"(the points are: {', '.join(sorted(names))})" if names is not None
                 else "(give the points with {param:points_file})")
        raise InputError(source, f"{text!r} needs X,Y,Z (three numbers, mm, LPS) or the name of a point {given}",
                         param=param)
    if names is None:
        raise InputError(source, f"{text!r} is neither X,Y,Z (mm) nor a name (give the points with "
                                 "{param:points_file})", param=param)
    if str(text) not in names:
        raise InputError(source, f"no point named {text!r} (the points are: {', '.join(sorted(names))})",
                         param=param)
    return np.asarray(names[str(text)], dtype=float)


def read_named_points(points_file) -> dict | None:
    """Names -> LPS points of a markups file (.mrk.json, .fcsv) or points CSV; None without one.
    A name given twice is refused (which point was meant?)."""
    if points_file is None:
        return None
    from margins.core.points import read_points
    try:
        names, pts = read_points(points_file)
    except InputError as exc:
        raise InputError(exc.source, exc.message, exc.field, param="points_file") from None
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise InputError(str(points_file), f"point names given more than once: {', '.join(twice)}",
                         param="points_file")
    return {n: p for n, p in zip(names, pts, strict=True)}


def run_trajectory(path, entry: str, target: str, diameter: float, points_file=None, search_mm: float | None = None,
                   step_mm: float | None = None, finalists: int | None = None, bone_hu: float | None = None,
                   output=None, overrides: dict | None = None, force: bool = False, progress=None) -> TrajectoryReport:
    """`margin trajectory`: the case checked as for planning (output folder `output`, default
    `<case output>-trajectory`), the points and the drill checked, the tunnel (or the search's
    choice) certified on `verify` and written; returns the report (typed: margins.outputs.schema).
    `progress(stage, i, n)`: 'ranked' each searched entry, 'comparing' each finalist,
    'certifying' once before the certification."""
    import time
    from pathlib import Path

    from margins.case.model import beside_output, case_output
    from margins.outputs.folder import check_output_folder
    from margins.outputs.report import provenance_content
    from margins.service import prepare
    start = time.perf_counter()
    path, src = Path(path), str(path)
    _check_options(src, diameter, search_mm, step_mm, finalists, bone_hu)
    names = read_named_points(points_file)
    a = parse_point(entry, names, src, "entry")
    b = parse_point(target, names, src, "target")
    if output is None:
        output = beside_output(case_output(path), "trajectory")
    if points_file is not None:          # --force must not replace the folder that holds the points
        check_output_folder(Path(output), {"points": Path(points_file)}, True, src)
    # the tunnel holds the drill's radius: the hit test adds none (every check of prepare sees that)
    case = prepare(path, Path(output), {**(overrides or {}), "burr_radius_mm": 0.0}, force)
    burr = case.spec.simulation.burr_radius_mm
    notes = list(case.notes)
    a = check_inside(case.grid, a, src, "entry")
    b = check_inside(case.grid, b, src, "target")
    if np.linalg.norm(b - a) < min(case.grid.spacing):
        raise InputError(src, "the entry and the target are the same point", param="entry")
    radius, h = diameter / 2, max(case.grid.spacing)
    if diameter < np.sqrt(3) * h:
        raise InputError(src, f"a {diameter:g} mm drill is thinner than the CT's voxel diagonal ({np.sqrt(3) * h:.3g} "
                              "mm): its voxelised tunnel could miss a structure it crosses", param="diameter")
    if burr:
        notes.append(f"the tunnel holds the drill's radius ({radius:g} mm); the case's burr_radius_mm "
                     f"({burr:g} mm) is not added to it")
    if diameter < 4 * h:
        notes.append(f"the drill ({diameter:g} mm) is less than four voxels ({h:g} mm) across: the voxelised "
                     "tunnel's wall is coarse")
    model = error_model(case)
    checker = TunnelChecker(case, model, radius)
    report = {"schema_version": SCHEMA_VERSION, "case": case.name, "diameter_mm": diameter, "seed": case.settings.seed,
              "stream": STREAM}
    if search_mm is not None:
        step = step_mm if step_mm is not None else max(0.25, 2 * h)
        a, info = search(checker, case.image, a, b, search_mm, step, finalists or 5,
                         300.0 if bone_hu is None else bone_hu, progress)
        if not info["surface_candidates"]:
            notes.append(f"the search found no bone surface (HU >= {info['bone_hu']:g}, clear outward) within "
                         f"{search_mm:g} mm of the entry: only the given entry was checked")
        report["search"] = info
    if progress:
        progress("certifying", 1, 1)
    best, maps = checker.check(a, b, STREAM, case.settings.validation_count, risk=True)
    if search_mm is not None:
        best.update({k: info["finalists_ranked"][0][k] for k in ("candidate", "given_entry", "rank")})
    tunnel = tunnel_mask(case.grid, a, b, checker.within)
    report.update(trajectory=best, tunnel_voxels=int(tunnel.sum()),
                  tunnel_volume_mm3=round(float(tunnel.sum() * case.grid.voxel_volume_mm3), 3),
                  all_passed=best["all_passed"], notes=notes, output=str(case.output))
    inputs = {**case.inputs, **({"points": Path(points_file).resolve()} if points_file is not None else {})}
    report.update(provenance_content(case, inputs, time.perf_counter() - start))
    typed = TrajectoryReport.model_validate(report)
    write_trajectory(typed, maps, tunnel, case)
    return typed


def _check_options(src: str, diameter, search_mm, step_mm, finalists, bone_hu) -> None:
    """The numbers of the command line, before anything is read (InputError naming the option)."""
    for value, param, what in ((diameter, "diameter", "the drill's diameter"), (search_mm, "search_mm",
                               "the search radius"), (step_mm, "step_mm", "the search step")):
        if value is not None and not (np.isfinite(value) and value > 0):
            raise InputError(src, f"{what} must be > 0 mm, not {value:g}", param=param)
    if bone_hu is not None and not np.isfinite(bone_hu):
        raise InputError(src, f"the bone threshold must be a finite HU value, not {bone_hu:g}", param="bone_hu")
    if search_mm is None:
        for value, param in ((step_mm, "step_mm"), (finalists, "finalists"), (bone_hu, "bone_hu")):
            if value is not None:
                raise InputError(src, f"{{param:{param}}} sets the search: it needs {{param:search_mm}} RADIUS_MM",
                                 param=param)


def write_trajectory(report: TrajectoryReport, maps: dict, tunnel: np.ndarray, case) -> None:
    """trajectory.json, trajectory.html (margins.outputs.trajectoryhtml), tunnel.nii.gz,
    trajectory.mrk.json (a 3D Slicer line) and the risk maps into the case's output folder."""
    from margins.core.markups import write_mrk_json
    from margins.io.images import write_image
    from margins.outputs.trajectoryhtml import render_trajectory_html

    from .verify import write_verification

    def extra(tmp):
        write_image(tmp / "tunnel.nii.gz", tunnel.astype(np.uint8), case.grid, "the drill's tunnel")
        t = report.trajectory
        write_mrk_json(tmp / "trajectory.mrk.json", [t.entry_mm, t.target_mm], ["entry", "target"], kind="Line")
        (tmp / "trajectory.html").write_text(render_trajectory_html(case, tunnel, report, maps), encoding="utf-8")
    write_verification(report, maps, case.output, case.grid, "trajectory.json", extra)
