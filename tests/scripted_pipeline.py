"""A stand-in for the motion pipeline whose joint targets are scripted, for timing tests of
the runtime (tests/unit/test_runtime.py, tests/system/test_sim_lag_compensation.py).

Frame i (centred on audio sample i * 160, like the real pipeline's) gets the joint targets
``script[i]`` (the last row held beyond the script) and is released as soon as the audio
``lookahead_frames`` frames past its centre has been pushed: a pipeline with exactly that
look-ahead, releasing one frame at a time.
"""

from __future__ import annotations

import numpy as np

from headsync.controller.pipeline import Frames

HOP = 160
RATE = 16000


class ScriptedPipeline:
    """Audio in, ``script`` out (see module docstring)."""

    def __init__(self, script: np.ndarray, lookahead_frames: int = 75) -> None:
        self.script = np.asarray(script, dtype=float).reshape(-1, 3)
        self.lookahead_frames = int(lookahead_frames)
        self.samples = 0
        self.released = 0
        self.t0: float | None = None  # capture time of stream sample 0

    @property
    def lookahead_ms(self) -> float:
        """Look-ahead in ms."""
        return self.lookahead_frames * 1000.0 * HOP / RATE

    def lookahead_breakdown(self) -> dict[str, float]:
        """One stage."""
        return {"script": self.lookahead_ms}

    def _frames(self, upto: int) -> Frames:
        idx = np.arange(self.released, max(self.released, upto))
        self.released = max(self.released, upto)
        rows = self.script[np.minimum(idx, len(self.script) - 1)]
        assert self.t0 is not None or not len(idx)
        t = (self.t0 or 0.0) + idx * HOP / RATE
        z = np.zeros((len(idx), 3))
        return Frames(idx.astype(np.int64), t, np.zeros(len(idx), np.float32),
                      np.ones(len(idx), bool), z, z, rows)

    def push(self, samples: np.ndarray, t_capture: float) -> Frames:
        """Frames whose look-ahead the stream now covers."""
        if self.t0 is None:
            self.t0 = float(t_capture) - self.samples / RATE
        self.samples += len(samples)
        # frame i is final once sample i * HOP + lookahead has arrived
        upto = (self.samples - 1 - self.lookahead_frames * HOP) // HOP + 1
        return self._frames(upto)

    def flush(self) -> Frames:
        """Every frame the stream has audio for."""
        return self._frames((self.samples - 1) // HOP + 1)
