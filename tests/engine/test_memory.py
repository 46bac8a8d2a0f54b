"""The memory guard: estimates grow with the work and refuse what the machine cannot hold."""

import os
import subprocess
import sys
import tempfile

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from cli.app import app
from margins.case.model import load_case
from margins.engine import kernel, memory
from margins.engine.plan import error_model
from margins.engine.trial import FormCache
from tests import casekit as ck
from tests import synth

runner = CliRunner()
# `margin plan`, its memory guard's estimate told on stderr
PLAN_TELLING_ESTIMATE = """
import sys
from margins.engine import memory
real = memory.estimate
def estimate(*args, **kwargs):
    est = real(*args, **kwargs)
    print("estimate", est["bytes"], est["compile"], file=sys.stderr)
    return est
memory.estimate = estimate
from cli.app import main
main()
"""
SAMPLE = ck.ROOT / "sample_cases" / "temporal_bone"
# Runs its arguments as a child and tells the child's peak. Linux's exec records the old memory's
# high-water mark as the new program's: a child started straight from a big pytest process (2.5 GB
# late in the suite) reports that. Started from this small process, the plan reports its own.
LAUNCH = """
import os, subprocess, sys
p = subprocess.Popen(sys.argv[1:])
_, status, usage = os.wait4(p.pid, 0)
print("maxrss", usage.ru_maxrss, file=sys.stderr)
sys.exit(os.waitstatus_to_exitcode(status))
"""


def plan_peak(case, out, *args) -> tuple[int, int, int]:
    """`margin plan` in a fresh process: its peak resident memory (bytes; the child's ru_maxrss,
    the interpreter, its libraries and kernels and the report's rendering included) and its memory
    guard's estimate (bytes, of which the compilation's)."""
    with tempfile.TemporaryFile() as err:
        code = subprocess.call([sys.executable, "-c", LAUNCH, sys.executable, "-c", PLAN_TELLING_ESTIMATE, "plan",
                                str(case), "-o", str(out), "-q", *args], stdout=subprocess.DEVNULL, stderr=err,
                                cwd=ck.ROOT)
        err.seek(0)
        text = err.read().decode()
    assert code in (0, 3), text
    told = next(line.split() for line in text.splitlines() if line.startswith("estimate "))
    maxrss = int(next(line.split() for line in text.splitlines() if line.startswith("maxrss "))[1])
    return maxrss * (1 if sys.platform == "darwin" else 1024), int(told[1]), int(told[2])


def sample_structure_case(folder, structure: str, trials: int):
    """The sample case with one of its structures, its files named absolutely (same CT, budget,
    placement), in `folder`."""
    data = yaml.safe_load((SAMPLE / "case.yaml").read_text())
    data.update(image=str(SAMPLE / data["image"]), labels=str(SAMPLE / data["labels"]),
                errors=str((SAMPLE / data["errors"]).resolve()),
                structures=[s for s in data["structures"] if s["name"] == structure])
    data["placement"]["fiducials"] = str(SAMPLE / data["placement"]["fiducials"])
    data["simulation"]["trials"] = trials
    folder.mkdir(parents=True, exist_ok=True)
    return ck.write_yaml(folder / "case.yaml", data)


@pytest.mark.slow
@pytest.mark.skipif(not hasattr(os, "wait4") or sys.platform == "win32", reason="ru_maxrss of one child")
@pytest.mark.parametrize("which, method", [("tiny", "monte_carlo"), ("sample chorda_tympani", "analytic")])
def test_estimate_covers_the_measured_peak_of_a_plan(tmp_path, which, method):
    """The whole process, as `margin check` estimates it: the tiny case (24^3, 400 trials) and the
    sample's chorda tympani alone (its 160 x 168 x 152 CT and robot budget, 2000 trials, the
    analytic preview); their figures are in margins/engine/memory.py's docstring."""
    case = ck.write_case(tmp_path / "case") if which == "tiny" else \
        sample_structure_case(tmp_path / "case", "chorda_tympani", 2000)
    peak, est, compiling = plan_peak(case, tmp_path / "out", "--method", method)
    assert peak <= est, (peak / 2 ** 20, est / 2 ** 20)
    if not compiling:                    # not grossly fat either (a cold cache's surcharge is a bound)
        assert est < 1.5 * peak, (peak / 2 ** 20, est / 2 ** 20)


