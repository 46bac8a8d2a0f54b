"""The suite in a clone without the project's real data: the tests that read it
are skipped with the reason, every other test of their modules runs, `pytest` exits 0."""

import os
import re
import subprocess
import sys

import pytest

from tests import casekit

ROOT = casekit.ROOT


@pytest.mark.slow
def test_without_the_real_data_its_tests_skip_with_the_reason_and_the_rest_run(tmp_path):
    env = dict(os.environ, MARGIN_SHARED_DATA=str(tmp_path / "nowhere"))
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs",
                        "tests/outputs/test_outputs_grid.py", "tests/case/test_anatomies.py",
                        "-k", "not the_vertebra and not preset_file"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    summary = r.stdout.strip().splitlines()[-1]
    skipped = int(re.search(r"(\d+) skipped", summary).group(1))
    assert skipped == 9 and "1 passed" in summary and "failed" not in summary, summary
    assert f"needs the project's real data in {tmp_path / 'nowhere'}" in r.stdout
