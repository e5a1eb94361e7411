"""The live dashboard in a real browser: headless Debian chromium driven by Playwright.

Each test starts the real ``headsync run --dashboard 127.0.0.1:0`` (dry-run, MuJoCo and the
Dynamixel backend on the emulated bus) with the shipped speech sample, opens the logged URL and
checks what a person watching would see: the page connects, the traces move while the speech
plays, updates arrive at >= 20 Hz, a bus that goes deaf mid-run shows as a fault with its
reason, and the page says "stopped" when the run ends. The page must fetch nothing but its
own server.
"""

from __future__ import annotations

import re
import statistics
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import REPO_ROOT

pytestmark = [pytest.mark.system, pytest.mark.realtime]

CHROMIUM = Path("/usr/bin/chromium")
# No network beyond loopback, no first-run or background traffic, a fresh profile per module.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
SPEECH = REPO_ROOT / "sim/assets/sample_speech.wav"
PROFILE = REPO_ROOT / "config/robots/xl430_head.toml"
URL_TIMEOUT_S = 60


@pytest.fixture(scope="module")
def browser() -> Iterator:
    sync_api = pytest.importorskip(
        "playwright.sync_api", reason="playwright not installed (pip install playwright)")
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium)")
    with sync_api.sync_playwright() as pw, tempfile.TemporaryDirectory() as profile_dir:
        context = pw.chromium.launch_persistent_context(
            profile_dir, executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport={"width": 1200, "height": 800})
        try:
            yield context
        finally:
            context.close()


