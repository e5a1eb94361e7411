"""Benchmark of the synthesised corpus: the issue's "at least 60 minutes across at least 10
speakers, generated in <= 10 minutes on this 2-core machine" (2 worker processes).

The full 60-minute, 12-speaker corpus (what ``make train`` generates) is written to a
temporary folder once; a single run is the measurement (it takes tens of seconds, and
repeating it would triple the cost of ``make bench`` for little extra precision).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path


def run() -> list[dict]:
    from models.corpus.generate import generate_corpus

    if shutil.which("espeak-ng") is None:
        return [{"group": "corpus", "name": "60 min / 12 speakers generation", "value": None,
                 "unit": "s", "ok": False, "detail": "espeak-ng not installed"}]
    with tempfile.TemporaryDirectory(prefix="headsync-bench-corpus-") as tmp:
        t0 = time.perf_counter()
        summary = generate_corpus(Path(tmp) / "corpus", minutes=60.0, n_speakers=12, seed=0,
                                  jobs=2)
        seconds = time.perf_counter() - t0
    minutes, speakers = summary["minutes"], summary["speakers"]
    return [
        {"group": "corpus", "name": "60 min / 12 speakers generation (2 jobs)",
         "value": seconds, "unit": "s", "target": "<= 600", "ok": seconds <= 600.0,
         "detail": f"{minutes:.1f} min of audio ({summary['speech_minutes']:.1f} speaking) "
                   f"in {summary['files']} files; {minutes * 60.0 / seconds:.0f}x real time"},
        {"group": "corpus", "name": "corpus size", "value": minutes, "unit": "min",
         "target": ">= 60, >= 10 speakers", "ok": minutes >= 60.0 and speakers >= 10,
         "detail": f"{speakers} speakers"},
    ]
