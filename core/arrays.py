"""Overlapping row views of a flat array, for the stages that stack frames or windows."""

from __future__ import annotations

import numpy as np


def overlapping_rows(flat: np.ndarray, count: int, width: int, step: int) -> np.ndarray:
    """A read-only (count, width) view of a contiguous 1-D array: row i is
    ``flat[i * step : i * step + width]``.

    What ``sliding_window_view(flat, width)[::step][:count]`` gives, built by the ndarray
    constructor: about 2 us instead of 25, which matters for the few-row views a live
    pipeline builds 50 times a second (low-latency mode).

    Raises:
        ValueError: ``flat`` is not a contiguous 1-D array, or the rows run past its end.
    """
    if flat.ndim != 1 or not flat.flags.c_contiguous:
        raise ValueError(f"overlapping_rows needs a contiguous 1-D array, got shape {flat.shape}")
    if count < 0 or (count > 0 and (count - 1) * step + width > len(flat)):
        raise ValueError(f"{count} rows of {width} every {step} run past {len(flat)} values")
    item = flat.itemsize
    view = np.ndarray((count, width), flat.dtype, flat, 0, (step * item, item))
    view.flags.writeable = False
    return view
