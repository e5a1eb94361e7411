"""Shared test set-up. With HEADSYNC_NO_SKIP=1 (CI) every skip becomes a failure."""

from __future__ import annotations

import os
import shutil

import pytest

NO_SKIP = os.environ.get("HEADSYNC_NO_SKIP", "") not in ("", "0")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if NO_SKIP and report.skipped and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        report.longrepr = f"skipped under HEADSYNC_NO_SKIP=1 (not allowed on CI): {report.longrepr}"


def require_executable(name: str) -> str:
    """The path of a system program, or a skip naming what to install."""
    path = shutil.which(name)
    if path is None:
        pytest.skip(f"{name} not installed (make setup installs it)")
    return path
