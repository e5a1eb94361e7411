"""The dry-run head: a :class:`~headsync.core.head.HeadDriver` that moves nothing and records.

It keeps the same safety envelope as the hardware backends (joint limits and the per-joint
velocity limit of the robot profile, non-finite targets refused), so a run on the dry run
shows what the real head would have been sent. Read-back is simulated as the last target
actually sent. ``port``, if given, names a CSV file the record is streamed to (flushed every
write), so another process can check what the head was told even after a crash.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import numpy as np

from headsync.core.errors import InputError, RuntimeFailure
from headsync.core.head import JOINT_ORDER, DriverStats, JointState
from headsync.core.safety import SafetyEnvelope

if TYPE_CHECKING:
    from headsync.controller.config import PipelineConfig
    from headsync.core.profile import RobotProfile

log = logging.getLogger(__name__)
RECORD_HEADER = "t,event,pan,tilt,roll"


@dataclass
class DryRunRecord:
    """What the dry-run head was told: one row per call, in order."""

    times: list[float] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    targets: list[np.ndarray] = field(default_factory=list)

    def positions(self, event: str = "write") -> np.ndarray:
        """The (n, 3) targets of every row with ``event``."""
        rows = [p for p, e in zip(self.targets, self.events, strict=True) if e == event]
        return np.array(rows).reshape(-1, 3)


class DryRunHead:
    """A head that only records, with the profile's limits applied like a real driver.

    Targets go through the same :class:`~headsync.core.safety.SafetyEnvelope` as on the
    hardware, timed by the monotonic clock as a real driver's are.

    Args:
        profile: Robot profile (joint limits, neutral pose, velocity limits, shutdown policy).
        config: Pipeline configuration (its control rate is the envelope's tick: the longest
            time one write is credited with).
        port: Optional path of a CSV file that receives the record as it happens.
        initial_pose: Pose reported by :meth:`start` (joint order pan, tilt, roll); defaults to
            the profile's neutral pose. Lets tests start the head away from neutral.
    """

    def __init__(self, profile: RobotProfile, config: PipelineConfig, port: str | None = None,
                 *, initial_pose: np.ndarray | None = None) -> None:
        self.profile = profile
        self.stats = DriverStats()
        self.record = DryRunRecord()
        self.started = False
        self.stopped = False
        self.tick_s = 1.0 / float(config.runtime.control_rate_hz)
        self.envelope = SafetyEnvelope.from_profile(profile, self.tick_s)
        self.neutral = np.array([profile.joint(n).neutral_rad for n in JOINT_ORDER])
        pose = self.neutral if initial_pose is None else np.asarray(initial_pose, dtype=float)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise InputError(f"dry-run initial pose must be 3 finite angles, got {pose!r}")
        self._pose = pose.copy()
        self._last_sent: np.ndarray | None = None
        self._port = port
        self._fh: TextIO | None = None

    # --- HeadDriver ---------------------------------------------------------------------

    def start(self) -> JointState:
        """Open the record file (if any) and report the initial pose."""
        if self._port:
            path = Path(self._port)
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                self._fh = path.open("w", buffering=1)
            except OSError as exc:
                raise InputError(f"dry-run record file {path}: {exc.strerror}") from None
            self._fh.write(RECORD_HEADER + "\n")
        self.started = True
        self.stopped = False
        now = time.monotonic()
        # As a real driver does with the pose it reads: the first goal starts from here.
        self.envelope.reset(self._pose, now)
        self._log("start", self._pose)
        return JointState(t=now, position_rad=self._pose.copy())

    def write_targets(self, targets_rad: np.ndarray) -> np.ndarray:
        """Limit by the safety envelope, record, and return what was 'sent'.

        ``stats.rejected_targets`` counts the targets the envelope refused or clamped.

        Raises:
            RuntimeFailure: Called before :meth:`start` or after :meth:`stop`.
            ValueError: ``targets_rad`` does not hold exactly three values.
        """
        if not self.started or self.stopped:
            raise RuntimeFailure("dry-run head: write_targets called while not started")
        res = self.envelope.apply(targets_rad, time.monotonic())
        if res.limited:
            self.stats.rejected_targets += 1
        if res.rejected:
            # A real driver refuses these rather than send garbage to a servo; so does this
            # one: nothing is recorded, the last goal holds.
            return res.sent
        self._pose = res.sent.copy()
        self._last_sent = res.sent.copy()
        self.stats.writes += 1
        self._log("write", res.sent)
        return res.sent

    def read_state(self) -> JointState | None:
        """The simulated read-back: the last target sent (None before the first write)."""
        if self._last_sent is None:
            return None
        return JointState(t=time.monotonic(), position_rad=self._last_sent.copy())

    def stop(self) -> None:
        """Record the shutdown policy (torque off or hold) and close the record file."""
        if self.stopped:
            return
        self.stopped = True
        self._log(self.profile.shutdown, self._pose)
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    # --- helpers ------------------------------------------------------------------------

    @property
    def pose(self) -> np.ndarray:
        """The simulated current pose."""
        return self._pose.copy()

    @property
    def lower(self) -> np.ndarray:
        """Lower joint limits (pan, tilt, roll), radians: the envelope's."""
        return self.envelope.min_rad.copy()

    @property
    def upper(self) -> np.ndarray:
        """Upper joint limits (pan, tilt, roll), radians: the envelope's."""
        return self.envelope.max_rad.copy()

    @property
    def max_step(self) -> np.ndarray:
        """The largest move one write may make per joint: the velocity limit over one tick."""
        return self.envelope.max_velocity * self.envelope.tick_s

    def _log(self, event: str, pose: np.ndarray) -> None:
        t = time.monotonic()
        self.record.times.append(t)
        self.record.events.append(event)
        self.record.targets.append(np.array(pose, dtype=float))
        if self._fh is not None:
            self._fh.write(f"{t:.6f},{event},{pose[0]:.6f},{pose[1]:.6f},{pose[2]:.6f}\n")


def read_dry_run_record(path: str | Path) -> DryRunRecord:
    """Read a record file written by :class:`DryRunHead` (a truncated last line is ignored)."""
    record = DryRunRecord()
    lines = Path(path).read_text().splitlines()
    if not lines or lines[0] != RECORD_HEADER:
        raise InputError(f"{path}: not a dry-run record (header {RECORD_HEADER!r} expected)")
    for line in lines[1:]:
        parts = line.split(",")
        if len(parts) != 5:
            continue
        try:
            values = [float(p) for p in (parts[0], *parts[2:])]
        except ValueError:
            continue
        record.times.append(values[0])
        record.events.append(parts[1])
        record.targets.append(np.array(values[1:]))
    return record
