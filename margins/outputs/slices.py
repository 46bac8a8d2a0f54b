"""Orthogonal CT slices of the HTML pages (report.html, verify.html, trajectory.html), drawn one
way so the three pages show the anatomy alike.

* `ct_window`: the display window chosen from the CT's HU range;
* `LPSView`: a grid's arrays reordered and flipped exactly onto axes along +L, +P, +S (the
  nearest image axis for an oblique CT), in mm (so the physical aspect follows the spacing);
* `orthogonal_slices`: axial, coronal and sagittal slices through one voxel, radiological layout
  (axial: patient right on the viewer's left, anterior up; coronal: right on the left, superior
  up; sagittal: anterior on the left, superior up), masks overlaid in their colours, optionally
  outlines, a value map on a colour scale, segments and points given in mm (LPS) projected
  onto each view.
"""

from __future__ import annotations

import numpy as np

from .figures import new_figure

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

    def point(self, n) -> np.ndarray:
        """mm (LPS) of view voxel n's centre."""
        return np.array([float(self.coord(b, n[b])) for b in range(3)])

    def index(self, point_mm) -> np.ndarray:
        """The view's voxel (L, P, S indices) nearest a point (mm, LPS), inside the grid."""
        n = np.rint((np.asarray(point_mm, dtype=float) - self.start) / self.spacing).astype(int)
        return np.clip(n, 0, np.asarray(self.shape) - 1)

    def box(self, mask_l: np.ndarray, points=(), pad_mm: float = VIEW_PAD_MM) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) view indices of the box around a mask's voxels (in view order) and view voxels
        `points`, grown by `pad_mm`."""
        idx = np.argwhere(mask_l)
        if len(points):
            idx = np.vstack([idx.reshape(-1, 3), np.asarray(points).reshape(-1, 3)])
        pad = np.ceil(pad_mm / self.spacing).astype(int)
        return np.maximum(idx.min(0) - pad, 0), np.minimum(idx.max(0) + pad + 1, self.shape)


def centre_voxel(mask_l: np.ndarray) -> np.ndarray:
    """The mask's voxel nearest its centroid (a voxel of it, whatever its shape)."""
    idx = np.argwhere(mask_l)
    return idx[np.argmin(((idx - idx.mean(0)) ** 2).sum(1))]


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


LETTERS = {0: ("R", "L"), 1: ("A", "P"), 2: ("I", "S")}


def _orient(ax, h: int, v: int, flip: bool) -> None:
    """The patient's directions at the edges of a view."""
    lt, lb = (LETTERS[v][0], LETTERS[v][1]) if flip else (LETTERS[v][1], LETTERS[v][0])
    for txt, xy, ha, va in ((LETTERS[h][0], (0.01, 0.5), "left", "center"),
                            (LETTERS[h][1], (0.99, 0.5), "right", "center"),
                            (lt, (0.5, 0.99), "center", "top"), (lb, (0.5, 0.01), "center", "bottom")):
        ax.text(*xy, txt, transform=ax.transAxes, ha=ha, va=va, color="white", fontsize=9, fontweight="bold")


def heat_scale(values: np.ndarray) -> tuple[float, str]:
    """(top of the colour scale, words for the bar's label): the map's maximum; a map that is 0
    everywhere (no plan voxel puts the structure at risk) gets 0 to 1 and says so - a scale
    topped at a hair above 0 would print as a figure (1e-12) the map does not hold."""
    peak = float(values.max()) if values.size else 0.0
    return (peak, "") if peak > 0 else (1.0, " (0 everywhere)")


