"""`margin trajectory`: a drill path's certified risk, and the search for the safest."""

import json

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import stats
from typer.testing import CliRunner

from cli.app import app
from margins.case.model import load_case
from margins.certify.trajectory import RANK_STREAM, SELECT_STREAM
from margins.certify.verify import STREAM
from margins.core.markups import read_mrk_json
from margins.core.tunnel import segment_distance, surface_entries
from margins.engine.plan import error_model
from tests import casekit

H = 0.05
SHAPE = (100, 80, 20)
R_NERVE, R_DRILL, D_AXES, SIGMA = 0.4, 0.4, 1.3, 0.3
IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def nerve_case(tmp_path, offset: float, trials: int = 20000):
    """A nerve: a cylinder of radius R_NERVE along z through the whole grid (so extruded across the
    z faces), its axis at (2, 2) mm shifted by `offset` voxels, under one shared isotropic Gaussian."""
    i, j, _ = np.indices(SHAPE)
    ax = 2.0 + offset * H
    lab = (np.hypot(i * H - ax, j * H - ax) <= R_NERVE + 1e-9).astype(np.uint8) * 2
    geo = dict(spacing=(H, H, H), origin=(0.0, 0.0, 0.0), direction=IDENTITY)
    case_file = casekit.shared_gaussian_case(tmp_path, lab, geo, [{"name": "nerve", "label": 2, "preservation": 0.9}],
                                             SIGMA, {"trials": 2000, "validation_trials": trials, "seed": 3})
    return case_file, lab == 2, ax


def run(*args):
    return CliRunner().invoke(app, ["trajectory", *map(str, args)])


@pytest.mark.parametrize("offset", [0.0, 0.5])
@pytest.mark.slow
def test_a_tunnel_past_a_nerve_hits_the_2d_normal_closed_form_and_a_brute_force_hit_test(tmp_path, offset):
    """A tunnel parallel to the nerve at axis distance D under a shared isotropic Gaussian t
    preserves it iff |(D, 0) + t_xy| >= R_nerve + r (the z shift runs along both): P = the
    non-central chi-square (2 dof) tail. The count equals an independent hit test of every tunnel
    voxel on the same trials, exactly."""
    case_file, S, ax = nerve_case(tmp_path, offset)
    entry, target = (ax + D_AXES, ax, 0.2), (ax + D_AXES, ax, 0.75)
    r = run(case_file, "--entry", ",".join(map(str, entry)), "--target", ",".join(map(str, target)),
            "--diameter", 2 * R_DRILL, "-o", tmp_path / "out", "--json")
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    row = rep["trajectory"]["structures"][0]
    n = row["trials"]
    assert n == 20000 and rep["stream"] == STREAM
    # independent: the same trials' shifts, every tunnel voxel displaced, nearest-cell test (extruded in z)
    case = load_case(case_file)
    theta = error_model(case).stream(STREAM, n).theta
    idx = np.argwhere(np.ones(SHAPE, bool))
    idx = idx[segment_distance(idx * H, entry, target) <= R_DRILL + 1e-3 * H]
    assert len(idx) == rep["tunnel_voxels"]
    failed = np.zeros(n, bool)
    for a in range(0, n, 1000):
        q = np.rint(idx[None] + theta[a:a + 1000, None, :] / H).astype(int)
        q[..., 2] = np.clip(q[..., 2], 0, SHAPE[2] - 1)
        ok = np.all((q >= 0) & (q < np.asarray(SHAPE)), axis=-1)
        q = np.clip(q, 0, np.asarray(SHAPE) - 1)
        failed[a:a + 1000] = (ok & S[q[..., 0], q[..., 1], q[..., 2]]).any(axis=1)
    assert row["preserved"] == n - failed.sum()
    # the closed form, with both radii known to within half a voxel's face diagonal
    h = H * np.sqrt(2) / 2
    lo, hi = (stats.ncx2.sf(((R_NERVE + R_DRILL + d) / SIGMA) ** 2, 2, (D_AXES / SIGMA) ** 2) for d in (h, -h))
    se = np.sqrt(lo * (1 - lo) / n)
    mid = stats.ncx2.sf(((R_NERVE + R_DRILL) / SIGMA) ** 2, 2, (D_AXES / SIGMA) ** 2)
    assert lo - 3 * se <= row["estimate"] <= hi + 3 * se, (lo, row["estimate"], hi)
    assert abs(row["estimate"] - mid) <= 4 * se + 0.25 * (hi - lo), (mid, row["estimate"])
    assert row["tunnel_voxels_inside"] == 0
    assert abs(row["wall_clearance_mm"] - (D_AXES - R_DRILL - R_NERVE)) <= H + 1e-9
    # outputs on the CT's grid: the tunnel, the risk map (zero off the tunnel), the line markup
    ct = sitk.ReadImage(str(tmp_path / "ct.nii.gz"))
    tun_img = sitk.ReadImage(str(tmp_path / "out" / "tunnel.nii.gz"))
    for f in ("GetOrigin", "GetSpacing", "GetDirection", "GetSize"):
        assert np.allclose(getattr(tun_img, f)(), getattr(ct, f)()), f
    tunnel = np.transpose(sitk.GetArrayFromImage(tun_img), (2, 1, 0)) > 0
    assert tunnel.sum() == len(idx) and tunnel[tuple(idx.T)].all()
    risk = np.transpose(sitk.GetArrayFromImage(sitk.ReadImage(str(tmp_path / "out" / "risk_nerve.nii.gz"))),
                        (2, 1, 0))
    assert risk.max() > 0.001 and not risk[~tunnel].any()
    names, pts = read_mrk_json(tmp_path / "out" / "trajectory.mrk.json")
    assert names == ["entry", "target"] and np.allclose(pts, [entry, target])
    assert json.loads((tmp_path / "out" / "trajectory.mrk.json").read_text())["markups"][0]["type"] == "Line"


