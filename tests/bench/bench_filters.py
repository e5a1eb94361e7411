"""Classical filters in streaming mode: time per second of 100 Hz motion (median)."""

from __future__ import annotations

from headsync.controller.filters import (
    Identity,
    OneEuroFilter,
    gaussian,
    moving_average,
    savitzky_golay,
)
from headsync.controller.stream import run_stream, split_chunks
from tests.bench.timing import median_seconds
from tests.helpers import head_motion

FILTERS = {
    "mva(35)": lambda: moving_average(35),
    "gaussian(8)": lambda: gaussian(8.0),
    "savgol(31,3)": lambda: savitzky_golay(31, 3),
    "one_euro": OneEuroFilter,
    "none": Identity,
}


def run() -> list[dict]:
    seconds = 60.0
    motion = head_motion(seconds)
    frame_chunks = split_chunks(motion, [1] * len(motion))  # one frame per control tick
    rows = []
    for name, make in FILTERS.items():
        t = median_seconds(lambda make=make: run_stream(make(), frame_chunks), repeats=5)
        rows.append({"group": "filters", "name": f"{name} streaming, 1 frame/push",
                     "value": 1e3 * t / seconds, "unit": "ms per s of motion",
                     "detail": f"median of 5 runs over {seconds:.0f} s"})
        t_off = median_seconds(lambda make=make: make().offline(motion), repeats=5)
        rows.append({"group": "filters", "name": f"{name} offline",
                     "value": 1e3 * t_off / seconds, "unit": "ms per s of motion"})
    return rows
