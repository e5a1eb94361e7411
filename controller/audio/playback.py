"""Audio-synchronous playback (``--play-audio``): play the input delayed by the pipeline latency.

When the robot plays the speech itself (its TTS, a remote voice), delaying the sound by the
pipeline's latency makes sound and motion line up. The player schedules by time, not by
queue length: the sample captured at time ``T`` is due at the loudspeaker at ``T + delay``.
In each output callback PortAudio says when the buffer's first sample will reach the DAC
(``outputBufferDacTime``, mapped to ``time.monotonic()`` with the callback's ``currentTime``);
the player starts playing at the sample due then, and afterwards plays contiguously,
measuring how far the contiguous position is from the due position. Only when that error
(smoothed) exceeds ``resync_ms`` does it jump, so jitter in the reported DAC times causes no
clicks while clock drift is still corrected.

sounddevice is imported lazily (only when a player is made).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from headsync.controller.audio.base import AudioBlock
from headsync.controller.audio.mic import MAX_ADC_AGE_S, import_sounddevice, resolve_device
from headsync.controller.audio.resample import StreamingResampler
from headsync.core.errors import RuntimeFailure
from headsync.core.rates import SAMPLE_RATE_HZ

log = logging.getLogger(__name__)

ERROR_SMOOTHING = 0.05  # EMA weight of the per-callback timing error


@dataclass
class PlayerStats:
    """Counters of a :class:`DelayedPlayer`.

    Attributes:
        callbacks: output callbacks run.
        played: samples taken from the input (device rate).
        missing: output samples for which no input was there yet (played as silence).
        resyncs: jumps made to follow the due position.
        underflows: output underflows reported by the device.
    """

    callbacks: int = 0
    played: int = 0
    missing: int = 0
    resyncs: int = 0
    underflows: int = 0


class DelayedPlayer:
    """Play :class:`AudioBlock` s on an output device ``delay_s`` after their capture time.

    Args:
        delay_s: wanted delay between capture and sound (the pipeline latency).
        device: sounddevice output device ("" / None = default, index, or part of a name).
        block_ms: output callback size.
        buffer_s: audio kept for playback beyond the delay.
        resync_ms: smoothed timing error beyond which the player jumps.

    Use ``start()``, ``push(block)`` from the audio thread, ``close()``. ``output_latency_s``
    is the device latency PortAudio reports; ``dac_lead_s`` the measured median time from
    callback to DAC; ``alignment_error_ms`` the recent smoothed error of the played position.
    """

    def __init__(self, delay_s: float, device: str | int | None = None, block_ms: float = 10.0,
                 buffer_s: float = 2.0, resync_ms: float = 5.0) -> None:
        if delay_s < 0:
            raise ValueError(f"delay_s must be >= 0, got {delay_s}")
        self._sd = import_sounddevice()
        self.device, self.device_info = resolve_device(device, "output")
        self.delay_s = float(delay_s)
        self.rate = self._pick_rate()
        self.resampler = (StreamingResampler(SAMPLE_RATE_HZ, self.rate)
                          if self.rate != SAMPLE_RATE_HZ else None)
        self.block = max(1, round(block_ms * self.rate / 1000.0))
        self.capacity = int((delay_s + buffer_s) * self.rate) + 4 * self.block
        self._ring = np.zeros(self.capacity, np.float32)
        self._written = 0  # device-rate samples written since the anchor
        self._anchor_t: float | None = None  # capture time of ring sample 0
        self._next_input: int | None = None  # expected start_sample of the next block
        self._pos: int | None = None  # next ring sample to play
        self._err = 0.0  # smoothed (pos - due) in samples
        self._resync = resync_ms * 1e-3 * self.rate
        self._dac_leads = np.zeros(256)
        self._lead_count = 0
        self._lock = threading.Lock()
        self._stream: Any | None = None  # a sounddevice.OutputStream (untyped) once started
        self.stats = PlayerStats()
        self.output_latency_s: float | None = None

    def _pick_rate(self) -> int:
        sd = self._sd
        for rate in (SAMPLE_RATE_HZ, int(self.device_info["default_samplerate"])):
            try:
                sd.check_output_settings(device=self.device, samplerate=rate, channels=1,
                                         dtype="float32")
                return rate
            except (ValueError, sd.PortAudioError):
                continue
        raise RuntimeFailure(f"output device {self.device_info['name']}: no usable settings")

    def start(self) -> None:
        """Open and start the output stream."""
        if self._stream is not None:
            return
        sd = self._sd
        try:
            self._stream = sd.OutputStream(device=self.device, samplerate=self.rate, channels=1,
                                           dtype="float32", blocksize=self.block,
                                           latency="low", callback=self._callback)
            self._stream.start()
        except sd.PortAudioError as exc:
            self._stream = None
            raise RuntimeFailure(f"cannot open output device {self.device_info['name']}: "
                                 f"{exc}") from exc
        self.output_latency_s = float(self._stream.latency)
        log.info("playback on %s at %d Hz, delay %.0f ms, reported output latency %.1f ms",
                 self.device_info["name"], self.rate, 1000 * self.delay_s,
                 1000 * self.output_latency_s)

    def push(self, block: AudioBlock) -> None:
        """Queue a block for playback at ``block.t_capture + delay_s`` (any thread)."""
        samples = np.asarray(block.samples, np.float32)
        with self._lock:
            if self._anchor_t is None:
                self._anchor_t = block.t_capture
                self._next_input = block.start_sample
            if self._next_input is None:  # set together with the anchor, never cleared
                raise RuntimeError("playback: anchored but no expected input sample")
            gap = block.start_sample - self._next_input
            if gap > 0:  # a hole in the input: keep time by playing silence for it
                samples = np.concatenate([np.zeros(gap, np.float32), samples])
            elif gap < 0:  # overlap with what we have: drop the repeated part
                samples = samples[-gap:]
            self._next_input = block.end_sample
        out = self.resampler.push(samples) if self.resampler is not None else samples
        if len(out):
            self._write(out.astype(np.float32))

    def _write(self, out: np.ndarray) -> None:
        with self._lock:
            n = len(out)
            if n > self.capacity:
                out, n = out[-self.capacity:], self.capacity
                self._written += len(out) - n
            start = self._written % self.capacity
            first = min(n, self.capacity - start)
            self._ring[start:start + first] = out[:first]
            self._ring[: n - first] = out[first:]
            self._written += n

    def _callback(self, outdata, frames, time_info, status) -> None:
        now = time.monotonic()
        st = self.stats
        st.callbacks += 1
        if status.output_underflow:
            st.underflows += 1
        lead = time_info.outputBufferDacTime - time_info.currentTime
        if not (time_info.outputBufferDacTime > 0 and 0.0 <= lead <= MAX_ADC_AGE_S):
            lead = self.output_latency_s or 0.0
        elif self.output_latency_s:
            # Never believe a DAC time further off than the stream's reported latency: through
            # PulseAudio's ALSA plugin the DAC times run 30 ms ahead with 20 ms reported, and
            # a loopback through a null sink hears the sound 10 ms before it was due.
            lead = min(lead, self.output_latency_s)
        self._dac_leads[self._lead_count % len(self._dac_leads)] = lead
        self._lead_count += 1
        out = outdata[:, 0]
        with self._lock:
            if self._anchor_t is None:
                out.fill(0.0)
                return
            due = (now + lead - self.delay_s - self._anchor_t) * self.rate
            if self._pos is None:
                self._pos = round(due)
            else:
                err = self._pos - due
                self._err += ERROR_SMOOTHING * (err - self._err)
                if abs(self._err) > self._resync:
                    self._pos = round(due)
                    self._err = 0.0
                    st.resyncs += 1
            self._read(out, self._pos, frames)
            self._pos += frames

    def _read(self, out: np.ndarray, pos: int, frames: int) -> None:
        """Copy ring samples [pos, pos+frames) into ``out``; zeros where there are none."""
        lo = max(pos, 0, self._written - self.capacity)
        hi = min(pos + frames, self._written)
        if hi <= lo:
            out.fill(0.0)
            self.stats.missing += frames
            return
        out[: lo - pos].fill(0.0)
        out[hi - pos:].fill(0.0)
        self.stats.missing += frames - (hi - lo)
        self.stats.played += hi - lo
        a, b = lo % self.capacity, hi % self.capacity
        if a < b:
            out[lo - pos: hi - pos] = self._ring[a:b]
        else:
            k = self.capacity - a
            out[lo - pos: lo - pos + k] = self._ring[a:]
            out[lo - pos + k: hi - pos] = self._ring[:b]

    @property
    def dac_lead_s(self) -> float | None:
        """Measured median time from output callback to DAC (None before any callback)."""
        n = min(self._lead_count, len(self._dac_leads))
        return float(np.median(self._dac_leads[:n])) if n else None

    @property
    def alignment_error_ms(self) -> float:
        """Smoothed error of the played position against the due position, ms (positive: the
        sound plays early, negative: late); bounded by ``resync_ms``."""
        return 1000.0 * self._err / self.rate

    def close(self) -> None:
        """Stop the stream; safe to call twice."""
        stream, self._stream = self._stream, None
        if stream is not None:
            try:
                stream.abort()
                stream.close()
            except Exception as exc:  # the device may be gone already
                log.debug("closing playback: %s", exc)

    def __enter__(self) -> DelayedPlayer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