def test_a_tunnel_through_the_nerve_preserves_it_never_and_exits_3(tmp_path):
    case_file, S, ax = nerve_case(tmp_path, 0.0, trials=600)
    r = run(case_file, f"--entry={ax + 0.2},{ax},0.2", "--target", f"{ax + 0.2},{ax},0.7", "--diameter", 0.8,
            "-o", tmp_path / "out")
    assert r.exit_code == 3, r.output
    row = json.loads((tmp_path / "out" / "trajectory.json").read_text())["trajectory"]["structures"][0]
    assert row["estimate"] == 0.0 and row["passed"] is False and row["tunnel_voxels_inside"] > 0
    assert row["wall_clearance_mm"] < 0
    assert "does NOT preserve" in r.stdout


@pytest.mark.parametrize("args,field,what", [
    (["--entry", "1,2", "--target", "2,2,0.5", "--diameter", "0.8"], "--entry",
     "'1,2' needs X,Y,Z (three numbers, mm, LPS) or the name of a point (give the points with --points)"),
    (["--entry", "3,2,0.2", "--target", "2,2,x", "--diameter", "0.8"], "--target",
     "'2,2,x' needs X,Y,Z (three numbers, mm, LPS) or the name of a point"),
    (["--entry", "9,2,0.2", "--target", "2,2,0.5", "--diameter", "0.8"], "--entry", "lies outside the CT"),
    (["--entry", "3,2,0.2", "--target", "tip", "--diameter", "0.8"], "--target", "neither X,Y,Z"),
    (["--entry", "3,2,0.2", "--target", "2,2,0.5", "--diameter", "0"], "--diameter", "must be > 0 mm"),
    (["--entry", "3,2,0.2", "--target", "3,2,0.2", "--diameter", "0.8"], "--entry", "the same point"),
    (["--entry", "3,2,0.2", "--target", "2,2,0.5", "--diameter", "0.8", "--search", "-1"], "--search", "> 0 mm"),
    (["--entry", "3,2,0.2", "--target", "2,2,0.5", "--diameter", "0.8", "--step", "0.1"], "--step", "needs --search"),
    (["--entry", "3,2,0.2", "--target", "2,2,0.5", "--diameter", "0.8", "--search", "1", "--bone-hu", "nan"],
     "--bone-hu", "finite HU value"),
    (["--entry", "3,2,0.2", "--target", "2,2,0.5", "--diameter", "0.06"], "--diameter", "thinner than the CT's voxel"),
    (["--entry", "E", "--target", "2,2,0.5", "--diameter", "0.8", "--points", "missing.csv"], "--points",
     "file not found"),
])
def test_bad_trajectories_are_refused_before_any_work(tmp_path, args, field, what):
    case_file, _, _ = nerve_case(tmp_path, 0.0, trials=600)
    r = run(case_file, *args, "-o", tmp_path / "out")
    assert r.exit_code == 1, r.output
    assert f": {field}: " in casekit.flat(r.output) and what in casekit.flat(r.output) and "Traceback" not in r.output
    assert not (tmp_path / "out").exists()


