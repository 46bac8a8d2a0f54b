"""Reliability: interruption, atomic outputs, reproducibility and provenance.

* A real `margin plan` subprocess interrupted mid-plan by SIGINT / SIGTERM exits 130 / 143 with one
  line and no traceback, and leaves nothing behind (no output, no `.tmp-` / `.old-` folder); a
  rerun of the same command starts clean and succeeds.
* An interruption or a failure while the outputs are being written never leaves half a result and
  never destroys an existing good output; `--force` replaces an output completely.
* Same inputs and seed give bit-identical images and the same report, on 1 or 2 numba threads; the
  report records tool and library versions, the seed and the SHA-256 of every input file.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
import margins
import margins.outputs.folder as folder
import margins.outputs.write as outputs
from cli.app import app
from margins.case.model import load_case
from margins.engine.plan import run_plan

pytestmark = pytest.mark.slow          # its fixtures run plans (about 45 s)

runner = CliRunner()
MAIN = "from cli.app import main; main()"
# As started from a terminal, where Ctrl-C reaches the process: a test run started as a
# background job of a non-interactive shell (CI scripts, `cmd &`) inherits SIGINT ignored, and
# Python keeps an ignored SIGINT ignored in the child (POSIX), so the plan could not be interrupted.
MAIN_AT_TERMINAL = "import signal; signal.signal(signal.SIGINT, signal.default_int_handler); " + MAIN
IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
IMAGES_TWO = {"margin_nerve.nii.gz", "thickness_nerve.nii.gz", "margin_sinus.nii.gz",
              "thickness_sinus.nii.gz", "margins.nii.gz", "target_trimmed.nii.gz",
              "removed_from_target.nii.gz"}


# --- helpers ---------------------------------------------------------------------------------------

def cli(*args):
    r = runner.invoke(app, [str(a) for a in args])
    assert "Traceback" not in r.stdout + r.stderr, r.stdout + r.stderr
    return r


def report(folder: Path) -> dict:
    return json.loads((Path(folder) / "report.json").read_text())


def hidden_leftovers(folder: Path) -> list[str]:
    """Temporary or displaced output folders (`.<name>.tmp-*`, `.<name>.old-*`) in `folder`."""
    return sorted(p.name for p in Path(folder).iterdir() if re.search(r"\.(tmp|old)-", p.name))


def images(folder: Path) -> dict:
    return {p.name: ck.read_array(p) for p in sorted(Path(folder).glob("*.nii.gz"))}


def write_two_structure_case(folder: Path, *, structures=("nerve", "sinus"), budget=None,
                             simulation=None, inline_budget=True, extra_budget_files=None) -> Path:
    """casekit's tiny case plus a second structure `sinus` (label 3, a small block)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lab = ck.label_array()
    lab[4:8, 4:8, 14:20] = 3
    ck.write_image(folder / "ct.nii.gz", np.where(lab > 0, 300, -800).astype(np.int16))
    ck.write_image(folder / "labels.nii.gz", lab)
    all_structures = {"nerve": {"name": "nerve", "label": 2, "preservation": 0.95},
                      "sinus": {"name": "sinus", "label": 3, "preservation": 0.9}}
    budget = budget or {"sources": [{"type": "gaussian", "sigma_mm": 0.25, "coupling": "shared"},
                                    {"type": "gaussian", "sigma_mm": 0.1, "coupling": "per_point"}]}
    data = {"name": "two", "image": "ct.nii.gz", "labels": "labels.nii.gz",
            "structures": [all_structures[s] for s in structures], "target": {"label": 1}}
    if inline_budget:
        data["errors"] = budget
    else:
        ck.write_yaml(folder / "budget.yaml", budget)
        data["errors"] = "budget.yaml"
    data["simulation"] = simulation or {"trials": 400, "validation_trials": 1000, "seed": 0,
                                        "add_fraction": 0.2, "max_iterations": 60}
    for name, text in (extra_budget_files or {}).items():
        (folder / name).write_text(text)
    return ck.write_yaml(folder / "case.yaml", data)


