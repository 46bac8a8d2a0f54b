"""`margin batch`: process pool and Dask (a real LocalCluster) give identical plans; a worker killed
mid-batch does not stop it; one bad case never stops the others; resume skips complete cases and
replans partial or changed ones."""

from __future__ import annotations

import csv
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
from cli.app import app
from margins.core.exceptions import InputError
from margins.studies import batch as mb
from margins.studies import executors, resume, tasks

distributed = pytest.importorskip("distributed")

runner = CliRunner()


def cli(*args):
    r = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in r.stdout + r.stderr, r.stdout + r.stderr
    return r


def make_cases(root: Path, n: int, start: int = 0) -> list[Path]:
    """n tiny cases c<i> (each in its own folder), with different budgets and seeds."""
    out = []
    for i in range(start, start + n):
        budget = {"sources": [{"type": "gaussian", "name": "setup", "sigma_mm": round(0.2 + 0.04 * i, 3),
                               "coupling": "shared"}]}
        out.append(ck.write_case(root / f"c{i}", extra={"name": f"c{i}"}, budget=budget,
                                 simulation={**ck.DEFAULT_SIMULATION, "seed": i}))
    return out


def report(folder: Path) -> dict:
    return json.loads((Path(folder) / "report.json").read_text())


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def local_cluster(**kw):
    return distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                                    **kw)


@pytest.mark.slow
def test_pool_and_local_cluster_give_identical_plans(tmp_path):
    cases = make_cases(tmp_path / "cases", 6)
    t0 = time.perf_counter()
    r = cli("batch", *cases, "--jobs", 2, "--output-root", tmp_path / "pool")
    t_pool = time.perf_counter() - t0
    assert r.exit_code == 0, r.stdout + r.stderr
    with local_cluster() as cluster:
        t0 = time.perf_counter()
        r = cli("batch", *cases, "--scheduler", cluster.scheduler_address, "--output-root", tmp_path / "dask")
        t_dask = time.perf_counter() - t0
    assert r.exit_code == 0, r.stdout + r.stderr
    print(f"6-case batch: process pool {t_pool:.1f} s, LocalCluster {t_dask:.1f} s")
    pool = json.loads((tmp_path / "pool" / "batch.json").read_text())
    dask = json.loads((tmp_path / "dask" / "batch.json").read_text())
    assert pool["counts"]["ok"] == dask["counts"]["ok"] == 6
    assert dask["executor"].startswith("Dask scheduler tcp://")
    for i in range(6):
        a, b = tmp_path / "pool" / f"c{i}", tmp_path / "dask" / f"c{i}"
        ra, rb = report(a), report(b)
        assert ck.without_runtime(ra) == ck.without_runtime(rb)
        images = sorted(p.name for p in a.glob("*.nii.gz"))
        assert images == sorted(p.name for p in b.glob("*.nii.gz")) and "margins.nii.gz" in images
        for name in images:
            assert np.array_equal(ck.read_array(a / name), ck.read_array(b / name)), name
        assert resume.read_key(a) == resume.read_key(b) is not None
    # the figures of the table are those of the reports
    table = rows(tmp_path / "dask" / "batch.csv")
    assert [t["case"] for t in table] == [f"c{i}" for i in range(6)]
    for t in table:
        s = report(tmp_path / "dask" / t["case"])["structures"][0]
        assert float(t["margin_volume_mm3"]) == s["margin_volume_mm3"]
        assert float(t["validation_estimate"]) == s["validation"]["estimate"]
        assert float(t["lower_bound"]) == s["validation"]["lower_bound"]
        assert t["status"] == "ok" and t["certified"] == "True"
    # different budgets really gave different margins
    assert len({t["margin_volume_mm3"] for t in table}) > 1


@pytest.mark.slow
def test_killed_worker_mid_batch_still_completes(tmp_path, monkeypatch):
    cases = make_cases(tmp_path / "cases", 3)
    monkeypatch.setenv(tasks.DELAY_ENV, "1.5")      # each task sleeps first: time to kill a worker in one
    with local_cluster() as cluster, distributed.Client(cluster) as client:
        box = {}

        def run():
            try:
                box["doc"] = mb.run_batch(cases, tmp_path / "out", scheduler=cluster.scheduler_address)
            except BaseException as exc:  # noqa: BLE001
                box["exc"] = exc
        th = threading.Thread(target=run)
        th.start()
        busy, deadline = None, time.time() + 60
        while busy is None and time.time() < deadline:
            for worker, keys in client.processing().items():
                if any(str(k).startswith("margin-plan-") for k in keys):
                    busy = worker
                    break
            time.sleep(0.1)
        assert busy is not None, "no task started"
        time.sleep(0.5)                          # the task is running (in its delay)
        pid = client.run(os.getpid, workers=[busy])[busy]
        os.kill(pid, signal.SIGKILL)
        th.join(180)
        assert not th.is_alive()
    assert "exc" not in box, box.get("exc")
    doc = box["doc"]
    assert [c["status"] for c in doc["cases"]] == ["ok"] * 3, doc["cases"]
    assert pid not in {c["pid"] for c in doc["cases"]}          # its task was run again elsewhere
    assert doc["exit_code"] == 0
    for i in range(3):
        folder = tmp_path / "out" / f"c{i}"
        assert resume.read_key(folder) is not None and (folder / "margins.nii.gz").is_file()


