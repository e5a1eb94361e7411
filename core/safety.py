"""The safety envelope: the last word on every goal before it reaches the bus.

Whatever the pipeline produces, the envelope guarantees three things about each goal it
returns (the goal the driver then sends, and reports back as "actually sent"):

- every joint is inside its limits ``[min_rad, max_rad]`` from the robot profile;
- no joint moves faster than its ``max_velocity_rad_s``: the step from the previous goal is at
  most ``v_max * min(dt, tick_s)``, where ``dt`` is the monotonic time since that goal. Capping
  ``dt`` at one control tick matters: after a pause (a late tick, a stalled pipeline) a large
  ``dt`` would otherwise allow one huge jump that the servo executes at its own top speed;
- a target vector holding NaN or inf is rejected as a whole (one bad joint means the upstream
  computation is broken) and the last safe goal is held.

All arithmetic is in radians at the joint; the driver converts to ticks afterwards.

Every head driver uses it the same way: build it with :meth:`SafetyEnvelope.from_profile`
(the profile and the control period), :meth:`~SafetyEnvelope.reset` it to the pose the head
reports at start-up, then pass each target through :meth:`~SafetyEnvelope.apply` with the
time of that goal and send (and return) ``result.sent``. A hardware driver gives monotonic
time; a simulated head gives its simulated time, so it stays deterministic.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from headsync.core.head import JOINT_ORDER

log = logging.getLogger(__name__)


@dataclass
class EnvelopeResult:
    """What the envelope did with one target vector."""

    sent: np.ndarray
    rejected: bool = False
    clamped: bool = False

    @property
    def limited(self) -> bool:
        """Whether the goal sent differs from the target asked for (rejected or clamped)."""
        return self.rejected or self.clamped


class SafetyEnvelope:
    """Per-joint position and velocity limits applied to a sequence of targets.

    Args:
        min_rad: Lower joint limits, shape (3,).
        max_rad: Upper joint limits, shape (3,).
        max_velocity_rad_s: Speed limits, shape (3,), all > 0.
        tick_s: The control period; the longest time one step may be credited with.

    Raises:
        ValueError: On inverted limits, non-positive speeds or tick, or wrong shapes.
    """

    def __init__(self, min_rad: np.ndarray, max_rad: np.ndarray,
                 max_velocity_rad_s: np.ndarray, tick_s: float) -> None:
        self.min_rad = np.asarray(min_rad, dtype=float).reshape(3)
        self.max_rad = np.asarray(max_rad, dtype=float).reshape(3)
        self.max_velocity = np.asarray(max_velocity_rad_s, dtype=float).reshape(3)
        if not np.all(np.isfinite(self.min_rad)) or not np.all(np.isfinite(self.max_rad)):
            raise ValueError("joint limits must be finite")
        if not np.all(self.min_rad < self.max_rad):
            raise ValueError(f"joint limits inverted: min {self.min_rad} max {self.max_rad}")
        if not np.all(self.max_velocity > 0) or not np.all(np.isfinite(self.max_velocity)):
            raise ValueError(f"speed limits must be positive and finite: {self.max_velocity}")
        if not (tick_s > 0 and np.isfinite(tick_s)):
            raise ValueError(f"tick_s must be positive, got {tick_s}")
        self.tick_s = float(tick_s)
        self._last = np.clip(np.zeros(3), self.min_rad, self.max_rad)
        self._last_t: float | None = None

    @classmethod
    def from_profile(cls, profile, tick_s: float) -> SafetyEnvelope:
        """Build the envelope from a :class:`headsync.core.profile.RobotProfile`."""
        joints = [profile.joint(name) for name in JOINT_ORDER]
        return cls(np.array([j.min_rad for j in joints]), np.array([j.max_rad for j in joints]),
                   np.array([j.max_velocity_rad_s for j in joints]), tick_s)

    @property
    def last_sent(self) -> np.ndarray:
        """A copy of the last goal the envelope let through (the held goal)."""
        return self._last.copy()

    def reset(self, position_rad: np.ndarray, t: float | None = None) -> np.ndarray:
        """Start from a measured pose (clipped into the limits); returns the stored pose.

        Non-finite entries keep their previous value (a failed read must not poison the
        envelope).
        """
        pos = np.asarray(position_rad, dtype=float).reshape(3)
        pos = np.where(np.isfinite(pos), pos, self._last)
        self._last = np.clip(pos, self.min_rad, self.max_rad)
        self._last_t = t
        return self.last_sent

    def reset_joint(self, index: int, position_rad: float) -> None:
        """Re-seed one joint (after a reboot the servo may have drooped)."""
        if np.isfinite(position_rad):
            self._last[index] = float(np.clip(position_rad, self.min_rad[index],
                                              self.max_rad[index]))

    def apply(self, targets_rad: np.ndarray, t: float) -> EnvelopeResult:
        """Limit one target vector at monotonic time ``t``.

        Args:
            targets_rad: (pan, tilt, roll) wanted, radians.
            t: Monotonic seconds of this goal. A time that does not advance allows no motion.

        Returns:
            The goal to send and whether the target was rejected or clamped.

        Raises:
            ValueError: If ``targets_rad`` does not hold exactly three values.
        """
        target = np.asarray(targets_rad, dtype=float)
        if target.shape != (3,):
            raise ValueError(f"expected 3 joint targets (pan, tilt, roll), got shape "
                             f"{target.shape}")
        dt = self.tick_s if self._last_t is None else min(max(t - self._last_t, 0.0), self.tick_s)
        self._last_t = t if self._last_t is None else max(t, self._last_t)
        if not np.all(np.isfinite(target)):
            return EnvelopeResult(self.last_sent, rejected=True)
        limited = np.clip(target, self.min_rad, self.max_rad)
        max_step = self.max_velocity * dt
        stepped = self._last + np.clip(limited - self._last, -max_step, max_step)
        # The clip again guards against rounding taking a goal a hair past a limit.
        sent = np.clip(stepped, self.min_rad, self.max_rad)
        clamped = bool(np.any(np.abs(sent - target) > 1e-12))
        self._last = sent
        return EnvelopeResult(sent.copy(), clamped=clamped)
