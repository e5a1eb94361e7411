"""``headsync calibrate --lag``: measure how long each joint takes to follow its target.

The head is started as for a run (:class:`~headsync.firmware_bridge.driver.DynamixelHead`:
checks, configuration, torque on), ramped to neutral, and driven at the control rate
through the chirp of :mod:`headsync.core.servo_lag` on all three joints at once (small
enough not to saturate the drive, 0.2-3 Hz: the band of speech-driven head motion), one
GroupSyncWrite of the goals per tick followed by one Sync Read of Present Position. Each read
is timed when its instruction was sent (the servos sample then; the status packets come
later). The lag of each joint is then fitted as the simulation fits it
(:func:`headsync.core.servo_lag.fit_lag_s`) and written as ``lag_ms`` into the user's profile
(:func:`headsync.firmware_bridge.calibration.write_profile`: validated, atomic, backed up).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from headsync.core.errors import RuntimeFailure
from headsync.core.joints import JOINT_ORDER
from headsync.core.servo_lag import CHIRP_AMPLITUDE_RAD, CHIRP_SECONDS, chirp, fit_lag_s
from headsync.firmware_bridge import tables
from headsync.firmware_bridge.calibration import write_profile
from headsync.firmware_bridge.tables import Reg

if TYPE_CHECKING:
    from headsync.firmware_bridge.driver import DynamixelHead

log = logging.getLogger(__name__)
LAG_KEYS = ("lag_ms",)
SETTLE_S = 0.5
# A read missing more than this share of its ticks makes the fit unreliable.
MAX_MISSED_SHARE = 0.1


@dataclass(frozen=True)
class JointLag:
    """The measured lag of one joint, as written to the profile."""

    lag_ms: float


@dataclass
class LagMeasurement:
    """What :func:`measure_lag` drove and read.

    Attributes:
        lag_ms: per joint, ms from writing a goal to the joint being there.
        t_write: (n,) time of each goal write (``time.monotonic``).
        sent: (n, 3) goals written, radians (after the safety envelope).
        t_read: (m,) time each Sync Read was sent.
        read: (m, 3) Present Position, joint radians.
        missed_reads: ticks whose Sync Read did not answer for every joint.
    """

    lag_ms: dict[str, float]
    t_write: np.ndarray
    sent: np.ndarray
    t_read: np.ndarray
    read: np.ndarray
    missed_reads: int = 0
    overruns: int = 0
    extra: dict = field(default_factory=dict)

    def values(self) -> dict[str, JointLag]:
        """The profile values (``lag_ms`` per joint), rounded to 0.1 ms."""
        return {n: JointLag(round(self.lag_ms[n], 1)) for n in JOINT_ORDER}


def lag_script(neutral: np.ndarray, lower: np.ndarray, upper: np.ndarray, rate_hz: float,
               seconds: float = CHIRP_SECONDS,
               amplitude_rad: float = CHIRP_AMPLITUDE_RAD) -> np.ndarray:
    """(n, 3) goals: neutral held, a chirp on every joint (a different phase each), held.

    The amplitude is reduced where a joint's limits are closer to neutral than that.
    """
    settle = np.zeros(round(SETTLE_S * rate_hz))
    cols = []
    for j in range(3):
        room = 0.8 * min(neutral[j] - lower[j], upper[j] - neutral[j])
        amp = max(0.0, min(amplitude_rad, room))
        cols.append(np.concatenate([settle, chirp(rate_hz, seconds, amp, phase=j * 2.1),
                                    settle]))
    return np.asarray(neutral, dtype=float) + np.stack(cols, axis=1)


def measure_lag(head: DynamixelHead, rate_hz: float = 100.0, seconds: float = CHIRP_SECONDS,
                amplitude_rad: float = CHIRP_AMPLITUDE_RAD,
                clock: Callable[[], float] = time.monotonic) -> LagMeasurement:
    """Drive the chirp on a started head (at neutral) and fit each joint's lag.

    Raises:
        RuntimeFailure: the head faulted, or too many Sync Reads went unanswered.
    """
    joints = head.joints
    lower = np.array([j.min_rad for j in joints])
    upper = np.array([j.max_rad for j in joints])
    script = lag_script(head.neutral, lower, upper, rate_hz, seconds, amplitude_rad)
    reg = tables.register(joints[0].model, Reg.PRESENT_POSITION)
    for j in joints:
        other = tables.register(j.model, Reg.PRESENT_POSITION)
        if (other.address, other.size) != (reg.address, reg.size):
            raise RuntimeFailure(f"{j.label}: Present Position is at another address than on "
                                 f"{joints[0].label}; no common Sync Read")
    ids = [j.dxl_id for j in joints]
    dt = 1.0 / rate_hz
    t_write = np.empty(len(script))
    sent = np.empty_like(script)
    t_read: list[float] = []
    read: list[list[float]] = []
    missed = overruns = 0
    deadline = clock()
    for k, goal in enumerate(script):
        now = clock()
        if deadline > now:
            time.sleep(deadline - now)
        elif now - deadline > dt:
            overruns += 1
        if head.fault is not None:
            raise RuntimeFailure(f"lag calibration stopped: {head.fault}")
        t_write[k] = clock()
        sent[k] = head.write_targets(goal)
        t_req = clock()
        data, _ = head.bus.sync_read(reg.address, reg.size, ids)
        if all(i in data for i in ids):
            t_read.append(t_req)
            read.append([j.angle(reg.decode(data[j.dxl_id])) for j in joints])
        else:
            missed += 1
        deadline += dt
    if missed > MAX_MISSED_SHARE * len(script):
        raise RuntimeFailure(f"lag calibration: {missed} of {len(script)} Sync Reads of "
                             "Present Position went unanswered; check the bus (baud rate, "
                             "return delay, latency timer) and retry")
    tr, q = np.array(t_read), np.array(read).reshape(-1, 3)
    lags = {n: 1e3 * fit_lag_s(t_write, sent[:, i], tr, q[:, i])
            for i, n in enumerate(JOINT_ORDER)}
    return LagMeasurement(lags, t_write, sent, tr, q, missed, overruns)


def write_lag(profile_path: str | Path, measurement: LagMeasurement,
              dest: str | Path | None = None) -> Path | None:
    """Write the measured ``lag_ms`` of each joint into a copy of the profile at ``dest``
    (validated, atomic, a replaced file kept as .bak); return the backup's path or None."""
    return write_profile(profile_path, measurement.values(), dest, keys=LAG_KEYS)
