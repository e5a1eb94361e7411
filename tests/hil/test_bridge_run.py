"""``headsync run --backend dynamixel`` end to end: the controller process drives the emulated
servos through the unmodified dynamixel-sdk on a pty; SIGTERM or Ctrl-C (SIGINT) ramps the head
to neutral and lets it go.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from scipy.io import wavfile

from headsync.core.profile import load_profile
from headsync.firmware_bridge.tables import Reg, rad_to_ticks
from headsync.firmware_bridge.virtual_bus import VirtualBus
from tests.helpers import REPO_ROOT
from tests.model_factory import write_config, write_postfilter, write_regressor

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

PROFILE_PATH = REPO_ROOT / "config/robots/xl430_head.toml"
IDS = (1, 2, 3)


@pytest.fixture(scope="module")
def run_config(tmp_path_factory):
    d = tmp_path_factory.mktemp("bridge_run")
    reg = write_regressor(d, "reg", past=25, future=2, hidden=16)[0]
    pf = write_postfilter(d, "pf", window=50, hop=4, keep=(44, 48), hidden=16)[0]
    config = write_config(d / "config.toml", (reg, pf), (reg, pf),
                          extra="[runtime]\nramp_s = 0.3\n")
    rng = np.random.default_rng(0)
    t = np.arange(16000 * 8) / 16000
    audio = (0.3 * np.sin(2 * np.pi * 150 * t) * (np.sin(2 * np.pi * 3 * t) > 0)
             + 0.01 * rng.standard_normal(len(t))).astype(np.float32)
    wav = d / "speech.wav"
    wavfile.write(wav, 16000, audio)
    return config, wav


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "Ctrl-C"])
def test_a_signal_mid_run_ramps_to_neutral_and_releases_the_head(run_config, tmp_path,
                                                                 sig) -> None:
    config, wav = run_config
    profile = load_profile(PROFILE_PATH)
    with VirtualBus(profile) as vbus:
        proc = subprocess.Popen(
            [sys.executable, "-m", "headsync.controller.cli", "run", "--config", str(config),
             "--backend", "dynamixel", "--profile", str(PROFILE_PATH), "--port",
             vbus.port_path, "--input", str(wav), "--mode", "low-latency", "--quiet",
             "--summary-json", str(tmp_path / "summary.json")],
            cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            # Streaming: torque on and goals arriving at 100 Hz.
            assert vbus.wait_for(lambda: vbus.goal_writes > 150, timeout=60), proc.stderr
            assert all(vbus.servo(i).torque for i in IDS)
            proc.send_signal(sig)
            _, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
        assert proc.returncode == 0, err
        time.sleep(0.2)  # longer than the watchdog period: a set watchdog would trip now
        with vbus.locked():
            for i in IDS:
                s = vbus.servo(i)
                assert not s.torque and not s.watchdog_tripped
                assert s.get(Reg.BUS_WATCHDOG) == 0
        for i in IDS:
            ticks = [t for _, t in vbus.goal_log(i)]
            assert ticks[-1] == rad_to_ticks(0.0)
        assert sig.name in (tmp_path / "summary.json").read_text()
