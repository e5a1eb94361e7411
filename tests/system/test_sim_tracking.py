"""The simulated XL430-W250 head follows recorded motion: RMS error, lag, joint limits."""

from __future__ import annotations

import numpy as np
import pytest

from headsync.controller.config import load_config
from headsync.controller.motion_io import read_motion_csv, write_motion_csv
from headsync.core.head import JOINT_ORDER
from headsync.sim.playback import playback
from tests.sim_helpers import RECORDED_MOTION, tuned_xl430

RMS_MAX_DEG = 1.5
LAG_MAX_MS = 30.0
# "Never outside the limits" to what the servo can measure: two encoder ticks (0.18 deg). The
# joint stops are stiff MuJoCo limit constraints (solreflimit 4 ms), which give a little.
LIMIT_TOL_RAD = 2 * 2 * np.pi / 4096


@pytest.fixture(scope="module")
def recorded_run():
    result = playback(RECORDED_MOTION, load_config(), tuned_xl430(), filters=[None],
                      video=False, out_dir=_tmp("recorded"), progress=False)
    return result.metrics["heads"][0]


def _tmp(name: str):
    import tempfile

    return tempfile.mkdtemp(prefix=f"headsync_sim_{name}_")


@pytest.mark.parametrize("joint", JOINT_ORDER)
def test_head_follows_recorded_motion_within_rms_and_lag(recorded_run, joint) -> None:
    j = recorded_run["joints"][joint]
    assert j["rms_error_deg"] <= RMS_MAX_DEG, j
    assert 0.0 < j["lag_ms"] <= LAG_MAX_MS, j


def test_recorded_motion_is_not_trivial(recorded_run) -> None:
    # the check above means something only if the head really moved: degrees, not noise
    motion = read_motion_csv(RECORDED_MOTION)
    assert np.degrees(np.ptp(motion, axis=0)).min() > 5.0
    assert recorded_run["driver"]["rejected_targets"] == 0


def test_head_never_leaves_the_joint_limits_even_when_driven_into_them(tmp_path) -> None:
    # The same motion scaled up 6x pushes every joint against its limits (targets clamp
    # there); the stiff, underdamped servo loop must not carry the head past them.
    profile = tuned_xl430()
    motion = read_motion_csv(RECORDED_MOTION) * 6.0
    csv = tmp_path / "big.csv"
    write_motion_csv(csv, motion)
    result = playback(csv, load_config(), profile, filters=[None], video=False,
                      out_dir=tmp_path, progress=False)
    run = result.runs[0]
    for j, name in enumerate(JOINT_ORDER):
        lo, hi = profile.joint(name).min_rad, profile.joint(name).max_rad
        assert run.targets[:, j].min() == pytest.approx(lo) or \
            run.targets[:, j].max() == pytest.approx(hi), f"{name}: limits never reached"
        assert run.positions[:, j].min() >= lo - LIMIT_TOL_RAD, name
        assert run.positions[:, j].max() <= hi + LIMIT_TOL_RAD, name
        assert result.metrics["heads"][0]["joints"][name]["limit_excursion_deg"] <= \
            np.degrees(LIMIT_TOL_RAD)


def test_a_stiffer_position_loop_follows_with_less_lag() -> None:
    # the shipped profile's P 800 against the tuned P: the lag is the servo's physics, not a
    # constant of the analysis
    slow = playback(RECORDED_MOTION, load_config(), tuned_xl430(800), filters=[None],
                    video=False, out_dir=_tmp("p800"), progress=False).metrics["heads"][0]
    fast = playback(RECORDED_MOTION, load_config(), tuned_xl430(), filters=[None],
                    video=False, out_dir=_tmp("tuned"), progress=False).metrics["heads"][0]
    for name in JOINT_ORDER:
        assert slow["joints"][name]["lag_ms"] > fast["joints"][name]["lag_ms"] + 15.0, name
        assert slow["joints"][name]["rms_error_deg"] > fast["joints"][name]["rms_error_deg"]
