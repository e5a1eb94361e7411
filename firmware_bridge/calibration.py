"""Calibration: from recorded servo positions to profile values, written safely.

This module holds no user interaction (that is ``headsync.controller.commands.servo_cmd``):
it turns the positions a person recorded with the head limp (neutral pose, then each joint at
its minimum and maximum) into ``zero_offset_rad``, ``min_rad``, ``max_rad`` and
``neutral_rad`` per joint, refuses limits that are inverted or too narrow, and writes the
calibrated profile (every comment of the original kept) atomically to the user's own file,
by default in the per-user config folder, keeping a backup of a file it replaces. It never
writes into the installed package: a shipped profile is a template shared by every user and
replaced by the next upgrade.

Frames: the positions are the servos' *reported* angles (radians from tick 2048) with the
profile's Drive Mode already applied, as :mod:`firmware_bridge.head_joints` defines them.
Joint 0 is the neutral pose, so ``neutral_rad`` becomes 0 and the shaft angle at neutral
becomes the zero offset (``zero = direction * reported``).
"""

from __future__ import annotations

import math
import os
import re
import shutil
import time
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from headsync.core.errors import InputError
from headsync.core.files import write_text_atomically
from headsync.core.joints import JOINT_ORDER
from headsync.core.profile import RobotProfile
from headsync.core.resources import SHIPPED_PACKAGES, package_dir, user_config_dir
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
        """The calibrated keys and their values, as written to the profile."""
        return {k: getattr(self, k) for k in CALIBRATED_KEYS}


# A recorded end this close to neutral means the joint was not moved at all.
NOT_MOVED_RAD = math.radians(1.0)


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
        if max(abs(lo - r0), abs(hi - r0)) < NOT_MOVED_RAD:
            # an unmoved joint reads min = max = neutral (give or take a tick): "inverted"
            # would send the user looking for a wiring fault that is not there
            raise InputError(
                f"joints.{name}: the joint did not move (both recorded ends within "
                f"{math.degrees(NOT_MOVED_RAD):.0f} deg of neutral); move it by hand to its "
                "negative end and then its positive end when asked, with torque off")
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


def render_profile(text: str, values: Mapping[str, object],
                   keys: tuple[str, ...] = CALIBRATED_KEYS) -> str:
    """``text`` with the calibrated keys of each ``[joints.X]`` table replaced (or added).

    ``keys`` are the attributes of each value written (default: the limits and offsets;
    ``("lag_ms",)`` for ``headsync calibrate --lag``). Everything else, comments included,
    is kept byte for byte.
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
        if k and section is not None and k.group("key") in keys:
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
    for name in sorted(header_at, key=header_at.__getitem__, reverse=True):
        if name not in values:
            continue
        extra = [f"{key} = {getattr(values[name], key)!r}\n" for key in keys
                 if key not in seen[name]]
        out[header_at[name]:header_at[name]] = extra
    text_out = "".join(out)
    for name in missing_tables:
        text_out += f"\n[joints.{name}]\n" + "".join(
            f"{key} = {getattr(values[name], key)!r}\n" for key in keys)
    return text_out


def default_output_path(profile_path: str | Path) -> Path:
    """Where a calibration of ``profile_path`` goes unless told otherwise.

    Args:
        profile_path: The profile calibrated (shipped or the user's own).

    Returns:
        ``user_config_dir() / "robots" / <its file name>``.
    """
    return user_config_dir() / "robots" / Path(profile_path).name


def resolve_destination(dest: str | Path) -> Path:
    """The file a profile write to ``dest`` replaces: ``dest`` with symlinks followed.

    Checked before anything is written (the calibrate command calls it before the person
    starts moving the head).

    Args:
        dest: The path the user named (may be a symlink, need not exist).

    Returns:
        The absolute path of the file that will be (re)written.

    Raises:
        InputError: The file is inside the installed package's data folders.
    """
    target = Path(dest).expanduser().resolve()
    for name in SHIPPED_PACKAGES:
        try:
            folder = package_dir(name).resolve()
        except FileNotFoundError:
            continue
        if target.is_relative_to(folder):
            linked = Path(os.path.abspath(Path(dest).expanduser())) != target
            where = f"{dest} (a link to {target})" if linked else str(dest)
            raise InputError(
                f"{where}: inside the installed headsync package ({folder}), which is "
                "never modified; write the calibrated profile to your own file, e.g. in "
                f"{user_config_dir() / 'robots'}")
    return target


def write_profile(path: str | Path, values: Mapping[str, object],
                  dest: str | Path | None = None,
                  keys: tuple[str, ...] = CALIBRATED_KEYS) -> Path | None:
    """Write the profile at ``path`` with ``values`` to ``dest``: validated, atomic, backed up.

    The new text is checked by loading it as a profile before anything is written. If
    ``dest`` is a symlink, the file it points to is written and the link kept. The text goes
    to a temporary file in the destination's folder, flushed to disk, and is renamed over the
    destination (a crash leaves either the old or the new file, never half of one). A file
    being replaced is first copied to ``<name>.<timestamp>.bak`` beside it.

    Args:
        path: The profile calibrated (read only, unless it is also ``dest``).
        values: The calibrated values per joint.
        dest: Where to write; default ``path`` itself.
        keys: The attributes of each value written (see :func:`render_profile`).

    Returns:
        The backup's path, or None when the destination did not exist.

    Raises:
        InputError: The result would not be a valid profile, or the destination is inside
            the installed package (nothing is written).
    """
    path = Path(path)
    target = resolve_destination(path if dest is None else dest)
    new_text = render_profile(path.read_text(), values, keys)
    try:
        from_dict(RobotProfile, tomllib.loads(new_text), str(path))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: calibrated profile would not parse: {exc}") from None
    target.parent.mkdir(parents=True, exist_ok=True)
    backup = _backup(target) if target.exists() else None
    write_text_atomically(target, new_text)
    load_toml(target)  # a last sanity check that what is on disk reads back
    return backup


def _backup(target: Path) -> Path:
    """Copy ``target`` to a ``.bak`` name beside it that no earlier backup uses."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    backup = target.with_name(f"{target.name}.{stamp}.bak")
    n = 1
    while backup.exists():
        backup = target.with_name(f"{target.name}.{stamp}-{n}.bak")
        n += 1
    shutil.copy2(target, backup)
    return backup
