"""`margin sensitivity`: variants of the budget, the ranking, the what-if scale."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

try:
    from tests import casekit as ck
    from tests import synth
except ImportError:  # tests/ run as plain folder
    import casekit as ck
    import synth
from cli.app import app
from errormodels.base import SourceContext
from errormodels.segmentation import Segmentation, SegmentationConfig
from margins.core.exceptions import InputError
from margins.engine.errormodel import ErrorModel
from margins.studies.sensitivity import ScaledSource, effects, parse_scales

runner = CliRunner()
BUDGET = {"sources": [{"type": "gaussian", "name": "setup", "sigma_mm": 0.3, "coupling": "shared"},
                      {"type": "uniform", "name": "jitter", "half_width_mm": 0.05, "coupling": "per_point"}]}
SIM = {"trials": 300, "validation_trials": 600, "seed": 0, "add_fraction": 0.25, "max_iterations": 60}


def cli(*args):
    r = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in r.stderr + r.stdout
    return r


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sens")
    case = ck.write_case(folder, budget=BUDGET, simulation=SIM)
    r = cli("sensitivity", case, "--json", "-q", "--scale", "jitter=2")
    return case, r, folder / "out" / "tiny-sensitivity"


def test_cli_ranks_sources_names_the_dominant_and_writes_the_page(run):
    case, r, out = run
    assert r.exit_code == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["dominant_source"] == "setup"                  # 0.3 mm shared vs 0.05 mm per point
    assert [e["source"] for e in res["effects"]] == ["setup", "jitter"]
    assert [v["key"] for v in res["variants"]] == ["all", "without:setup", "without:jitter", "only:setup",
                                                   "only:jitter", "as_given"]
    assert {e["source"]: e["scale"] for e in res["effects"]} == {"setup": 1.0, "jitter": 2.0}
    by = {v["key"]: v for v in res["variants"]}
    # Two sources: 'without jitter' is 'setup only' -- same sources, same random numbers.
    def figures(v):
        return [{k: x for k, x in r.items() if k != "runtime_s"} for r in v["structures"]]
    assert figures(by["without:jitter"]) == figures(by["only:setup"])
    s_all = by["all"]["structures"][0]
    assert {"margin_volume_mm3", "thickness_max_mm", "certified", "lower_bound"} <= set(s_all)
    assert by["without:setup"]["total_margin_mm3"] < by["all"]["total_margin_mm3"]
    assert res["trials"] == 300                               # the case's own trials (< 5000)
    assert sorted(p.name for p in out.iterdir()) == ["sensitivity.html", "sensitivity.json"]
    assert json.loads((out / "sensitivity.json").read_text())["dominant_source"] == "setup"
    page = (out / "sensitivity.html").read_text()
    assert "data:image/png;base64," in page and "setup" in page
    # nothing else beside the output (atomic write)
    assert sorted(p.name for p in out.parent.iterdir()) == ["tiny-sensitivity"]


def test_cli_table_names_the_dominant_source_and_reruns_into_its_folder(run, tmp_path):
    case, _, out = run
    r = cli("sensitivity", case, "-q", "--trials", "200")        # replaces the previous result
    assert r.exit_code == 0, r.stderr
    assert "dominant error source: setup" in ck.flat(r.stdout)
    assert "without setup" in r.stdout and "jitter only" in r.stdout
    assert json.loads((out / "sensitivity.json").read_text())["trials"] == 200


@pytest.mark.parametrize("scale, words", [("nosuch=0.5", "no error source named 'nosuch'"),
                                          ("setup", "use SOURCE=FACTOR"),
                                          ("setup=-1", "finite number >= 0"),
                                          ("setup=abc", "is not a number")])
def test_bad_scale_is_one_message_and_writes_nothing(tmp_path, scale, words):
    case = ck.write_case(tmp_path, budget=BUDGET, simulation=SIM)
    r = cli("sensitivity", case, "--scale", scale)
    assert r.exit_code == 1
    assert words in ck.flat(r.stderr) and "--scale" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_scaled_source_scales_every_kind_of_displacement_with_the_same_draws():
    g = synth.cube_grid(9, 0.5)
    pts = g.index_to_physical(np.array([[1, 2, 3], [4, 4, 4], [8, 0, 5]], float))
    vids = g.linear_ids(np.array([[1, 2, 3], [4, 4, 4], [8, 0, 5]]))
    for src in (synth.gaussian([0.2, 0.1, 0.3], "shared", g), synth.gaussian(0.2, "per_point", g),
                synth.uniform(0.1, "per_point", g)):
        plain = ErrorModel([src], 3, source_ids=[1])
        half = ErrorModel([ScaledSource(src, 0.5)], 3, source_ids=[1])
        e1 = plain.displacements(pts, plain.stream("rank", 50), vids)
        e2 = half.displacements(pts, half.stream("rank", 50), vids)
        assert np.allclose(e2, 0.5 * e1) and np.abs(e1).max() > 0
        th = plain.stream("rank", 5).theta
        xi = [np.ones((5, len(pts), t.L.shape[2])) for t in src.point_terms(pts)]
        scaled = ScaledSource(src, 0.5)
        assert np.allclose(scaled.exact_displacement(pts, 0.5 * th, xi), 0.5 * src.exact_displacement(pts, th, xi))
    seg = Segmentation(SegmentationConfig(type="segmentation", sigma_mm=0.2, mean_mm=0.1), SourceContext(g))
    a = ErrorModel([seg], 0).stream("stop", 40).thresh
    b = ErrorModel([ScaledSource(seg, 3.0)], 0).stream("stop", 40).thresh
    assert np.allclose(b, 3.0 * a)


def test_parse_scales_by_name_then_type():
    g = synth.cube_grid(5, 1.0)
    a, b = synth.gaussian(0.1, "shared", g), synth.gaussian(0.2, "per_point", g)
    a.name, b.name = "first", "second"
    assert parse_scales(["second=0.5"], [a, b], "x") == {1: 0.5}
    assert parse_scales(["gaussian=2"], [a, b], "x") == {0: 2.0, 1: 2.0}     # a type: all of them
    with pytest.raises(InputError, match="did you mean 'second'"):
        parse_scales(["secnd=1"], [a, b], "x")


def test_single_source_budget_is_its_own_dominant():
    rows = [{"structure": "s", "margin_volume_mm3": 5.0}]
    res = {"sources": [{"name": "only", "type": "gaussian", "scale": 1.0}],
           "variants": [{"key": "all", "total_margin_mm3": 5.0, "structures": rows}]}
    eff = effects(res)
    assert eff["dominant_source"] == "only" and eff["effects"][0]["drop_when_removed_mm3"] == 5.0


def test_variants_sharing_their_draws_plan_as_separate_plans_do(run):
    """The variants share one DrawMemo: each variant's figures are those of a plan of its budget
    with a model of its own (fresh draws), bit for bit."""
    from margins.case.model import load_case
    from margins.engine.errormodel import DrawMemo
    from margins.studies.sensitivity import DEFAULT_TRIALS, plan_structures, run_sensitivity
    case = load_case(run[0])
    res = run_sensitivity(case, {1: 2.0})
    settings = case.settings.merged(str(case.path), trials=min(case.settings.trials, DEFAULT_TRIALS),
                                    compare_uniform=False)
    srcs = [case.budget.sources[0], ScaledSource(case.budget.sources[1], 2.0)]
    keep = {"all": [0, 1], "without:setup": [1], "only:setup": [0]}
    for v in res["variants"]:
        if v["key"] not in keep:
            continue
        ids = keep[v["key"]]
        alone = ErrorModel([srcs[i] for i in ids], settings.seed, settings.burr_radius_mm, source_ids=ids,
                           draws=DrawMemo(0))
        rows = plan_structures(case, alone, settings)
        strip = [{k: x for k, x in r.items() if k != "runtime_s"} for r in rows]
        assert strip == [{k: x for k, x in r.items() if k != "runtime_s"} for r in v["structures"]], v["key"]
