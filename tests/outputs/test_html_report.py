"""`report.html`: self-contained, one set of figures per structure, decodable PNGs."""

from __future__ import annotations

import base64
import re
import struct

import numpy as np
import pytest

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
from margins.case.model import load_case
from margins.core.geometry import Grid
from margins.engine.plan import run_plan
from margins.outputs import htmlreport
from margins.outputs.write import write_outputs

pytestmark = pytest.mark.slow          # its fixture runs a plan

KINDS = {"slices", "thickness", "convergence", "error", "uniform"}
IMG = re.compile(r'<img data-structure="([^"]+)" data-kind="(\w+)"[^>]*src="data:image/png;base64,([^"]+)"')


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    folder = tmp_path_factory.mktemp("html")
    structures = [{"name": "nerve", "label": ck.SPHERE_LABEL, "preservation": 0.9},
                  {"name": "block", "label": ck.TARGET_LABEL, "preservation": 0.8}]
    budget = {"sources": [{"type": "gaussian", "name": "setup", "sigma_mm": [0.3, 0.2, 0.1], "coupling": "shared"},
                          {"type": "uniform", "name": "jitter", "half_width_mm": 0.05, "coupling": "per_point"}]}
    plan = run_plan(load_case(ck.write_case(folder, structures=structures, budget=budget, target=False)))
    out = folder / "out"
    report = write_outputs(plan, out).report.model_dump(mode="json")      # as a script reads report.json
    return plan, report, (out / "report.html").read_text(encoding="utf-8")


def png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.mark.slow
def test_each_structure_has_its_figures_as_valid_pngs(rendered):
    plan, report, text = rendered
    images = {}
    for name, kind, b64 in IMG.findall(text):
        data = base64.b64decode(b64)
        w, h = png_size(data)
        assert w > 0 and h > 0 and len(data) > 100
        images[(name, kind)] = data
    names = [p.structure.name for p in plan.structures]
    assert set(images) == {(n, k) for n in names for k in KINDS}
    for kind in KINDS:
        assert images[("nerve", kind)] != images[("block", kind)], kind


def test_page_is_self_contained_and_has_the_summary(rendered):
    plan, report, text = rendered
    assert text.startswith("<!DOCTYPE html>")
    srcs = re.findall(r'(?:src|href)="([^"]*)"', text) + re.findall(r"(?:src|href)='([^']*)'", text)
    assert srcs and all(s.startswith("data:") for s in srcs)     # nothing outside the file
    assert "<script" not in text
    for s in report["structures"]:
        assert f"id='structure-{s['name']}'" in text
        assert f"{s['validation']['lower_bound']:.5f}" in text
        assert f"{s['margin_volume_mm3']:.2f}" in text
    assert "bone window (W 4000 HU, L 700 HU)" in text           # casekit CT: air -800, bone 1200


def test_ct_window_follows_the_hu_range():
    air_bone = np.array([-1000.0] * 50 + [1500.0] * 50)
    assert htmlreport.ct_window(air_bone)[:2] == (700.0, 4000.0)
    soft = np.array([-1000.0] * 50 + [40.0] * 50)
    assert htmlreport.ct_window(soft)[:2] == (40.0, 400.0)
    # an abdominal CT: 0.4 % cortex above 300 HU (the 99.5th percentile is soft tissue) is a bone case
    spine = np.array([-1000.0] * 3000 + [40.0] * 6960 + [700.0] * 40)
    assert np.percentile(spine, 99.5) < 700 and htmlreport.ct_window(spine)[:2] == (700.0, 4000.0)
    vessels = np.array([-1000.0] * 3000 + [40.0] * 6990 + [280.0] * 10)      # contrast below 300 HU
    assert htmlreport.ct_window(vessels)[:2] == (40.0, 400.0)
    level, width, text = htmlreport.ct_window(np.linspace(0, 255, 1000))   # not HU: percentiles
    assert 120 < level < 135 and 240 < width < 256 and "percentile" in text


