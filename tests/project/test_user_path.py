"""What a new user tripped over, each reproduced and fixed; each test is named by the
behaviour it checks, and its docstring, where it has one, says what the user met before."""

import os
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli.app import app
from tests import casekit


def test_sensitivity_help_names_the_folder_it_writes(tmp_path):
    """The help said `<case output>/sensitivity`; the command writes `<case output>-sensitivity`."""
    from margins.case.model import load_case
    from margins.studies.sensitivity import default_output
    help_text = casekit.flat(CliRunner().invoke(app, ["sensitivity", "--help"], env={"COLUMNS": "200"}).output)
    assert "<case output>-sensitivity" in help_text and "<case output>/sensitivity" not in help_text
    case = load_case(casekit.write_case(tmp_path))
    assert default_output(case) == case.output.with_name(case.output.name + "-sensitivity")


def test_version_prints_margin_and_its_libraries():
    from margins import __version__
    r = CliRunner().invoke(app, ["--version"])
    assert r.exit_code == 0, r.output
    first, second = r.output.splitlines()[:2]
    assert first == f"margin {__version__}"
    for lib in ("numpy", "SimpleITK", "numba"):
        assert re.search(rf"\b{lib} \d+\.\d+", second), (lib, second)


def test_one_scan_gives_no_spread_and_no_budget(tmp_path):
    """`margin scanner` with one scan wrote an A_std of zeros to --budget-out without a word: one
    scan shows no spread, so the budget is refused (exit 1, nothing written) and the table says so."""
    root = casekit.ROOT / "sample_cases" / "tools"
    out = tmp_path / "distortion.yaml"
    r = CliRunner().invoke(app, ["scanner", str(root / "phantom.csv"), str(root / "scan1.csv"), "--budget-out",
                                 str(out)])
    assert r.exit_code == 1, r.output
    assert f"error: {out}: --budget-out: the scan-to-scan spread (A_std) needs at least 2 scans, 1 given" in \
        casekit.flat(r.output)
    assert not out.exists()
    r = CliRunner().invoke(app, ["scanner", str(root / "phantom.csv"), str(root / "scan1.csv")], env={"COLUMNS": "200"})
    assert r.exit_code == 0 and "one scan: no spread" in casekit.flat(r.output) and "+-" not in r.output.split("A_c")[1]
    r = CliRunner().invoke(app, ["scanner", str(root / "phantom.csv"), str(root / "scan1.csv"), str(root / "scan2.csv"),
                                 "--budget-out", str(out)])
    assert r.exit_code == 0 and "A_std:" in out.read_text()


def test_check_says_the_plan_would_be_refused_for_memory(tmp_path):
    """`margin check` printed "memory about 0.93 GB at peak (0.9 GB available)" and nothing else."""
    case = casekit.write_case(tmp_path)
    r = CliRunner().invoke(app, ["check", str(case)], env={"MARGIN_MEMORY_LIMIT_GB": "0.00001", "COLUMNS": "200"})
    assert r.exit_code == 1, r.output
    text = casekit.flat(r.output)
    assert "margin plan would refuse this case (exit 1): the plan needs about" in text and "use fewer trials" in text
    r = CliRunner().invoke(app, ["plan", str(case), "-q"], env={"MARGIN_MEMORY_LIMIT_GB": "0.00001"})
    assert r.exit_code == 1 and "the plan needs about" in r.output
    r = CliRunner().invoke(app, ["check", str(case)], env={"COLUMNS": "200"})
    assert r.exit_code == 0 and "would refuse" not in r.output


def test_tre_map_prints_where_it_wrote(tmp_path, case_file):
    case = case_file
    fid = tmp_path / "fid.csv"
    fid.write_text("x,y,z\n30,0,0\n-20,25,5\n-15,-30,10\n5,5,-40\n")
    out = tmp_path / "tre_map.nii.gz"
    r = CliRunner().invoke(app, ["tre", str(fid), "--fle-rms", "0.3", "--targets", str(fid), "--map", str(case),
                                 "--map-output", str(out)], env={"COLUMNS": "300"})
    assert r.exit_code == 0, r.output
    assert out.exists() and f"TRE map written to {out}" in casekit.flat(r.output)