class HeadsyncRun:
    """``headsync run ... --dashboard 127.0.0.1:0`` in a subprocess, its URL read from the log."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "headsync.controller.cli", "run", "--input", str(SPEECH),
             "--quiet", "--dashboard", "127.0.0.1:0", *args],
            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.stderr: list[str] = []
        self._url = threading.Event()
        self.url = ""
        threading.Thread(target=self._read_stderr, daemon=True).start()
        if not self._url.wait(URL_TIMEOUT_S):
            self.kill()
            pytest.fail("no dashboard URL logged:\n" + "".join(self.stderr))

    def _read_stderr(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.stderr.append(line)
            m = re.search(r"dashboard: (http://\S+)", line)
            if m and not self.url:
                self.url = m.group(1)
                self._url.set()

    def wait(self, timeout: float = 60) -> int:
        self.proc.communicate(timeout=timeout)
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def open_dashboard(browser, url: str):
    """A new tab on ``url``; records every request it makes."""
    page = browser.new_page()
    page.requests = []  # type: ignore[attr-defined]
    page.on("request", lambda req: page.requests.append(req.url))
    page.goto(url)
    page.wait_for_function("() => window.headsyncDashboard && headsyncDashboard.connected",
                           timeout=15_000)
    return page


def seen(page) -> dict:
    return page.evaluate("""() => { const D = headsyncDashboard; return {
        messages: D.messages, ticks: D.ticks, rate: D.rateHz, state: D.state, fault: D.fault,
        drawn: D.drawn, states: D.states.map((s) => s.state),
        rows: D.rows.slice(-300),
        pan: document.getElementById("c-pan").toDataURL(),
        energy: document.getElementById("c-energy").toDataURL(),
        badge: document.getElementById("state").textContent,
        conn: document.getElementById("conn").textContent,
        faultShown: !document.getElementById("fault").hidden,
        faultText: document.getElementById("fault-detail").textContent,
        noReadback: !document.getElementById("nrb-pan").hidden,
        busErrors: document.getElementById("bus-errors").textContent,
        late: document.getElementById("late").textContent,
    }; }""")


def badge_is(page, text: str, timeout_s: float) -> None:
    page.wait_for_function(f"() => document.getElementById('state').textContent === '{text}'",
                           timeout=timeout_s * 1000)


def assert_only_own_server(page, url: str) -> None:
    foreign = [u for u in page.requests if not u.startswith(url)]
    assert not foreign, f"the page reached beyond its server: {foreign}"


@pytest.mark.parametrize("backend", ["dry-run", "mujoco"])
def test_traces_follow_the_speech_live_and_the_page_ends_stopped(browser, backend) -> None:
    run = HeadsyncRun("--backend", backend, "--duration", "6")
    try:
        page = open_dashboard(browser, run.url)
        badge_is(page, "speaking", 20)
        # While the speech plays: new ticks arrive, the traces are redrawn, the head moves.
        rates, before = [], seen(page)
        for _ in range(4):
            page.wait_for_timeout(700)
            now = seen(page)
            if now["state"] == "streaming":
                rates.append(now["rate"])
        after = seen(page)
        assert after["ticks"] > before["ticks"] + 100  # 2.8 s of 100 Hz ticks, less slack
        assert after["drawn"] > before["drawn"]
        assert after["pan"] != before["pan"] and after["energy"] != before["energy"]
        pan_target = [r[5] for r in after["rows"] if r[1] == 1]  # phase "run"
        assert np.ptp(pan_target) > 0.5, "the pan target did not move (degrees)"
        energy = [r[2] for r in after["rows"] if r[2] is not None]
        assert max(energy) > -45 and np.ptp(energy) > 10  # the level follows the syllables
        # The measured pose is shown: both backends read back (dry-run: what it was sent).
        assert not after["noReadback"]
        measured = [r[11] for r in after["rows"] if r[11] is not None]
        assert len(measured) > 100
        assert rates and statistics.median(rates) >= 20.0, rates
        # the late-frame count is shown; with a browser drawing on the same 2 cores a frame
        # may now and then miss its tick, never more than one in a hundred
        assert after["late"].isdigit() and int(after["late"]) <= after["ticks"] // 100, \
            (after["late"], after["ticks"])
        assert run.wait() == 0, "".join(run.stderr)
        badge_is(page, "stopped", 10)
        end = seen(page)
        assert end["states"][-1] == "stopped" and "streaming" in end["states"]
        assert not end["faultShown"]
        page.wait_for_function(
            "() => document.getElementById('conn').textContent.includes('exited')",
                               timeout=10_000)
        assert_only_own_server(page, run.url)
        page.close()
    finally:
        run.kill()


def test_a_bus_that_goes_deaf_mid_run_shows_as_a_fault_then_stopped(browser) -> None:
    from headsync.core.profile import load_profile
    from headsync.firmware_bridge.fault_specs import apply_fault_spec
    from headsync.firmware_bridge.virtual_bus import VirtualBus

    with VirtualBus(load_profile(PROFILE)) as vbus:
        run = HeadsyncRun("--backend", "dynamixel", "--profile", str(PROFILE), "--port",
                          vbus.port_path, "--duration", "15")
        try:
            page = open_dashboard(browser, run.url)
            badge_is(page, "speaking", 30)
            assert not seen(page)["faultShown"]
            # The cable is cut: nothing is heard or answered for 3 s (the profile's silence
            # timeout is 0.3 s), so the driver puts the head in its safe state mid-run.
            apply_fault_spec(vbus, "deaf=3")
            page.wait_for_function("() => !document.getElementById('fault').hidden",
                                   timeout=15_000)
            shown = seen(page)
            assert shown["fault"] and shown["faultText"] == shown["fault"]
            assert "fault" in shown["states"]
            assert page.locator("#events li.fault").count() == 1
            assert run.wait() == 1, "".join(run.stderr)
            badge_is(page, "stopped", 10)
            end = seen(page)
            assert end["faultShown"]  # the reason stays on the page after the run
            assert int(end["busErrors"]) > 0  # bus health shows the silence too
            assert end["states"][-1] == "stopped"
            # The same reason the command printed as its last line.
            assert end["fault"].split(";")[0] in "".join(run.stderr)
            assert_only_own_server(page, run.url)
            page.close()
        finally:
            run.kill()


def test_a_head_without_read_back_shows_no_read_back(browser, tmp_path) -> None:
    """In process, as ``headsync serve`` uses it: DashboardServer + Runtime on a write-only head."""
    from headsync.controller.audio.wav import WavSource
    from headsync.controller.config import load_config
    from headsync.controller.dashboard import DashboardServer
    from headsync.controller.dry_run import DryRunHead
    from headsync.controller.pipeline import build_pipeline
    from headsync.controller.runtime import Runtime
    from headsync.controller.status import StatusLine
    from headsync.core.profile import load_profile
    from headsync.core.resources import resolve_path

    class WriteOnlyHead(DryRunHead):
        """A head that cannot report its pose (no read-back at all)."""

        def read_state(self):
            return None

    config = load_config(None, {"mode": "low-latency", "runtime": {"ramp_s": 0.3}})
    profile = load_profile(resolve_path(config.runtime.profile))
    with DashboardServer() as dash:
        runtime = Runtime(config, profile, WriteOnlyHead(profile, config),
                          build_pipeline(config, "low-latency", profile=profile),
                          WavSource(SPEECH, realtime=True), duration_s=4.0,
                          meta={"backend": "write-only"}, status=StatusLine(enabled=False),
                          observers=[dash.observer])
        done = threading.Event()
        thread = threading.Thread(target=lambda: (runtime.run(), done.set()), daemon=True)
        thread.start()
        try:
            page = open_dashboard(browser, dash.url)
            badge_is(page, "speaking", 20)
            page.wait_for_timeout(1000)
            shown = seen(page)
            assert shown["noReadback"]
            assert all(r[11] is None for r in shown["rows"])
            assert any(r[8] is not None for r in shown["rows"])  # what was sent is traced
            assert page.locator("#temps").text_content() == "no read-back"
            thread.join(30)
            assert done.is_set()
        finally:
            thread.join(30)
        badge_is(page, "stopped", 10)
    page.close()