def test_form_cache_peak_follows_the_cache_growing(tmp_path):
    """form_cache_peak is the most the cache's arrays hold, the old beside the new while it grows,
    for forms stored a chunk at a time."""
    class Costly:
        shared_dim, fam, costly_form = 2, np.zeros(1, np.int64), True

        def linear_form(self, pts):
            return np.zeros((len(pts), 3, 2)), np.zeros((len(pts), 3, 1))
    grid = synth.cube_grid(40, 0.5)
    cache = FormCache(Costly(), grid, grid.size)
    per_voxel = 24 * 3 + 4
    flat = np.arange(50_000)
    rows = np.stack(np.unravel_index(flat, grid.size), axis=1)
    peak = 0
    for a in range(0, len(flat), 2048):
        before = len(cache.G)
        cache(rows[a:a + 2048], flat[a:a + 2048])
        if len(cache.G) != before:
            peak = max(peak, before + len(cache.G))
    assert memory.form_cache_peak(len(flat), per_voxel, 2048) == peak * per_voxel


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


def test_structures_growing_at_once_add_their_shares(tmp_path, monkeypatch):
    monkeypatch.setattr(memory, "kernels_compiled", lambda method="monte_carlo": True)
    case = load_case(ck.write_case(tmp_path, structures=[
        {"name": "nerve", "label": ck.SPHERE_LABEL, "preservation": 0.9},
        {"name": "block", "label": ck.TARGET_LABEL, "preservation": 0.9}], target=False))
    one, two = (memory.estimate(case, error_model(case), workers=w) for w in (1, 2))
    shares = sorted(one["per_structure"].values())
    assert two["bytes"] - one["bytes"] == shares[0] + memory.WORKER_BYTES + 2 * 2 * case.grid.n_voxels
    assert memory.estimate(case, error_model(case), workers=8)["bytes"] == two["bytes"]   # two structures


@pytest.mark.slow
def test_a_cold_numba_cache_adds_the_compilation(tmp_path, monkeypatch):
    """Compiling runs beside the first structure's growth and leaves memory behind for the rest:
    the estimate counts the larger; a cache in a fresh folder holds no kernels."""
    case = load_case(ck.write_case(tmp_path))
    monkeypatch.setattr(memory, "kernels_compiled", lambda method="monte_carlo": True)
    warm = memory.estimate(case, error_model(case))
    monkeypatch.setattr(memory, "kernels_compiled", lambda method="monte_carlo": False)
    cold = memory.estimate(case, error_model(case))
    assert warm["compile"] == 0 and cold["bytes"] - warm["bytes"] == cold["compile"]
    assert cold["compile"] >= memory.COMPILED_BYTES
    assert cold["bytes"] >= memory.BASELINE_BYTES + memory.COMPILE_BYTES + max(warm["per_structure"].values())
    code = "from margins.engine import memory; print(memory.kernels_compiled())"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ck.ROOT,
                       env={**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(not hasattr(kernel, "_damage_numba"))     # without numba nothing compiles

def test_plan_refuses_when_memory_is_short(tmp_path, monkeypatch):
    case = ck.write_case(tmp_path)
    monkeypatch.setenv("MARGIN_MEMORY_LIMIT_GB", "0.001")
    r = runner.invoke(app, ["plan", str(case)])
    assert r.exit_code == 1
    assert "simulation.trials: the plan needs about" in r.stderr and "use fewer trials" in r.stderr
    assert not (tmp_path / "out").exists()