def test_an_unwritable_output_is_refused_before_any_work(tmp_path, case_file):
    """An unwritable --output failed after the whole plan with `error: cannot write outputs: [Errno
    2] ...`; now `error: <case>: output: ...` at once, exit 1, nothing written."""
    case = case_file
    (tmp_path / "a_file").write_text("x")
    for out, what in ((tmp_path / "a_file" / "out", "is a file, not a folder"),
                      ("/proc/margin-out", "is not writable")):
        r = CliRunner().invoke(app, ["plan", str(case), "-o", str(out), "-q"], env={"COLUMNS": "300"})
        assert r.exit_code == 1, r.output
        text = casekit.flat(r.output)
        assert text.startswith(f"error: {case}: output: cannot write the outputs to ") and what in text, text
        assert "Traceback" not in r.output and "planning" not in text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "case"]


def unwritable_places(tmp_path) -> list[tuple[Path, str]]:
    """(a place no output can be written to, what the refusal says): a read-only folder (not for
    root, whom chmod does not stop), a path under a regular file, and /proc (for root too)."""
    (tmp_path / "a_file").write_text("x")
    places = [(tmp_path / "a_file" / "sub", "is a file, not a folder"), (Path("/proc"), "/proc is not writable")]
    if os.geteuid() != 0:
        (tmp_path / "read_only").mkdir()
        os.chmod(tmp_path / "read_only", 0o500)
        places.append((tmp_path / "read_only", "is not writable (Permission denied)"))
    return places


def test_batch_refuses_an_unwritable_output_root_before_any_case(tmp_path, case_file):
    """`margin batch --output-root <read-only>` planned every case and then failed with a raw
    `[Errno 30]`; now `error: <root>: --output-root: ...` before any case, exit 1."""
    for root, what in unwritable_places(tmp_path):
        before = casekit.listing(tmp_path)
        r = CliRunner().invoke(app, ["batch", str(case_file), "--output-root", str(root), "-j", "1"],
                               env={"COLUMNS": "300"})
        assert r.exit_code == 1, r.output
        text = casekit.flat(r.output)
        assert text.startswith(f"error: {root}: --output-root: cannot write the outputs there: ") and what in text, text
        assert "Errno" not in text and "[1/1]" not in text and "Traceback" not in r.output
        assert casekit.listing(tmp_path) == before


def test_tre_refuses_an_unwritable_map_output_before_any_work(tmp_path, case_file, monkeypatch):
    """`margin tre --map-output <unwritable>` computed the map, then printed the C library's line
    and its temporary file's name; now `error: <file>: --map-output: ...` first, exit 1."""
    from margins.characterise import tre

    def never(*a, **k):
        raise AssertionError("work done before the output was probed")
    monkeypatch.setattr(tre, "tre_report", never)
    monkeypatch.setattr(tre, "tre_field", never)
    fid = tmp_path / "fid.csv"
    fid.write_text("x,y,z\n30,0,0\n-20,25,5\n-15,-30,10\n5,5,-40\n")
    for folder, what in unwritable_places(tmp_path):
        out = folder / "tre_map.nii.gz"
        r = CliRunner().invoke(app, ["tre", str(fid), "--fle-rms", "0.3", "--targets", str(fid), "--map",
                                     str(case_file), "--map-output", str(out)], env={"COLUMNS": "300"})
        assert r.exit_code == 1, r.output
        text = casekit.flat(r.output)
        assert text.startswith(f"error: {out}: --map-output: cannot write the map: ") and what in text, text
        assert ".tmp-" not in text and "Traceback" not in r.output
    for out, what in ((tmp_path, "it is a folder"), (tmp_path / "nowhere" / "m.nii.gz", "does not exist")):
        r = CliRunner().invoke(app, ["tre", str(fid), "--fle-rms", "0.3", "--targets", str(fid), "--map",
                                     str(case_file), "--map-output", str(out)], env={"COLUMNS": "300"})
        text = casekit.flat(r.output)
        assert r.exit_code == 1 and text.startswith(f"error: {out}: --map-output: ") and what in text, r.output
    assert not list(tmp_path.rglob(".tre_map*")) and not list(tmp_path.rglob(".margin-probe*"))


COMMANDS = ("plan", "check", "errors", "verify", "trajectory", "tre", "scanner", "phantom", "fiducials",
            "sensitivity", "batch", "sweep")


