"""Denoising on test motion with people's high-frequency content, not only the corpus's.

The synthesised corpus moves more smoothly than people: its share of angle power above 2 Hz
is a third to two thirds of the real reference's (``models/reference/head_motion_stats.json``;
the corpus section of the report). A post-filter tuned on it could smooth real, faster
motion away. So
the denoising comparison (``evaluate.denoising``) is repeated on the clean test motion with
its band above 2 Hz raised, per axis, until that share is the reference's: the same noise,
the same filters, the best moving average and Gaussian searched again on this motion.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from headsync.core.rates import FRAME_RATE_HZ
from headsync.models.corpus.calibrate import REFERENCE_PATH, load_reference, motion_stats

CUT_HZ = 2.0     # the band raised: above this (the reference's "above 2 Hz" share) ...
RAMP_HZ = 1.0    # ... with a raised-cosine ramp this wide, centred on the cut (no ringing)
_ITERATIONS = 20  # the share converges to 1e-6 relative in about 12
_PAD_FRAMES = 300  # 3 s of reflected motion at each end: the FFT's wrap-around lands there


def sharpen(motion: np.ndarray, gains: np.ndarray, fs: float = FRAME_RATE_HZ) -> np.ndarray:
    """``motion`` (n, 3) with its spectrum above :data:`CUT_HZ` scaled by ``gains`` (3,).

    Each end is extended by point reflection about its last frame (as ``filtfilt`` pads), so
    the motion continues without a jump or a kink and the raised band adds nothing there;
    below ``CUT_HZ - RAMP_HZ / 2`` the motion is unchanged.
    """
    x = np.asarray(motion, dtype=float)
    pad = min(len(x) - 1, _PAD_FRAMES)
    ext = np.concatenate([2.0 * x[0] - x[pad:0:-1], x, 2.0 * x[-1] - x[-2:-pad - 2:-1]])
    spec = np.fft.rfft(ext, axis=0)
    f = np.fft.rfftfreq(len(ext), 1.0 / fs)
    ramp = np.clip((f - (CUT_HZ - RAMP_HZ / 2)) / RAMP_HZ, 0.0, 1.0)
    ramp = 0.5 - 0.5 * np.cos(np.pi * ramp)
    spec *= 1.0 + (np.asarray(gains, dtype=float)[None, :] - 1.0) * ramp[:, None]
    return np.fft.irfft(spec, n=len(ext), axis=0)[pad:pad + len(x)]


def share_above_2hz(motions: list[np.ndarray]) -> np.ndarray:
    """Per-axis share of angle power above 2 Hz, as the reference statistics measure it."""
    return np.asarray(motion_stats(motions)["angle_band"]["fraction_above_2hz"])


def gains_for_share(motions: list[np.ndarray], target: np.ndarray) -> np.ndarray:
    """Per-axis gains of :func:`sharpen` that give the motions ``target`` share above 2 Hz."""
    target = np.asarray(target, dtype=float)
    gains = np.ones(3)
    for _ in range(_ITERATIONS):
        share = share_above_2hz([sharpen(m, gains) for m in motions])
        gains *= np.sqrt(target / np.maximum(share, 1e-12))
    return gains


def sharper_test_motion(motions: list[np.ndarray], reference_path: str | Path = REFERENCE_PATH
                        ) -> tuple[list[np.ndarray], dict[str, Any]]:
    """The clean test motions sharpened to the reference's share of power above 2 Hz.

    Returns:
        The sharpened motions, and a record: ``share_corpus`` and ``share_reference`` (per
        axis, above 2 Hz) and the ``gains`` used.
    """
    reference = load_reference(reference_path)
    target = np.asarray(reference["sources"]["pooled"]["rotvec"]["angle_band"]
                        ["fraction_above_2hz"], dtype=float)
    gains = gains_for_share(motions, target)
    return ([sharpen(m, gains) for m in motions],
            {"share_corpus": share_above_2hz(motions).tolist(),
             "share_reference": target.tolist(), "gains": gains.tolist()})
