"""``headsync scan / servo / calibrate`` against the emulated bus, and the profile rewrite."""

from __future__ import annotations

import io
import math
import shutil
import sys
import tomllib

import pytest

from headsync.controller.cli import main
from headsync.core.errors import InputError
from headsync.core.profile import load_profile
from headsync.core.resources import package_dir
from headsync.firmware_bridge.calibration import compute_calibration, render_profile, write_profile
from headsync.firmware_bridge.tables import RAD_PER_TICK, Reg
from headsync.firmware_bridge.virtual_bus import VirtualBus
from tests.helpers import REPO_ROOT

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

PROFILE_PATH = REPO_ROOT / "config/robots/xl430_head.toml"
PROFILE = load_profile(PROFILE_PATH)


@pytest.fixture()
def vbus():
    with VirtualBus(PROFILE) as bus:
        yield bus


# --- scan ----------------------------------------------------------------------------------


def test_scan_lists_every_emulated_servo(vbus, capsys) -> None:
    assert main(["scan", "--port", vbus.port_path]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.strip()[:1].isdigit()]
    assert [(r[0], r[1], r[2]) for r in rows] == [("1", "XL430-W250", "1060"),
                                                   ("2", "XL430-W250", "1060"),
                                                   ("3", "XL430-W250", "1060")]
    assert "3 servo(s)" in out


def test_scan_at_the_wrong_baud_says_what_was_tried(vbus, capsys) -> None:
    assert main(["scan", "--port", vbus.port_path, "--baud", "57600"]) == 1
    err = capsys.readouterr().err
    assert vbus.port_path in err and "57600" in err and "--all-bauds" in err


def test_scan_of_a_missing_port_fails_cleanly(tmp_path, capsys) -> None:
    assert main(["scan", "--port", str(tmp_path / "ttyUSB9")]) == 1
    assert "does not exist" in capsys.readouterr().err


# --- servo ---------------------------------------------------------------------------------


def test_servo_info_shows_model_and_state(vbus, capsys) -> None:
    assert main(["servo", "--port", vbus.port_path, "--id", "2", "info"]) == 0
    out = capsys.readouterr().out
    assert "XL430-W250 (1060)" in out
    assert "torque            off" in out
    assert "hardware error    none" in out


def test_servo_torque_on_and_off_reach_the_servo(vbus) -> None:
    assert main(["servo", "--port", vbus.port_path, "--id", "3", "torque", "on"]) == 0
    assert vbus.servo(3).torque
    assert main(["servo", "--port", vbus.port_path, "--id", "3", "torque", "off"]) == 0
    assert not vbus.servo(3).torque


def test_servo_reboot_clears_a_hardware_error(vbus, capsys) -> None:
    vbus.raise_hardware_error(1, 0x20)
    assert vbus.servo(1).hardware_error == 0x20
    assert main(["servo", "--port", vbus.port_path, "--id", "1", "reboot"]) == 0
    assert vbus.servo(1).hardware_error == 0
    assert "rebooted" in capsys.readouterr().out


def test_servo_set_id_moves_the_servo_and_refuses_a_taken_id(vbus, capsys) -> None:
    assert main(["servo", "--port", vbus.port_path, "--id", "3", "set-id", "2"]) == 2
    assert "already used" in capsys.readouterr().err
    assert main(["servo", "--port", vbus.port_path, "--id", "3", "set-id", "7"]) == 0
    assert vbus.servo(7).get(Reg.ID) == 7
    with pytest.raises(KeyError):
        vbus.servo(3)


def test_servo_set_id_with_torque_on_turns_torque_off_first(vbus) -> None:
    assert main(["servo", "--port", vbus.port_path, "--id", "1", "torque", "on"]) == 0
    assert main(["servo", "--port", vbus.port_path, "--id", "1", "set-id", "9"]) == 0
    assert vbus.servo(9).get(Reg.ID) == 9 and not vbus.servo(9).torque


def test_servo_that_does_not_answer_points_to_scan(vbus, capsys) -> None:
    assert main(["servo", "--port", vbus.port_path, "--id", "42", "info"]) == 1
    assert "headsync scan" in capsys.readouterr().err


# --- calibrate -----------------------------------------------------------------------------


class MovingStdin(io.StringIO):
    """stdin for --non-interactive: each line first puts the emulated head in a pose."""

    def __init__(self, vbus, poses: list[dict[int, float]]) -> None:
        super().__init__()
        self.vbus = vbus
        self.poses = list(poses)

    def readline(self, *args) -> str:
        if not self.poses:
            return ""
        for dxl_id, shaft in self.poses.pop(0).items():
            self.vbus.set_position(dxl_id, shaft)
        return "\n"