def test_help_texts_cite_papers_by_authors_and_year():
    """Help texts cited "H 9", "D Appendix A", "the seed's grid phantom"; a user has neither paper's
    abbreviation nor the seed. Every command's help, the main help, the README and every page of docs/."""
    root = casekit.ROOT
    texts = {c: CliRunner().invoke(app, [c, "--help"], env={"COLUMNS": "250"}).output for c in COMMANDS}
    texts["margin"] = CliRunner().invoke(app, ["--help"], env={"COLUMNS": "250"}).output
    texts["README"] = (root / "README.md").read_text()
    pages = sorted((root / "docs").rglob("*.md"))
    assert len(pages) >= 10, pages
    texts |= {str(p.relative_to(root)): p.read_text() for p in pages}
    bad = re.compile(r"\((?:[DH]) ?\d|\b[DH] \d+(?:\.\d+)?\b[),]|\b[DH] Appendix|the seed's")
    for name, text in texts.items():
        found = bad.findall(text)
        assert not found, (name, found)


def _plan(case, out, *args):
    r = CliRunner().invoke(app, ["plan", str(case), "-o", str(out), *map(str, args)], env={"COLUMNS": "200"})
    assert r.exit_code in (0, 3), r.output
    return r


@pytest.mark.slow
def test_every_nested_level_and_its_penalty_in_md_html_and_the_terminal(tmp_path):
    """Nested levels appeared only in report.json; report.md, report.html and the terminal showed
    the last level alone and no penalty."""
    import json
    case = casekit.write_case(tmp_path / "case", structures=[{"name": "nerve", "label": 2,
                                                             "preservation": [0.8, 0.9]}])
    r = _plan(case, tmp_path / "out", "-q")
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    levels = rep["structures"][0]["levels"]
    eta = f"{rep['structures'][0]['penalty']['eta']:.4g}"
    md = (tmp_path / "out" / "report.md").read_text()
    html = (tmp_path / "out" / "report.html").read_text()
    assert "## Nested levels" in md and "<h3>Nested levels</h3>" in html
    for lv in levels:
        v = lv["validation"]
        cell = f"{v['estimate']:.5f} ({v['lower_bound']:.5f}, {v['trials']})"
        assert f"| nerve | {lv['level']} | {lv['preservation_target']} |" in md and cell in md
        assert f"<td>{lv['level']}</td><td>{lv['preservation_target']}</td>" in html and cell in html
    assert f"penalty eta = {eta}" in md and f"penalty eta = {eta}" in html
    r = _plan(case, tmp_path / "out2")
    text = casekit.flat(r.output)
    assert "nested levels" in text and f"nerve: penalty eta = {eta}" in text


@pytest.mark.slow
def test_the_summary_never_cuts_a_figure_at_80_columns(tmp_path, case_file):
    """At 80 columns the table showed `thickn...`, `2.74/5...`: now it stacks when it does not fit."""
    import json

    from rich.console import Console

    from cli import views
    from margins.outputs import tables
    from margins.outputs.schema import PlanReport
    case = case_file
    _plan(case, tmp_path / "out", "-q")
    rep = PlanReport.model_validate(json.loads((tmp_path / "out" / "report.json").read_text()))
    for width in (80, 200):
        con = Console(width=width, record=True, highlight=False)
        views.summary(con, rep, tmp_path / "out")
        text = con.export_text()
        assert "…" not in text and "..." not in text
        for row in tables.summary_rows(rep):
            for cell in row:
                assert cell in text, (width, cell)
        assert all(len(line) <= width for line in text.splitlines() if "│" in line)


