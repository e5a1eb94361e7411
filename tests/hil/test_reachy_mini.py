"""``headsync run --backend reachy-mini`` against the Reachy Mini SDK's own simulated robot.

The real daemon (``reachy-mini-daemon --sim``, MuJoCo, from ``.venv-reachy``, made by
``scripts/reachy_daemon_venv.sh``) runs in a private network namespace (it advertises itself
by mDNS on every interface); every client runs inside that namespace (``nsenter``). Tracking
and latency are judged against the SDK's own response: a chirp sent through the SDK alone
(``ReachyMini.set_target`` with the SDK's ``create_head_pose``, no headsync code) gives the
simulated head's lag and how far it follows; headsync's run on speech must do as well. Every
process started here is checked gone afterwards.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from headsync.controller.telemetry import read_telemetry
from headsync.core.profile import load_profile
from headsync.core.servo_lag import chirp, fit_lag_s
from headsync.firmware_bridge.reachy_mini.sim_daemon import (
    SimDaemon,
    default_venv,
    process_group_members,
    unavailable_reason,
)
from tests.helpers import REPO_ROOT

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

PROFILE = REPO_ROOT / "config/robots/reachy_mini.toml"
CLIP = REPO_ROOT / "sim/assets/speech/audio_1.wav"  # 5.04 s of speech, 16 kHz
LONG_CLIP = REPO_ROOT / "sim/assets/sample_speech.wav"  # 17.6 s
JOINTS = ("pan", "tilt", "roll")
HEADSYNC = [sys.executable, "-m", "headsync.controller.cli"]
RUN_TIMEOUT_S = 120

# Through the SDK alone (no headsync code): the (yaw, pitch, roll) rows of the .npy file
# argv[1] written at 100 Hz from the neutral pose, the head pose read back every tick.
# Prints one JSON object.
SDK_PLAY = r"""
import json, sys, time
import numpy as np
from reachy_mini import ReachyMini
from reachy_mini.utils import create_head_pose
from reachy_mini.utils.rotation import Rotation

cmd = np.load(sys.argv[1])
mini = ReachyMini(connection_mode="localhost_only", media_backend="no_media",
                  log_level="WARNING")
mini.goto_target(head=np.eye(4), duration=1.0)
tw, meas = [], []
t0 = time.monotonic()
for k, (yaw, pitch, roll) in enumerate(cmd):
    while time.monotonic() < t0 + k / 100:
        time.sleep(0.0005)
    mini.set_target(head=create_head_pose(roll=roll, pitch=pitch, yaw=yaw, degrees=False))
    tw.append(time.monotonic() - t0)
    r, p, y = Rotation.from_matrix(mini.get_current_head_pose()[:3, :3]).as_euler("xyz")
    meas.append([y, p, r])
mini.goto_target(head=np.eye(4), duration=0.5)
mini.client.disconnect()
print(json.dumps({"t": tw, "meas": meas}))
"""

# The head pose the daemon reports now, as (yaw, pitch, roll) and translation, via the SDK.
SDK_POSE = r"""
import json
from reachy_mini import ReachyMini
from reachy_mini.utils.rotation import Rotation
mini = ReachyMini(connection_mode="localhost_only", media_backend="no_media",
                  log_level="WARNING")
