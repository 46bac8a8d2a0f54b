"""`margin sensitivity`: which error source drives the margins.

The case is loaded once and re-planned per variant of its error budget:

* ``all``            every source (the reference),
* ``without <s>``    every source but s, for each source s (when the budget has more than one),
* ``<s> only``       s alone, for each source s (when the budget has more than one),
* ``as given``       with ``--scale``: the budget before scaling, for comparison.

Every variant keeps the random numbers of the sources it keeps (`ErrorModel.source_ids` are the
sources' budget indices), so differences between variants are differences of the budget, not of
the draws; those draws are made once and kept for every variant (`DrawMemo`). Each variant is a
full plan of the case (`margins.engine.plan.run_plan`, with the variant's error model) with
certification as the case asks; by default with fewer decision trials than `plan`
(`DEFAULT_TRIALS`, at most the case's own); the validation trials follow the usual rule
(50 / (1 - P*) by default).

Effect of a source: the drop in total margin volume (over every structure) when it is removed;
sources are ranked by it (ties: the margin volume it needs alone), and the first is the dominant
source. ``--scale SOURCE=FACTOR`` is a what-if: the source (by name, else by type) has its
displacement multiplied by FACTOR (`ScaledSource`), in every variant.
"""

from __future__ import annotations

import html
import json
import math
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from errormodels.base import ErrorSource, PointTerm
from margins.core.exceptions import InputError, suggest
from margins.engine.errormodel import DrawMemo, ErrorModel
from margins.engine.plan import error_model, run_plan
from margins.outputs.figures import img_tag, png_bytes
from margins.outputs.folder import atomic_folder

DEFAULT_TRIALS = 5000
RESULT_FILES = ("sensitivity.html", "sensitivity.json")


# --- what-if: a scaled source ----------------------------------------------------------------

class ScaledSource(ErrorSource):
    """Another source with its displacement multiplied by `factor`: the shared draws theta, the
    per-point scales L and the boundary shift are scaled; the random numbers stay the inner
    source's. Works for every source type (only the `ErrorSource` interface is used)."""

    def __init__(self, inner: ErrorSource, factor: float):
        self.inner = inner
        self.factor = float(factor)
        self.config = inner.config
        self.context = inner.context
        self.name = inner.name
        self.type_name = inner.type_name
        self.shared_dim = inner.shared_dim
        self.has_point_terms = inner.has_point_terms
        self.has_boundary_shift = inner.has_boundary_shift
        self.has_mount = inner.has_mount
        self.costly_form = inner.costly_form

    def draw_shared(self, rng, n_trials):
        return self.factor * np.asarray(self.inner.draw_shared(rng, n_trials), dtype=float)

    def shared_sensitivity(self, points):
        return self.inner.shared_sensitivity(points)

    def point_terms(self, points):
        return [PointTerm(t.family, t.L * self.factor) for t in self.inner.point_terms(points)]

    def point_layout(self):
        return self.inner.point_layout()

    def components(self):
        return self.inner.components()

    def evaluable(self, points):
        return self.inner.evaluable(points)

    def mount_arms(self, points):
        arms = np.array(self.inner.mount_arms(points), dtype=float)
        arms[:, 3] *= self.factor          # the force scaled: the mount part scales with it
        return arms

    def mount_compliances(self, theta):
        """The inner source's S_k, from its own (unscaled) draws."""
        if self.factor == 0.0:
            return np.zeros((np.shape(theta)[0], 6, 6))
        return self.inner.mount_compliances(np.asarray(theta) / self.factor)

    def envelope(self):
        return self.inner.envelope()

    @property
    def mount_axes(self):
        return self.inner.mount_axes

    def draw_boundary_shift(self, rng, n_trials):
        return self.factor * np.asarray(self.inner.draw_boundary_shift(rng, n_trials), dtype=float)

    def exact_displacement(self, points, theta, xi):
        if self.factor == 0.0:
            return np.zeros((np.shape(theta)[0], len(points), 3))
        return self.factor * self.inner.exact_displacement(points, np.asarray(theta) / self.factor, xi)

    def describe(self):
        return f"{self.inner.describe()} (x {self.factor:g})"