@pytest.mark.slow
def test_one_wording_one_unit_for_the_target(tmp_path):
    """No target gave 0 in `plan` and - in `batch`; the terminal column was voxels while report.md
    said mm³; batch repeated the case total on every structure row."""
    import csv
    import json
    from pathlib import Path
    two = [{"name": "nerve", "label": 2, "preservation": 0.9}, {"name": "block", "label": 1, "preservation": 0.9}]
    with_t = casekit.write_case(tmp_path / "t", structures=[two[0]], extra={"name": "with"})
    without = casekit.write_case(tmp_path / "n", structures=two, target=False, extra={"name": "without"})
    _plan(with_t, tmp_path / "out_t", "-q")
    _plan(without, tmp_path / "out_n", "-q")
    rep_t = json.loads((tmp_path / "out_t" / "report.json").read_text())
    for folder in ("out_t", "out_n"):
        md = (tmp_path / folder / "report.md").read_text()
        assert "target spared mm³" in md and "target removed" not in md
    assert "| - | " in (tmp_path / "out_n" / "report.md").read_text().split("## Error sources")[0]
    r = CliRunner().invoke(app, ["batch", str(with_t), str(without), "--output-root", str(tmp_path / "b"), "-j", "1"],
                           env={"COLUMNS": "200"})
    assert r.exit_code in (0, 3), r.output
    rows = list(csv.DictReader(open(tmp_path / "b" / "batch.csv")))
    spared = {(Path(row["case_file"]).parent.name, row["structure"]): row["target_spared_mm3"] for row in rows}
    assert float(spared[("t", "nerve")]) == rep_t["structures"][0]["target_overlap_mm3"] > 0
    assert spared[("n", "nerve")] == spared[("n", "block")] == ""
    assert "target" in r.output and "spared mm³" in r.output


@pytest.mark.slow
def test_a_case_folder_never_depends_on_the_rest_of_the_batch(tmp_path):
    """Two unnamed */case.yaml got hashed folders only while both were in the batch: rerun with one
    and it was planned again into a new folder. Now the folder is the case's own; two cases
    declaring one name are refused before any work."""
    import json
    a = casekit.write_case(tmp_path / "a", extra={"name": casekit.DELETE})
    b = casekit.write_case(tmp_path / "b", extra={"name": casekit.DELETE})
    root = tmp_path / "out"
    r = CliRunner().invoke(app, ["batch", str(a), str(b), "--output-root", str(root), "-j", "1", "-q"])
    assert r.exit_code == 0, r.output
    first = {c["case_file"]: c["name"] for c in json.loads((root / "batch.json").read_text())["cases"]}
    r = CliRunner().invoke(app, ["batch", str(a), "--output-root", str(root), "-j", "1", "-q"])
    assert r.exit_code == 0, r.output
    again = json.loads((root / "batch.json").read_text())["cases"]
    assert again[0]["name"] == first[str(a)] and again[0]["status"] == "skipped"
    assert (first[str(a)], first[str(b)]) == ("a", "b")        # a case.yaml without a name: its folder's name
    n1 = casekit.write_case(tmp_path / "n1", extra={"name": "same"})
    n2 = casekit.write_case(tmp_path / "n2", extra={"name": "same"})
    r = CliRunner().invoke(app, ["batch", str(n1), str(n2), "--output-root", str(tmp_path / "o2"), "-j", "1"],
                           env={"COLUMNS": "300"})
    assert r.exit_code == 1
    assert f"error: {n2}: name: its output folder 'same' is also {n1}'s" in casekit.flat(r.output)
    assert not (tmp_path / "o2").exists()


@pytest.mark.slow
def test_the_thickness_map_and_the_report_each_say_what_they_are(tmp_path, case_file):
    """The thickness maps' maxima differed from the report's (1.38 vs 1.46 mm) without a word."""
    import json

    import numpy as np
    case = case_file
    r = _plan(case, tmp_path / "out")
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    s = rep["structures"][0]
    tmap = casekit.read_array(tmp_path / "out" / "thickness_nerve.nii.gz")
    margin = casekit.read_array(tmp_path / "out" / "margin_nerve.nii.gz") > 0
    vals = tmap[margin]
    assert s["thickness_map_mm"]["max"] == round(float(vals.max()), 4)
    assert s["thickness_map_mm"]["min"] == round(float(vals.min()), 4)
    assert s["thickness_map_mm"]["max"] <= s["thickness_mm"]["max"] + 1e-9
    t = s["thickness_map_mm"]
    rng = f"nerve {t['min']:.2f} / {t['median']:.2f} / {t['max']:.2f} mm"
    for text in ((tmp_path / "out" / "report.md").read_text(), (tmp_path / "out" / "report.html").read_text(),
                 casekit.flat(r.output)):
        assert "the distance to the structure of the drillable voxels that bound the margin" in text and rng in text
    assert np.isfinite(vals).all()


