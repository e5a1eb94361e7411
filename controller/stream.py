"""The streaming-stage contract shared by every stage of the pipeline.

A stage turns a stream of frames into a stream of frames. ``push`` takes any number of
input frames (rows) and returns whatever output is ready; ``flush`` returns the rest at the
end of the stream. ``latency_frames`` is the stage's algorithmic look-ahead: how many input
frames past a frame the stage must see before that frame's output is final.

Every stage has an offline twin (``offline(x)`` over a whole array); the tests check that
streaming equals offline for any chunking.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Stage(Protocol):
    """A streaming stage: rows in, rows out, with a stated look-ahead."""

    latency_frames: int

    def push(self, chunk: np.ndarray) -> np.ndarray:
        """Consume ``chunk`` (n, d_in) and return the output rows now final (m, d_out)."""
        ...

    def flush(self) -> np.ndarray:
        """Return the remaining output at the end of the stream and reset."""
        ...


def run_stream(stage: Stage, chunks: Iterable[np.ndarray]) -> np.ndarray:
    """Push every chunk through ``stage``, flush, and concatenate the outputs."""
    outputs = [stage.push(np.asarray(c)) for c in chunks]
    outputs.append(stage.flush())
    non_empty = [o for o in outputs if len(o)]
    if not non_empty:
        return outputs[-1]
    return np.concatenate(non_empty, axis=0)


def split_chunks(x: np.ndarray, sizes: Iterable[int]) -> list[np.ndarray]:
    """Cut ``x`` into consecutive chunks of the given sizes (the last takes the rest)."""
    out, start = [], 0
    for size in sizes:
        if start >= len(x):
            break
        out.append(x[start : start + size])
        start += size
    if start < len(x):
        out.append(x[start:])
    return out


class Chain:
    """Stages in series; its look-ahead is the sum of theirs."""

    def __init__(self, stages: list[Stage]) -> None:
        self.stages = stages
        self.latency_frames = sum(s.latency_frames for s in stages)

    def push(self, chunk: np.ndarray) -> np.ndarray:
        for stage in self.stages:
            chunk = stage.push(chunk)
        return chunk

    def flush(self) -> np.ndarray:
        out = None
        for stage in self.stages:
            if out is None:
                out = stage.flush()
            else:
                tail = stage.push(out)
                rest = stage.flush()
                out = np.concatenate([tail, rest], axis=0) if len(tail) or len(rest) else tail
        return out