def default_output(case) -> Path:
    """Where `margin sensitivity` writes without --output: beside the plan's folder, `<name>-sensitivity`."""
    from margins.case.model import beside_output
    return beside_output(case.output, "sensitivity")


def parse_scales(scales: list[str] | None, sources: list[ErrorSource], where: str) -> dict[int, float]:
    """`SOURCE=FACTOR` items -> {budget index: factor}. SOURCE is a source's name, else its type
    (every source of that type)."""
    out: dict[int, float] = {}
    for item in scales or []:
        if "=" not in item:
            raise InputError(where, f"'{item}': use SOURCE=FACTOR (e.g. registration=0.5)", param="scales")
        key, value = (v.strip() for v in item.rsplit("=", 1))
        try:
            factor = float(value)
        except ValueError:
            raise InputError(where, f"'{item}': FACTOR '{value}' is not a number", param="scales") from None
        if not math.isfinite(factor) or factor < 0:
            raise InputError(where, f"'{item}': FACTOR must be a finite number >= 0", param="scales")
        hit = [i for i, s in enumerate(sources) if s.name == key] or \
              [i for i, s in enumerate(sources) if s.type_name == key]
        if not hit:
            names = [s.name for s in sources] + [s.type_name for s in sources]
            raise InputError(where, f"no error source named '{key}'{suggest(key, names)}; sources: "
                                    + ", ".join(f"{s.name} ({s.type_name})" for s in sources), param="scales")
        for i in hit:
            out[i] = out.get(i, 1.0) * factor
    return out


# --- variants ----------------------------------------------------------------------------------

@dataclass
class Variant:
    key: str
    label: str
    kind: str                 # all | without | only | as_given
    source: str | None
    keep: list[int]
    scaled: bool = True


def variants(names: list[str], scaled: bool) -> list[Variant]:
    n = len(names)
    out = [Variant("all", "all sources", "all", None, list(range(n)))]
    if n > 1:
        out += [Variant(f"without:{nm}", f"without {nm}", "without", nm, [j for j in range(n) if j != i])
                for i, nm in enumerate(names)]
        out += [Variant(f"only:{nm}", f"{nm} only", "only", nm, [i]) for i, nm in enumerate(names)]
    if scaled:
        out.append(Variant("as_given", "all sources, unscaled", "as_given", None, list(range(n)), False))
    return out


def plan_structures(case, model: ErrorModel, settings) -> list[dict]:
    """Plan the case under `model` (`run_plan`); figures per structure."""
    vv = case.grid.voxel_volume_mm3
    rows = []
    for p in run_plan(case, model=model, settings=settings).structures:
        s, res, values = p.structure, p.result, p.thickness_values
        v = res.validation
        n = int(res.margin.sum())
        rows.append({"structure": s.name, "preservation_target": s.strictest,
                     "margin_voxels": n, "margin_volume_mm3": round(n * vv, 4),
                     "thickness_max_mm": round(float(values.max()), 4) if len(values) else 0.0,
                     "thickness_median_mm": round(float(np.median(values)), 4) if len(values) else 0.0,
                     "certified": bool(res.certified),
                     "estimate": None if v is None else round(float(v.estimate), 6),
                     "lower_bound": None if v is None else round(float(v.lower_bound), 6),
                     "iterations": int(res.iterations), "runtime_s": round(res.timings["total_s"], 2)})
    return rows


