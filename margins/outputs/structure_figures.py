"""The per-structure figures of report.html: the margin's thickness histogram, the convergence of
its growth (logit axis, every certification round), its preservation against uniform margins
(report.json's curve) and the error at its centre (principal deviations, 1-sigma ellipses)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from . import viewers
from .figures import new_figure

if TYPE_CHECKING:
    from .schema import StructureReport


def thickness_figure(sp):
    fig = new_figure(5.2, 3.4)
    ax = fig.add_subplot(1, 1, 1)
    t = np.asarray(sp.thickness_values, dtype=float)
    colour = viewers.margin_colour(sp.structure.index)
    if len(t):
        bins = min(40, max(5, int(np.ceil(np.sqrt(len(t))))))
        ax.hist(t, bins=bins, color=colour, edgecolor="black", linewidth=0.4)
        med = float(np.median(t))
        ax.axvline(med, color="black", linestyle="--", linewidth=1, label=f"median {med:.2f} mm")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no final shell", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("margin thickness at the final shell (mm)", fontsize=9)
    ax.set_ylabel("shell voxels", fontsize=9)
    ax.set_title(f"{sp.structure.name}: thickness ({len(t)} shell voxels)", fontsize=10)
    ax.tick_params(labelsize=8)
    fig.subplots_adjust(left=0.14, right=0.97, bottom=0.15, top=0.9)   # fixed: no second draw
    return fig


def convergence_figure(sp, trials: int):
    r = sp.result
    hist = r.history
    eps = 0.5 / max(trials, 1)

    def clip(v):
        return float(np.clip(v, eps, 1 - eps))

    fig = new_figure(5.8, 4.4)
    ax = fig.add_subplot(1, 1, 1)
    it = [h["iteration"] for h in hist]
    analytic = r.method == "analytic"
    ax.plot(it, [clip(h["preservation_stop"]) for h in hist], "-o", ms=2.5, color="black",
            label="analytic preservation (decides)" if analytic
            else "stop stream (decides; far from the target, on its first trials)")
    if not analytic:     # the rank stream's figure is taken once, over the final shell
        ax.axhline(clip(r.in_sample_rank), color="grey", ls="--", lw=1,
                   label="rank stream, final shell (ranked on it: optimistic)")
    levels = r.levels
    for n, p in enumerate(levels):
        ax.axhline(p, color="tab:green", lw=1.2, ls="-" if p == levels[-1] else ":",
                   label=f"wanted {', '.join(str(t) for t in levels)}" if n == 0 else None)
    cert = [(h["iteration"], h["certification"]) for h in hist if "certification" in h]
    # Final independent evaluations that no history entry shows (growth ended uncertified).
    finals, end = [], 0
    for lv in r.level_results:
        end += lv.iterations
        if lv.validation is not None:
            finals.append((end, lv.validation))
    for i, v in finals:
        if not any(abs(c["estimate"] - v.estimate) < 1e-12 and abs(c["lower_bound"] - v.lower_bound) < 1e-12
                   for _, c in cert):
            cert.append((i, {"estimate": v.estimate, "lower_bound": v.lower_bound}))
    v = r.validation
    shown = [clip(h["preservation_stop"]) for h in hist] + ([] if analytic else [clip(r.in_sample_rank)])
    for n, (i, c) in enumerate(cert):
        veps = 0.5 / max(v.trials if v else trials, 1)
        e, lb = (float(np.clip(x, veps, 1 - veps)) for x in (c["estimate"], c["lower_bound"]))
        shown += [e, lb]
        ax.plot([i, i], [lb, e], color="tab:blue", lw=1.5)
        ax.plot(i, e, "D", color="tab:blue", ms=5, label="independent estimate" if n == 0 else None)
        ax.plot(i, lb, "v", color="tab:red", ms=6, label="lower bound (round r at 1 - alpha/2^r)" if n == 0 else None)
    lows = [clip(h["preservation_stop"]) for h in hist] + list(levels)
    ax.set_yscale("logit")
    # above every point drawn (an estimate of 1 is drawn at 1 - 0.5/n): half its failure share more
    top = max(shown + [levels[-1]])
    y0, y1 = max(eps, min(lows) * 0.9), 1 - min(eps, (1 - levels[-1]) / 5, (1 - top) / 2)
    ax.set_ylim(y0, y1)
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullFormatter, NullLocator
    ticks = sorted({10.0 ** -k for k in range(1, 8)} | {0.5} | {1 - 10.0 ** -k for k in range(1, 8)})
    ticks = [t for t in ticks if y0 <= t <= y1]
    ax.yaxis.set_major_locator(FixedLocator(ticks))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:.7f}".rstrip("0").rstrip(".")))
    ax.yaxis.set_minor_locator(NullLocator())
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.grid(axis="y", color="0.9", lw=0.5)
    ax.set_xlabel("iteration", fontsize=9)
    ax.set_ylabel("preservation", fontsize=9)
    ax.set_title(f"{sp.structure.name}: convergence ({r.stop_reason})", fontsize=10)
    ax.tick_params(labelsize=7)
    # below the axes, never over the curve
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.4, -0.16), ncol=1, frameon=False)
    fig.subplots_adjust(left=0.17, right=0.97, bottom=0.4, top=0.92)   # fixed: no second draw
    return fig


def uniform_figure(rs: StructureReport):
    """Preservation of uniform margins against their thickness (report.json's `curve`, on the
    trials of the last certification round), the wanted level, and this margin at the uniform
    thickness of its volume; None without the comparison."""
    u = rs.uniform_margin
    if u is None or not u.curve:
        return None
    fig = new_figure(5.8, 4.4)
    ax = fig.add_subplot(1, 1, 1)
    mm = [c[0] for c in u.curve]
    ax.plot(mm, [c[1] / u.trials for c in u.curve], "-o", ms=2.5, color="0.3", label="uniform margin of that thickness")
    ax.axhline(u.level, color="tab:green", lw=1.2, label=f"wanted {u.level}")
    if rs.validation is not None:
        ax.plot(u.equal_volume.thickness_mm, rs.validation.estimate, "D", color="tab:blue", ms=6,
                label=f"this margin, at the thickness of its volume ({u.equal_volume.thickness_mm:.2f} mm)")
    if u.same_preservation is not None:
        ax.axvline(u.same_preservation.thickness_mm, color="tab:red", ls=":", lw=1,
                   label=f"thinnest uniform margin certifying it ({u.same_preservation.thickness_mm:.2f} mm)")
    ax.set_xlabel("uniform margin thickness (mm)", fontsize=9)
    ax.set_ylabel(f"preservation ({u.trials} trials)", fontsize=9)
    ax.set_title(f"{rs.name}: against uniform margins", fontsize=10)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.45, -0.16), ncol=1, frameon=False)   # over no data
    fig.subplots_adjust(left=0.15, right=0.97, bottom=0.4, top=0.92)
    return fig


def _cov(row) -> np.ndarray:
    std = np.asarray(row["principal_std_mm"], dtype=float)
    axes = np.asarray(row["principal_axes"], dtype=float)
    return (axes.T * std ** 2) @ axes


def error_figure(sp):
    rows = sp.error_sources
    fig = new_figure(13.5, 4.1)
    gs = fig.add_gridspec(1, 4, width_ratios=[1.6, 1, 1, 1], left=0.05, right=0.99, bottom=0.3,
                          top=0.88, wspace=0.35)
    ax = fig.add_subplot(gs[0, 0])
    n = len(rows)
    w = 0.8 / 3
    cmap = __import__("matplotlib").colormaps["tab10"]
    for k in range(3):
        vals = [r["principal_std_mm"][k] for r in rows]
        ax.bar(np.arange(n) + (k - 1) * w, vals, w, label=f"\u03c3{k + 1}",
               color=["0.15", "0.45", "0.75"][k])
    ax.set_xticks(np.arange(n))
    ax.set_xticklabels([r["name"] for r in rows], fontsize=7, rotation=15)
    ax.set_ylabel("principal std (mm)", fontsize=8)
    ax.set_title("principal standard deviations at the centre", fontsize=9)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.3), frameon=False)   # over no bar
    planes = [("axial (x, y)", 0, 1, True), ("coronal (x, z)", 0, 2, False), ("sagittal (y, z)", 1, 2, False)]
    t = np.linspace(0, 2 * np.pi, 120)
    reach = 1e-6
    for r in rows:
        reach = max(reach, float(np.max(r["principal_std_mm"])) * 1.15)
    for j, (title, a, b, flip) in enumerate(planes):
        ax = fig.add_subplot(gs[0, j + 1])
        for n_, r in enumerate(rows):
            c = _cov(r)[np.ix_([a, b], [a, b])]
            wv, vv = np.linalg.eigh(c)
            pts = vv @ (np.sqrt(np.clip(wv, 0, None))[:, None] * np.vstack([np.cos(t), np.sin(t)]))
            total = r["type"] == "total"
            ax.plot(pts[0], pts[1], color="black" if total else cmap(n_ % 10), lw=2 if total else 1,
                    label=r["name"])
        ax.set_aspect("equal")
        ax.set_xlim(-reach, reach)
        ax.set_ylim((reach, -reach) if flip else (-reach, reach))
        ax.axhline(0, color="0.8", lw=0.5)
        ax.axvline(0, color="0.8", lw=0.5)
        ax.set_xlabel("xyz"[a] + " mm", fontsize=8)
        ax.set_ylabel("xyz"[b] + " mm", fontsize=8)
        ax.set_title(f"1\u03c3 ellipse, {title}", fontsize=9)
        ax.tick_params(labelsize=7)
        if j == 2:      # one legend under the three planes, over no ellipse
            handles, labels = ax.get_legend_handles_labels()
            fig.legend(handles, labels, fontsize=7, ncol=min(len(labels), 6), loc="lower center",
                       bbox_to_anchor=(0.69, 0.0), frameon=False)
    return fig