@pytest.mark.slow
def test_a_structure_at_an_image_face_is_said_to_be_extruded(tmp_path):
    """A structure touching an image face is taken to continue beyond it: the report says so for
    that structure (json, md, html, terminal), naming the face; one inside the image gets nothing."""
    import json

    import numpy as np
    case = casekit.write_case(tmp_path / "case", structures=[
        {"name": "nerve", "label": 2, "preservation": 0.9}, {"name": "rod", "label": 3, "preservation": 0.9}])
    lab = casekit.label_array()
    lab[3:6, 3:6, :] = np.where(lab[3:6, 3:6, :] == 0, 3, lab[3:6, 3:6, :])      # a rod through both z faces
    casekit.write_image(tmp_path / "case" / "labels.nii.gz", lab)
    r = _plan(case, tmp_path / "out")
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    faces = {s["name"]: s["extruded_faces"] for s in rep["structures"]}
    assert faces["nerve"] == [] and faces["rod"] == ["inferior (k = 0)", "superior (k = 23)"]
    note = "rod touches the image's inferior (k = 0) and superior (k = 23) faces: the plan takes it to continue"
    assert any(n.startswith(note) for n in rep["notes"])
    import html
    for text in ((tmp_path / "out" / "report.md").read_text(),
                 html.unescape((tmp_path / "out" / "report.html").read_text()), casekit.flat(r.output)):
        assert note in text


