"""The live status line of ``headsync run`` on stderr.

On a terminal the line is rewritten in place (carriage return); otherwise (a log file, a test
capturing stderr) each update is its own line, so nothing is lost to control characters.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import TextIO

import numpy as np


@dataclass
class StatusSnapshot:
    """The numbers shown on one status line."""

    elapsed_s: float
    frames: int
    latency_ms: np.ndarray  # recent per-frame latencies
    loop_rate_hz: float
    late_frames: int
    bus_errors: int
    audio_overflows: int = 0


def format_status(s: StatusSnapshot) -> str:
    """One line: elapsed time, frames, latency p50/p99, loop rate, late frames, bus errors."""
    if len(s.latency_ms):
        p50, p99 = np.percentile(s.latency_ms, [50, 99])
        lat = f"latency p50 {p50:6.1f} ms p99 {p99:6.1f} ms"
    else:
        lat = "latency p50    --  ms p99    --  ms"
    line = (f"[{s.elapsed_s:7.1f} s] frames {s.frames:6d}  {lat}  loop {s.loop_rate_hz:5.1f} Hz"
            f"  late {s.late_frames}  bus errors {s.bus_errors}")
    if s.audio_overflows:
        line += f"  audio overflows {s.audio_overflows}"
    return line


class StatusLine:
    """Writes :func:`format_status` lines to ``stream`` (stderr by default)."""

    def __init__(self, stream: TextIO | None = None, enabled: bool = True) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.interactive = bool(getattr(self.stream, "isatty", lambda: False)())
        self._width = 0
        self.lines_written = 0

    def update(self, snapshot: StatusSnapshot) -> None:
        """Show ``snapshot`` (in place on a terminal)."""
        if not self.enabled:
            return
        text = format_status(snapshot)
        if self.interactive:
            pad = max(0, self._width - len(text))
            self.stream.write("\r" + text + " " * pad)
            self._width = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
        self.lines_written += 1

    def close(self) -> None:
        """End the in-place line so later messages start on a fresh line."""
        if self.enabled and self.interactive and self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0
