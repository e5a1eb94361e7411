"""Audio files as a source, paced in real time or as fast as possible.

The file is read by :mod:`~headsync.controller.audio.ingest` (WAV, FLAC, OGG/Opus, MP3; any
rate and channel count, converted to 16 kHz mono) one block at a time, so a long recording
streams without being loaded whole. :func:`load_wav` is the whole-file reader under its old
name. A bad file raises :class:`~headsync.core.errors.InputError` when the source is made,
before a robot starts moving.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from headsync.controller.audio.base import AudioBlock, ConditionedSource
from headsync.controller.audio.ingest import AudioInfo, AudioReader, read_audio
from headsync.core.rates import SAMPLE_RATE_HZ


def load_wav(path: str | Path, sample_rate: int = SAMPLE_RATE_HZ
             ) -> tuple[np.ndarray, AudioInfo]:
    """Read a whole audio file (any format :func:`~headsync.controller.audio.ingest.read_audio`
    reads) as float32 mono at ``sample_rate``, not conditioned.

    Raises:
        InputError: the file is missing, empty, truncated, not audio or holds no samples.
    """
    return read_audio(path, sample_rate)


class WavSource(ConditionedSource):
    """An audio file (WAV, FLAC, OGG/Opus, MP3) as an audio source.

    Args:
        path: the file (any format :class:`~headsync.controller.audio.ingest.AudioReader`
            reads).
        realtime: pace blocks on the monotonic clock as a microphone would deliver them; else
            yield them as fast as the consumer takes them.
        block_ms: block length (the last block may be shorter).
        dc_block: run the DC blocker of the input conditioning.

    Timestamps: in real time, block k covering samples [s, s+n) has ``t_capture = t0 + s/16000``
    (t0 = ``time.monotonic()`` when the first block is ready) and is yielded once its last
    sample has "arrived", at ``t_capture + n/16000``; so a consumer that is late sees the
    lateness in its measured latency, as with a microphone. As fast as possible,
    ``t_capture = s/16000`` (synthesised from the sample index; not a wall-clock time).

    Raises:
        InputError: at construction for anything the header shows (missing, empty, truncated,
            not audio); while streaming if the file cannot be decoded to its end.
    """

    def __init__(self, path: str | Path, realtime: bool = True, block_ms: float = 10.0,
                 dc_block: bool = True) -> None:
        super().__init__(name=Path(path).name, dc_block=dc_block)
        self.path = Path(path)
        self.reader = AudioReader(path, SAMPLE_RATE_HZ)
        self.info = self.reader.info
        self.realtime = realtime
        self.block_samples = max(1, round(block_ms * SAMPLE_RATE_HZ / 1000.0))
        self.t_start: float | None = None

    @property
    def duration_s(self) -> float:
        """Length of the file as its header states it (an estimate for MP3)."""
        return self.info.duration_s

    def _deliver(self, raw: np.ndarray, t_capture: float, start_sample: int) -> AudioBlock:
        block = super()._deliver(raw, t_capture, start_sample)
        # NaN/inf are replaced while reading (before resampling); count them as the
        # conditioner's own.
        self.stats.nonfinite += self.reader.nonfinite
        return block

    def _raw_blocks(self) -> Iterator[np.ndarray]:
        """The file's 16 kHz samples in blocks of ``block_samples`` (the last may be short)."""
        n = self.block_samples
        pending = np.zeros(0, np.float32)
        for chunk in self.reader.chunks():
            pending = np.concatenate([pending, chunk]) if len(pending) else chunk
            k = 0
            while len(pending) - k >= n:
                yield pending[k:k + n]
                k += n
            pending = pending[k:]
        if len(pending):
            yield pending

    def blocks(self) -> Iterator[AudioBlock]:
        """Yield the file as timestamped blocks, paced in real time if ``realtime``."""
        t0: float | None = None
        self.conditioner.reset()
        start = 0
        for raw in self._raw_blocks():
            if self._closed:
                return
            if t0 is None:
                # After the first decode, so its cost does not make the first block late.
                t0 = time.monotonic() if self.realtime else 0.0
                self.t_start = t0
            t_capture = t0 + start / SAMPLE_RATE_HZ
            if self.realtime:
                wait = t_capture + len(raw) / SAMPLE_RATE_HZ - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            yield self._deliver(raw, t_capture, start)
            start += len(raw)

    def close(self) -> None:
        """Stop the stream and close the file reader."""
        super().close()
        self.reader.close()