def run_sensitivity(case, scales: dict[int, float] | None = None, trials: int | None = None,
                    progress=None) -> dict:
    """Every variant's margins; the effect ranking; the dominant source. `trials` (a command-line
    option) is validated like the case's `simulation.trials`."""
    scales = dict(scales or {})
    base = list(case.budget.sources)
    scaled_src = [ScaledSource(s, scales[i]) if i in scales else s for i, s in enumerate(base)]
    names = [s.name for s in base]
    n_trials = int(trials) if trials else min(case.settings.trials, DEFAULT_TRIALS)
    settings = case.settings.merged(str(case.path), trials=n_trials, compare_uniform=False)   # not reported here
    t_all = time.perf_counter()
    out_variants = []
    todo = variants(names, bool(scales))
    draws = DrawMemo()              # a source's stream draws serve every variant that keeps it
    for k, var in enumerate(todo):
        srcs = scaled_src if var.scaled else base
        model = error_model(case, var.keep, settings, srcs, draws)
        if progress:
            progress(k, len(todo), var.label, None)
        t0 = time.perf_counter()
        rows = plan_structures(case, model, settings)
        dt = time.perf_counter() - t0
        if progress:
            progress(k, len(todo), var.label, dt)
        out_variants.append({"key": var.key, "label": var.label, "kind": var.kind, "source": var.source,
                             "sources": [names[i] for i in var.keep], "runtime_s": round(dt, 2),
                             "total_margin_mm3": round(sum(r["margin_volume_mm3"] for r in rows), 4),
                             "structures": rows})
    result = {"case": case.name, "trials": n_trials, "seed": settings.seed,
              "validation_trials": settings.validation_trials, "certify": settings.certify,
              "sources": [{"name": s.name, "type": s.type_name, "coupling": s.coupling,
                           "scale": scales.get(i, 1.0)} for i, s in enumerate(base)],
              "variants": out_variants}
    result.update(effects(result))
    result["runtime_s"] = round(time.perf_counter() - t_all, 2)
    return result


def effects(result: dict) -> dict:
    """Per source: margin volume dropped when it is removed (total and per structure) and the
    margin it needs alone; the ranking (largest drop first) and the dominant source."""
    by_key = {v["key"]: v for v in result["variants"]}
    ref = by_key["all"]
    structures = [r["structure"] for r in ref["structures"]]
    rows = []
    for src in result["sources"]:
        nm = src["name"]
        wo, alone = by_key.get(f"without:{nm}"), by_key.get(f"only:{nm}")
        if wo is None:          # a single source: removing it removes every margin
            drop = {r["structure"]: r["margin_volume_mm3"] for r in ref["structures"]}
            alone_v = dict(drop)
        else:
            drop = {a["structure"]: round(a["margin_volume_mm3"] - b["margin_volume_mm3"], 4)
                    for a, b in zip(ref["structures"], wo["structures"], strict=True)}
            alone_v = {r["structure"]: r["margin_volume_mm3"] for r in alone["structures"]}
        rows.append({"source": nm, "type": src["type"], "scale": src["scale"],
                     "drop_when_removed_mm3": round(sum(drop.values()), 4),
                     "drop_when_removed_share": (round(sum(drop.values()) / ref["total_margin_mm3"], 4)
                                                 if ref["total_margin_mm3"] > 0 else None),
                     "alone_margin_mm3": round(sum(alone_v.values()), 4),
                     "per_structure": {s: {"drop_when_removed_mm3": drop[s], "alone_margin_mm3": alone_v[s]}
                                       for s in structures}})
    rows.sort(key=lambda r: (-r["drop_when_removed_mm3"], -r["alone_margin_mm3"], r["source"]))
    for i, r in enumerate(rows):
        r["rank"] = i + 1
    per_structure = {}
    for s in structures:
        order = sorted(rows, key=lambda r: (-r["per_structure"][s]["drop_when_removed_mm3"],
                                            -r["per_structure"][s]["alone_margin_mm3"], r["source"]))
        per_structure[s] = order[0]["source"]
    alone_rank = sorted(rows, key=lambda r: (-r["alone_margin_mm3"], r["source"]))
    return {"effects": rows, "dominant_source": rows[0]["source"] if rows else None,
            "dominant_alone": alone_rank[0]["source"] if alone_rank else None,
            "dominant_per_structure": per_structure}


# --- output -------------------------------------------------------------------------------------

