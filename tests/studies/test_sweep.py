"""`margin sweep`: --set parsing and addressing, derived case files, the table and the plot."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
from cli.app import app
from margins.case.model import load_case
from margins.core.exceptions import InputError
from margins.studies import sweep as sw

runner = CliRunner()


def cli(*args):
    r = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in r.stdout + r.stderr, r.stdout + r.stderr
    return r


def test_split_and_parse_values():
    assert sw.split_values("0.1, [0.1, 0.2, 0.3],simulate") == ["0.1", "[0.1, 0.2, 0.3]", "simulate"]
    p = sw.parse_set("registration.fle_rms_mm=0.1,0.2,[0.1, 0.1, 0.3],tre_gaussian,true")
    assert p.text == "registration.fle_rms_mm"
    assert p.values == [0.1, 0.2, [0.1, 0.1, 0.3], "tre_gaussian", True]
    for bad in ("sigma_mm=0.1", "setup.sigma_mm", "setup.sigma_mm=", "setup.sigma_mm=0.1,,0.2", ".x=1"):
        with pytest.raises(InputError):
            sw.parse_set(bad)


def test_addressing_by_name_type_and_simulation():
    sources = [{"type": "gaussian", "name": "lumped.setup", "sigma_mm": 0.1},
               {"type": "gaussian", "sigma_mm": 0.2},
               {"type": "uniform", "half_width_mm": 0.05, "coupling": "per_point"}]
    p = sw.resolve(sw.parse_set("lumped.setup.sigma_mm=0.1,0.2"), sources)     # a name with a dot
    assert (p.source_index, p.key) == (0, ("sigma_mm",))
    p = sw.resolve(sw.parse_set("uniform.half_width_mm=0.1"), sources)
    assert (p.source_index, p.key) == (2, ("half_width_mm",))
    p = sw.resolve(sw.parse_set("simulation.add_fraction=0.1,0.2"), sources)
    assert (p.selector, p.source_index, p.key) == ("simulation", None, ("add_fraction",))
    with pytest.raises(InputError, match="2 sources have type 'gaussian'"):
        sw.resolve(sw.parse_set("gaussian.sigma_mm=0.1"), sources)
    with pytest.raises(InputError, match="no error source named or of type 'robot'"):
        sw.resolve(sw.parse_set("robot.tip_force_n=1"), sources)
    with pytest.raises(InputError, match="type cannot be swept"):
        sw.resolve(sw.parse_set("uniform.type=gaussian"), sources)


def test_derived_cases_are_self_contained(tmp_path):
    """A budget in its own file naming a fiducial CSV: the variant inlines it with absolute paths."""
    case = ck.write_case(tmp_path / "case", inline_budget=False, budget={"sources": [
        {"type": "registration", "name": "fid", "fiducials": "fid.csv", "fle_rms_mm": 0.2},
        {"type": "gaussian", "sigma_mm": 0.1}]})
    (tmp_path / "case" / "fid.csv").write_text("x,y,z\n0,-25,5\n-12,-14,5\n-4,-20,16\n-6,-12,10\n")
    params = [sw.parse_set("fid.fle_rms_mm=0.1,0.3"), sw.parse_set("simulation.connectivity=6,26")]
    variants = sw.derive(case, params)
    assert [v.values for v in variants] == [
        {"fid.fle_rms_mm": 0.1, "simulation.connectivity": 6}, {"fid.fle_rms_mm": 0.1, "simulation.connectivity": 26},
        {"fid.fle_rms_mm": 0.3, "simulation.connectivity": 6}, {"fid.fle_rms_mm": 0.3, "simulation.connectivity": 26}]
    sw.write_variants(variants, tmp_path / "elsewhere" / "variants")
    data = yaml.safe_load(variants[2].path.read_text())
    assert Path(data["image"]).is_absolute() and Path(data["labels"]).is_absolute()
    assert data["errors"]["sources"][0]["fiducials"] == str((tmp_path / "case" / "fid.csv").resolve())
    assert data["errors"]["sources"][0]["fle_rms_mm"] == 0.3 and data["simulation"]["connectivity"] == 6
    assert "output" not in data
    c = load_case(variants[2].path)                        # loads from its new folder
    assert c.settings.connectivity == 6 and c.name == variants[2].name
    # an unknown key or a bad value: refused before any planning, naming the parameter
    with pytest.raises(InputError, match="did you mean 'fle_rms_mm'"):
        sw.derive(case, [sw.parse_set("fid.fle_rms=0.1")])
    with pytest.raises(InputError, match="sets simulation.connectivity=7"):
        sw.derive(case, [sw.parse_set("simulation.connectivity=7")])


@pytest.mark.slow
def test_sweep_of_gaussian_sigma(tmp_path, case_file):
    case = case_file
    root = tmp_path / "sweep"
    r = cli("sweep", case, "--set", "setup.sigma_mm=0.1,0.2,0.3", "--jobs", 1, "--output-root", root)
    assert r.exit_code == 0, r.stdout + r.stderr
    with open(root / "sweep.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert [float(t["setup.sigma_mm"]) for t in table] == [0.1, 0.2, 0.3]
    assert {t["status"] for t in table} == {"ok"}
    volumes = [float(t["margin_volume_mm3"]) for t in table]
    assert volumes[0] < volumes[1] < volumes[2], volumes
    removed = [float(t["target_removed_mm3"]) for t in table]
    assert removed == sorted(removed)
    assert (root / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((root / "sweep.json").read_text())
    assert doc["parameters"] == ["setup.sigma_mm"] and len(doc["variants"]) == 3
    assert len(list((root / "variants").glob("*.yaml"))) == 3
    for v in doc["variants"]:
        assert (root / v["name"] / "report.json").is_file()
    # resumable like a batch; and a bad --set is one message, exit 1, nothing planned
    r = cli("sweep", case, "--set", "setup.sigma_mm=0.1,0.2,0.3", "--jobs", 1, "--output-root", root)
    assert r.exit_code == 0
    assert {v["status"] for v in json.loads((root / "sweep.json").read_text())["variants"]} == {"skipped"}
    r = cli("sweep", case, "--set", "nosuch.sigma_mm=1", "--output-root", tmp_path / "bad")
    assert r.exit_code == 1 and "no error source named or of type 'nosuch'" in ck.flat(r.stderr)
    assert not (tmp_path / "bad").exists()
    r = cli("sweep", case, "--set", "simulation.seed=1,2", "--seed", 3, "--output-root", tmp_path / "bad")
    assert r.exit_code == 1 and "do not give --seed" in ck.flat(r.stderr)


@pytest.mark.slow
def test_plot_panels_per_other_parameter(tmp_path):
    def variant(a, b, vol, status="ok"):
        return {"name": f"v{a}{b}", "values": {"x.a": a, "simulation.b": b}, "status": status,
                "structures": [{"name": "nerve", "margin_volume_mm3": vol}, {"name": "cord", "margin_volume_mm3": vol / 2}],
                "target_removed_mm3": 1.0}
    doc = {"case": "c.yaml", "parameters": ["x.a", "simulation.b"],
           "variants": [variant(a, b, a * 10 + (b == "q")) for a in (0.1, 0.2, 0.3) for b in ("p", "q")]
           + [variant(0.4, "p", 0, "error")]}
    sw.plot_sweep(doc, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 1000
    doc["parameters"] = ["simulation.b", "x.a"]            # categorical x axis
    sw.plot_sweep(doc, tmp_path / "q.png")
    assert (tmp_path / "q.png").stat().st_size > 1000
