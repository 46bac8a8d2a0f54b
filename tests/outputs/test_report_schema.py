"""The output files' contract (report.json, verify.json, trajectory.json): the shipped JSON Schemas
are the ones the models generate, a changed model without a new schema version fails, and the
reports plans write validate against the schema (verify.json and trajectory.json: in
tests/certify, on every variant those tests write)."""

import copy
import json

import jsonschema
import pytest
from typer.testing import CliRunner

from cli.app import app
from margins.outputs import schema
from tests import casekit

# Every published schema version and the digest of its schema text. A model change gives a new
# digest: give it a new SCHEMA_VERSION (margins/outputs/schema.py says how), add the line here and
# regenerate the shipped file with `python -m margins.outputs.schema`.
PUBLISHED = {("report", "1.0"): "b952d993c7c5b77496e65c7201d4e2d5b842f134500830d7a91c92e106381385",
             ("verify", "1.0"): "69a8613852a9fb4f8320fb81aaf184b9c78811d74886c8a2405119eef3b5fa71",
             ("trajectory", "1.0"): "0d37318ac859a8c4d172db545923dd44447d0b37d95e7fd4fd06241b19dafcc0",
             ("report", "1.1"): "e325c9f979ec56b5ab7ed874fc13417bc8eddbaff8c4d12ffb1c82ab3bdb4f44",   # created_utc
             ("verify", "1.1"): "45ca3f4741226e08165dbb73d339ab74d765ad05028b4ebac2552c129b380706",
             ("trajectory", "1.1"): "cbb7dc296a9bc376d811fa84b4544ce806c290ea73f14fa3d53732a2338361ce",
             ("report", "1.2"): "17a1cbdb09611ca85b07045c4b72d3e9a591fef32c825a9633a1c6b674319c7d",
             ("verify", "1.2"): "760e69c6ee261a64c8e3660a084ad5e193c0454007ace8419be77e5afc8dbd5b",   # provenance
             ("trajectory", "1.2"): "64566af91f9c3ea07c7d7ef03789a5950015285a8fe18c8cf38e9d0a40a7469e"}


def test_the_shipped_schema_is_the_generated_one_and_its_version_is_published():
    for kind in schema.MODELS:
        shipped = (schema.SCHEMA_DIR / f"{kind}.schema.json").read_text()
        assert shipped == schema.schema_text(kind), f"regenerate: python -m margins.outputs.schema ({kind})"
        assert PUBLISHED.get((kind, schema.SCHEMA_VERSION)) == schema.schema_digest(kind), (
            f"the {kind} models changed: bump SCHEMA_VERSION ({schema.SCHEMA_VERSION}) and publish its digest")


def test_a_changed_field_changes_the_digest(monkeypatch):
    """The guard above can fail: one more optional field is another schema."""
    from pydantic import create_model
    grown = create_model("PlanReport", __base__=schema.PlanReport, extra_field=(int | None, None))
    monkeypatch.setitem(schema.MODELS, "report", grown)
    assert schema.schema_digest("report") != PUBLISHED[("report", schema.SCHEMA_VERSION)]


def test_the_order_the_models_list_fields_in_is_not_the_contract(monkeypatch):
    """The digest is of the contract: the same fields in another order are the same schema, and
    another field is not (so the comparison can fail)."""
    from pydantic import create_model
    fields = {n: (f.annotation, f) for n, f in schema.Thickness.model_fields.items()}
    texts = {}
    for order, names in (("as declared", list(fields)), ("reversed", list(fields)[::-1]),
                         ("one more", list(fields) + ["mean"])):
        model = create_model("Thickness", __config__=schema.Thickness.model_config,
                             **{n: fields.get(n, (float, ...)) for n in names})
        monkeypatch.setitem(schema.MODELS, "probe", model)
        texts[order] = schema.schema_text("probe")
    assert texts["as declared"] == texts["reversed"]
    assert texts["one more"] != texts["as declared"]


def test_report_json_writes_every_field_as_built_in_the_files_order(report_plan):
    """The typed report loses nothing on the way to report.json: the text equals the fields as the
    builder made them (key order included), for a plan with nested levels, a level not grown, a
    target and the uniform comparison."""
    from margins.outputs.report import build_report, report_content, report_json
    content = report_content(report_plan)
    assert any(not lv["grown"] for lv in content["structures"][0]["levels"])
    assert report_json(build_report(report_plan)) == json.dumps(content, indent=2) + "\n"


@pytest.fixture(scope="module")
def report_plan(tmp_path_factory):
    """A plan (in process) whose outer level is not grown (one iteration), with a target and the
    uniform comparison."""
    from margins.case.model import load_case
    from margins.engine.plan import run_plan
    case = casekit.write_case(tmp_path_factory.mktemp("content") / "case", structures=[
        {"name": "nerve", "label": 2, "preservation": [0.9, 0.95]}],
        simulation={**casekit.DEFAULT_SIMULATION, "max_iterations": 1})
    return run_plan(load_case(case))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """A plan with nested levels, a target and the uniform-margin comparison: most optional parts."""
    tmp = tmp_path_factory.mktemp("schema")
    case = casekit.write_case(tmp / "case", structures=[
        {"name": "nerve", "label": 2, "preservation": [0.8, 0.9]}], simulation={"trials": 1000})
    r = CliRunner().invoke(app, ["plan", str(case), "-o", str(tmp / "out"), "-q"])
    assert r.exit_code in (0, 3), r.output
    return json.loads((tmp / "out" / "report.json").read_text())


@pytest.mark.slow
def test_a_written_report_validates_against_the_shipped_schema(report):
    shipped = json.loads((schema.SCHEMA_DIR / "report.schema.json").read_text())
    jsonschema.validate(report, shipped)
    assert report["schema_version"] == schema.SCHEMA_VERSION
    s = report["structures"][0]
    assert s["levels"] and s["penalty"] and s["uniform_margin"] and report["target"]   # the optional parts


@pytest.mark.parametrize("change", ["extra key", "missing key", "wrong type", "nested extra key"])
def test_the_schema_refuses_a_report_that_drifts(report, change):
    shipped = json.loads((schema.SCHEMA_DIR / "report.schema.json").read_text())
    bad = copy.deepcopy(report)
    if change == "extra key":
        bad["surprise"] = 1
    elif change == "missing key":
        del bad["structures"][0]["margin_voxels"]
    elif change == "wrong type":
        bad["structures"][0]["certified"] = None
    else:
        bad["structures"][0]["validation"]["p_value"] = 0.5
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, shipped)
    with pytest.raises(ValueError):                     # the models, which build_report applies
        schema.PlanReport.model_validate(bad)
