"""report.json's contract: the shipped JSON Schema is the one the models generate, a changed model
without a new schema version fails, and the reports plans write validate against the schema."""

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
PUBLISHED = {("report", "1.0"): "d8eea24d9f82c42d1f6bbd08559cbf08d4b6f8708d524fad159d8c1619e46c27"}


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
    assert schema.schema_digest("report") != PUBLISHED[("report", "1.0")]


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
        schema.validated("report", bad)
