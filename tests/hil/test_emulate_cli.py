"""``headsync emulate`` refuses what it cannot serve: exit 2, one line naming the culprit.

Each case runs the real command line in a subprocess, as a user would.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

CLI = [sys.executable, "-m", "headsync.controller.cli", "emulate"]


def _refused(*args: str) -> str:
    """Run ``headsync emulate ARGS``; assert exit 2 with one stderr line; return that line."""
    res = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=30)
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    return lines[0]


@pytest.mark.parametrize(("args", "named"), [
    (["--duration", "-5"], "--duration -5"),
    (["--fault", "silent=-1"], "silent=-1"),
    (["--fault", "deaf=0.3@-2"], "deaf=0.3@-2"),
    (["--fault", "drop=1.5"], "drop=1.5"),
    (["--fault", "corrupt=-0.1"], "corrupt=-0.1"),
    (["--fault", "delay=-0.004"], "delay=-0.004"),
    (["--fault", "drop=0.5@1+-3"], "drop=0.5@1+-3"),
    (["--drop", "2"], "--drop 2"),
])
def test_bad_values_are_refused_naming_the_flag(args: list[str], named: str) -> None:
    line = _refused(*args)
    assert named in line


def test_link_in_a_missing_folder_is_refused(tmp_path: Path) -> None:
    link = tmp_path / "nowhere" / "bus"
    line = _refused("--link", str(link))
    assert str(link) in line and "does not exist" in line


def test_a_second_emulator_on_a_live_link_is_refused_and_leaves_it_alone(tmp_path: Path
                                                                          ) -> None:
    link = tmp_path / "bus"
    first = subprocess.Popen([*CLI, "--link", str(link), "--duration", "20"],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert first.stdout is not None
        pty = first.stdout.readline().strip()  # printed once the link exists
        assert os.readlink(link) == pty
        line = _refused("--link", str(link))
        assert str(link) in line and f"process {first.pid}" in line
        # The refused one neither re-pointed nor removed the first one's link.
        assert os.readlink(link) == pty
        # And the first emulator still serves on it.
        res = subprocess.run([sys.executable, "-m", "headsync.controller.cli", "scan",
                              "--port", str(link)], capture_output=True, text=True,
                             timeout=30)
        assert res.returncode == 0, res.stderr
    finally:
        first.terminate()
        first.wait(timeout=10)
    assert not link.is_symlink() and not link.with_name("bus.lock").exists()


def test_a_stale_link_of_a_killed_emulator_is_taken_over(tmp_path: Path) -> None:
    link = tmp_path / "bus"
    first = subprocess.Popen([*CLI, "--link", str(link), "--duration", "20"],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert first.stdout is not None
    first.stdout.readline()
    first.kill()  # no clean-up: link and lock file stay behind, unlocked
    first.wait(timeout=10)
    assert link.is_symlink()
    second = subprocess.run([*CLI, "--link", str(link), "--duration", "0.3"],
                            capture_output=True, text=True, timeout=30)
    assert second.returncode == 0, second.stderr
    time.sleep(0.05)
    assert not link.is_symlink()
