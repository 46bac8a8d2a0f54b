"""verify.html and trajectory.html: beside their JSON, self-contained, the JSON's figures as the
terminal prints them, one decodable slice figure per structure (and the search's), provenance."""

import base64
import hashlib
import html
import re
from pathlib import Path

import numpy as np
from scipy import ndimage
from typer.testing import CliRunner

from cli.app import app
from margins.core.geometry import Grid
from margins.core.markups import write_mrk_json
from margins.core.tunnel import segment_distance
from margins.outputs.slices import LPSView, heat_scale
from margins.outputs.trajectoryhtml import closest_approach
from margins.outputs.verifyhtml import risk_centre
from tests import casekit
from tests.certify.test_trajectory import HS, R_DRILL, SURF_K, nerve_case, window_case

IMG = re.compile(r'<img data-structure="([^"]+)" data-kind="(\w+)"[^>]*src="data:image/png;base64,([^"]+)"')
SPACING = (0.1, 0.1, 0.1)


def run(*args):
    return CliRunner().invoke(app, list(map(str, args)))


def pngs(text: str) -> list[tuple[str, str]]:
    """(structure, kind) of every embedded figure, each checked to be a PNG with a header."""
    out = []
    for name, kind, b64 in IMG.findall(text):
        data = base64.b64decode(b64, validate=True)
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) > 1000
        out.append((name, kind))
    assert len(out) == text.count("<img ")                # every image is one of them
    return out


def row(text: str, first: str, table: int = 0) -> list[str]:
    """The cells (tags stripped) of the row whose first cell is `first` in the page's `table`-th table."""
    tab = re.findall(r"<table>.*?</table>", text, flags=re.S)[table]
    for tr in re.findall(r"<tr>(.*?)</tr>", tab, flags=re.S):
        cells = [html.unescape(re.sub(r"<[^>]+>", "", c)) for c in re.findall(r"<td>(.*?)</td>", tr, flags=re.S)]
        if cells and cells[0] == first:
            return cells
    raise AssertionError(f"no row {first!r}")


def self_contained(text: str) -> None:
    refs = re.findall(r"""(?:src|href)\s*=\s*["']([^"']*)["']""", text)
    assert refs and all(r.startswith("data:image/png;base64,") for r in refs)
    assert "http" not in "".join(refs) and "<script" not in text and "<link" not in text and "url(" not in text


def provenance_holds(text: str, rep: dict, doing: str) -> None:
    """Every input with its absolute path and hash, the date, the version, the runtime."""
    prov = text[text.index("<h2>Provenance</h2>"):]
    for v in rep["inputs"].values():
        assert f"<code>{v['sha256']}</code>" in prov and f"<code>{Path(v['path']).resolve()}</code>" in prov
    assert rep["created_utc"] in prov and f"margin {rep['version']}" in prov
    assert f"after {rep['runtime_s']:.1f} s of {doing}" in prov
    assert all(html.escape(s["detail"]) in prov for s in rep["error_budget"]["sources"])


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def two_balls(tmp_path):
    """Balls A (r 0.6 mm, label 2) and B (r 0.4 mm, label 3) under a shared Gaussian of 0.15 mm;
    the plan: every voxel beyond 0.3 mm of A, B's voxels among them (so B is never preserved)."""
    shape = (44, 44, 44)
    i, j, k = np.indices(shape)
    lab = np.zeros(shape, np.uint8)
    lab[np.sqrt((i - 15) ** 2 + (j - 15) ** 2 + (k - 20) ** 2) * 0.1 <= 0.6] = 2
    lab[np.sqrt((i - 33) ** 2 + (j - 32) ** 2 + (k - 22) ** 2) * 0.1 <= 0.4] = 3
    geo = dict(spacing=SPACING, origin=(3.0, -2.0, 7.5), direction=casekit.DIRECTION)
    plan = ndimage.distance_transform_edt(lab != 2, sampling=SPACING) > 0.3
    casekit.write_image(tmp_path / "plan.nii.gz", plan.astype(np.uint8), **geo)
    return casekit.shared_gaussian_case(tmp_path, lab, geo, [{"name": "ball_a", "label": 2, "preservation": 0.5},
                                                             {"name": "ball_b", "label": 3, "preservation": 0.9}],
                                        0.15, {"trials": 200, "validation_trials": 600, "seed": 3})


