"""Suite-wide rule: under ``UPRISE_REQUIRE_ALL=1`` (set by ``./run test``, so by CI) a skipped
test is a failure. Skips exist for a developer's machine without QEMU, the ARM toolchain or
vcan0; in CI the set-up installs all of them, so a skip there means a broken install that
would otherwise pass silently. Tests whose skip is legitimate everywhere carry
``@pytest.mark.may_skip``.
"""
import os

import pytest

REQUIRE_ALL = os.environ.get("UPRISE_REQUIRE_ALL") == "1"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    if REQUIRE_ALL and rep.skipped and item.get_closest_marker("may_skip") is None:
        reason = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)
        rep.outcome = "failed"
        rep.longrepr = f"skipped under UPRISE_REQUIRE_ALL=1 (./run test installs every tool): {reason}"