@pytest.mark.slow
def test_no_bar_hides_another_and_no_legend_covers_the_curve(tmp_path, case_file):
    """The sensitivity chart drew "drop when removed" full height behind "margin alone"; the
    convergence plot's legend covered the curve."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from margins.outputs.htmlreport import convergence_figure
    from margins.service import plan_case
    from margins.studies.sensitivity import chart
    result = {"variants": [{"label": "all", "kind": "all", "source": "all",
                            "structures": [{"structure": "nerve", "margin_volume_mm3": 10.0}]}],
              "sources": [{"name": "a"}, {"name": "b"}], "dominant_source": "a",
              "effects": [{"source": "a", "drop_when_removed_mm3": 8.0, "alone_margin_mm3": 7.0},
                          {"source": "b", "drop_when_removed_mm3": 1.0, "alone_margin_mm3": 2.0}]}
    result["dominant_source"] = "a source with a long name, the dominant one by far"
    sfig = chart(result)
    FigureCanvasAgg(sfig).draw()
    ax1 = sfig.axes[0]
    leg1, box1 = ax1.get_legend().get_window_extent(), ax1.get_window_extent()
    assert leg1.y1 <= box1.y0 + 1e-6 and leg1.y0 >= 0 and leg1.x1 <= sfig.bbox.x1     # the legend covered the bars
    for a in sfig.axes:                                                      # a title cut at the figure's edge
        t = a.title.get_window_extent()
        assert t.x0 >= 0 and t.x1 <= sfig.bbox.x1 and t.y1 <= sfig.bbox.y1, a.title.get_text()
    from margins.studies.sensitivity import percent
    assert percent(-0.003) == "0 %" and percent(0.126) == "13 %" and percent(-0.2) == "-20 %"
    ax2 = sfig.axes[1]
    leg2, box2 = ax2.get_legend().get_window_extent(), ax2.get_window_extent()
    assert leg2.y1 <= box2.y0 + 1e-6 and leg2.x0 >= 0 and leg2.x1 <= sfig.bbox.x1   # below the bars, inside
    drop, alone = ax2.containers
    for r1, r2 in zip(drop.patches, alone.patches, strict=True):           # per source: side by side, never overlapping
        assert r1.get_y() >= r2.get_y() + r2.get_height() - 1e-9 or r2.get_y() >= r1.get_y() + r1.get_height() - 1e-9
    plan = plan_case(case_file, output=tmp_path / "out")
    fig = convergence_figure(plan.structures[0], plan.settings.trials)
    FigureCanvasAgg(fig).draw()
    ax = fig.axes[0]
    leg, box = ax.get_legend().get_window_extent(), ax.get_window_extent()
    assert leg.y1 <= box.y0 + 1e-6, (leg, box)                 # wholly below the axes: over no data
    assert leg.x0 >= 0 and leg.x1 <= fig.bbox.x1 and leg.y0 >= 0, (leg, fig.bbox)   # and not cut off


@pytest.mark.slow
def test_figures_are_rendered_at_twice_their_shown_size(tmp_path, case_file):
    """report.html's figures were rendered at 1x (small tick labels on a modern screen): now at 2x,
    shown at their size, the page still self-contained."""
    import base64
    import re

    from margins.outputs.figures import png_size
    case = case_file
    _plan(case, tmp_path / "out", "-q")
    page = (tmp_path / "out" / "report.html").read_text()
    tags = re.findall(r'<img [^>]*width="(\d+)" height="(\d+)" src="data:image/png;base64,([^"]+)"', page)
    assert len(tags) >= 3 and "src=\"http" not in page
    for w, h, b64 in tags:
        assert png_size(base64.b64decode(b64)) == (2 * int(w), 2 * int(h))


def test_the_time_left_counts_growth_certification_and_comparison():
    """The estimate said "about 1-15 s left" at a structure's end, then certification and the
    uniform comparison took minutes: every stage is counted, first at its prior, then at the rate
    the plan measured (cli.eta)."""
    from cli import eta as E
    now = {"t": 0.0}
    clock = lambda: now["t"]      # noqa: E731
    s = E.StructureEta(clock, {}, compare=True)
    assert s.update(0.9, 0.99) is None                      # one iteration: no trend yet
    s.staged("growing", 1000.0)
    now["t"] = 2.0
    per_cert = E.STAGE_ITERATIONS["certifying"] * 2.0       # stages not begun, in iterations of 2 s
    per_cmp = E.STAGE_ITERATIONS["comparing"] * 2.0
    # failure 0.1 -> 0.05 in a 2 s step: 0.05 -> 0.01 needs ceil(log 0.2 / log 0.5) = 3 more
    assert s.update(0.95, 0.99) == pytest.approx(3 * 2.0 + per_cert + per_cmp)
    s.staged("growing", 1000.0)
    now["t"] = 4.0
    # 0.1 -> 0.05 -> 0.025: halves every 2 s step; 0.025 -> 0.01 needs ceil(log 0.4 / log 0.5) = 2
    assert s.update(0.975, 0.99) == pytest.approx(2 * 2.0 + per_cert + per_cmp)
    s.staged("growing", 1000.0)
    now["t"] = 6.0
    assert s.update(0.995, 0.99) == pytest.approx(per_cert + per_cmp)    # reached: the stages are left
    # the certification's evaluations at the prior rate (growth: 2 s per 1000 evaluations)
    assert s.staged("certifying", 50_000.0) == pytest.approx(50_000 * 0.002 * E.CERTIFY_PRIOR + per_cmp)
    now["t"] = 16.0                                         # it took 10 s: the case's measured rate
    assert s.staged("comparing", 20_000.0) == pytest.approx(20_000 * 0.002 * E.COMPARE_PRIOR)
    assert s.rates["certifying"] == pytest.approx(10.0 / 50_000) and s.rates["certifying_iterations"] == 5.0
    now["t"] = 18.0
    assert s.staged("done", 0.0) == 0.0 and s.rates["comparing"] == pytest.approx(2.0 / 20_000)
    # a second structure of the case starts from what the first measured
    t = E.StructureEta(clock, s.rates, compare=True)
    t.update(0.9, 0.99)
    t.staged("growing", 500.0)
    now["t"] = 19.0
    t.update(0.999, 0.99)
    assert t.left() == pytest.approx(5.0 * 1.0 + (2.0 / 2.0) * 1.0)   # 5 steps certifying, 1 comparing
    assert t.staged("certifying", 100_000.0) == pytest.approx(100_000 * 10.0 / 50_000 + 1.0)
    assert E.StructureEta(clock).update(0.9, 0.99) is None


def test_the_case_counts_its_structures_workers_and_the_writing():
    from cli import eta as E
    now = {"t": 0.0}
    clock = lambda: now["t"]      # noqa: E731
    case = E.CaseEta(3, sequential=True, clock=clock, compare=False)
    case.update("a", 0.9, 0.99)
    case.staged("a", "growing", 100.0)
    now["t"] = 10.0
    left, case_left = case.update("a", 0.95, 0.99)           # 0.1 -> 0.05: ceil(log 0.2 / log 0.5) = 3 more
    cert = E.STAGE_ITERATIONS["certifying"] * 10.0
    write = 3 * E.WRITE_S_PER_STRUCTURE
    assert left == pytest.approx(30.0 + cert) and case_left == pytest.approx(left + 2 * (10.0 + left) + write)
    now["t"] = 50.0
    case.staged("a", "done")                                 # marked done at once, not at b's first tick
    assert case.finished == {"a": 50.0}
    case.update("b", 0.5, 0.9)
    assert case.case_left() is None                          # "b" has no trend yet
    now["t"] = 60.0
    case.staged(None, "writing")                              # the case writes its outputs
    assert case.case_left() == pytest.approx(write)
    side = E.CaseEta(4, sequential=False, clock=clock, workers=4, compare=False)
    now["t"] = 0.0
    for n in "abcd":
        side.update(n, 0.9, 0.99)
        side.staged(n, "growing", 100.0)
    now["t"] = 10.0
    for n in "abcd":
        left, total = side.update(n, 0.95, 0.99)
    assert total == pytest.approx(left + 4 * E.WRITE_S_PER_STRUCTURE)   # side by side: not 4 x left
    assert E.say(40.0) == "about 40 s left" and E.say(600.0) == "about 10 min left" and E.say(None) == ""


@pytest.mark.slow
@pytest.mark.parametrize("cold", [True, False])
def test_a_first_run_says_it_compiles_the_kernels(tmp_path, case_file, monkeypatch, cold):
    """The first run was silent for minutes while numba compiled: piped output (no live progress
    line) gets a note, only when numba's cache lacks the kernels."""
    from margins.engine import memory
    monkeypatch.setattr(memory, "kernels_compiled", lambda method="monte_carlo": not cold)
    r = _plan(case_file, tmp_path / "out")
    assert ("note: compiling the engine's kernels (numba, first run only" in casekit.flat(r.stderr)) is cold


