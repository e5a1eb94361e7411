"""``headsync calibrate --lag`` against the emulated bus with MuJoCo physics behind it.

The real dynamixel-sdk drives the emulated servos on a pseudo-terminal; their motion is the
MuJoCo head (``MujocoServoPhysics``), which records the true joint angles at every 2 ms step.
The lag the calibration fits from its own Sync Reads must be the one the physics shows for
the goals it was sent (within 3 ms), and the one the in-process simulation gives without a
bus delay (the virtual bus adds none: its delay is its own wire time).
"""

from __future__ import annotations

import dataclasses
import re
import shutil

import numpy as np
import pytest

from headsync.controller.cli import main
from headsync.controller.config import load_config
from headsync.core.head import JOINT_ORDER
from headsync.core.profile import load_profile
from headsync.core.servo_lag import fit_lag_s
from headsync.sim.lag import measure_lag_ms
from headsync.sim.servo_physics import MujocoServoPhysics
from tests.helpers import CONFIG_DIR

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

pytest.importorskip("dynamixel_sdk")

PROFILE_PATH = CONFIG_DIR / "robots" / "xl430_head.toml"
TOLERANCE_MS = 3.0  # calibrate --lag against the lag the physics shows (issue 14)
# The in-process head against the one behind the bus: the bus's lag moves by about +-2 ms from
# run to run (where the goals land between its 2 ms physics steps; 4 runs: -2.2..+0.6 ms),
# so the "one servo model" bound of 5 ms applies here.
ONE_MODEL_MS = 5.0


@pytest.fixture(scope="module")
def in_process_ms() -> dict[str, float]:
    """The simulation's lag of the same head with no bus delay."""
    return measure_lag_ms(load_profile(PROFILE_PATH), load_config(), bus_delay_ticks=0)


def test_measured_lag_is_the_lag_of_the_physics(in_process_ms) -> None:
    from headsync.firmware_bridge.driver import DynamixelHead
    from headsync.firmware_bridge.lag_calibration import measure_lag
    from headsync.firmware_bridge.virtual_bus import VirtualBus

    profile = load_profile(PROFILE_PATH)
    config = load_config(overrides={"runtime": {"ramp_s": 0.3}})
    physics = MujocoServoPhysics(profile, record=True)
    with VirtualBus(profile, physics=physics) as bus:
        profile = dataclasses.replace(profile, reply_margin_ms=bus.reply_margin_ms)
        head = DynamixelHead(profile, config, bus.port_path)
        head.start()
        try:
            head.ramp_to(head.neutral)
            m = measure_lag(head)
        finally:
            head.stop()
    assert m.missed_reads == 0
    assert len(m.t_read) == len(m.t_write)
    # the chirp really moved every joint by degrees
    assert np.degrees(np.ptp(m.read, axis=0)).min() > 5.0
    t_rec, q_rec = physics.recording()
    for i, name in enumerate(JOINT_ORDER):
        truth = 1e3 * fit_lag_s(m.t_write, m.sent[:, i], t_rec, q_rec[:, i])
        assert 20.0 < truth < 100.0, (name, truth)
        assert m.lag_ms[name] == pytest.approx(truth, abs=TOLERANCE_MS), (name, m.lag_ms)
        assert m.lag_ms[name] == pytest.approx(in_process_ms[name], abs=ONE_MODEL_MS), (
            name, m.lag_ms, in_process_ms)


def test_calibrate_lag_writes_lag_ms_into_the_users_profile(tmp_path, monkeypatch, capsys,
                                                            in_process_ms) -> None:
    from headsync.firmware_bridge.virtual_bus import VirtualBus

    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    profile = load_profile(PROFILE_PATH)
    with VirtualBus(profile, physics=MujocoServoPhysics(profile)) as bus:
        src = tmp_path / "head.toml"
        text = re.sub(r"(?m)^reply_margin_ms = \S+", f"reply_margin_ms = {bus.reply_margin_ms}",
                      PROFILE_PATH.read_text())
        text = re.sub(r"(?m)^lag_ms = \S+", "lag_ms = 0.0", text)
        src.write_text(text)
        dest = tmp_path / "xdg" / "headsync" / "robots" / "head.toml"
        dest.parent.mkdir(parents=True)
        shutil.copy(src, dest)  # an earlier file there: replaced, kept as a backup
        rc = main(["calibrate", "--lag", "--port", bus.port_path, "--profile", str(src)])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert f"wrote {dest}" in out.out
    new = load_profile(dest)
    for name in JOINT_ORDER:
        assert new.joint(name).lag_ms == pytest.approx(in_process_ms[name], abs=ONE_MODEL_MS)
        # nothing else changed
        old = load_profile(src).joint(name)
        assert dataclasses.replace(new.joint(name), lag_ms=0.0) == old
    assert "# yaw, about the vertical axis" in dest.read_text()
    backups = list(dest.parent.glob("head.toml.*.bak"))
    assert len(backups) == 1 and backups[0].read_text() == text
    assert src.read_text() == text  # the input is never modified
