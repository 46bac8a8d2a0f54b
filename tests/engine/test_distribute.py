"""One case's structures grown side by side (`margin plan --jobs`, `--scheduler`): the outputs are
those of a single process, bit for bit, and the progress ticks are the same."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
from cli.app import app
from margins.case.model import load_case
from margins.engine.plan import run_plan

runner = CliRunner()

STRUCTURES = [{"name": "nerve", "label": ck.SPHERE_LABEL, "preservation": 0.95},
              {"name": "block", "label": ck.TARGET_LABEL, "preservation": [0.8, 0.9]}]
BUDGET = {"sources": [{"type": "gaussian", "name": "setup", "sigma_mm": [0.3, 0.2, 0.25], "coupling": "shared"},
                      {"type": "gaussian", "name": "tremor", "sigma_mm": 0.15, "coupling": "per_point"}]}


@pytest.fixture(scope="module")
def case_file(tmp_path_factory):
    return ck.write_case(tmp_path_factory.mktemp("dist"), structures=STRUCTURES, budget=BUDGET, target=False)


def _plan(case_file, out, *extra):
    r = runner.invoke(app, ["plan", str(case_file), "-o", str(out), "-q", *extra])
    assert r.exit_code in (0, 3), r.stdout + r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    return r.exit_code


def _comparable(folder):
    files = ck.tree(folder)
    report = ck.without_runtime(json.loads(files.pop("report.json")))
    files = {k: v for k, v in files.items() if k not in ("report.md", "report.html")}
    return files, report


@pytest.mark.slow
def test_jobs_and_dask_give_the_single_process_outputs(case_file, tmp_path):
    pytest.importorskip("distributed")
    codes = [_plan(case_file, tmp_path / "one"), _plan(case_file, tmp_path / "two", "--jobs", "2"),
             _plan(case_file, tmp_path / "dask", "--scheduler", "local:2")]
    assert len(set(codes)) == 1
    one_files, one_report = _comparable(tmp_path / "one")
    assert [s["name"] for s in one_report["structures"]] == ["nerve", "block"]     # case order
    assert all(s["margin_voxels"] > 0 for s in one_report["structures"])
    for other in ("two", "dask"):
        files, report = _comparable(tmp_path / other)
        assert files.keys() == one_files.keys()
        for name in files:
            assert files[name] == one_files[name], f"{other}: {name} differs"
        assert report == one_report


class Recorder:
    """A progress display with stages: every tick and stage, in order."""

    def __init__(self):
        self.events = []

    def __call__(self, *args):
        self.events.append(("tick", *args))

    def stage(self, *args):
        self.events.append(("stage", *args))


@pytest.mark.slow
def test_pool_progress_ticks_and_stages_equal_in_process_ones(case_file):
    """Worker processes send the same ticks and stages (certifying, comparing, done, with the
    same evaluation counts) as one process; the stages change no figure."""
    case = load_case(case_file)
    seen = {1: Recorder(), 2: Recorder()}
    results = {w: run_plan(case, progress=seen[w], workers=w) for w in (1, 2)}
    for name in ("nerve", "block"):
        one = [e for e in seen[1].events if e[1] == name]
        assert [e for e in seen[2].events if e[1] == name] == one
        stages = [e[2] for e in one if e[0] == "stage" and e[2] != "growing"]
        assert stages[0] == "certifying" and stages[-2:] == ["comparing", "done"], stages
        assert all(e[3] > 0 for e in one if e[0] == "stage" and e[2] in ("certifying", "comparing"))
    assert len(seen[1].events) > 8
    plain = run_plan(case, progress=lambda *a: None)            # a display without stages
    for a, b in zip(plain.structures, results[1].structures, strict=True):
        assert a.result.history == b.result.history and np.array_equal(a.margin, b.margin)
    for a, b in zip(results[1].structures, results[2].structures, strict=True):
        assert np.array_equal(a.margin, b.margin)
        assert a.result.history == b.result.history


def test_bad_scheduler_refused_before_work(case_file, tmp_path):
    out = tmp_path / "never"
    r = runner.invoke(app, ["plan", str(case_file), "-o", str(out), "--scheduler", "local:zero"])
    assert r.exit_code == 1
    assert ck.flat(r.stderr) == "error: --scheduler: 'local:zero': local:N needs a positive number of workers"
    assert not out.exists()