def test_verify_html_shows_the_verdict_slices_and_provenance_of_verify_json(tmp_path):
    case_file = two_balls(tmp_path)
    out = tmp_path / "out"
    r = run("verify", case_file, "--plan", tmp_path / "plan.nii.gz", "-o", out)
    assert r.exit_code == 3, r.output
    rep = casekit.valid_output("verify", out / "verify.json")
    assert f"open: {out / 'verify.html'}" in casekit.flat(r.stdout)
    text = (out / "verify.html").read_text(encoding="utf-8")
    self_contained(text)
    a, b = rep["structures"]
    assert a["passed"] and a["max_voxel_risk"] > 0 and not b["passed"] and b["plan_voxels_inside"] > 0
    for s in rep["structures"]:                          # the verdict table: the JSON's figures as printed
        assert row(text, s["name"]) == [s["name"], f"{s['preservation_target']}", f"{s['estimate']:.5f}",
                                        f"{s['lower_bound']:.5f}", f"{s['confidence']:g}",
                                        "yes" if s["passed"] else "NO", f"{s['trials']}", f"{s['closest_mm']:.2f}",
                                        f"{s['plan_voxels_inside']}"]
        assert f"{s['estimate']:.5f} ({s['preserved']} of {s['trials']} trials preserved)" in text
    assert f"{b['plan_voxels_inside']} plan voxels lie inside it</span>" in text
    assert "Every structure is preserved as wanted: <span class=no>NO</span>" in text
    assert pngs(text) == [("ball_a", "slices"), ("ball_b", "slices")]
    # provenance: the plan file joins the case's inputs, hashed as it is on disk
    assert rep["inputs"]["plan"] == {"path": str((tmp_path / "plan.nii.gz").resolve()),
                                     "sha256": sha256(tmp_path / "plan.nii.gz")}
    assert rep["inputs"]["image"]["sha256"] == sha256(tmp_path / "ct.nii.gz")
    provenance_holds(text, rep, "verification")


def test_trajectory_html_shows_the_path_its_closest_approach_notes_and_provenance(tmp_path):
    case_file, _, ax = nerve_case(tmp_path, 0.0, trials=600)
    spec = casekit.yaml.safe_load(case_file.read_text())
    spec["simulation"]["burr_radius_mm"] = 0.1                   # the tunnel holds the drill: a note
    casekit.write_yaml(case_file, spec)
    write_mrk_json(tmp_path / "pts.mrk.json", [[ax + 1.3, ax, 0.2], [ax + 1.3, ax, 0.75]], ["E", "T"])
    out = tmp_path / "out"
    r = run("trajectory", case_file, "--entry", "E", "--target", "T", "--points", tmp_path / "pts.mrk.json",
            "--diameter", 2 * R_DRILL, "-o", out)
    assert r.exit_code == 0, r.output
    rep = casekit.valid_output("trajectory", out / "trajectory.json")
    assert f"open: {out / 'trajectory.html'}" in casekit.flat(r.stdout)
    text = (out / "trajectory.html").read_text(encoding="utf-8")
    self_contained(text)
    t = rep["trajectory"]
    (s,) = t["structures"]
    assert row(text, "nerve") == ["nerve", f"{s['preservation_target']}", f"{s['estimate']:.5f}",
                                  f"{s['lower_bound']:.5f}", f"{s['confidence']:g}", "yes", f"{s['trials']}",
                                  f"{s['wall_clearance_mm']:.2f}", "0"]
    assert f"Risk share {t['risk_share']:.3f}" in text and f"{t['length_mm']:.1f} mm" in text
    # the closest approach: the axis distance, less the drill's radius, is the JSON's wall clearance
    m = re.search(r"lies ([0-9.]+) mm from the drill's axis, at \(([^)]+)\) mm, ([0-9.]+) mm from the entry", text)
    assert m and abs(float(m.group(1)) - R_DRILL - s["wall_clearance_mm"]) <= 0.006
    assert f"the tunnel's wall clears it by {s['wall_clearance_mm']:.2f} mm" in text
    assert any("burr_radius_mm" in n for n in rep["notes"])
    assert all(f"<li>{html.escape(n)}</li>" in text for n in rep["notes"])
    assert pngs(text) == [("nerve", "slices")]
    assert rep["inputs"]["points"]["sha256"] == sha256(tmp_path / "pts.mrk.json")
    provenance_holds(text, rep, "certification")