def test_points_by_name_from_a_markups_file(tmp_path):
    from margins.core.markups import write_mrk_json
    case_file, _, ax = nerve_case(tmp_path, 0.0, trials=600)
    write_mrk_json(tmp_path / "pts.mrk.json", [[ax + 1.3, ax, 0.2], [ax + 1.3, ax, 0.75]], ["E", "T"])
    r = run(case_file, "--entry", "E", "--target", "T", "--points", tmp_path / "pts.mrk.json", "--diameter", 0.8,
            "-o", tmp_path / "a", "--json")
    assert r.exit_code == 0, r.output
    assert np.allclose(json.loads(r.stdout)["trajectory"]["entry_mm"], [ax + 1.3, ax, 0.2])
    r = run(case_file, "--entry", "X", "--target", "T", "--points", tmp_path / "pts.mrk.json", "--diameter", 0.8,
            "-o", tmp_path / "b")
    assert r.exit_code == 1 and "no point named 'X' (the points are: E, T)" in casekit.flat(r.output)
    r = run(case_file, "--entry", "1,2", "--target", "T", "--points", tmp_path / "pts.mrk.json", "--diameter", 0.8,
            "-o", tmp_path / "b")
    assert r.exit_code == 1 and ("--entry: '1,2' needs X,Y,Z (three numbers, mm, LPS) or the name of a point "
                                 "(the points are: E, T)") in casekit.flat(r.output), r.output
    write_mrk_json(tmp_path / "twice.mrk.json", [[ax + 1.3, ax, 0.2], [ax, ax, 0.2]], ["E", "E"])
    r = run(case_file, "--entry", "E", "--target", "T", "--points", tmp_path / "twice.mrk.json", "--diameter", 0.8,
            "-o", tmp_path / "c")
    assert r.exit_code == 1 and "--points: point names given more than once: E" in casekit.flat(r.output)
    # --force never replaces the folder that holds the points
    (tmp_path / "d").mkdir()
    write_mrk_json(tmp_path / "d" / "pts.mrk.json", [[ax + 1.3, ax, 0.2], [ax + 1.3, ax, 0.75]], ["E", "T"])
    r = run(case_file, "--entry", "E", "--target", "T", "--points", tmp_path / "d" / "pts.mrk.json", "--diameter",
            0.8, "-o", tmp_path / "d", "--force")
    assert r.exit_code == 1 and (tmp_path / "d" / "pts.mrk.json").exists(), r.output


def test_a_structure_on_the_drill_line_beyond_the_entry_is_not_preserved(tmp_path):
    """The shaft: a nerve in the air above the bone, on the line from the target out through the
    entry, is cut although the tunnel (entry -> target) clears it; the search never offers such an
    entry."""
    case_file = window_case(tmp_path)
    lab = casekit.read_array(tmp_path / "labels.nii.gz")
    i, j, k = np.indices(SHAPE_S)
    lab[(np.hypot(i * HS - 4.0, j * HS - 3.0) <= 0.25) & (k == SURF_K + 4)] = 6          # a vessel 0.4 mm above the entry
    casekit.write_image(tmp_path / "labels.nii.gz", lab, spacing=(HS, HS, HS), origin=(0.0, 0.0, 0.0),
                        direction=IDENTITY)
    spec = casekit.yaml.safe_load((tmp_path / "case.yaml").read_text())
    spec["structures"].append({"name": "vessel", "label": 6, "preservation": 0.9})
    casekit.write_yaml(tmp_path / "case.yaml", spec)
    r = run(case_file, "--entry", f"4,3,{SURF_K * HS}", "--target", "4,3,0.5", "--diameter", 0.6, "-o",
            tmp_path / "out", "--json")
    assert r.exit_code == 3, r.output
    doc = casekit.valid_output("trajectory", tmp_path / "out" / "trajectory.json")    # a structure the line meets
    assert json.loads(r.stdout) == doc
    row = next(s for s in doc["trajectory"]["structures"] if s["name"] == "vessel")
    assert row["tunnel_voxels_inside"] == 0 and row["shaft_voxels_inside"] > 0 and row["passed"] is False
    case = load_case(case_file)
    blocked = case.structures[-1].mask
    pts = surface_entries(case.image, case.grid, (4.0, 3.0, 3.5), (4.0, 3.0, 0.5), 0.6, 0.1, 300.0, blocked)
    near = np.hypot(pts[:, 0] - 4, pts[:, 1] - 3) <= 0.15
    assert len(pts) > 20 and not near.any()


