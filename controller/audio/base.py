"""The audio-source interface: 16 kHz mono float32 blocks with capture timestamps.

Every source (microphone, WAV file, text-to-speech) yields :class:`AudioBlock` objects from
``blocks()``. ``t_capture`` is on the ``time.monotonic()`` clock, so the runtime can measure
latency as "time a servo target is written minus capture time of the audio at that frame's
centre": the capture time of sample ``i`` of a block is ``t_capture + (i - start_sample) / 16000``.
Sources count what they had to repair (see :class:`SourceStats`); none of them raises from
deep inside numpy on bad audio.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from headsync.controller.audio.conditioning import InputConditioner
from headsync.core.rates import SAMPLE_RATE_HZ


@dataclass(frozen=True)
class AudioBlock:
    """A block of audio as the pipeline sees it.

    Attributes:
        samples: float32 1-D mono samples at 16 kHz, nominally in [-1, 1].
        t_capture: ``time.monotonic()`` seconds at which the first sample was captured.
        start_sample: index of the first sample in the stream (0 at the stream start).
    """

    samples: np.ndarray
    t_capture: float
    start_sample: int

    @property
    def n(self) -> int:
        """Number of samples in the block."""
        return len(self.samples)

    @property
    def end_sample(self) -> int:
        """Stream index one past the block's last sample."""
        return self.start_sample + len(self.samples)

    @property
    def duration_s(self) -> float:
        """Length of the block in seconds at 16 kHz."""
        return len(self.samples) / SAMPLE_RATE_HZ


@dataclass
class SourceStats:
    """What a source delivered and what it had to repair.

    Attributes:
        blocks: blocks yielded.
        samples: samples yielded (16 kHz), including zero-filled dropouts.
        overflows: capture overflows reported by the audio device (samples lost in the driver).
        dropouts: samples lost because the consumer fell behind (the bounded queue was full);
            they are replaced by zeros so sample indices and timestamps stay true.
        nonfinite: NaN or infinite samples replaced by 0.
        clipped: samples at or beyond full scale (clipping in the recording).
        untimed_blocks: microphone blocks without a usable ADC timestamp (arrival time used).
    """

    blocks: int = 0
    samples: int = 0
    overflows: int = 0
    dropouts: int = 0
    nonfinite: int = 0
    clipped: int = 0
    untimed_blocks: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict (for JSON and status lines)."""
        return dataclasses.asdict(self)


@runtime_checkable
class AudioSource(Protocol):
    """Anything that yields timestamped 16 kHz mono blocks."""

    sample_rate: int
    stats: SourceStats

    def blocks(self) -> Iterator[AudioBlock]:
        """Yield blocks until the source ends (end of file) or is closed."""
        ...

    def close(self) -> None:
        """Release the device or files; ``blocks()`` then ends. Safe to call twice."""
        ...


class ConditionedSource:
    """Shared plumbing: the input conditioner, the counters, ``with`` support.

    Subclasses produce raw 16 kHz float blocks and pass each through :meth:`_deliver`.
    """

    sample_rate: int = SAMPLE_RATE_HZ

    def __init__(self, name: str, dc_block: bool = True) -> None:
        self.name = name
        self.stats = SourceStats()
        self.conditioner = InputConditioner(name=name, dc_block=dc_block)
        self._closed = False

    def _deliver(self, raw: np.ndarray, t_capture: float, start_sample: int) -> AudioBlock:
        samples = self.conditioner.process(raw)
        self.stats.blocks += 1
        self.stats.samples += len(samples)
        self.stats.nonfinite = self.conditioner.nonfinite
        self.stats.clipped = self.conditioner.clipped
        return AudioBlock(samples, t_capture, start_sample)

    def blocks(self) -> Iterator[AudioBlock]:  # pragma: no cover - overridden
        """Yield conditioned 16 kHz blocks until the source ends or is closed."""
        raise NotImplementedError

    def close(self) -> None:
        """Stop the source: a running :meth:`blocks` ends at its next block."""
        self._closed = True

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has been called."""
        return self._closed

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __iter__(self) -> Iterator[AudioBlock]:
        return self.blocks()
