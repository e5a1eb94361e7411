"""Calibration: from recorded servo positions to profile values, written safely.

This module holds no user interaction (that is ``commands_servo``): it turns the positions a
person recorded with the head limp (neutral pose, then each joint at its minimum and maximum)
into ``zero_offset_rad``, ``min_rad``, ``max_rad`` and ``neutral_rad`` per joint, refuses
limits that are inverted or too narrow, and rewrites the profile file atomically, keeping a
backup and every comment of the original.

Frames: the positions are the servos' *reported* angles (radians from tick 2048) with the
profile's Drive Mode already applied, as :mod:`firmware_bridge.driver` defines them. Joint 0
is the neutral pose, so ``neutral_rad`` becomes 0 and the shaft angle at neutral becomes the
zero offset (``zero = direction * reported``).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shutil
import tempfile
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

from headsync.core.errors import InputError
from headsync.core.joints import JOINT_ORDER
from headsync.core.profile import RobotProfile
from headsync.core.settings import from_dict, load_toml

CALIBRATED_KEYS = ("zero_offset_rad", "min_rad", "max_rad", "neutral_rad")
DEFAULT_MIN_SPAN_RAD = math.radians(10.0)
DEFAULT_MARGIN_RAD = math.radians(2.0)


@dataclass(frozen=True)
class JointCalibration:
    """The calibrated values of one joint (radians)."""

    zero_offset_rad: float
    min_rad: float
    max_rad: float
    neutral_rad: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in CALIBRATED_KEYS}


def compute_calibration(profile: RobotProfile, neutral: dict[str, float],
                        lows: dict[str, float], highs: dict[str, float],
                        min_span_rad: float = DEFAULT_MIN_SPAN_RAD,
                        margin_rad: float = DEFAULT_MARGIN_RAD) -> dict[str, JointCalibration]:
    """Profile values from recorded reported angles.

    Args:
        profile: The profile being calibrated (for each joint's direction).
        neutral: Reported angle of each joint with the head at neutral.
        lows: Reported angle of each joint at its recorded minimum.
        highs: Reported angle of each joint at its recorded maximum.
        min_span_rad: The narrowest usable range (after the margins).
        margin_rad: Kept clear of each recorded end (the mechanical stop).

    Returns:
        ``{joint: JointCalibration}`` for pan, tilt and roll.

    Raises:
        InputError: Limits inverted, too narrow, or not around the neutral pose; the message
            names the joint and the values.
    """
    out = {}
    for name in JOINT_ORDER:
        d = profile.joint(name).direction
        r0, lo, hi = neutral[name], lows[name], highs[name]
        if not lo < hi:
            raise InputError(
                f"joints.{name}: recorded minimum {lo - r0:+.3f} rad is not below the maximum "
                f"{hi - r0:+.3f} rad (relative to neutral): the limits are inverted. Record the "
                f"negative end first, or flip joints.{name}.direction; if the range crosses "
                "servo tick 0/4095, remount the horn near the centre")
        min_rad, max_rad = lo - r0 + margin_rad, hi - r0 - margin_rad
        if max_rad - min_rad < min_span_rad:
            raise InputError(
                f"joints.{name}: recorded range {math.degrees(hi - lo):.1f} deg leaves "
                f"{math.degrees(max_rad - min_rad):.1f} deg after the "
                f"{math.degrees(margin_rad):.1f} deg margins, narrower than "
                f"{math.degrees(min_span_rad):.1f} deg; move the joint to its real ends")
        if not min_rad < 0.0 < max_rad:
            raise InputError(
                f"joints.{name}: the neutral pose is not inside the recorded range "
                f"[{min_rad:+.3f}, {max_rad:+.3f}] rad (with margins); record neutral again")
        zero = _wrap(d * r0)
        out[name] = JointCalibration(zero_offset_rad=round(zero, 4), min_rad=round(min_rad, 4),
                                     max_rad=round(max_rad, 4), neutral_rad=0.0)
    return out


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


_SECTION = re.compile(r"^\s*\[\s*joints\.([A-Za-z_]+)\s*\]\s*(#.*)?$")
_ANY_SECTION = re.compile(r"^\s*\[")
_KEY = re.compile(r"^(?P<indent>\s*)(?P<key>[A-Za-z_]+)(?P<eq>\s*=\s*)(?P<value>[^#\n]*?)"
                  r"(?P<rest>\s*(#.*)?)$")


def render_profile(text: str, values: dict[str, JointCalibration]) -> str:
    """``text`` with the calibrated keys of each ``[joints.X]`` table replaced (or added).

    Everything else, comments included, is kept byte for byte.
    """
    lines = text.splitlines(keepends=True)
    out: list[str] = []
    section: str | None = None
    seen: dict[str, set[str]] = {name: set() for name in values}
    header_at: dict[str, int] = {}

    for line in lines:
        m = _SECTION.match(line)
        if m:
            section = m.group(1)
            out.append(line)
            header_at[section] = len(out)
            continue
        if _ANY_SECTION.match(line):
            section = None
        k = _KEY.match(line.rstrip("\r\n")) if section in values else None
        if k and k.group("key") in CALIBRATED_KEYS:
            key = k.group("key")
            seen[section].add(key)
            value = getattr(values[section], key)
            ending = line[len(line.rstrip("\r\n")):]
            out.append(f"{k.group('indent')}{key}{k.group('eq')}{value!r}{k.group('rest')}"
                       f"{ending}")
            continue
        out.append(line)
    missing_tables = [n for n in values if n not in header_at]
    # Insert missing keys right after their table header (from the end, indices stay valid).
    for name in sorted(header_at, key=header_at.get, reverse=True):
        if name not in values:
            continue
        extra = [f"{key} = {getattr(values[name], key)!r}\n" for key in CALIBRATED_KEYS
                 if key not in seen[name]]
        out[header_at[name]:header_at[name]] = extra
    text_out = "".join(out)
    for name in missing_tables:
        text_out += f"\n[joints.{name}]\n" + "".join(
            f"{key} = {getattr(values[name], key)!r}\n" for key in CALIBRATED_KEYS)
    return text_out


def write_profile(path: str | Path, values: dict[str, JointCalibration]) -> Path:
    """Rewrite the profile at ``path`` with ``values``: validated, atomic, with a backup.

    The new text is checked by loading it as a profile before anything is replaced; it is
    written to a temporary file in the same folder, flushed to disk, and renamed over the
    original (a crash leaves either the old or the new file, never half of one). The original
    is first copied to ``<name>.<timestamp>.bak``.

    Returns:
        The backup's path.

    Raises:
        InputError: The result would not be a valid profile (nothing is written).
    """
    path = Path(path)
    text = path.read_text()
    new_text = render_profile(text, values)
    try:
        from_dict(RobotProfile, tomllib.loads(new_text), str(path))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: calibrated profile would not parse: {exc}") from None
    stamp = time.strftime("%Y%m%d-%H%M%S")
    backup = path.with_name(f"{path.name}.{stamp}.bak")
    n = 1
    while backup.exists():
        backup = path.with_name(f"{path.name}.{stamp}-{n}.bak")
        n += 1
    shutil.copy2(path, backup)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(new_text)
            fh.flush()
            os.fsync(fh.fileno())
        shutil.copymode(path, tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    load_toml(path)  # a last sanity check that what is on disk reads back
    return backup