@pytest.mark.slow
def test_the_progress_shows_each_stage_and_marks_a_structure_done(tmp_path, case_file):
    r = _plan(case_file, tmp_path / "out")
    text = casekit.flat(r.output)
    assert "1 of 1 structures done" in text and "done" in text and "…" not in r.output


def test_every_path_the_readme_and_the_help_texts_name_exists():
    """The README named configs/robot_mastoid_4axis.yaml (twice), which did not exist. The README,
    every page of docs/ (method.md among them) and benchmarks/README.md."""
    root = casekit.ROOT
    pages = sorted((root / "docs").rglob("*.md"))
    assert len(pages) >= 10 and root / "docs" / "method.md" in pages, pages
    texts = [(root / "README.md").read_text(), *(p.read_text() for p in pages),
             (root / "benchmarks" / "README.md").read_text()]
    texts += [CliRunner().invoke(app, [c, "--help"], env={"COLUMNS": "250"}).output for c in COMMANDS]
    named = set()
    for text in texts:
        named |= set(re.findall(r"(?<![\w./-])((?:configs|sample_cases|benchmarks|margins|errormodels|cli|tests|docs)"
                                r"/[\w./-]*\w)", text))
    named = {p for p in named if "/out/" not in p}          # outputs a command writes
    missing = sorted(p for p in named if not (root / p).exists())
    assert len(named) > 30 and not missing, missing


@pytest.mark.slow
def test_an_outer_level_not_grown_is_shown_and_counted(tmp_path):
    """When an inner level fails the outer ones are not grown: they appear as such, eta counts
    them at the last grown level's estimate (a lower bound, said), and the summary says which
    level its figures are of."""
    import json
    case = casekit.write_case(tmp_path / "case", structures=[{"name": "nerve", "label": 2, "preservation": [0.9, 0.95]}],
                              simulation={**casekit.DEFAULT_SIMULATION, "max_iterations": 1})
    r = _plan(case, tmp_path / "out")
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    s = rep["structures"][0]
    assert [lv["grown"] for lv in s["levels"]] == [True, False] and s["penalty"]["levels_not_grown"] == [2]
    inner = s["levels"][0]["validation"]["estimate"]
    assert abs(s["penalty"]["eta"] - 2 * (1 - inner)) < 1e-6
    md = (tmp_path / "out" / "report.md").read_text()
    assert "| nerve | 2 | 0.95 | - | not grown (an inner level failed) | **NO** |" in md
    assert f"penalty eta = {s['penalty']['eta']:.4g} at least" in md and "0.95 (figures: 0.9)" in md
    assert "not grown" in casekit.flat(r.output)
