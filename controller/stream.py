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

    def offline(self, x: np.ndarray) -> np.ndarray:
        """Process a whole array ``x`` (n, d_in) at once; equals streaming it in any chunks."""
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
        """Feed ``chunk`` through every stage in order and return what the last one emits."""
        for stage in self.stages:
            chunk = stage.push(chunk)
        return chunk

    def flush(self) -> np.ndarray:
        """Flush the stages in order, pushing each one's tail through the ones after it.

        Raises:
            ValueError: if the chain has no stages (there is nothing to flush).
        """
        out: np.ndarray | None = None
        for stage in self.stages:
            if out is None:
                out = stage.flush()
            else:
                tail = stage.push(out)
                rest = stage.flush()
                out = np.concatenate([tail, rest], axis=0) if len(tail) or len(rest) else tail
        if out is None:
            raise ValueError("cannot flush an empty Chain: it has no stages")
        return out

    def offline(self, x: np.ndarray) -> np.ndarray:
        """Run each stage's offline twin over ``x`` in series."""
        for stage in self.stages:
            x = stage.offline(x)
        return x