def write_big_case(folder: Path, n: int = 60) -> Path:
    """A 60^3 grid, a sphere of radius 3 mm, per-point errors, 20000 trials: several seconds of work."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    i, j, k = np.indices((n, n, n))
    c = (n - 1) / 2
    lab = np.zeros((n, n, n), dtype=np.uint8)
    lab[((i - c) ** 2 + (j - c) ** 2 + (k - c) ** 2) * 0.25 <= 3.0 ** 2] = 2
    geo = dict(spacing=(0.5, 0.5, 0.5), origin=(0.0, 0.0, 0.0), direction=IDENTITY)
    ck.write_image(folder / "ct.nii.gz", np.where(lab > 0, 40, -800).astype(np.int16), **geo)
    ck.write_image(folder / "labels.nii.gz", lab, **geo)
    case = {"name": "big", "image": "ct.nii.gz", "labels": "labels.nii.gz",
            "structures": [{"name": "nerve", "label": 2, "preservation": 0.999}],
            "errors": {"sources": [{"type": "gaussian", "sigma_mm": 0.5, "coupling": "per_point"}]},
            "simulation": {"trials": 20000, "validation_trials": 20000, "add_fraction": 0.02}}
    return ck.write_yaml(folder / "case.yaml", case)


# --- interruption of a real process ------------------------------------------------------------------

def start_plan(case: Path, out: Path | None, *extra, command: str = "plan") -> tuple[subprocess.Popen, list]:
    """Start `margin COMMAND CASE [-o OUT] EXTRA...` with rich's live progress forced on (so stdout
    shows the iterations), in a session of its own (its process group: what a terminal's Ctrl-C
    reaches)."""
    env = dict(os.environ, TTY_INTERACTIVE="1", TTY_COMPATIBLE="1", COLUMNS="120")
    args = [command, str(case), *(["-o", str(out)] if out is not None else []), *map(str, extra)]
    proc = subprocess.Popen([sys.executable, "-c", MAIN_AT_TERMINAL, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, start_new_session=True)
    buf: list = [b""]

    def pump():
        while True:
            chunk = proc.stdout.read1(4096)
            if not chunk:
                return
            buf[0] += chunk

    threading.Thread(target=pump, daemon=True).start()
    return proc, buf


def wait_until_growing(proc, buf, min_iteration: int = 3, timeout: float = 60.0) -> int:
    """Block until the progress display reports growth iteration >= min_iteration."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        assert proc.poll() is None, f"plan ended (rc {proc.returncode}) before it could be interrupted"
        seen = re.findall(rb"iteration (\d+)", buf[0])
        if seen and int(seen[-1]) >= min_iteration:
            return int(seen[-1])
        time.sleep(0.05)
    proc.kill()
    pytest.fail("the plan never reported progress")


@pytest.fixture(scope="module")
def big_case(tmp_path_factory):
    return write_big_case(tmp_path_factory.mktemp("big"))


@pytest.mark.parametrize("sig, code, word", [(signal.SIGINT, 130, "interrupted"),
                                             (signal.SIGTERM, 143, "terminated")])
@pytest.mark.slow
def test_signal_mid_plan_exits_cleanly_and_leaves_nothing(big_case, tmp_path, sig, code, word):
    out = tmp_path / "result"
    before = set(os.listdir(tmp_path))
    case_dir_before = ck.listing(big_case.parent)
    proc, buf = start_plan(big_case, out)
    wait_until_growing(proc, buf)
    assert proc.poll() is None
    proc.send_signal(sig)
    rc = proc.wait(timeout=60)
    stderr = proc.stderr.read().decode()
    assert rc == code, stderr
    assert "Traceback" not in stderr and "Traceback" not in buf[0].decode(errors="replace")
    assert word in stderr and "nothing was written" in stderr
    assert not out.exists()
    assert set(os.listdir(tmp_path)) == before          # no .result.tmp-* / .result.old-* beside it
    assert hidden_leftovers(tmp_path) == []
    assert ck.listing(big_case.parent) == case_dir_before