# the search: four nerves framing a window the tunnel must pass, the target below, bone up to a surface
HS = 0.1
SHAPE_S = (80, 60, 40)
C_W, SURF_K = 0.95, 35


def window_case(tmp_path):
    """Nerves of radius 0.2 mm: two along y at x = 4 -+ 0.95 mm (z = 2.2), two along x at
    y = 3 -+ 0.95 (z = 1.6), each through the whole grid (extruded); bone (1000 HU) up to z index
    35, air above; the target at (4, 3, 0.5) below the window's centre. A tunnel from (x, y) on the
    surface to the target crosses the nerves' planes at 57 % and 37 % of its offset: the worst
    nerve's risk is smallest for the entry straight above the target and grows linearly (a kink,
    not a flat top) away from it. The search's drill (0.7 mm) is 3.5 voxels in radius, so the
    centred tunnel's voxels are symmetric and any offset moves its wall by a voxel towards a nerve
    (with a radius of whole voxels the centred tunnel holds both wall columns and is the widest)."""
    i, j, k = np.indices(SHAPE_S)
    lab = np.zeros(SHAPE_S, np.uint8)
    for sgn, label in ((-1, 2), (1, 3)):
        lab[np.hypot(i * HS - (4.0 + sgn * C_W), k * HS - 2.2) <= 0.2 + 1e-9] = label
        lab[np.hypot(j * HS - (3.0 + sgn * C_W), k * HS - 1.6) <= 0.2 + 1e-9] = label + 2
    ct = np.where(k <= SURF_K, 1000, -1000).astype(np.int16)
    geo = dict(spacing=(HS, HS, HS), origin=(0.0, 0.0, 0.0), direction=IDENTITY)
    return casekit.shared_gaussian_case(
        tmp_path, lab, geo, [{"name": n, "label": v, "preservation": 0.95}
                             for n, v in (("left", 2), ("right", 3), ("front", 4), ("back", 5))],
        0.2, {"trials": 1500, "validation_trials": 6000, "seed": 5}, ct=ct)


@pytest.mark.slow
def test_the_search_finds_the_entry_above_the_target_and_certifies_it_on_fresh_trials(tmp_path):
    case_file = window_case(tmp_path)
    given = (4.3, 3.2, SURF_K * HS)
    r = run(case_file, "--entry", ",".join(map(str, given)), "--target", "4,3,0.5", "--diameter", 0.7,
            "--search", 0.6, "--step", 0.1, "--finalists", 4, "-o", tmp_path / "out", "--json")
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert casekit.valid_output("trajectory", tmp_path / "out" / "trajectory.json") == rep    # with the search's parts
    sr, best = rep["search"], rep["trajectory"]
    assert sr["rank_stream"] == RANK_STREAM != rep["stream"] == STREAM and sr["rank_trials"] == 1500
    assert sr["candidates"] > 50 and len(sr["finalists_ranked"]) == 4
    assert np.allclose(best["entry_mm"][:2], [4.0, 3.0], atol=1e-6), best["entry_mm"]
    # the given entry (its tunnel tilted towards the right and the back nerves) ranks below the best
    given_doc = next(d for d in sr["ranking"] if d["given_entry"])
    assert given_doc["estimate_share"] > sr["ranking"][0]["estimate_share"]
    # the chosen entry is certified on `verify`, which neither the ranking nor the comparison of the
    # finalists (on `trajectory-select`) saw: its figures are exactly those of `margin trajectory`
    # with its entry alone
    assert sr["select_stream"] == SELECT_STREAM and all(d["stream"] == SELECT_STREAM for d in sr["finalists_ranked"])
    assert best["stream"] == STREAM and best["candidate"] == sr["finalists_ranked"][0]["candidate"]
    r2 = run(case_file, "--entry", ",".join(map(repr, best["entry_mm"])), "--target", "4,3,0.5", "--diameter", 0.7,
             "-o", tmp_path / "alone", "--json")
    shown = run(case_file, "--entry", ",".join(map(str, given)), "--target", "4,3,0.5", "--diameter", 0.7,
                "--search", 0.3, "--step", 0.15, "--finalists", 2, "-o", tmp_path / "shown")
    assert shown.exit_code == 0 and "ranked" in shown.stderr             # every stage shows its progress
    assert "comparing finalist 1/2 on fresh trials" in shown.stderr and "comparing finalist 2/2" in shown.stderr
    assert "certifying the trajectory on trials of its own" in shown.stderr
    assert r2.exit_code == 0, r2.output
    alone = json.loads(r2.stdout)["trajectory"]["structures"]
    keys = ("preserved", "estimate", "lower_bound", "trials", "evaluated_voxels", "wall_clearance_mm")
    assert [{k: s[k] for k in keys} for s in alone] == [{k: s[k] for k in keys} for s in best["structures"]]
    assert [d["risk_share"] for d in sr["finalists_ranked"]] == sorted(d["risk_share"] for d in sr["finalists_ranked"])