def orthogonal_slices(view: LPSView, ct_l: np.ndarray, masks_l: list, window, centre, lo, hi, *,
                      outlines=(), always=(), heat: tuple | None = None,
                      lines=(), marks=()):
    """Axial, coronal and sagittal slices through view voxel `centre` over the view box lo .. hi.

    `masks_l`: (mask, rgb, alpha, name) in view order, drawn bottom to top, in the legend when some
    slice shows them or their name is in `always`; `outlines`: (mask, colour) drawn as lines; `heat`:
    (values in view order, label) drawn where > 0 on a colour scale with its bar; `lines`: (a mm, b
    mm, colour, label) segments and `marks`: (point mm, marker, colour, label), LPS, projected."""
    level, width, _ = window
    vmin, vmax = level - width / 2, level + width / 2
    cx, cy, cz = (int(v) for v in centre)
    # (title, 2-D selector on an LPS volume, horizontal axis, vertical axis, vertical flipped)
    views = [("axial", lambda v: v[lo[0]:hi[0], lo[1]:hi[1], cz].T, 0, 1, True),
             ("coronal", lambda v: v[lo[0]:hi[0], cy, lo[2]:hi[2]].T, 0, 2, False),
             ("sagittal", lambda v: v[cx, lo[1]:hi[1], lo[2]:hi[2]].T, 1, 2, False)]
    names = {0: "x", 1: "y", 2: "z"}
    fig = new_figure(13.5, 5.0)
    shown: set[str] = set(always)
    widths = [(hi[h] - lo[h]) * view.spacing[h] for _, _, h, _, _ in views]
    heights = [(hi[v] - lo[v]) * view.spacing[v] for _, _, _, v, _ in views]
    ratios = [w / max(hh, 1e-9) for w, hh in zip(widths, heights, strict=True)]
    gs = fig.add_gridspec(1, 3 + (heat is not None), width_ratios=ratios + ([0.05] if heat is not None else []),
                          left=0.05, right=0.95 if heat is not None else 0.99, bottom=0.12, top=0.84, wspace=0.25)
    where = {"axial": f"z = {view.coord(2, cz):.2f} mm", "coronal": f"y = {view.coord(1, cy):.2f} mm",
             "sagittal": f"x = {view.coord(0, cx):.2f} mm"}
    scale = None
    top, empty = heat_scale(heat[0]) if heat is not None else (1.0, "")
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
        if heat is not None:
            scale = ax.imshow(np.ma.masked_less_equal(sel(heat[0]), 0), cmap="inferno", vmin=0, vmax=top,
                              extent=extent, origin=origin, interpolation="nearest", aspect="equal", alpha=0.85)
        for mask, colour in outlines:
            plane = sel(mask).astype(float)
            if plane.any() and plane.shape[0] > 1 and plane.shape[1] > 1:
                xs = view.coord(h, np.arange(lo[h], hi[h]))
                ys = view.coord(v, np.arange(lo[v], hi[v]))
                ax.contour(xs, ys, plane, levels=[0.5], colors=[colour], linewidths=0.6)
        for a, b, colour, _ in lines:
            ax.plot([a[h], b[h]], [a[v], b[v]], color=colour, lw=1.4)
        for p, marker, colour, _ in marks:
            ax.plot(p[h], p[v], marker, color=colour, ms=7, mec="black", mew=0.6)
        ax.set_xlim(x0, x1)
        ax.set_ylim((y1, y0) if flip else (y0, y1))
        ax.set_title(f"{title} ({where[title]})", fontsize=10)
        ax.set_xlabel(f"{names[h]} mm  ({LETTERS[h][0]} \u2192 {LETTERS[h][1]})", fontsize=8)
        ax.set_ylabel(f"{names[v]} mm", fontsize=8)
        ax.tick_params(labelsize=7)
        _orient(ax, h, v, flip)
    if heat is not None and scale is not None:
        bar = fig.colorbar(scale, cax=fig.add_subplot(gs[0, 3]))
        bar.set_label(heat[1] + empty, fontsize=8)
        bar.ax.tick_params(labelsize=7)
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    handles: list = [Patch(color=rgb, label=name) for _, rgb, _, name in masks_l[::-1] if name in shown]
    handles += [Line2D([], [], color=c, lw=1.4, label=label) for _, _, c, label in lines]
    handles += [Line2D([], [], marker=m, ls="", color=c, mec="black", label=label) for _, m, c, label in marks]
    fig.legend(handles=handles, loc="upper center", ncol=min(len(handles), 6), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 1.0))
    return fig
