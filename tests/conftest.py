"""Markers of the suite (registered in pyproject.toml, `--strict-markers`):

* `needs_data` - reads the project's real data (casekit.SHARED_DATA, beside the repository);
  skipped with a reason where that folder is absent, so a bare clone's `pytest` passes.
* `slow` - over about 30 s on 2 cores; `pytest -m "not slow"` leaves them out of a quick loop.

Fixtures of the case writer (tests/casekit.py):

* `case_file` - the default tiny case written into ``tmp_path / "case"``; its ``case.yaml``.
* `write_case` - ``write_case(**kwargs)`` is ``casekit.write_case(tmp_path / "case", **kwargs)``;
  ``name="case2"`` writes into ``tmp_path / "case2"`` instead (a second case in the same test).
"""

from __future__ import annotations

import pytest

try:
    from tests import casekit
    from tests.casekit import SHARED_DATA
except ImportError:  # tests/ run as plain folder
    import casekit
    from casekit import SHARED_DATA


def pytest_collection_modifyitems(config, items):
    if SHARED_DATA.is_dir():
        return
    skip = pytest.mark.skip(reason=f"needs the project's real data in {SHARED_DATA} (docs/development.md; "
                                   "or set MARGIN_SHARED_DATA)")
    for item in items:
        if "needs_data" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def write_case(tmp_path):
    """`write_case(**kwargs)`: casekit.write_case into ``tmp_path / name`` (``name="case"``); the case file."""
    def write(*, name: str = "case", **kwargs):
        return casekit.write_case(tmp_path / name, **kwargs)
    return write


@pytest.fixture
def case_file(write_case):
    """The default case of casekit.write_case, written into ``tmp_path / "case"``: its case.yaml."""
    return write_case()
