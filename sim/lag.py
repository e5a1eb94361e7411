"""The lag of each joint of the simulated head, for a profile's gains and servo model.

This is where the shipped profiles' ``lag_ms`` come from: the in-process head
(:class:`sim.backend.MujocoHead`, one tick of bus delay) follows the chirp of
:mod:`core.servo_lag` on all three joints at once (a different phase per joint), and the lag
is fitted from the commanded and simulated angles as ``headsync calibrate --lag`` fits it on
a bus. Row k of the simulated angles is the head at tick k, before that tick's write.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from headsync.core.head import JOINT_ORDER
from headsync.core.servo_lag import chirp, fit_lag_s

if TYPE_CHECKING:
    from headsync.controller.config import PipelineConfig
    from headsync.core.profile import RobotProfile

SETTLE_S = 0.5


def chirp_targets(profile: RobotProfile, rate_hz: float) -> np.ndarray:
    """(n, 3) joint targets: the neutral pose held, then a chirp on every joint, then held."""
    neutral = np.array([profile.joint(n).neutral_rad for n in JOINT_ORDER])
    settle = np.zeros(round(SETTLE_S * rate_hz))
    cols = [np.concatenate([settle, chirp(rate_hz, phase=j * 2.1), settle])
            for j in range(len(JOINT_ORDER))]
    return neutral + np.stack(cols, axis=1)


def measure_lag_ms(profile: RobotProfile, config: PipelineConfig,
                   bus_delay_ticks: int | None = None) -> dict[str, float]:
    """Per joint, ms from writing a target to the simulated joint being there."""
    from headsync.sim.playback import simulate

    rate = config.runtime.control_rate_hz
    targets = chirp_targets(profile, rate)
    positions, _, _ = simulate(targets, profile, config, bus_delay_ticks)
    t = np.arange(len(targets)) / rate
    return {name: 1e3 * fit_lag_s(t, targets[:, j], t, positions[:, j])
            for j, name in enumerate(JOINT_ORDER)}
