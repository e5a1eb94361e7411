"""Benchmark of the synthesised corpus: the target "at least 60 minutes across at least 10
speakers, generated in <= 10 minutes on this 2-core machine" (2 worker processes), and how
much of the generated motion any speech -> motion regressor could learn.

The full 60-minute, 12-speaker corpus (what ``make train`` generates) is written to a
temporary folder once; a single run is the measurement (it takes tens of seconds, and
repeating it would triple the cost of ``make bench`` for little extra precision).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

PREDICTABILITY_DRAWS = 60   # motion draws per utterance (same speech, other motion seeds)
PREDICTABILITY_TARGET = 0.2  # share of pitch variance a regressor should be able to explain


def predictability(n_speakers: int = 3, seconds: float = 30.0) -> np.ndarray:
    """The largest share of motion variance per axis that a perfect regressor could explain.

    For one utterance per speaker the motion generator is run ``PREDICTABILITY_DRAWS`` times
    on the same speech (same prosody, same speaker style, other random draws). The mean over
    draws is E[motion | speech, speaker], the best any regressor can predict under MSE; its
    variance over the total variance is the achievable R^2 (1 - the lowest reachable nMSE).
    """
    from headsync.models.corpus import motion, prosody, synth
    from headsync.models.corpus.speakers import make_speakers

    out = []
    for i, style in enumerate(make_speakers(12, seed=0)[:n_speakers]):
        utt = synth.synth_utterance(style, seconds, np.random.default_rng(i))
        pros = prosody.analyse(synth.to_pcm16(utt.audio).astype(np.float32) / 32768.0)
        draws = np.stack([motion.generate_motion(pros, style, np.random.default_rng(10_000 + k))
                          for k in range(PREDICTABILITY_DRAWS)])
        draws -= draws.mean(axis=1, keepdims=True)  # models work about each file's mean pose
        # the mean of N draws still holds 1/N of the per-frame spread: subtract that bias
        bias = draws.var(axis=0, ddof=1).mean(axis=0) / len(draws)
        explained = draws.mean(axis=0).var(axis=0) - bias
        out.append(np.maximum(explained, 0.0) / draws.var(axis=(0, 1)))
    return np.mean(out, axis=0)


def run() -> list[dict]:
    from headsync.models.corpus.generate import generate_corpus

    if shutil.which("espeak-ng") is None:
        return [{"group": "corpus", "name": "60 min / 12 speakers generation", "value": None,
                 "unit": "s", "ok": False, "detail": "espeak-ng not installed"}]
    with tempfile.TemporaryDirectory(prefix="headsync-bench-corpus-") as tmp:
        t0 = time.perf_counter()
        summary = generate_corpus(Path(tmp) / "corpus", minutes=60.0, n_speakers=12, seed=0,
                                  jobs=2)
        seconds = time.perf_counter() - t0
    minutes, speakers = summary["minutes"], summary["speakers"]
    r2 = predictability()
    return [
        {"group": "corpus", "name": "60 min / 12 speakers generation (2 jobs)",
         "value": seconds, "unit": "s", "target": "<= 600", "ok": seconds <= 600.0,
         "detail": f"{minutes:.1f} min of audio ({summary['speech_minutes']:.1f} speaking) "
                   f"in {summary['files']} files; {minutes * 60.0 / seconds:.0f}x real time"},
        {"group": "corpus", "name": "corpus size", "value": minutes, "unit": "min",
         "target": ">= 60, >= 10 speakers", "ok": minutes >= 60.0 and speakers >= 10,
         "detail": f"{speakers} speakers"},
        {"group": "corpus", "name": "learnable share of pitch variance (max R^2)",
         "value": float(r2[0]), "unit": "", "target": f">= {PREDICTABILITY_TARGET}",
         "ok": bool(r2[0] >= PREDICTABILITY_TARGET),
         "detail": f"per axis pitch/yaw/roll {r2[0]:.3f}/{r2[1]:.3f}/{r2[2]:.3f}: E[motion | "
                   f"speech, speaker] over {PREDICTABILITY_DRAWS} motion draws, 3 speakers; "
                   "the lowest nMSE any regressor can reach is 1 - R^2"},
    ]