def ranked_rows(result: dict, structure: str) -> list[dict]:
    """The variants' rows for one structure: reference first, then removals by effect (largest
    drop first), then single sources by margin (largest first), then the unscaled budget."""
    ref_v = None
    rows = []
    for v in result["variants"]:
        r = next(x for x in v["structures"] if x["structure"] == structure)
        rows.append((v, r))
        if v["kind"] == "all":
            ref_v = r["margin_volume_mm3"]
    order = {"all": 0, "without": 1, "only": 2, "as_given": 3}
    rows.sort(key=lambda vr: (order[vr[0]["kind"]],
                              vr[1]["margin_volume_mm3"] if vr[0]["kind"] == "without"
                              else -vr[1]["margin_volume_mm3"]))
    return [{"variant": v["label"], "kind": v["kind"], **r,
             "change_mm3": round(r["margin_volume_mm3"] - ref_v, 4)} for v, r in rows]


def chart(result: dict):
    """Grouped bars: margin volume per structure and variant; and the effect of each source, its
    two bars side by side (neither hides the other)."""
    from margins.outputs.figures import new_figure
    var = result["variants"]
    structures = [r["structure"] for r in var[0]["structures"]]
    fig = new_figure(12, 4.4)
    gs = fig.add_gridspec(1, 2, width_ratios=[2.2, 1], left=0.06, right=0.99, bottom=0.42, top=0.86, wspace=0.3)
    ax = fig.add_subplot(gs[0, 0])
    import matplotlib
    cmap = matplotlib.colormaps["tab20"]
    w = 0.8 / len(var)
    x = np.arange(len(structures))
    for k, v in enumerate(var):
        vals = [r["margin_volume_mm3"] for r in v["structures"]]
        si = next((i for i, s in enumerate(result["sources"]) if s["name"] == v["source"]), 0)
        colour = {"all": "black", "as_given": "0.6"}.get(v["kind"]) or \
            cmap((2 * si + (v["kind"] == "only")) % 20)        # per source: removed dark, alone light
        ax.bar(x + (k - (len(var) - 1) / 2) * w, vals, w, label=v["label"], color=colour)
    ax.set_xticks(x)
    ax.set_xticklabels(structures, fontsize=8, rotation=15)
    ax.set_ylabel("margin volume (mm³)", fontsize=9)
    ax.set_title("margin volume per structure and error budget", fontsize=10)
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.22), frameon=False)   # over no bar
    ax.tick_params(labelsize=8)
    ax2 = fig.add_subplot(gs[0, 1])
    eff = result["effects"]
    y = np.arange(len(eff))[::-1]
    ax2.barh(y + 0.19, [e["drop_when_removed_mm3"] for e in eff], height=0.36, color="tab:red",
             label="drop when removed")
    ax2.barh(y - 0.19, [e["alone_margin_mm3"] for e in eff], height=0.36, color="tab:blue", label="margin alone")
    ax2.set_yticks(y)
    ax2.set_yticklabels([e["source"] for e in eff])
    ax2.set_xlabel("total margin volume (mm³)", fontsize=9)
    ax2.set_title(textwrap.fill(f"effect of each source (dominant: {result['dominant_source']})", 40), fontsize=10)
    ax2.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, frameon=False)   # over no bar
    ax2.tick_params(labelsize=8)
    return fig


def percent(share: float) -> str:
    """'12 %': a share in whole percent, never '-0 %' (a drop of -0.3 % is 0 %)."""
    return f"{round(100 * share) + 0} %"


