"""WAV files: a tolerant loader and a source paced in real time or as fast as possible.

``load_wav`` reads PCM 8/16/24/32-bit and 32/64-bit float WAV (scipy.io.wavfile), downmixes
channels by averaging, replaces NaN/inf by 0 and resamples other rates to 16 kHz with
``scipy.signal.resample_poly``, logging each conversion. Anything it cannot read faithfully
(missing, empty, truncated, not a WAV) raises :class:`controller.errors.InputError` naming the
file and the problem, before a robot starts moving.
"""

from __future__ import annotations

import logging
import struct
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.io import wavfile

from headsync.controller.audio.base import AudioBlock, ConditionedSource
from headsync.controller.audio.resample import resample
from headsync.core.errors import InputError
from headsync.core.rates import SAMPLE_RATE_HZ

log = logging.getLogger(__name__)

_FORMAT_TAGS = {1: "PCM", 3: "float", 0xFFFE: "extensible"}


@dataclass(frozen=True)
class WavInfo:
    """What the file held and what was done to it.

    Attributes:
        path: the file.
        sample_rate: the file's rate in Hz.
        channels: the file's channel count.
        format: "PCM16", "PCM24", "PCM32", "PCM8", "float32" or "float64".
        frames: samples per channel in the file.
        duration_s: frames / sample_rate.
        conversions: human-readable list of what was converted (empty = used as is).
        nonfinite: NaN/inf samples replaced by 0.
    """

    path: str
    sample_rate: int
    channels: int
    format: str
    frames: int
    duration_s: float
    conversions: tuple[str, ...] = ()
    nonfinite: int = 0


def _sample_format(path: Path, data: np.ndarray) -> str:
    """Name the sample format, from the fmt chunk when it can be read (24-bit looks like
    32-bit once scipy has read it)."""
    bits = None
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
        pos = 12
        while pos + 8 <= len(head):
            cid, size = head[pos:pos + 4], struct.unpack("<I", head[pos + 4:pos + 8])[0]
            if cid == b"fmt ":
                bits = struct.unpack("<H", head[pos + 22:pos + 24])[0]
                break
            pos += 8 + size + (size & 1)
    except (OSError, struct.error):
        bits = None
    if data.dtype.kind == "f":
        return f"float{data.dtype.itemsize * 8}"
    return f"PCM{bits or data.dtype.itemsize * 8}"


def _to_float(data: np.ndarray) -> np.ndarray:
    """Integer PCM to float in [-1, 1); float data as is (float64)."""
    if data.dtype == np.uint8:
        return (data.astype(np.float64) - 128.0) / 128.0
    if data.dtype == np.int16:
        return data.astype(np.float64) / 32768.0
    if data.dtype == np.int32:  # 24-bit is read left-justified into int32, so same scale
        return data.astype(np.float64) / 2147483648.0
    if data.dtype.kind == "f":
        return data.astype(np.float64)
    raise InputError(f"unsupported sample type {data.dtype}")


