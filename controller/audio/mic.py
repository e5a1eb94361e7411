"""Microphone capture with sounddevice (PortAudio), timestamped, bounded, never hanging.

sounddevice is imported here only, when a microphone is opened, so the rest of headsync
works without PortAudio. The PortAudio callback runs at real-time priority: it copies the
block into a bounded ``queue.Queue`` and returns; it does not log, block or raise. It records
overflow flags and blocks it had to drop (queue full) as counters for the consumer thread,
which reports them. Dropped samples are replaced by zeros on the consumer side so that sample
indices, and therefore timestamps, stay true.

Timestamps (:class:`CaptureClock`): the device clock runs at its nominal rate, so the capture
time of device frame ``f`` is ``origin + f / rate``; what has to be estimated is ``origin`` on
the ``time.monotonic()`` clock. Two kinds of evidence exist. Arrival: the callback reads
``time.monotonic()``, and a block cannot have been captured after it arrived, so every block
bounds ``origin`` from above; the lowest bound seen (allowed to rise by 100 ppm for clock
drift) is the *arrival envelope*. ADC time: PortAudio's ``inputBufferAdcTime`` (mapped to the
monotonic clock through the callback's ``currentTime``) says how long before arrival the block
was captured. Its lead over the envelope, clamped to [0, one block], is subtracted from the
envelope; the smallest lead seen so far is kept, since a later ADC time that contradicts an
earlier, larger claim shows that claim was not capture latency. Hence timestamps are smooth in
the sample index, never later than the arrival, and follow the ADC by at most one block.
Measured with PulseAudio's ALSA plugin: its ADC ages start at ~170 ms and stay there for up
to 1.5 s, then drain to ~6 ms (less than the block itself, i.e. a capture after arrival),
while arrivals stay on a steady 10 ms grid throughout; believing them would shift the
timestamps by 160 ms mid-run. The clamp bounds that start-up error to one block. Blocks with no
ADC time at all are counted (``untimed_blocks``).

With PulseAudio's ALSA plugin the first stream opened in a process delivers its first block
about 1.7 s after ``start`` (measured here); hence the separate, longer start-up timeout.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from headsync.controller.audio.base import AudioBlock, ConditionedSource
from headsync.controller.audio.resample import StreamingResampler
from headsync.core.errors import InputError, RuntimeFailure
from headsync.core.rates import SAMPLE_RATE_HZ

log = logging.getLogger(__name__)

PORTAUDIO_HINT = "apt-get install libportaudio2"
STARTUP_TIMEOUT_S = 5.0
STALL_TIMEOUT_S = 1.0
MAX_ADC_AGE_S = 2.0  # an ADC time further back than this from the callback is not believed
DRIFT_PPM = 100.0  # device clock vs monotonic clock: beyond a typical crystal (20-50 ppm)


def import_sounddevice() -> Any:
    """Import sounddevice, turning a missing PortAudio into a message saying what to install.

    Raises:
        RuntimeFailure: PortAudio or the sounddevice package is missing.
    """
    try:
        import sounddevice
    except OSError as exc:  # sounddevice raises OSError("PortAudio library not found")
        raise RuntimeFailure(f"the microphone and --play-audio need the PortAudio library, "
                             f"which was not found ({exc}): {PORTAUDIO_HINT}") from exc
    except ImportError as exc:
        raise RuntimeFailure("the microphone needs the sounddevice package: "
                             "pip install sounddevice") from exc
    return sounddevice


def list_devices(kind: str = "input") -> list[str]:
    """Names of the audio devices with ``kind`` ("input" or "output") channels."""
    sd = import_sounddevice()
    key = "max_input_channels" if kind == "input" else "max_output_channels"
    return [f"{i}: {d['name']}" for i, d in enumerate(sd.query_devices()) if d[key] > 0]


def resolve_device(device: str | int | None, kind: str = "input") -> tuple[int, dict]:
    """A device index and its info from a config value ("" = default, digits = index, else a
    (part of a) name).

    Raises:
        InputError: no such device, or it has no channels of that kind.
    """
    sd = import_sounddevice()
    spec: str | int | None = device
    if isinstance(spec, str):
        spec = spec.strip()
        spec = int(spec) if spec.isdigit() else (spec or None)
    if spec is None:
        default = sd.default.device[0 if kind == "input" else 1]
        if default is None or int(default) < 0:
            raise InputError(f"no default {kind} audio device; available: "
                             f"{', '.join(list_devices(kind)) or 'none'} "
                             f"(set audio.device in the config)")
        spec = int(default)
    try:
        info = sd.query_devices(spec, kind)
    except (ValueError, sd.PortAudioError) as exc:
        raise InputError(f"audio.device = {device!r}: {exc}; available {kind} devices: "
                         f"{', '.join(list_devices(kind)) or 'none'}") from exc
    return int(info["index"]), dict(info)


class CaptureClock:
    """Capture time (monotonic s) of a capture device's frames; see the module docstring.

    Args:
        rate: device frames per second.
        max_adc_lead_s: the largest ADC age beyond the arrival envelope that is believed
            (one block).
    """

    def __init__(self, rate: float, max_adc_lead_s: float) -> None:
        self.rate = float(rate)
        self.max_adc_lead_s = float(max_adc_lead_s)
        self._env: float | None = None
        self._last_now = 0.0
        self._adc_blocks = 0
        self.lead_s = 0.0

    def update(self, first_frame: int, frames: int, adc_age_s: float | None, now: float
               ) -> float:
        """Take one block's evidence; return the capture time of device frame ``first_frame``.

        Args:
            first_frame: index of the block's first frame in the stream.
            frames: frames in the block.
            adc_age_s: how long before ``now`` the ADC captured the first frame (None if the
                host API gives no usable ADC time).
            now: ``time.monotonic()`` when the block arrived.
        """
        bound = now - (first_frame + frames) / self.rate
        if self._env is None:
            self._env = bound
        else:
            self._env = min(self._env + DRIFT_PPM * 1e-6 * (now - self._last_now), bound)
        self._last_now = now
        if adc_age_s is not None:
            adc_origin = now - adc_age_s - first_frame / self.rate
            lead = min(max(self._env - adc_origin, 0.0), self.max_adc_lead_s)
            # The smallest lead seen: an ADC time that contradicts an earlier, larger claim
            # shows that claim was not capture latency.
            self.lead_s = lead if self._adc_blocks == 0 else min(self.lead_s, lead)
            self._adc_blocks += 1
        return self._env - self.lead_s + first_frame / self.rate


class MicSource(ConditionedSource):
    """Live microphone as an audio source.

    Args:
        device: sounddevice device ("" or None = default, an index, or part of a name).
        block_ms: capture block length.
        queue_blocks: capacity of the capture queue (blocks); when full, new blocks are
            dropped and counted, never queued without bound.
        startup_timeout_s: how long to wait for the first block.
        stall_timeout_s: how long without a block means the device is gone.

    Raises:
        InputError: unknown device. RuntimeFailure: PortAudio missing, stream fails to open.
    """

    def __init__(self, device: str | int | None = None, block_ms: float = 10.0,
                 queue_blocks: int = 64, startup_timeout_s: float = STARTUP_TIMEOUT_S,
                 stall_timeout_s: float = STALL_TIMEOUT_S) -> None:
        self._sd = import_sounddevice()
        self.device, self.device_info = resolve_device(device, "input")
        super().__init__(name=f"mic:{self.device_info['name']}")
        self.block_ms = block_ms
        # How long after its last sample a block may reach the consumer: measured through
        # PulseAudio's ALSA plugin, p99 7.8 ms and max 9.8 ms with 10 ms blocks. The runtime
        # adds it to the presentation delay so such blocks are not late.
        self.delivery_margin_s = max(block_ms, 10.0) / 1000.0
        self.startup_timeout_s = startup_timeout_s
        self.stall_timeout_s = stall_timeout_s
        self.device_rate, self.channels = self._pick_settings()
        self.resampler = (StreamingResampler(self.device_rate, SAMPLE_RATE_HZ)
                          if self.device_rate != SAMPLE_RATE_HZ else None)
        self._device_block = max(1, round(block_ms * self.device_rate / 1000.0))
        self._q: queue.Queue = queue.Queue(maxsize=queue_blocks)
        # Written by the callback thread only (plain int updates, no locks).
        self._cb_frames = 0
        self._cb_overflows = 0
        self._cb_dropped_frames = 0
        self._cb_sentinel_lost = False
        self._reported_overflows = 0
        self._reported_dropped = 0
        self._next_frame = 0  # device frames accounted for by the consumer
        self._out_samples = 0  # 16 kHz samples yielded
        self.clock: CaptureClock | None = None  # made when the stream's latency is known
        self._stream: Any | None = None  # a sounddevice.InputStream (untyped) once started
        self._lock = threading.Lock()
        self.latency_s: float | None = None
        self._last_warn = 0.0

    def _pick_settings(self) -> tuple[int, int]:
        sd = self._sd
        for rate in (SAMPLE_RATE_HZ, int(self.device_info["default_samplerate"])):
            for ch in (1, max(1, int(self.device_info["max_input_channels"]))):
                try:
                    sd.check_input_settings(device=self.device, samplerate=rate, channels=ch,
                                            dtype="float32")
                except (ValueError, sd.PortAudioError):
                    continue
                if rate != SAMPLE_RATE_HZ:
                    log.info("%s: device takes no 16 kHz; capturing at %d Hz and resampling",
                             self.name, rate)
                if ch != 1:
                    log.info("%s: capturing %d channels, downmixed to mono", self.name, ch)
                return rate, ch
        raise RuntimeFailure(f"{self.name}: no usable capture settings (tried 16000 Hz and "
                             f"{self.device_info['default_samplerate']:.0f} Hz)")

    # --- PortAudio thread ------------------------------------------------------------------

    def _callback(self, indata, frames, time_info, status) -> None:
        now = time.monotonic()
        if status.input_overflow:
            self._cb_overflows += 1
        try:
            self._q.put_nowait((indata.copy(), time_info.inputBufferAdcTime,
                                time_info.currentTime, now, self._cb_frames))
        except queue.Full:
            self._cb_dropped_frames += frames
        self._cb_frames += frames

    def _finished(self) -> None:
        try:
            self._q.put_nowait(None)
        except queue.Full:
            self._cb_sentinel_lost = True

    # --- consumer thread -------------------------------------------------------------------

    def start(self) -> None:
        """Open and start the input stream (``blocks()`` does it if needed)."""
        if self._stream is not None:
            return
        sd = self._sd
        try:
            self._stream = sd.InputStream(
                device=self.device, samplerate=self.device_rate, channels=self.channels,
                dtype="float32", blocksize=self._device_block, latency="low",
                callback=self._callback, finished_callback=self._finished)
            self._stream.start()
        except sd.PortAudioError as exc:
            self._stream = None
            raise RuntimeFailure(f"{self.name}: cannot open the input stream: {exc}") from exc
        self.latency_s = float(self._stream.latency)
        self.clock = CaptureClock(self.device_rate, self._device_block / self.device_rate)
        log.info("%s: capturing at %d Hz, %d-frame blocks, reported input latency %.1f ms",
                 self.name, self.device_rate, self._device_block, 1000 * self.latency_s)

    def _adc_age(self, adc: float, cur: float) -> float | None:
        age = cur - adc
        if adc > 0 and cur > 0 and 0.0 <= age <= MAX_ADC_AGE_S:
            return age
        self.stats.untimed_blocks += 1
        return None

    def _report_counters(self) -> None:
        overflows, dropped = self._cb_overflows, self._cb_dropped_frames
        self.stats.overflows = overflows
        now = time.monotonic()
        if (overflows > self._reported_overflows or dropped > self._reported_dropped) and \
                now - self._last_warn >= 1.0:
            self._last_warn = now
            log.warning("%s: %d input overflows, %d samples dropped (consumer too slow) so far",
                        self.name, overflows, dropped)
            self._reported_overflows, self._reported_dropped = overflows, dropped

    def blocks(self) -> Iterator[AudioBlock]:
        """Yield 16 kHz blocks until closed.

        Raises:
            RuntimeFailure: the device stops delivering audio (disconnected, server gone).
        """
        self.start()
        timeout = self.startup_timeout_s
        while not self._closed:
            try:
                item = self._q.get(timeout=timeout)
            except queue.Empty:
                if self._closed:
                    return
                active = bool(self._stream is not None and self._stream.active)
                raise RuntimeFailure(
                    f"{self.name}: no audio for {timeout:.1f} s (stream "
                    f"{'still open' if active else 'stopped'}): device disconnected?") from None
            if item is None:
                if self._closed:
                    return
                raise RuntimeFailure(f"{self.name}: the input stream stopped unexpectedly")
            timeout = self.stall_timeout_s
            block = self._convert(*item)
            self._report_counters()
            if block is not None:
                yield block
        return

    def _convert(self, data: np.ndarray, adc: float, cur: float, now: float,
                 frame_index: int) -> AudioBlock | None:
        frames = len(data)
        x = data[:, 0] if self.channels == 1 else data.mean(axis=1)
        gap = frame_index - self._next_frame
        if gap > 0:
            # Blocks dropped in the callback: zeros keep sample indices equal to time.
            x = np.concatenate([np.zeros(gap, np.float32), x])
            self.stats.dropouts += round(gap * SAMPLE_RATE_HZ / self.device_rate)
        first_frame = frame_index - max(gap, 0)
        if self.clock is None:  # start() makes it before any block can arrive
            raise RuntimeError(f"{self.name}: audio block before the capture clock was made")
        t_block = self.clock.update(first_frame, len(x), self._adc_age(adc, cur), now)
        self._next_frame = frame_index + frames
        if self.resampler is None:
            out, start = x, first_frame
            t_capture = t_block
        else:
            out = self.resampler.push(x)
            start = self._out_samples
            # Output sample m sits at device position m * rate / 16000 (zero-phase filter).
            t_capture = t_block + (start * self.device_rate / SAMPLE_RATE_HZ
                                   - first_frame) / self.device_rate
            if not len(out):
                return None
        self._out_samples = start + len(out)
        return self._deliver(out, t_capture, start)

    def close(self) -> None:
        """Stop the stream (also after the device vanished); wakes a blocked ``blocks()``."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            stream, self._stream = self._stream, None
        if stream is not None:
            try:
                stream.abort()
                stream.close()
            except Exception as exc:  # the device may already be gone; closing must not fail
                log.debug("%s: closing the stream: %s", self.name, exc)
        with contextlib.suppress(queue.Full):  # a full queue wakes the consumer anyway
            self._q.put_nowait(None)
        log.info("%s: closed after %d blocks (%d overflows, %d samples dropped)", self.name,
                 self.stats.blocks, self.stats.overflows, self.stats.dropouts)