def render_html(result: dict) -> str:
    e = html.escape
    parts = ["<!DOCTYPE html><html><head><meta charset='utf-8'>",
             f"<title>Sensitivity: {e(result['case'])}</title><style>body{{font-family:sans-serif;margin:1.5em}}"
             "table{border-collapse:collapse;font-size:0.9em;margin-bottom:1em}td,th{border:1px solid #bbb;"
             "padding:3px 7px;text-align:right}th{background:#eee}td:first-child{text-align:left}"
             "img{max-width:100%}</style></head><body>",
             f"<h1>Sensitivity of the margins: {e(result['case'])}</h1>",
             f"<p>Dominant error source: <b>{e(str(result['dominant_source']))}</b> (largest drop in total "
             f"margin volume when removed). {result['trials']} decision trials per stream per variant, seed "
             f"{result['seed']}, certification {'on' if result['certify'] else 'off'}.</p>",
             img_tag(png_bytes(chart(result)), "sensitivity chart"),
             "<h2>Sources, ranked by effect</h2><table><tr><th>rank</th><th>source</th><th>type</th>"
             "<th>scale</th><th>drop when removed mm³</th><th>share</th><th>margin alone mm³</th></tr>"]
    for r in result["effects"]:
        share = "-" if r["drop_when_removed_share"] is None else percent(r["drop_when_removed_share"])
        parts.append(f"<tr><td>{r['rank']}</td><td>{e(r['source'])}</td><td>{e(r['type'])}</td>"
                     f"<td>{r['scale']:g}</td><td>{r['drop_when_removed_mm3']:.2f}</td><td>{share}</td>"
                     f"<td>{r['alone_margin_mm3']:.2f}</td></tr>")
    parts.append("</table>")
    for s in [r["structure"] for r in result["variants"][0]["structures"]]:
        parts.append(f"<h2>{e(s)}</h2><p>dominant here: {e(result['dominant_per_structure'][s])}</p>"
                     "<table><tr><th>budget</th><th>margin mm³</th><th>change mm³</th>"
                     "<th>max thickness mm</th><th>median thickness mm</th><th>certified</th>"
                     "<th>estimate</th><th>95 % lower bound</th><th>iterations</th></tr>")
        for r in ranked_rows(result, s):
            parts.append(f"<tr><td>{e(r['variant'])}</td><td>{r['margin_volume_mm3']:.2f}</td>"
                         f"<td>{r['change_mm3']:+.2f}</td><td>{r['thickness_max_mm']:.2f}</td>"
                         f"<td>{r['thickness_median_mm']:.2f}</td><td>{'yes' if r['certified'] else 'NO'}</td>"
                         f"<td>{r['estimate'] if r['estimate'] is not None else '-'}</td>"
                         f"<td>{r['lower_bound'] if r['lower_bound'] is not None else '-'}</td>"
                         f"<td>{r['iterations']}</td></tr>")
        parts.append("</table>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def write_sensitivity(result: dict, out: Path) -> None:
    """sensitivity.html and sensitivity.json into `out`, atomically (like plan outputs)."""
    with atomic_folder(out) as tmp:
        (tmp / "sensitivity.json").write_text(json.dumps(result, indent=2) + "\n")
        (tmp / "sensitivity.html").write_text(render_html(result), encoding="utf-8")


def sensitivity_case(path: Path, scales: list[str] | None = None, trials: int | None = None, seed: int | None = None,
                     output: Path | None = None, force: bool = False, progress=None) -> tuple[dict, Path]:
    """`margin sensitivity`: the case checked as for planning (`prepare`: its inputs, the output
    folder, the memory and the sources' linearisation, with the trials the variants run with),
    the what-if `scales` (SOURCE=FACTOR) parsed, every variant planned and sensitivity.json / .html
    written into `output` (default: beside the plan's folder). (result, folder); InputError
    before any long work."""
    from margins.case.model import beside_output, case_output, case_spec
    from margins.service import prepare
    path = Path(path)
    folder = Path(output) if output is not None else beside_output(case_output(path), "sensitivity")
    previous = folder.is_dir() and all(p.name in RESULT_FILES for p in folder.iterdir())
    n_trials = trials if trials else min(case_spec(path).simulation.trials, DEFAULT_TRIALS)
    case = prepare(path, folder, {"seed": seed, "trials": n_trials}, force or previous)
    factors = parse_scales(scales, case.budget.sources, str(path))
    result = run_sensitivity(case, factors, n_trials, progress)
    write_sensitivity(result, folder)
    return result, folder