def test_lps_view_reorders_exactly_onto_increasing_l_p_s():
    # image axes: i along -P (so flipped), j along +S, k along -L; anisotropic spacing
    direction = (0, 0, -1, -1, 0, 0, 0, 1, 0)
    g = Grid((4, 5, 6), (0.5, 1.0, 2.0), (3.0, -1.0, 7.0), tuple(float(v) for v in direction))
    view = htmlreport.LPSView(g)
    idx = np.indices(g.size).transpose(1, 2, 3, 0)
    phys = g.index_to_physical(idx.reshape(-1, 3)).reshape(*g.size, 3)
    assert not view.oblique and np.allclose(view.spacing, (2.0, 0.5, 1.0))
    for b in range(3):
        lps = view(phys[..., b])
        assert lps.shape == (6, 4, 5) == view.shape
        coord = np.moveaxis(lps, b, 0)                   # physical coordinate b along LPS axis b
        assert np.allclose(coord, view.coord(b, np.arange(lps.shape[b]))[:, None, None])


def test_page_shows_the_uniform_margin_comparison_of_each_structure(rendered):
    """report.html says what report.json holds of the uniform-margin comparison."""
    plan, report, text = rendered
    for s in report["structures"]:
        u = s["uniform_margin"]
        assert u is not None
        eq = u["equal_volume"]
        assert f"({eq['thickness_mm']:.2f} mm) preserves {eq['estimate']:.5f}" in text
        if u["same_preservation"]:
            assert f"is {u['same_preservation']['thickness_mm']:.2f} mm" in text


@pytest.mark.slow
def test_page_and_markdown_say_where_the_plan_comes_from(rendered):
    """report.html had no provenance, report.json no date, report.md mixed relative and absolute
    paths: the page lists every input with its full path and hash, the budget, the date, the
    runtime and the versions; report.md's inputs are absolute paths."""
    import datetime
    from pathlib import Path
    plan, report, text = rendered
    stamp = datetime.datetime.fromisoformat(report["created_utc"].replace("Z", "+00:00"))
    assert stamp.tzinfo is not None and abs((datetime.datetime.now(datetime.timezone.utc) - stamp).days) < 1
    assert "<h2>Provenance</h2>" in text and report["created_utc"] in text and report["version"] in text
    for v in report["inputs"].values():
        assert v["sha256"] in text and str(Path(v["path"]).resolve()) in text
    assert all(src["detail"] in text for src in report["error_budget"]["sources"])
    md = (Path(plan.case.path).parent / "out" / "report.md").read_text()
    listed = re.findall(r"^- \w[\w.\[\]]*: `([^`]+)` sha256", md, flags=re.M)
    assert len(listed) == len(report["inputs"]) and all(Path(p).is_absolute() for p in listed), listed
    assert report["created_utc"] not in md            # report.md stays the same bytes run to run


@pytest.mark.slow
def test_convergence_figure_shows_every_marker_even_at_a_preservation_of_one(tmp_path):
    """The logit axis stopped below 1 - 0.5/n: an independent estimate of 1 (every trial
    preserved), drawn at 1 - 0.5/n, fell outside the axes and was clipped."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    budget = {"sources": [{"type": "gaussian", "sigma_mm": 0.02, "coupling": "shared"}]}
    plan = run_plan(load_case(ck.write_case(tmp_path / "case", budget=budget, target=False)))
    sp = plan.structures[0]
    assert sp.result.validation.estimate == 1.0                  # the case this is about
    fig = htmlreport.convergence_figure(sp, plan.settings.trials)
    FigureCanvasAgg(fig).draw()
    ax = fig.axes[0]
    lo, hi = ax.get_ylim()
    ys = [y for line in ax.get_lines() for y in np.atleast_1d(line.get_ydata()) if line.get_marker() not in (None, "None", "")]
    assert ys and all(lo <= y <= hi for y in ys), (lo, hi, max(ys))


@pytest.mark.slow
def test_error_figure_legends_cover_no_axes(rendered):
    """The sagittal ellipses' legend sat over the ellipses (and the bars' over the bars)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    plan, _, _ = rendered
    fig = htmlreport.error_figure(plan.structures[0])
    FigureCanvasAgg(fig).draw()
    legends = [a.get_legend() for a in fig.axes if a.get_legend() is not None] + list(fig.legends)
    assert len(legends) == 2
    for leg in legends:
        box = leg.get_window_extent()
        assert box.x0 >= 0 and box.y0 >= 0 and box.x1 <= fig.bbox.x1
        for a in fig.axes:
            assert not box.overlaps(a.get_window_extent()), (leg, a.get_title())
