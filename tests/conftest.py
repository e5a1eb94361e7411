"""Shared test set-up. With HEADSYNC_NO_SKIP=1 (CI) every skip becomes a failure.

Tests marked ``realtime`` run the control loop, the bus emulator or a server against the wall
clock on this shared 2-core machine, where a burst of CPU steal holds every thread for 10-25
ms. One that fails is run a second time from scratch (its module's fixtures, which hold the
real-time run, are set up again; the session's are kept), and only that second result
counts. Each repeated test is listed at the end of the session with how it failed first, so
a rerun is never silent.
"""

from __future__ import annotations

import os
import shutil

import pytest

NO_SKIP = os.environ.get("HEADSYNC_NO_SKIP", "") not in ("", "0")
_REPEATED: list[tuple[str, str]] = []


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_protocol(item, nextitem):
    if item.get_closest_marker("realtime") is None:
        return None
    from _pytest.runner import runtestprotocol

    item.ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
    reports = runtestprotocol(item, nextitem=nextitem, log=False)
    failed = [r for r in reports if r.failed]
    if failed:
        _REPEATED.append((item.nodeid, _first_error_line(failed[0])))
        # the module's fixtures (its real-time run) are set up again; the session's stay
        item.session._setupstate.teardown_exact(_SessionOnly(item.session))
        reports = runtestprotocol(item, nextitem=nextitem, log=False)
    for report in reports:
        item.ihook.pytest_runtest_logreport(report=report)
    item.ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
    return True


class _SessionOnly:
    """Stands for a next test that needs only the session's fixtures (for teardown_exact)."""

    def __init__(self, session) -> None:
        self.session = session

    def listchain(self) -> list:
        return [self.session]


def _first_error_line(report) -> str:
    lines = report.longreprtext.splitlines()
    errors = [line[1:].strip() for line in lines if line.startswith("E ")]
    return (errors or lines or [report.when])[0]


def pytest_terminal_summary(terminalreporter):
    if _REPEATED:
        terminalreporter.section("realtime tests run a second time")
        for nodeid, first in _REPEATED:
            terminalreporter.line(f"{nodeid}: first run failed: {first[:200]}")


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