pose = mini.get_current_head_pose()
r, p, y = Rotation.from_matrix(pose[:3, :3]).as_euler("xyz")
mini.client.disconnect()
print(json.dumps({"joints": [y, p, r], "translation": pose[:3, 3].tolist()}))
"""


def _in_namespace(daemon: SimDaemon, argv: list[str], *, timeout: float = RUN_TIMEOUT_S,
                  stop_after_s: float | None = None) -> subprocess.CompletedProcess:
    """Run ``argv`` inside the daemon's network namespace, in its own process group;
    optionally SIGTERM it after ``stop_after_s``. Asserts nothing of it is left running."""
    proc = subprocess.Popen(daemon.command(argv), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            cwd=REPO_ROOT, env=dict(os.environ, DO_NOT_TRACK="1"))
    try:
        if stop_after_s is not None:
            time.sleep(stop_after_s)
            os.killpg(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=timeout)
    except BaseException:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    assert process_group_members(proc.pid) == [], "a client process was left behind"
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def _sdk(daemon: SimDaemon, script: str, *args: str) -> dict:
    res = _in_namespace(daemon, [sys.executable, "-c", script, *args])
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def _sdk_response(daemon: SimDaemon, cmd: np.ndarray, tmp_path) -> dict[str, tuple]:
    """Per joint (lag s, relative tracking error) of the SDK alone playing ``cmd``."""
    path = tmp_path / "sdk_cmd.npy"
    np.save(path, cmd)
    r = _sdk(daemon, SDK_PLAY, str(path))
    t, meas = np.array(r["t"]), np.array(r["meas"])
    return {name: _tracking(t, cmd[:, j], meas[:, j]) for j, name in enumerate(JOINTS)}


def _tracking(t: np.ndarray, cmd: np.ndarray, meas: np.ndarray) -> tuple[float, float]:
    """(lag s, RMS of measured minus the command shifted by that lag / RMS of the motion)."""
    lag = fit_lag_s(t, cmd, t, meas)
    ok = t - lag >= t[0]
    err = meas[ok] - np.interp(t[ok] - lag, t, cmd)
    motion = cmd[ok] - cmd[ok].mean()
    return lag, float(np.sqrt(np.mean(err ** 2)) / np.sqrt(np.mean(motion ** 2)))


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(f"Reachy Mini simulation: {reason}")
    sim = SimDaemon(log_path=tmp_path_factory.mktemp("reachy") / "daemon.log").start()
    try:
        yield sim
    finally:
        leftovers = sim.stop()
    assert leftovers == [], f"daemon processes left behind: {leftovers}"
    assert sim.proc is not None and sim.proc.poll() is not None


def test_the_sdks_own_response_is_the_lag_in_the_profile(daemon, tmp_path) -> None:
    # the chirp of core/servo_lag.py on all three axes, a different phase each, as the
    # profile's lag_ms was measured
    settle = np.zeros(50)
    cmd = np.stack([np.concatenate([settle, chirp(100, phase=j * 2.1), settle])
                    for j in range(3)], 1)
    profile = load_profile(PROFILE)
    # 7 runs here gave the profile's value +-15 ms (later on a loaded machine)
    for name, (lag, _) in _sdk_response(daemon, cmd, tmp_path).items():
        assert abs(lag * 1e3 - profile.joint(name).lag_ms) < 35.0, (name, lag)


def test_speech_run_tracks_within_the_sdks_response_and_ends_at_neutral(
        daemon, tmp_path) -> None:
    summary_path, telemetry_path = tmp_path / "summary.json", tmp_path / "telemetry.csv"
    res = _in_namespace(daemon, [*HEADSYNC, "run", "--backend", "reachy-mini", "--profile",
                                 str(PROFILE), "--input", str(CLIP), "--quiet",
                                 "--summary-json", str(summary_path),
                                 "--telemetry", str(telemetry_path)])
    assert res.returncode == 0, res.stderr[-3000:]
    s = json.loads(summary_path.read_text())
    assert s["backend"] == "reachy-mini" and s["stopped_by"] == "end of input"
    # 100 Hz: one target per 10 ms frame of the 5.04 s clip. A frame is passed over
    # ("superseded") only when a tick runs more than half a period late (woken late by the
    # OS, which the daemon's physics on the same two cores can cause). How many come late on
    # this shared machine is timing (`make bench`, reachy row "late frames": 0 of 1763 on
    # a quiet VM); in CI runs while the VM lost CPU to its host, 2-7 of 504 were.
    assert set(s["dropped_by"]) <= {"superseded", "late"}, s["dropped_by"]
    assert s["frames"] + s["dropped_frames"] in (503, 504, 505), s
    assert s["dropped_frames"] <= 25, s["dropped_by"]
    assert s["bus_errors"] == 0 and s["driver"]["writes"] >= s["frames"]
    assert s["shutdown"]["head"].startswith("at neutral")
    # the runtime writes each axis its profile lag early: the head, not the command, is on time
    profile = load_profile(PROFILE)
    assert s["servo_lag_ms"] == {n: profile.joint(n).lag_ms for n in JOINTS}

    tel = read_telemetry(telemetry_path)
    # Ticks are grid slots (t = t0 + tick / 100 Hz): a tick whose write came more than half a
    # period after its slot is one where two frames were due. The slots' t0 is the median
    # offset of the writes (the loop's jitter is 0.1 ms).
    ticking = np.isin(tel["phase"], ("run", "hold"))
    t0 = np.median(tel["t"][ticking] - tel["tick"][ticking] / 100.0)
    late_ms = dict(zip(tel["tick"][ticking].tolist(),
                       (1e3 * (tel["t"][ticking] - t0 - tel["tick"][ticking] / 100.0)).tolist(),
                       strict=True))
    for tick in tel["tick"][(tel["phase"] == "dropped") & (tel["late"] == 0)].tolist():
        assert late_ms.get(tick, 0.0) > 4.0, f"frame passed over at tick {tick}, on time"
    t, sent, read = tel["t"][ticking], tel.triple("sent")[ticking], tel.triple("read")[ticking]
    assert np.all(np.isfinite(read))
    # the same motion played through the SDK alone: what the simulated robot itself does
    sdk = _sdk_response(daemon, sent, tmp_path)
    for j, name in enumerate(JOINTS):
        assert np.degrees(np.std(sent[:, j])) > 0.5, f"{name}: the head hardly moved"
        lag, rel_err = _tracking(t, sent[:, j], read[:, j])
        sdk_lag, sdk_err = sdk[name]
        # commanded -> measured as with the SDK alone: the same lag and no more tracking
        # error than the robot's own response gives. On 5 s of speech the fitted lag of the
        # SDK alone varies by +-25 ms from one replay to the next (the daemon's simulation on
        # a shared machine), hence 60 ms.
        assert abs(lag - sdk_lag) < 0.06, (name, lag, sdk_lag)
        assert rel_err < sdk_err + 0.1, (name, rel_err, sdk_err)

    # the ramp out ends at neutral, and the SDK's read-back (a new client) says it stayed there
    np.testing.assert_allclose(tel.triple("sent")[tel["phase"] == "ramp_out"][-1], 0.0,
                               atol=1e-9)
    after = _sdk(daemon, SDK_POSE)
    assert np.max(np.abs(after["joints"])) < 0.03
    assert np.linalg.norm(after["translation"]) < 0.002


def test_sigterm_mid_run_ramps_to_neutral_and_exits_cleanly(daemon, tmp_path) -> None:
    summary_path = tmp_path / "summary.json"
    res = _in_namespace(daemon, [*HEADSYNC, "run", "--backend", "reachy-mini", "--profile",
                                 str(PROFILE), "--input", str(LONG_CLIP), "--quiet",
                                 "--summary-json", str(summary_path)], stop_after_s=8.0)
    assert res.returncode == 0, res.stderr[-3000:]
    s = json.loads(summary_path.read_text())
    assert s["stopped_by"] == "SIGTERM"
    assert 0 < s["frames"] < 1700 and s["late_frames"] <= 0.05 * s["frames"]
    assert s["shutdown"]["head"].startswith("at neutral")
    assert np.max(np.abs(_sdk(daemon, SDK_POSE)["joints"])) < 0.03


def test_every_pose_inside_the_profile_is_reachable_by_the_sdks_kinematics() -> None:
    py = default_venv() / "bin" / "python"
    if not py.is_file():
        pytest.skip(f"no Reachy Mini daemon venv at {py.parent.parent} "
                    "(run scripts/reachy_daemon_venv.sh)")
    profile = load_profile(PROFILE)
    lim = [profile.joint(n).max_rad for n in JOINTS]
    script = (
        "import itertools, sys, numpy as np\n"
        "from reachy_mini.kinematics import AnalyticalKinematics\n"
        "from reachy_mini.utils import create_head_pose\n"
        "k = AnalyticalKinematics(automatic_body_yaw=True)\n"
        f"lim = np.array({lim!r})\n"
        "bad = 0\n"
        "for s in itertools.product(np.linspace(-1, 1, 9), repeat=3):\n"
        "    y, p, r = lim * np.array(s)\n"
        "    j = k.ik(create_head_pose(roll=r, pitch=p, yaw=y, degrees=False))\n"
        "    bad += j is None or bool(np.any(np.isnan(j)))\n"
        "print(bad)\n")
    res = subprocess.run([str(py), "-c", script], capture_output=True, text=True,
                         timeout=120, env=dict(os.environ, DO_NOT_TRACK="1"))
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split()[-1] == "0"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_no_daemon_is_one_line_and_exit_1(tmp_path) -> None:
    pytest.importorskip("reachy_mini", reason="the Reachy Mini SDK (the reachy extra) is not "
                        "installed")
    res = subprocess.run([*HEADSYNC, "run", "--backend", "reachy-mini", "--profile",
                          str(PROFILE), "--input", str(CLIP), "--quiet",
                          "--port", str(_free_port())],
                         capture_output=True, text=True, timeout=60, cwd=REPO_ROOT)
    assert res.returncode == 1
    last = res.stderr.strip().splitlines()[-1]
    assert "no Reachy Mini daemon answers at localhost:" in last
    assert "Traceback" not in res.stderr


def test_a_missing_sdk_is_one_line_naming_the_extra(tmp_path) -> None:
    # the SDK made unimportable for this one process, as on an install without the extra
    code = ("import sys; sys.modules['reachy_mini'] = None\n"
            "from headsync.controller.cli import main\n"
            f"sys.exit(main(['run', '--backend', 'reachy-mini', '--profile', {str(PROFILE)!r}, "
            f"'--input', {str(CLIP)!r}, '--quiet']))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, cwd=REPO_ROOT)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install 'headsync[reachy]'" in lines[0]


def test_a_dynamixel_profile_is_refused_before_anything_moves() -> None:
    res = subprocess.run([*HEADSYNC, "run", "--backend", "reachy-mini", "--profile",
                          str(REPO_ROOT / "config" / "robots" / "xl430_head.toml"),
                          "--input", str(CLIP), "--quiet"],
                         capture_output=True, text=True, timeout=60, cwd=REPO_ROOT)
    assert res.returncode == 2
    assert "config/robots/reachy_mini.toml" in res.stderr.strip().splitlines()[-1]