@pytest.mark.slow
def test_killed_pool_worker_is_replaced(tmp_path, monkeypatch):
    psutil = pytest.importorskip("psutil")
    cases = make_cases(tmp_path / "cases", 3)
    monkeypatch.setenv(tasks.DELAY_ENV, "1.5")
    box = {}
    th = threading.Thread(target=lambda: box.update(doc=mb.run_batch(cases, tmp_path / "out", jobs=2)))
    th.start()
    victim, deadline = None, time.time() + 60
    while victim is None and time.time() < deadline:
        for child in psutil.Process().children():
            try:
                cmd = " ".join(child.cmdline())
            except psutil.Error:
                continue
            if "spawn_main" in cmd:
                victim = child
                break
        time.sleep(0.1)
    assert victim is not None
    time.sleep(1.0)                    # started and inside its first task's delay
    victim.kill()
    th.join(180)
    doc = box["doc"]
    assert [c["status"] for c in doc["cases"]] == ["ok"] * 3, doc["cases"]
    assert victim.pid not in {c["pid"] for c in doc["cases"]}


@pytest.mark.slow
def test_bad_case_never_stops_the_others(tmp_path):
    good = make_cases(tmp_path / "cases", 2)
    bad = ck.write_case(tmp_path / "cases" / "bad", extra={"name": "bad"},
                        structures=[{"name": "nerve", "label": 7, "preservation": 0.9}])
    missing = tmp_path / "cases" / "nowhere.yaml"
    r = cli("batch", good[0], bad, missing, good[1], "--jobs", 1, "--output-root", tmp_path / "out")
    assert r.exit_code == 1
    text = ck.flat(r.stdout)
    assert "label 7 does not occur in the label map" in text and "error" in text
    table = {t["case"]: t for t in rows(tmp_path / "out" / "batch.csv")}
    assert table["bad"]["status"] == "error" and "label 7" in table["bad"]["message"]
    assert "\n" not in table["bad"]["message"]
    assert table["nowhere"]["status"] == "error" and "not found" in table["nowhere"]["message"]
    assert table["c0"]["status"] == table["c1"]["status"] == "ok"
    assert not (tmp_path / "out" / "bad").exists()
    for n in ("c0", "c1"):
        assert report(tmp_path / "out" / n)["all_reached"]


@pytest.mark.slow
def test_not_reached_exits_3_on_local_n_cluster(tmp_path):
    good = make_cases(tmp_path / "cases", 1)
    hard = ck.write_case(tmp_path / "cases" / "hard", extra={"name": "hard"},
                         structures=[{"name": "nerve", "label": ck.SPHERE_LABEL, "preservation": 0.999}],
                         simulation={**ck.DEFAULT_SIMULATION, "validation_trials": 3000, "max_iterations": 1})
    r = cli("batch", good[0], hard, "--scheduler", "local:2", "--jobs", 3, "--output-root", tmp_path / "out")
    assert r.exit_code == 3, r.stdout + r.stderr
    assert "ignored" in r.stderr
    doc = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert doc["executor"] == "Dask LocalCluster (2 worker processes)"
    assert [c["status"] for c in doc["cases"]] == ["ok", "not_reached"]
    assert (tmp_path / "out" / "hard" / "report.json").is_file()     # outputs written, and say which
    r = cli("batch", good[0], hard, "--jobs", 1, "--output-root", tmp_path / "out")   # resumed: still 3
    assert r.exit_code == 3
    doc = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert [c["status"] for c in doc["cases"]] == ["skipped", "skipped"]