def group_alive(pgid: int) -> list[str]:
    """The processes still alive in process group `pgid` (their command lines), from /proc."""
    alive = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()
            if int(fields[2]) == pgid and fields[0] != "Z":
                alive.append((d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
        except (OSError, ValueError):
            continue
    return alive


def write_two_big(folder: Path, n: int = 60) -> Path:
    """write_big_case with a second sphere (label 3): two structures, several seconds each."""
    case = write_big_case(folder, n)
    lab = ck.read_array(folder / "labels.nii.gz")
    i, j, k = np.indices(lab.shape)
    lab[((i - 12) ** 2 + (j - 12) ** 2 + (k - 12) ** 2) * 0.25 <= 2.0 ** 2] = 3
    geo = dict(spacing=(0.5, 0.5, 0.5), origin=(0.0, 0.0, 0.0), direction=IDENTITY)
    ck.write_image(folder / "labels.nii.gz", lab, **geo)
    data = yaml.safe_load(case.read_text())
    data["structures"].append({"name": "sinus", "label": 3, "preservation": 0.999})
    return ck.write_yaml(case, data)


@pytest.mark.parametrize("how, sig, code, word", [
    ("plan --jobs 2, Ctrl-C", signal.SIGINT, 130, "interrupted"),
    ("plan --jobs 2, kill -TERM", signal.SIGTERM, 143, "terminated"),
    ("batch --jobs 2, Ctrl-C", signal.SIGINT, 130, "interrupted")])
@pytest.mark.slow
def test_one_signal_ends_a_pool_and_every_worker(tmp_path, how, sig, code, word):
    """One Ctrl-C (to the whole terminal group) or one SIGTERM (to the main process)
    ends `--jobs 2` at once with 130 / 143, one line, no traceback, no worker or helper left."""
    case = write_two_big(tmp_path / "case")
    out = tmp_path / "out"
    if how.startswith("batch"):
        second = write_two_big(tmp_path / "case2")
        data = yaml.safe_load(second.read_text())
        ck.write_yaml(second, {**data, "name": "big2"})
        proc, buf = start_plan(case, None, second, "--jobs", 2, "--output-root", out, command="batch")
        t0 = time.monotonic()
        while time.monotonic() - t0 < 90 and len(group_alive(proc.pid)) < 3:   # the driver and 2 workers
            time.sleep(0.2)
        time.sleep(8.0)                                         # the workers are planning
    else:
        proc, buf = start_plan(case, out, "--jobs", 2)
        wait_until_growing(proc, buf, timeout=120)
    assert proc.poll() is None and len(group_alive(proc.pid)) >= 3, group_alive(proc.pid)
    if sig == signal.SIGINT:
        os.killpg(proc.pid, sig)                                # as a terminal's Ctrl-C
    else:
        os.kill(proc.pid, sig)                                  # as `kill -TERM <pid>`
    t0 = time.monotonic()
    try:
        rc = proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"{how}: still running 30 s after one signal")
    stderr = proc.stderr.read().decode()
    assert rc == code, stderr
    assert time.monotonic() - t0 < 15
    assert "Traceback" not in stderr and word in stderr, stderr
    deadline = time.monotonic() + 5
    while group_alive(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert group_alive(proc.pid) == []


@pytest.mark.slow
def test_an_interrupted_pool_kills_a_worker_that_ignores_sigterm():
    """The driver interrupted (here at a worker's first tick) ends both workers even when a call
    ignores SIGTERM: SIGKILL after pool.GRACE_S; nothing is left."""
    import multiprocessing

    from margins.engine import pool
    ticks = []

    def tick(*a):
        ticks.append(a)
        raise KeyboardInterrupt
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        pool.run_calls([(ck.stubborn_worker, ()), (ck.stubborn_worker, ())], 2, 1, lambda *a: None, on_tick=tick)
    took = time.monotonic() - t0
    assert ticks == [("started",)]
    assert multiprocessing.active_children() == []
    assert pool.GRACE_S - 0.5 <= took < 60                 # it waited its grace, then killed


def test_sigterm_inside_a_finaliser_ends_the_worker_at_once_and_silently(capfd):
    """SIGTERM arriving while a worker runs a `__del__` (llvmlite's, when numba loads a kernel):
    the Interrupted it raises there is unraisable; the worker still ends at once with no
    "Exception ignored ... Traceback" on stderr (it used to print one and run on until killed)."""
    import multiprocessing

    from margins.engine import pool

    def tick(*a):
        raise KeyboardInterrupt
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        pool.run_calls([(ck.finalising_worker, ())], 1, 1, lambda *a: None, on_tick=tick)
    took = time.monotonic() - t0
    err = capfd.readouterr().err
    assert multiprocessing.active_children() == []
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert took < pool.GRACE_S - 1                        # ended by itself, not killed after the grace


@pytest.mark.slow
def test_rerun_after_interruption_starts_clean_and_succeeds(big_case, tmp_path):
    out = tmp_path / "result"
    proc, buf = start_plan(big_case, out)
    wait_until_growing(proc, buf)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    r = subprocess.run([sys.executable, "-c", MAIN, "plan", str(big_case), "-o", str(out), "-q"],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert {"margin_nerve.nii.gz", "thickness_nerve.nii.gz", "margins.nii.gz", "report.json",
            "report.md"} <= {p.name for p in out.iterdir()}
    assert report(out)["structures"][0]["certified"] is True
    assert hidden_leftovers(tmp_path) == []


# --- interruption and failure while writing (in process) --------------------------------------------

def failing_writer(monkeypatch, exc, on_call: int = 3):
    """Patch the image writer used by write_outputs to raise `exc` on its `on_call`-th call."""
    real = outputs.write_image
    calls = []

    def writer(path, *a, **kw):
        calls.append(Path(path).name)
        if len(calls) == on_call:
            raise exc
        return real(path, *a, **kw)

    monkeypatch.setattr(outputs, "write_image", writer)
    return calls


@pytest.fixture
def good_output(tmp_path):
    case = write_two_structure_case(tmp_path / "case")
    out = tmp_path / "result"
    assert cli("plan", case, "-o", out, "-q").exit_code == 0
    return case, out


@pytest.mark.slow
def test_sigint_during_writing_keeps_the_existing_output_byte_identical(good_output, monkeypatch):
    case, out = good_output
    before, beside = ck.tree(out), set(os.listdir(out.parent))
    calls = failing_writer(monkeypatch, KeyboardInterrupt())
    r = cli("plan", case, "-o", out, "-q", "--force", "--seed", "5")
    assert len(calls) == 3                               # it really was interrupted while writing
    assert r.exit_code == 130
    assert "interrupted" in r.stderr
    assert ck.tree(out) == before
    assert set(os.listdir(out.parent)) == beside and hidden_leftovers(out.parent) == []


def test_sigint_during_writing_a_new_output_leaves_no_folder(tmp_path, monkeypatch):
    case = write_two_structure_case(tmp_path / "case")
    out = tmp_path / "fresh" / "result"
    calls = failing_writer(monkeypatch, KeyboardInterrupt())
    r = cli("plan", case, "-o", out, "-q")
    assert len(calls) == 3 and r.exit_code == 130
    assert not out.exists()
    assert hidden_leftovers(out.parent) == [] and list(out.parent.iterdir()) == []


@pytest.mark.slow
def test_write_outputs_failure_never_destroys_a_good_output(good_output, monkeypatch):
    case, out = good_output
    before = ck.tree(out)
    result = run_plan(load_case(case, output=out, overrides={"seed": 9}))
    failing_writer(monkeypatch, OSError(28, "No space left on device"))
    with pytest.raises(OSError):
        outputs.write_outputs(result, out)
    assert ck.tree(out) == before
    assert hidden_leftovers(out.parent) == []
    # the same failure through the command line: not success, output untouched
    monkeypatch.undo()
    failing_writer(monkeypatch, OSError(28, "No space left on device"))
    r = runner.invoke(app, ["plan", str(case), "-o", str(out), "-q", "--force"])
    assert r.exit_code != 0
    assert ck.tree(out) == before and hidden_leftovers(out.parent) == []


@pytest.mark.slow
def test_write_outputs_interrupted_after_the_old_output_is_moved_aside(good_output, monkeypatch):
    """A signal can arrive between the two renames of atomic_folder (old output aside, new in)."""
    case, out = good_output
    before = ck.tree(out)
    result = run_plan(load_case(case, output=out))
    real_rename = os.rename
    renames = []

    def rename(src, dst):
        real_rename(src, dst)
        renames.append((Path(src).name, Path(dst).name))
        if len(renames) == 1:                 # SIGINT delivered right after the first rename
            raise KeyboardInterrupt

    monkeypatch.setattr(folder.os, "rename", rename)
    with pytest.raises(KeyboardInterrupt):
        outputs.write_outputs(result, out)
    monkeypatch.undo()
    assert renames and renames[0][0] == "result"          # the old output was moved first
    assert out.is_dir(), "the good output folder is gone"
    assert set(ck.tree(out)) == set(before)              # a complete output (old or new) is in place
    assert hidden_leftovers(out.parent) == []




@pytest.mark.slow
def test_force_replaces_the_output_completely(tmp_path):
    folder = tmp_path / "case"
    out = tmp_path / "result"
    case = write_two_structure_case(folder)
    assert cli("plan", case, "-o", out, "-q").exit_code == 0
    assert IMAGES_TWO <= {p.name for p in out.glob("*.nii.gz")}
    (out / "notes-by-hand.txt").write_text("stale")      # anything in the old folder goes too
    first = report(out)
    case = write_two_structure_case(folder, structures=("nerve",))
    r = cli("plan", case, "-o", out, "-q")
    assert r.exit_code == 1 and "--force" in ck.flat(r.stderr)    # not without --force
    assert cli("plan", case, "-o", out, "-q", "--force").exit_code == 0
    names = {p.name for p in out.iterdir()}
    assert {"margin_nerve.nii.gz", "thickness_nerve.nii.gz", "margins.nii.gz", "target_trimmed.nii.gz",
            "removed_from_target.nii.gz", "report.json", "report.md"} <= names
    assert "notes-by-hand.txt" not in names
    assert not [n for n in names if "sinus" in n], names          # the removed structure's files
    rep = report(out)
    assert [s["name"] for s in rep["structures"]] == ["nerve"]
    assert len(first["structures"]) == 2
    assert set(np.unique(ck.read_array(out / "margins.nii.gz"))) <= {0, 2}
    assert "sinus" not in (out / "report.md").read_text()
    assert hidden_leftovers(tmp_path) == []


# --- reproducibility and provenance -----------------------------------------------------------------

def run_sub(case: Path, out: Path, *args, threads: int | None = None):
    env = dict(os.environ)
    if threads is not None:
        env["NUMBA_NUM_THREADS"] = str(threads)
    r = subprocess.run([sys.executable, "-c", MAIN, "plan", str(case), "-o", str(out), "-q", *map(str, args)],
                       capture_output=True, text=True, timeout=180, env=env)
    assert "Traceback" not in r.stderr, r.stderr
    return r


REPRO_SIM = {"trials": 600, "validation_trials": 2000, "seed": 11, "add_fraction": 0.15,
             "max_iterations": 60}
REPRO_BUDGET = {"sources": [{"type": "gaussian", "sigma_mm": [0.15, 0.2, 0.25], "coupling": "shared"},
                            {"type": "gaussian", "sigma_mm": 0.15, "coupling": "per_point"},
                            {"type": "uniform", "half_width_mm": 0.1, "coupling": "per_point"}]}


@pytest.fixture(scope="module")
def repro_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("repro")
    case = write_two_structure_case(base / "case", budget=REPRO_BUDGET, simulation=REPRO_SIM)
    runs = {}
    for key, threads in (("t1", 1), ("t2", 2), ("t2b", 2)):
        r = run_sub(case, base / key, threads=threads)
        assert r.returncode in (0, 3), r.stderr
        runs[key] = base / key
    assert cli("plan", case, "-o", base / "seed", "-q", "--seed", 12).exit_code in (0, 3)
    runs["seed"] = base / "seed"
    return case, runs


def comparable(rep: dict) -> dict:
    return ck.without_runtime(json.loads(json.dumps(rep)))


@pytest.mark.slow
def test_same_seed_bit_identical_across_runs_and_thread_counts(repro_runs):
    _, runs = repro_runs
    ref = images(runs["t1"])
    assert IMAGES_TWO <= set(ref)
    for key in ("t2", "t2b"):
        other = images(runs[key])
        assert set(other) == set(ref)
        for name, arr in ref.items():
            assert arr.dtype == other[name].dtype and np.array_equal(arr, other[name]), (key, name)
        assert comparable(report(runs[key])) == comparable(report(runs["t1"])), key
        assert (runs[key] / "report.md").read_text() == (runs["t1"] / "report.md").read_text()
    assert any(a.any() for n, a in ref.items() if n.startswith("margin_")), "margins are empty: test is void"


def test_different_seed_changes_the_figures(repro_runs):
    _, runs = repro_runs
    a, b = report(runs["t1"]), report(runs["seed"])
    assert (a["seed"], b["seed"]) == (11, 12)
    figures = lambda rep: [(s["validation"]["preserved"], s["in_sample"], s["history"])  # noqa: E731
                           for s in rep["structures"]]
    assert figures(a) != figures(b)
    va = [s["validation"]["preserved"] for s in a["structures"]]
    vb = [s["validation"]["preserved"] for s in b["structures"]]
    assert va != vb


def test_report_records_versions_seed_and_input_hashes(repro_runs):
    case, runs = repro_runs
    rep = report(runs["t1"])
    assert rep["version"] == margins.__version__ == metadata.version("margin")
    libs = rep["libraries"]
    for lib in ("numpy", "scipy", "SimpleITK", "nibabel", "numba"):
        assert libs[lib] == metadata.version(lib), lib
    assert rep["seed"] == 11 and rep["trials"] == 600
    folder = case.parent
    expected = {"case": case, "image": folder / "ct.nii.gz", "labels": folder / "labels.nii.gz"}
    assert set(rep["inputs"]) == set(expected)           # inline budget: it lives in the case file
    for role, path in expected.items():
        entry = rep["inputs"][role]
        assert Path(entry["path"]).resolve() == path.resolve()
        assert entry["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest(), role


@pytest.mark.slow
def test_report_hashes_a_separate_budget_and_mask_files(tmp_path):
    folder = tmp_path / "case"
    case = write_two_structure_case(folder, inline_budget=False)
    lab = ck.read_array(folder / "labels.nii.gz")
    ck.write_image(folder / "sinus_mask.nii.gz", (lab == 3).astype(np.uint8))
    data = yaml.safe_load(case.read_text())
    data["structures"][1] = {"name": "sinus", "file": "sinus_mask.nii.gz", "preservation": 0.9}
    ck.write_yaml(case, data)
    out = tmp_path / "result"
    assert cli("plan", case, "-o", out, "-q").exit_code == 0
    rep = report(out)
    files = {"case": case, "image": folder / "ct.nii.gz", "labels": folder / "labels.nii.gz",
             "errors": folder / "budget.yaml", "structures[1].file": folder / "sinus_mask.nii.gz"}
    assert set(rep["inputs"]) == set(files)
    for role, path in files.items():
        assert rep["inputs"][role]["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest(), role
    # the inline budget is covered by the case file's hash: changing it changes that hash
    case2 = write_two_structure_case(tmp_path / "inline", budget={"sources": [
        {"type": "gaussian", "sigma_mm": 0.26, "coupling": "shared"}]})
    rep2 = build_report_of(case2)
    assert rep2["inputs"]["case"]["sha256"] == hashlib.sha256(case2.read_bytes()).hexdigest()
    assert "errors" not in rep2["inputs"]


def build_report_of(case: Path) -> dict:
    """report.json's content as a script reads it."""
    from margins.outputs.report import build_report, report_json
    return json.loads(report_json(build_report(run_plan(load_case(case)))))


FIDUCIALS_CSV = "x,y,z,name\n0,0,0,a\n30,0,0,b\n0,30,0,c\n0,0,30,d\n"


def test_report_hashes_the_fiducials_file_a_budget_names(tmp_path):
    folder = tmp_path / "case"
    budget = {"sources": [{"type": "registration", "fiducials": "fiducials.csv", "fle_rms_mm": 0.1,
                           "method": "tre_gaussian"}]}
    case = write_two_structure_case(folder, budget=budget, inline_budget=False,
                                    extra_budget_files={"fiducials.csv": FIDUCIALS_CSV})
    rep = build_report_of(case)
    digest = hashlib.sha256((folder / "fiducials.csv").read_bytes()).hexdigest()
    assert digest in {v["sha256"] for v in rep["inputs"].values()}, sorted(rep["inputs"])




def test_an_interruption_wrapped_in_another_exception_is_still_an_interruption():
    """A signal that lands while compiled code calls back into Python (numba unpickling a constant)
    comes out as another exception caused by KeyboardInterrupt / Interrupted: still 130 / 143."""
    from cli.console import interruption
    for inner, code in ((KeyboardInterrupt(), 130), (margins.Interrupted(143), 143)):
        try:
            try:
                raise inner
            except BaseException as exc:
                raise SystemError("numba: error in callback") from exc
        except SystemError as wrapped:
            assert interruption(wrapped) == code
    assert interruption(ValueError("a real error")) is None
