"""The memory guard: estimates grow with the work and refuse what the machine cannot hold."""

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from cli.app import app
from margins.case.model import load_case
from margins.engine import memory
from margins.engine.plan import error_model
from tests import casekit as ck

runner = CliRunner()


@pytest.mark.slow
def test_estimate_grows_with_trials_and_covers_the_real_peak(tmp_path):
    case = ck.write_case(tmp_path)
    small = load_case(case, overrides={"trials": 1000})
    large = load_case(case, overrides={"trials": 100000})
    a = memory.estimate(small, error_model(small))
    b = memory.estimate(large, error_model(large))
    assert b["bytes"] > a["bytes"]
    # a real plan in a fresh process: after a warm-up plan (imports, numba compilation), the peak
    # resident memory of a second plan, above what the process held before it, is within the estimate
    code = """
import sys
from pathlib import Path
from margins.case.model import load_case
from margins.engine.plan import run_plan
def status(key):
    for line in open('/proc/self/status'):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
run_plan(load_case(Path(sys.argv[1]), overrides={"trials": 1000}))
before = status('VmRSS:')
open('/proc/self/clear_refs', 'w').write('5')   # reset the peak (VmHWM)
run_plan(load_case(Path(sys.argv[1]), overrides={"trials": 1000}))
print(status('VmHWM:') - before)
"""
    r = subprocess.run([sys.executable, "-c", code, str(case)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.strip().splitlines()[-1]) < a["bytes"]


def test_structures_growing_at_once_add_their_shares(tmp_path):
    case = load_case(ck.write_case(tmp_path, structures=[
        {"name": "nerve", "label": ck.SPHERE_LABEL, "preservation": 0.9},
        {"name": "block", "label": ck.TARGET_LABEL, "preservation": 0.9}], target=False))
    one, two = (memory.estimate(case, error_model(case), workers=w) for w in (1, 2))
    shares = sorted(one["per_structure"].values())
    assert two["bytes"] - one["bytes"] == shares[0] + memory.WORKER_BYTES + 2 * 2 * case.grid.n_voxels
    assert memory.estimate(case, error_model(case), workers=8)["bytes"] == two["bytes"]   # two structures

def test_plan_refuses_when_memory_is_short(tmp_path, monkeypatch):
    case = ck.write_case(tmp_path)
    monkeypatch.setenv("MARGIN_MEMORY_LIMIT_GB", "0.001")
    r = runner.invoke(app, ["plan", str(case)])
    assert r.exit_code == 1
    assert "simulation.trials: the plan needs about" in r.stderr and "use fewer trials" in r.stderr
    assert not (tmp_path / "out").exists()