def test_surface_entries_lie_on_the_outer_surface_seen_along_the_drill(tmp_path):
    """Candidates: bone voxels with a non-bone neighbour, within the radius, one per step, and
    none under an overhang (the ray outward meets bone again)."""
    case = load_case(window_case(tmp_path))
    ct = case.image.copy()
    pts = surface_entries(ct, case.grid, (4.0, 3.0, 3.5), (4.0, 3.0, 0.5), 1.0, 0.2)
    assert len(pts) > 50
    assert np.allclose(pts[:, 2], SURF_K * HS) and np.all(np.hypot(pts[:, 0] - 4, pts[:, 1] - 3) <= 1.0 + 1e-9)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(pts)) * 9
    assert d.min() >= 0.1 - 1e-9
    ct[:40, :, SURF_K + 3] = 1000          # a roof over x < 4 mm
    covered = surface_entries(ct, case.grid, (4.0, 3.0, 3.5), (4.0, 3.0, 0.5), 1.0, 0.2)
    low = covered[np.isclose(covered[:, 2], SURF_K * HS)]
    assert len(low) and np.all(low[:, 0] >= 4.0 - 1e-6)         # the old surface under the roof is gone
    assert np.allclose(covered[~np.isclose(covered[:, 2], SURF_K * HS), 2], (SURF_K + 3) * HS)  # the roof's top


@pytest.mark.slow
def test_the_cochlear_access_sample_has_its_2_5_mm_recess_and_the_readme_figures(tmp_path):
    """The committed phantom (sample_cases/cochlear_access): the centred path clears the nerve and
    the chorda by 0.5 mm each (a 2.5 mm recess for the 1.5 mm drill), the hand-placed entry passes
    the nerve 0.25 mm nearer; `margin trajectory` on that entry prints the README's row."""
    import re

    from margins.core.markups import read_mrk_json
    root = casekit.ROOT
    case_dir = root / "sample_cases" / "cochlear_access"
    case = load_case(case_dir / "case.yaml")
    names, pts = read_mrk_json(case_dir / "points.mrk.json")
    p = dict(zip(names, pts, strict=True))
    by = {s.name: case.grid.index_to_physical(np.argwhere(s.mask).astype(float)) for s in case.structures}
    clear = {n: segment_distance(v, p["entry_centred"], p["round_window"]).min() - 0.75 for n, v in by.items()}
    assert abs(clear["facial_nerve"] - 0.5) <= 0.1 and abs(clear["chorda_tympani"] - 0.5) <= 0.1
    assert abs(clear["facial_nerve"] + clear["chorda_tympani"] + 1.5 - 2.5) <= 0.1
    assert min(clear["ossicles"], clear["external_auditory_canal"]) > 1.0
    nerve_planned = segment_distance(by["facial_nerve"], p["entry_planned"], p["round_window"]).min() - 0.75
    assert abs(clear["facial_nerve"] - nerve_planned - 0.25) <= 0.05
    r = run(case_dir / "case.yaml", "--points", case_dir / "points.mrk.json", "--entry", "entry_planned",
            "--target", "round_window", "--diameter", 1.5, "-o", tmp_path / "out", "--json")
    assert r.exit_code == 3, r.output
    rows = {s["name"]: s for s in json.loads(r.stdout)["trajectory"]["structures"]}
    readme = (root / "README.md").read_text()
    for name, label in (("facial_nerve", "facial nerve"), ("chorda_tympani", "chorda tympani"),
                        ("ossicles", "ossicles"), ("external_auditory_canal", "external auditory canal")):
        m = re.search(rf"^\| {label} \(0\.\d+\) \| ([0-9.]+), ([0-9.]+), ([0-9.]+) mm", readme, re.M)
        assert m, label
        s = rows[name]
        assert (f"{s['estimate']:.5f}", f"{s['lower_bound']:.5f}", f"{s['wall_clearance_mm']:.2f}") == m.groups(), name