@pytest.mark.slow
def test_resume_skips_complete_and_replans_partial(tmp_path):
    cases = make_cases(tmp_path / "cases", 3)
    root = tmp_path / "out"

    def run(*extra, which=cases):
        r = cli("batch", *which, "--jobs", 1, "--output-root", root, *extra)
        assert r.exit_code == 0, r.stdout + r.stderr
        doc = json.loads((root / "batch.json").read_text())
        return {c["name"]: c for c in doc["cases"]}

    first = run()
    assert {c["status"] for c in first.values()} == {"ok"}
    mtimes = {n: (root / n / "report.json").stat().st_mtime_ns for n in first}

    second = run()
    assert {c["status"] for c in second.values()} == {"skipped"}
    for n in first:      # figures read back from report.json
        assert second[n]["structures"] == first[n]["structures"]
        assert second[n]["target_removed_mm3"] == first[n]["target_removed_mm3"]
        assert (root / n / "report.json").stat().st_mtime_ns == mtimes[n]
    table = rows(root / "batch.csv")
    assert {t["status"] for t in table} == {"skipped"} and all(t["margin_volume_mm3"] for t in table)

    # an interrupted / partial folder is not mistaken for complete
    (root / "c0" / resume.KEY_FILE).unlink()                    # outputs renamed in, key never written
    (root / "c1" / resume.KEY_FILE).write_text("{not json")     # corrupt key
    assert {n: c["status"] for n, c in run().items()} == {"c0": "ok", "c1": "ok", "c2": "skipped"}
    key = resume.read_key(root / "c2")
    (root / "c2" / "margins.nii.gz").rename(root / "c2" / "kept.nii.gz")   # incomplete under a good key
    assert resume.completed_report(root / "c2", key) is None
    (root / "c2" / "kept.nii.gz").rename(root / "c2" / "margins.nii.gz")
    assert resume.completed_report(root / "c2", key).case == "c2"
    assert resume.completed_report(root / "c2", "0" * 64) is None

    # --redo forces; changed settings or inputs are replanned, the rest skipped
    assert run("--redo", which=cases[:1])["c0"]["status"] == "ok"
    assert run("--seed", 7, which=cases[:1])["c0"]["status"] == "ok"
    data = ck.case_data(extra={"name": "c1"}, simulation={**ck.DEFAULT_SIMULATION, "seed": 1, "add_fraction": 0.3})
    ck.write_yaml(cases[1], data)
    assert {n: c["status"] for n, c in run().items()} == {"c0": "ok", "c1": "ok", "c2": "skipped"}
    key = json.loads((root / "c1" / resume.KEY_FILE).read_text())
    assert key["settings"]["seed"] == 1 and key["settings"]["add_fraction"] == 0.3
    assert set(key["inputs"]) >= {"case", "image", "labels"} and key["version"]


def test_tasks_names_and_unit_of_work(tmp_path):
    a = ck.write_case(tmp_path / "a", extra={"name": ck.DELETE})     # both */case.yaml without a name
    b = ck.write_case(tmp_path / "b", extra={"name": ck.DELETE})
    c = ck.write_case(tmp_path / "x", extra={"name": "odd name/with slash"})
    tasks, notes = mb.make_tasks([a, b, a, c], tmp_path / "root", trials=500, seed=3)
    assert len(tasks) == 3 and len(notes) == 1 and "more than once" in notes[0]
    names = [t.name for t in tasks]
    assert names == ["a", "b", "odd_name_with_slash"]
    assert mb.make_tasks([a], tmp_path / "root")[0][0].name == names[0]      # whatever else is in the batch
    t = tasks[0]
    assert t.args() == (str(a.resolve()), str((tmp_path / "root").resolve() / names[0]), 500, 3, False)
    assert all(isinstance(v, (str, int, bool)) for v in t.args())    # only paths and small settings
    assert mb.exit_code([{"status": "ok", "reached": True}, {"status": "skipped", "reached": False}]) == 3
    assert mb.exit_code([{"status": "error", "reached": False}, {"status": "not_reached", "reached": False}]) == 1
    with pytest.raises(InputError):
        executors.parse_scheduler("local:zero")
    r = cli("batch", a, "--scheduler", "local:0", "--output-root", tmp_path / "r")
    assert r.exit_code == 1 and "local:N" in r.stderr
    assert not (tmp_path / "r").exists()
    (tmp_path / "file").write_text("x")
    r = cli("batch", a, "--output-root", tmp_path / "file")
    assert r.exit_code == 1 and "not a folder" in r.stderr


def test_key_covers_files_the_budget_names(tmp_path):
    from margins.case.model import load_case
    case = ck.write_case(tmp_path / "case", inline_budget=False, budget={"sources": [
        {"type": "registration", "name": "fid", "fiducials": "fid.csv", "fle_rms_mm": 0.2}]})
    fid = tmp_path / "case" / "fid.csv"
    fid.write_text("x,y,z\n0,-25,5\n-12,-14,5\n-4,-20,16\n-6,-12,10\n")
    k1 = resume.case_key(load_case(case))
    assert k1 == resume.case_key(load_case(case))
    assert resume.case_key(load_case(case, overrides={"seed": 9}))["key"] != k1["key"]
    fid.write_text("x,y,z\n0,-25,5\n-12,-14,5\n-4,-20,16\n-6,-12,11\n")
    assert resume.case_key(load_case(case))["key"] != k1["key"]


@pytest.mark.parametrize("command", ["batch", "sweep"])
def test_bad_overrides_refused_before_any_case(tmp_path, command):
    """--trials / --seed meet the bounds of `simulation:` (exit 1, one message, nothing planned)."""
    case = make_cases(tmp_path, 1)[0]
    before = ck.listing(tmp_path)
    extra = ["--set", "setup.sigma_mm=0.2,0.3"] if command == "sweep" else []
    r = cli(command, case, *extra, "--trials", 5, "--output-root", tmp_path / "out")
    assert r.exit_code == 1
    assert ck.flat(r.stderr) == ("error: command line: simulation.trials (--trials): "
                                 "Input should be greater than or equal to 100 (got 5)")
    assert ck.listing(tmp_path) == before