def load_wav(path: str | Path, sample_rate: int = SAMPLE_RATE_HZ) -> tuple[np.ndarray, WavInfo]:
    """Read a WAV file as float32 mono at ``sample_rate``.

    Args:
        path: the WAV file.
        sample_rate: the rate wanted (the pipeline's 16 kHz by default).

    Returns:
        (samples float32 1-D, :class:`WavInfo`).

    Raises:
        InputError: the file is missing, empty, truncated, not a WAV or holds no samples.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    if not p.is_file():
        raise InputError(f"{p}: not a file")
    if p.stat().st_size == 0:
        raise InputError(f"{p}: empty file (0 bytes)")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            rate, data = wavfile.read(p)
    except (ValueError, struct.error, EOFError, OSError) as exc:
        raise InputError(f"{p}: not a readable WAV file ({exc})") from exc
    for w in caught:
        if "EOF prematurely" in str(w.message):
            raise InputError(f"{p}: truncated WAV: {w.message} (repair it with "
                             f"`sox --ignore-length {p.name} fixed.wav`)")
        log.warning("%s: %s", p, w.message)
    if data.ndim == 1:
        data = data[:, None]
    frames, channels = data.shape
    fmt = _sample_format(p, data)
    if frames == 0:
        raise InputError(f"{p}: the WAV holds no audio samples")
    if rate <= 0:
        raise InputError(f"{p}: invalid sample rate {rate} Hz in the header")
    x = _to_float(data)
    conversions = []
    if fmt != "PCM16":
        conversions.append(f"{fmt} -> float32")
    nonfinite = 0
    if x.dtype.kind == "f" and not np.isfinite(x).all():
        # Replaced here, before resampling would smear one NaN over the whole filter length.
        bad = ~np.isfinite(x)
        nonfinite = int(bad.sum())
        x = np.where(bad, 0.0, x)
        conversions.append(f"{nonfinite} NaN/inf samples -> 0")
        log.warning("%s: replaced %d NaN/inf samples by 0", p, nonfinite)
    if channels > 1:
        x = x.mean(axis=1)
        conversions.append(f"{channels} channels -> mono (average)")
    else:
        x = x[:, 0]
    if rate != sample_rate:
        x = resample(x, rate, sample_rate)
        conversions.append(f"{rate} Hz -> {sample_rate} Hz (resample_poly)")
    if conversions:
        log.info("%s: %s", p, "; ".join(conversions))
    info = WavInfo(str(p), int(rate), int(channels), fmt, int(frames), frames / rate,
                   tuple(conversions), nonfinite)
    return x.astype(np.float32), info


class WavSource(ConditionedSource):
    """A WAV file as an audio source.

    Args:
        path: the WAV file (any format :func:`load_wav` reads).
        realtime: pace blocks on the monotonic clock as a microphone would deliver them; else
            yield them as fast as the consumer takes them.
        block_ms: block length (the last block may be shorter).
        dc_block: run the DC blocker of the input conditioning.

    Timestamps: in real time, block k covering samples [s, s+n) has ``t_capture = t0 + s/16000``
    (t0 = ``time.monotonic()`` when iteration starts) and is yielded once its last sample has
    "arrived", at ``t_capture + n/16000``; so a consumer that is late sees the lateness in its
    measured latency, as with a microphone. As fast as possible, ``t_capture = s/16000``
    (synthesised from the sample index; not a wall-clock time).

    Raises:
        InputError: from :func:`load_wav` at construction, before anything runs.
    """

    def __init__(self, path: str | Path, realtime: bool = True, block_ms: float = 10.0,
                 dc_block: bool = True) -> None:
        super().__init__(name=Path(path).name, dc_block=dc_block)
        self.path = Path(path)
        self.audio, self.info = load_wav(path)
        self.realtime = realtime
        self.block_samples = max(1, round(block_ms * SAMPLE_RATE_HZ / 1000.0))
        self._upstream_nonfinite = self.info.nonfinite
        self.stats.nonfinite = self.info.nonfinite
        self.t_start: float | None = None

    @property
    def duration_s(self) -> float:
        return len(self.audio) / SAMPLE_RATE_HZ

    def _deliver(self, raw: np.ndarray, t_capture: float, start_sample: int) -> AudioBlock:
        block = super()._deliver(raw, t_capture, start_sample)
        self.stats.nonfinite += self._upstream_nonfinite
        return block

    def blocks(self) -> Iterator[AudioBlock]:
        n = self.block_samples
        t0 = time.monotonic() if self.realtime else 0.0
        self.t_start = t0
        self.conditioner.reset()
        for start in range(0, len(self.audio), n):
            if self._closed:
                return
            raw = self.audio[start:start + n]
            t_capture = t0 + start / SAMPLE_RATE_HZ
            if self.realtime:
                wait = t_capture + len(raw) / SAMPLE_RATE_HZ - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            yield self._deliver(raw, t_capture, start)
