"""Issue 18: what a new user tripped over, each reproduced (the test names the item) and fixed."""

import re

from typer.testing import CliRunner

from cli.app import app

from . import casekit


def test_item_2_sensitivity_help_names_the_folder_it_writes(tmp_path):
    """The help said `<case output>/sensitivity`; the command writes `<case output>-sensitivity`."""
    from margins.case.model import load_case
    from margins.studies.sensitivity import default_output
    help_text = casekit.flat(CliRunner().invoke(app, ["sensitivity", "--help"], env={"COLUMNS": "200"}).output)
    assert "<case output>-sensitivity" in help_text and "<case output>/sensitivity" not in help_text
    case = load_case(casekit.write_case(tmp_path))
    assert default_output(case) == case.output.with_name(case.output.name + "-sensitivity")


def test_item_13_version_prints_margin_and_its_libraries():
    from margins import __version__
    r = CliRunner().invoke(app, ["--version"])
    assert r.exit_code == 0, r.output
    first, second = r.output.splitlines()[:2]
    assert first == f"margin {__version__}"
    for lib in ("numpy", "SimpleITK", "numba"):
        assert re.search(rf"\b{lib} \d+\.\d+", second), (lib, second)


def test_item_6_one_scan_gives_no_spread_and_no_budget(tmp_path):
    """`margin scanner` with one scan wrote an A_std of zeros to --budget-out without a word: one
    scan shows no spread, so the budget is refused (exit 1, nothing written) and the table says so."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / "sample_cases" / "tools"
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


def test_item_10_check_says_the_plan_would_be_refused_for_memory(tmp_path):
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


def test_item_10_tre_map_prints_where_it_wrote(tmp_path):
    case = casekit.write_case(tmp_path / "case")
    fid = tmp_path / "fid.csv"
    fid.write_text("x,y,z\n30,0,0\n-20,25,5\n-15,-30,10\n5,5,-40\n")
    out = tmp_path / "tre_map.nii.gz"
    r = CliRunner().invoke(app, ["tre", str(fid), "--fle-rms", "0.3", "--targets", str(fid), "--map", str(case),
                                 "--map-output", str(out)], env={"COLUMNS": "300"})
    assert r.exit_code == 0, r.output
    assert out.exists() and f"TRE map written to {out}" in casekit.flat(r.output)
