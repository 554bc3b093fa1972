"""Under CI (``CI`` set, as .ci/run runs), a test that skips because the real recordings under
../shared/data are missing fails instead: a green CI must mean that the real-data tests ran.
``FACTORCAL_ALLOW_MISSING_DATA=1`` lets them skip again (a CI without the data, on purpose)."""

from __future__ import annotations

import os

import pytest

#: The words every skip for missing real data has in its reason (tests/plus_data.py and the
#: other real-data tests).
DATA_SKIP = "not found under shared/data"


def data_must_be_there() -> bool:
    ci = os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")
    return ci and not os.environ.get("FACTORCAL_ALLOW_MISSING_DATA")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if not (report.skipped and data_must_be_there()):
        return
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    if DATA_SKIP in reason:
        report.outcome = "failed"
        report.longrepr = (f"{reason.removeprefix('Skipped: ')}: CI needs ../shared/data beside "
                           "the checkout (FACTORCAL_ALLOW_MISSING_DATA=1 to skip instead)")


#: Test files that share what a process caches (factorcal.datasets.rigs keeps the depth rig's
#: seeds, ~4 s of rendering and ICP each, for the rest of the process): under pytest-xdist's
#: ``--dist loadgroup`` (the README's test command) they run in one worker.
SHARED_WORKER = {"test_rigs.py": "depth rig", "test_robust.py": "depth rig",
                 "test_engine.py": "depth rig"}


def pytest_collection_modifyitems(config, items):
    """One xdist group per test file (module fixtures are built once, as in a serial run), the
    files of SHARED_WORKER in one group, and that group first: it is the longest (about 2.5 min
    of the suite's 9 CPU minutes), and started last it would leave one worker idle at the end."""
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group(SHARED_WORKER.get(name, name)))
    items.sort(key=lambda item: item.path.name not in SHARED_WORKER)  # stable: order kept