def _stepwise(neutral: dict[int, float], ends: dict[int, tuple[float, float]]
              ) -> list[dict[int, float]]:
    """The poses at the seven prompts: neutral, then each joint at its low and high end."""
    out = [dict(neutral)]
    for dxl_id in (1, 2, 3):
        lo, hi = ends[dxl_id]
        out += [{dxl_id: lo}, {dxl_id: hi}]
    return out


@pytest.fixture()
def profile_copy(tmp_path):
    path = tmp_path / "head.toml"
    shutil.copy(PROFILE_PATH, path)
    return path


@pytest.fixture(autouse=True)
def user_config(tmp_path, monkeypatch):
    """``$XDG_CONFIG_HOME`` in the test's folder: calibrate never touches the real home."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    return tmp_path / "xdg" / "headsync"


NEUTRAL = {1: 0.10, 2: -0.05, 3: 0.02}
ENDS = {1: (-1.0, 1.2), 2: (-0.6, 0.5), 3: (-0.4, 0.45)}


def _assert_calibrated(path, neutral=NEUTRAL, ends=ENDS, margin_deg: float = 2.0) -> None:
    """The profile at ``path`` holds the offsets and limits of the recorded poses."""
    new = load_profile(path)
    margin = math.radians(margin_deg)
    for name, dxl_id in (("pan", 1), ("tilt", 2), ("roll", 3)):
        j = new.joint(name)
        assert j.zero_offset_rad == pytest.approx(neutral[dxl_id], abs=RAD_PER_TICK)
        assert j.min_rad == pytest.approx(ends[dxl_id][0] - neutral[dxl_id] + margin,
                                          abs=2 * RAD_PER_TICK)
        assert j.max_rad == pytest.approx(ends[dxl_id][1] - neutral[dxl_id] - margin,
                                          abs=2 * RAD_PER_TICK)
        assert j.neutral_rad == 0.0


def _calibrate(vbus, monkeypatch, profile, *extra: str) -> tuple[int, MovingStdin]:
    """``headsync calibrate --non-interactive`` through the seven poses of NEUTRAL/ENDS."""
    stdin = MovingStdin(vbus, _stepwise(NEUTRAL, ENDS))
    monkeypatch.setattr(sys, "stdin", stdin)
    rc = main(["calibrate", "--port", vbus.port_path, "--profile", str(profile),
               "--non-interactive", *extra])
    return rc, stdin


def test_calibrate_records_offsets_and_limits_and_keeps_a_backup(vbus, profile_copy, user_config,
                                                                 monkeypatch, capsys) -> None:
    original = profile_copy.read_text()
    dest = user_config / "robots" / "head.toml"
    dest.parent.mkdir(parents=True)
    dest.write_text(original)  # an earlier calibration, replaced and kept as the backup
    rc, _ = _calibrate(vbus, monkeypatch, profile_copy, "--margin-deg", "2")
    assert rc == 0, capsys.readouterr().err
    _assert_calibrated(dest)
    backups = list(dest.parent.glob("head.toml.*.bak"))
    assert len(backups) == 1 and backups[0].read_text() == original
    # Comments and untouched keys survive the rewrite.
    text = dest.read_text()
    assert "# yaw, about the vertical axis" in text and 'hardware_error_policy = "stop"' in text
    assert profile_copy.read_text() == original  # the input is a template, left alone
    assert not vbus.servo(1).torque  # calibration leaves the head limp


def test_calibrate_writes_to_the_user_config_folder_by_default(vbus, user_config, monkeypatch,
                                                               capsys) -> None:
    shipped = PROFILE_PATH.read_text()
    rc, _ = _calibrate(vbus, monkeypatch, "config/robots/xl430_head.toml")
    out = capsys.readouterr().out
    assert rc == 0
    dest = user_config / "robots" / "xl430_head.toml"
    _assert_calibrated(dest)
    assert PROFILE_PATH.read_text() == shipped  # the shipped profile is never modified
    assert not list(dest.parent.glob("*.bak"))  # nothing was replaced
    assert f"wrote {dest}\n" in out and f"--profile {dest}" in out


def test_calibrate_out_names_the_file_written(vbus, profile_copy, user_config, tmp_path,
                                             monkeypatch, capsys) -> None:
    original = profile_copy.read_text()
    dest = tmp_path / "mine" / "calibrated.toml"
    rc, _ = _calibrate(vbus, monkeypatch, profile_copy, "--out", str(dest))
    assert rc == 0, capsys.readouterr().err
    _assert_calibrated(dest)
    assert profile_copy.read_text() == original
    assert not user_config.exists()
    assert f"--profile {dest}" in capsys.readouterr().out


def test_calibrate_recalibrates_a_profile_in_the_user_config_folder_in_place(
        vbus, profile_copy, user_config, monkeypatch, capsys) -> None:
    mine = user_config / "robots" / "head.toml"
    mine.parent.mkdir(parents=True)
    shutil.copy(profile_copy, mine)
    rc, _ = _calibrate(vbus, monkeypatch, mine)
    assert rc == 0, capsys.readouterr().err
    _assert_calibrated(mine)
    backups = list(mine.parent.glob("head.toml.*.bak"))
    assert len(backups) == 1 and backups[0].read_text() == profile_copy.read_text()


def test_calibrate_follows_a_symlinked_profile_and_keeps_the_link(
        vbus, profile_copy, user_config, tmp_path, monkeypatch, capsys) -> None:
    target = tmp_path / "dotfiles" / "head.toml"
    target.parent.mkdir()
    target.write_text("# an earlier version\n" + profile_copy.read_text())
    before = target.read_text()
    link = user_config / "robots" / "head.toml"
    link.parent.mkdir(parents=True)
    link.symlink_to(target)
    rc, _ = _calibrate(vbus, monkeypatch, profile_copy)
    assert rc == 0, capsys.readouterr().err
    assert link.is_symlink() and link.resolve() == target.resolve()
    _assert_calibrated(target)
    backups = list(target.parent.glob("head.toml.*.bak"))  # beside the file it replaced
    assert len(backups) == 1 and backups[0].read_text() == before
    assert sorted(p.name for p in link.parent.iterdir()) == ["head.toml"]


@pytest.mark.parametrize("how", ["out", "symlink"])
def test_calibrate_refuses_to_write_into_the_installed_package(
        vbus, profile_copy, user_config, tmp_path, monkeypatch, capsys, how) -> None:
    inside = package_dir("config") / "robots" / "calibrated-by-a-test.toml"
    if how == "out":
        extra = ["--out", str(inside)]
    else:  # a link in the user's folder that points into the package
        link = user_config / "robots" / "head.toml"
        link.parent.mkdir(parents=True)
        link.symlink_to(inside)
        extra = []
    before = sorted(inside.parent.iterdir())
    rc, stdin = _calibrate(vbus, monkeypatch, profile_copy, *extra)
    assert rc == 2
    err = capsys.readouterr().err
    assert "installed headsync package" in err and len(err.strip().splitlines()) == 1
    assert sorted(inside.parent.iterdir()) == before
    assert len(stdin.poses) == 7  # refused before the person was asked to move the head


def test_calibrate_refuses_an_out_that_is_the_input(vbus, profile_copy, monkeypatch,
                                                   capsys) -> None:
    original = profile_copy.read_text()
    rc, stdin = _calibrate(vbus, monkeypatch, profile_copy, "--out", str(profile_copy))
    assert rc == 2
    err = capsys.readouterr().err
    assert "input profile" in err and len(err.strip().splitlines()) == 1
    assert profile_copy.read_text() == original
    assert len(stdin.poses) == 7


def test_calibrate_refuses_inverted_limits_and_leaves_the_profile_alone(
        vbus, profile_copy, user_config, monkeypatch, capsys) -> None:
    neutral = {1: 0.0, 2: 0.0, 3: 0.0}
    ends = {1: (0.8, -0.8), 2: (-0.5, 0.5), 3: (-0.4, 0.4)}  # pan recorded the wrong way round
    original = profile_copy.read_text()
    monkeypatch.setattr(sys, "stdin", MovingStdin(vbus, _stepwise(neutral, ends)))
    rc = main(["calibrate", "--port", vbus.port_path, "--profile", str(profile_copy),
               "--non-interactive"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "joints.pan" in err and "inverted" in err
    assert profile_copy.read_text() == original
    assert not list(profile_copy.parent.glob("*.bak"))
    assert not (user_config / "robots").exists()  # nothing written where it would have gone


def test_calibrate_refuses_too_narrow_limits(vbus, profile_copy, monkeypatch, capsys) -> None:
    neutral = {1: 0.0, 2: 0.0, 3: 0.0}
    ends = {1: (-0.8, 0.8), 2: (-0.05, 0.06), 3: (-0.4, 0.4)}  # tilt barely moved
    monkeypatch.setattr(sys, "stdin", MovingStdin(vbus, _stepwise(neutral, ends)))
    rc = main(["calibrate", "--port", vbus.port_path, "--profile", str(profile_copy),
               "--non-interactive"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "joints.tilt" in err and "narrower" in err


def test_calibrate_stops_when_stdin_ends(vbus, profile_copy, monkeypatch, capsys) -> None:
    monkeypatch.setattr(sys, "stdin", MovingStdin(vbus, [{1: 0.0, 2: 0.0, 3: 0.0}]))
    rc = main(["calibrate", "--port", vbus.port_path, "--profile", str(profile_copy),
               "--non-interactive"])
    assert rc == 2
    assert "stdin ended" in capsys.readouterr().err


def test_calibrate_without_a_terminal_asks_for_non_interactive(vbus, profile_copy,
                                                               monkeypatch, capsys) -> None:
    monkeypatch.setattr(sys, "stdin", io.StringIO("\n" * 7))
    assert main(["calibrate", "--port", vbus.port_path, "--profile", str(profile_copy)]) == 2
    assert "--non-interactive" in capsys.readouterr().err


# --- the profile rewrite, without a bus ----------------------------------------------------


def test_reverse_direction_joint_gets_its_shaft_angle_as_zero_offset() -> None:
    import dataclasses

    tilt = dataclasses.replace(PROFILE.joint("tilt"), direction=-1)
    profile = dataclasses.replace(PROFILE, joints={**PROFILE.joints, "tilt": tilt})
    # Reverse mode reports r = -shaft; the head's neutral sits at shaft +0.2.
    values = compute_calibration(profile, {"pan": 0.0, "tilt": -0.2, "roll": 0.0},
                                 {"pan": -1, "tilt": -0.8, "roll": -0.5},
                                 {"pan": 1, "tilt": 0.4, "roll": 0.5}, margin_rad=0.0)
    assert values["tilt"].zero_offset_rad == pytest.approx(0.2)
    assert (values["tilt"].min_rad, values["tilt"].max_rad) == pytest.approx((-0.6, 0.6))


def test_neutral_outside_the_range_is_refused() -> None:
    with pytest.raises(InputError, match=r"joints\.roll.*neutral"):
        compute_calibration(PROFILE, {"pan": 0.0, "tilt": 0.0, "roll": 0.9},
                            {"pan": -1, "tilt": -1, "roll": -0.5},
                            {"pan": 1, "tilt": 1, "roll": 0.5})


def test_a_joint_that_never_moved_is_named_as_not_moved_not_inverted() -> None:
    # the user skipped roll: its ends read neutral, one tick apart
    tick = 0.0015
    with pytest.raises(InputError, match=r"joints\.roll: the joint did not move") as err:
        compute_calibration(PROFILE, {"pan": 0.0, "tilt": 0.0, "roll": 0.2},
                            {"pan": -1, "tilt": -1, "roll": 0.2 + tick},
                            {"pan": 1, "tilt": 1, "roll": 0.2})
    assert "inverted" not in str(err.value)


def test_render_adds_missing_keys_and_keeps_everything_else(tmp_path) -> None:
    text = PROFILE_PATH.read_text().replace("zero_offset_rad = 0.0\n", "", 1)
    values = compute_calibration(PROFILE, {"pan": 0.3, "tilt": 0.0, "roll": 0.0},
                                 {"pan": -0.5, "tilt": -0.5, "roll": -0.5},
                                 {"pan": 1.0, "tilt": 0.5, "roll": 0.5}, margin_rad=0.0)
    out = render_profile(text, {k: v for k, v in values.items()})
    table = tomllib.loads(out)
    assert table["joints"]["pan"]["zero_offset_rad"] == pytest.approx(0.3)
    assert table["joints"]["pan"]["min_rad"] == pytest.approx(-0.8)
    assert table["joints"]["tilt"]["p_gain"] == 900
    assert len(out.splitlines()) == len(text.splitlines()) + 1


def test_write_profile_refuses_a_result_that_is_not_a_profile(tmp_path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(PROFILE_PATH.read_text().replace('shutdown = "torque_off"',
                                                     'shutdown = "explode"'))
    values = compute_calibration(PROFILE, {"pan": 0.0, "tilt": 0.0, "roll": 0.0},
                                 {"pan": -1, "tilt": -0.5, "roll": -0.5},
                                 {"pan": 1, "tilt": 0.5, "roll": 0.5})
    before = path.read_text()
    with pytest.raises(InputError, match="shutdown"):
        write_profile(path, values)
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_servo_set_baud_moves_the_servo_to_the_new_rate(vbus, capsys) -> None:
    assert main(["servo", "--port", vbus.port_path, "--id", "3", "set-baud", "57600"]) == 0
    assert "baud_rate = 57600" in capsys.readouterr().out
    assert vbus.servo(3).baud == 57600
    assert main(["scan", "--port", vbus.port_path, "--baud", "57600"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()
            if line.strip()[:1].isdigit()]
    assert [(r[0], r[-1]) for r in rows] == [("3", "57600")]
