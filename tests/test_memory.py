"""The memory guard: estimates grow with the work and refuse what the machine cannot hold."""

import subprocess
import sys

from typer.testing import CliRunner

from cli.app import app
from margins import memory
from margins.case import load_case
from margins.plan import error_model

from . import casekit as ck

runner = CliRunner()


def test_estimate_grows_with_trials_and_covers_the_real_peak(tmp_path):
    case = ck.write_case(tmp_path)
    small = load_case(case, trials=1000)
    large = load_case(case, trials=100000)
    a = memory.estimate(small, error_model(small))
    b = memory.estimate(large, error_model(large))
    assert b["bytes"] > a["bytes"]
    # a real plan of this case in a fresh process stays below the estimate plus the interpreter
    code = ("import resource, sys; from cli.app import main; sys.argv=['margin','plan',sys.argv[1],'--quiet',"
            "'--trials','1000'];\ntry:\n main()\nexcept SystemExit: pass\n"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    r = subprocess.run([sys.executable, "-c", code, str(case)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    peak_bytes = int(r.stdout.strip().splitlines()[-1]) * 1024
    baseline = 1024 * 2 ** 20  # interpreter and libraries ~400 MB, plus LLVM when numba compiles
    assert peak_bytes < baseline + a["bytes"]


def test_plan_refuses_when_memory_is_short(tmp_path, monkeypatch):
    case = ck.write_case(tmp_path)
    monkeypatch.setenv("MARGIN_MEMORY_LIMIT_GB", "0.001")
    r = runner.invoke(app, ["plan", str(case)])
    assert r.exit_code == 1
    assert "simulation.trials: the plan needs about" in r.stderr and "use fewer trials" in r.stderr
    assert not (tmp_path / "out").exists()
