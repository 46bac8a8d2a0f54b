"""Markers of the suite (registered in pyproject.toml, `--strict-markers`):

* `needs_data` - reads the project's real data (casekit.SHARED_DATA, beside the repository);
  skipped with a reason where that folder is absent, so a bare clone's `pytest` passes.
* `slow` - over about 30 s on 2 cores; `pytest -m "not slow"` leaves them out of a quick loop.
"""

from __future__ import annotations

import pytest

try:
    from tests.casekit import SHARED_DATA
except ImportError:  # tests/ run as plain folder
    from casekit import SHARED_DATA


def pytest_collection_modifyitems(config, items):
    if SHARED_DATA.is_dir():
        return
    skip = pytest.mark.skip(reason=f"needs the project's real data in {SHARED_DATA} (README, Development; "
                                   "or set MARGIN_SHARED_DATA)")
    for item in items:
        if "needs_data" in item.keywords:
            item.add_marker(skip)
