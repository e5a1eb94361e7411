"""The rates of the pipeline, defined once and checked to divide.

Audio at 16 kHz, a 10 ms feature hop (160 samples) gives 100 motion frames per second; the
control loop runs at the motion frame rate and the MuJoCo physics step (2 ms) divides the
control tick. A configuration that breaks one of these is refused at start-up rather than
drifting at run time.
"""

from __future__ import annotations

from dataclasses import dataclass

SAMPLE_RATE_HZ = 16_000
FRAME_RATE_HZ = 100
HOP_SAMPLES = SAMPLE_RATE_HZ // FRAME_RATE_HZ
PHYSICS_TIMESTEP_S = 0.002


@dataclass(frozen=True)
class Rates:
    """Sample rate, feature hop and window, control tick and physics step, all consistent."""

    sample_rate_hz: int = SAMPLE_RATE_HZ
    hop_ms: float = 10.0
    win_ms: float = 25.0
    control_rate_hz: int = FRAME_RATE_HZ
    physics_timestep_s: float = PHYSICS_TIMESTEP_S

    def __post_init__(self) -> None:
        hop = self.sample_rate_hz * self.hop_ms / 1000.0
        win = self.sample_rate_hz * self.win_ms / 1000.0
        if abs(hop - round(hop)) > 1e-9 or abs(win - round(win)) > 1e-9:
            raise ValueError(
                f"hop {self.hop_ms} ms and window {self.win_ms} ms must be whole numbers of "
                f"samples at {self.sample_rate_hz} Hz"
            )
        frame_rate = 1000.0 / self.hop_ms
        if abs(frame_rate - self.control_rate_hz) > 1e-9:
            raise ValueError(
                f"control rate {self.control_rate_hz} Hz must equal the feature frame rate "
                f"{frame_rate:g} Hz (1000 / hop_ms)"
            )
        steps = 1.0 / self.control_rate_hz / self.physics_timestep_s
        if abs(steps - round(steps)) > 1e-9:
            raise ValueError(
                f"physics step {self.physics_timestep_s} s must divide the control tick "
                f"{1.0 / self.control_rate_hz} s"
            )

    @property
    def hop_samples(self) -> int:
        """Audio samples per feature hop."""
        return round(self.sample_rate_hz * self.hop_ms / 1000.0)

    @property
    def win_samples(self) -> int:
        """Audio samples per feature analysis window."""
        return round(self.sample_rate_hz * self.win_ms / 1000.0)

    @property
    def physics_steps_per_tick(self) -> int:
        """Physics steps per control tick."""
        return round(1.0 / self.control_rate_hz / self.physics_timestep_s)