def test_trajectory_search_html_has_the_candidates_the_finalists_and_a_figure_each(tmp_path):
    case_file = window_case(tmp_path)
    out = tmp_path / "out"
    r = run("trajectory", case_file, "--entry", f"4.3,3.2,{SURF_K * HS}", "--target", "4,3,0.5", "--diameter", 0.7,
            "--search", 0.3, "--step", 0.15, "--finalists", 2, "-o", out)
    assert r.exit_code in (0, 3), r.output
    rep = casekit.valid_output("trajectory", out / "trajectory.json")
    text = (out / "trajectory.html").read_text(encoding="utf-8")
    self_contained(text)
    names = [s["name"] for s in rep["trajectory"]["structures"]]
    assert pngs(text) == [("search", "search")] + [(n, "slices") for n in names]
    sr = rep["search"]
    for d in sr["finalists_ranked"]:                      # the finalists, as the terminal prints them
        worst = next(s for s in d["structures"] if s["name"] == d["worst_structure"])
        entry = ", ".join(f"{v:.2f}" for v in d["entry_mm"]) + (" (given)" if d["given_entry"] else "")
        assert row(text, str(d["rank"]), table=1) == [str(d["rank"]), entry, f"{d['risk_share']:.3f}",
                                                     "yes" if d["all_passed"] else "NO", worst["name"],
                                                     f"{worst['lower_bound']:.5f}", f"{d['min_clearance_mm']:.2f}"]
    ranked = re.findall(r"<tr>.*?</tr>", re.findall(r"<table>.*?</table>", text, flags=re.S)[2], flags=re.S)
    assert len(ranked) == 1 + len(sr["ranking"]) == 1 + sr["candidates"]
    for n, d in enumerate(sr["ranking"], start=1):
        cells = row(text, str(n), table=2)
        assert cells[1] == str(d["candidate"]) and cells[3] == f"{d['estimate_share']:.3f}"
        assert cells[5:] == [f"{d['estimates'][s]:.5f}" for s in names]
    for s in rep["trajectory"]["structures"]:
        assert row(text, s["name"])[2:4] == [f"{s['estimate']:.5f}", f"{s['lower_bound']:.5f}"]


def test_closest_approach_is_the_structure_voxel_nearest_the_axis():
    g = Grid((12, 10, 8), (0.5, 0.25, 1.0), (3.0, -1.0, 7.0), (0.0, 0.0, -1.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0))
    rng = np.random.default_rng(1)
    mask = rng.random(g.size) < 0.05
    a, b = g.index_to_physical(np.array([[1.0, 1.0, 1.0], [10.0, 8.0, 6.0]]))
    q, p, d = closest_approach(g, mask, a, b)
    vox = g.index_to_physical(np.argwhere(mask).astype(float))
    assert np.isclose(d, segment_distance(vox, a, b).min()) and np.isclose(np.linalg.norm(q - p), d)
    assert np.isclose(segment_distance(q[None], a, b)[0], d) and np.isclose(segment_distance(p[None], a, b)[0], 0)


def test_verify_slices_go_through_the_voxel_of_highest_risk_on_a_flipped_grid():
    g = Grid((6, 7, 8), (0.5, 1.0, 2.0), (3.0, -1.0, 7.0), (0.0, 0.0, -1.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0))
    view = LPSView(g)
    risk = np.zeros(g.size, np.float32)
    risk[4, 2, 5], risk[1, 1, 1] = 0.3, 0.1
    mask = np.zeros(g.size, bool)
    mask[0, 0, 0] = True
    centre, risky = risk_centre(view, view(mask), view(risk))
    assert risky and np.allclose(view.point(centre), g.index_to_physical(np.array([[4.0, 2.0, 5.0]]))[0])
    centre, risky = risk_centre(view, view(mask), view(np.zeros_like(risk)))     # no risk: the structure
    assert not risky and np.allclose(view.point(centre), g.index_to_physical(np.zeros((1, 3)))[0])


def test_a_risk_map_of_zeros_gets_a_scale_of_0_to_1_and_says_so():
    """The sample's facial nerve: no plan voxel puts it at risk; its bar read 0 .. 1e-12."""
    assert heat_scale(np.zeros((3, 4, 5))) == (1.0, " (0 everywhere)")
    risk = np.zeros((3, 4, 5))
    risk[1, 2, 3] = 0.25
    assert heat_scale(risk) == (0.25, "")
