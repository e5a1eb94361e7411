"""MFCC cost: streaming (real-time path, 10 ms blocks) and offline (training path).

Times are CPU time of this process (``time.process_time``), median of repeats, so that other
processes sharing the two cores do not inflate them.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from headsync.controller.audio.conditioning import InputConditioner
from headsync.controller.features import StreamingMfcc, mfcc
from headsync.core.rates import SAMPLE_RATE_HZ

REPEATS = 5
STREAM_SECONDS = 10
OFFLINE_SECONDS = 60
# Share of the whole pipeline's 10 ms CPU per second of audio given to the MFCC.
STREAM_TARGET_MS = 3.0
OFFLINE_TARGET_X = 300.0  # headsync predict >= 300x real time, so the MFCC must be far faster


def _audio(seconds: float) -> np.ndarray:
    rng = np.random.default_rng(0)
    return (0.1 * rng.standard_normal(int(seconds * SAMPLE_RATE_HZ))).astype(np.float32)


def _median_cpu(fn) -> float:
    times = []
    for _ in range(REPEATS):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return statistics.median(times)


def run() -> list[dict]:
    x = _audio(STREAM_SECONDS)
    blocks = [x[i : i + 160] for i in range(0, len(x), 160)]

    def stream() -> None:
        stage = StreamingMfcc()
        for b in blocks:
            stage.push(b)
        stage.flush()

    def condition_and_stream() -> None:
        cond, stage = InputConditioner(), StreamingMfcc()
        for b in blocks:
            stage.push(cond.process(b))
        stage.flush()

    stream_ms = 1000 * _median_cpu(stream) / STREAM_SECONDS
    cond_ms = 1000 * _median_cpu(condition_and_stream) / STREAM_SECONDS
    y = _audio(OFFLINE_SECONDS)
    offline_s = _median_cpu(lambda: mfcc(y))
    speed = OFFLINE_SECONDS / max(offline_s, 1e-9)
    return [
        {"group": "features", "name": "streaming MFCC, 10 ms blocks", "value": stream_ms,
         "unit": "ms CPU / s audio", "target": f"<= {STREAM_TARGET_MS}",
         "ok": stream_ms <= STREAM_TARGET_MS,
         "detail": f"median of {REPEATS} x {STREAM_SECONDS} s"},
        {"group": "features", "name": "conditioning + streaming MFCC", "value": cond_ms,
         "unit": "ms CPU / s audio", "target": f"<= {STREAM_TARGET_MS}",
         "ok": cond_ms <= STREAM_TARGET_MS,
         "detail": "NaN/clip check + DC blocker + MFCC, 10 ms blocks"},
        {"group": "features", "name": "offline MFCC", "value": speed, "unit": "x real time",
         "target": f">= {10 * OFFLINE_TARGET_X:g}", "ok": speed >= 10 * OFFLINE_TARGET_X,
         "detail": f"{OFFLINE_SECONDS} s of audio in {1000 * offline_s:.1f} ms CPU"},
    ]
