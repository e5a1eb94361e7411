"""Gesture sampler: give the head a speaker's spread, which a regressor's mean lacks.

Why: a regressor trained on mean squared error predicts the *mean* head motion given the
speech. People's heads also drift, and make gestures whose timing and direction are their
own; the mean of those is about zero, so a regressor alone moves the head a third to a half
as much as a person. This stage gives the variance back, per axis:

- ``mean_gain``: the filtered mean motion is scaled (global-variance compensation), which
  keeps its speech-locked timing (nods on accents, calmer in pauses);
- drift: smooth, slowly wandering rotation (white noise through two one-pole low-passes of
  time constant ``drift_tau_s``), ``drift_deg`` std per axis, for the spread that is slower
  than the speech;
- gestures: band-limited motion (white noise through a ``band_hz`` FIR band-pass) whose
  amplitude follows the regressor's second output, the predicted motion activity (the
  head's speed, deg/s), ``gesture_deg`` std at the corpus's mean activity.

The processes have unit variance by construction and start at rest (the sway grows in over
about a second, so a stream does not start with a jump); the gains are fitted
in training (``models/training/gestures.py``) so that the output has the spread and the speed
of the corpus's motion on validation speakers (in the regressor's card, key ``gestures``).
The output is a pure function of the input, the seed and the activity: streaming (any
chunking) and :meth:`offline` give the same frames, and the stage adds no look-ahead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from headsync.core.errors import InputError
from headsync.core.one_pole import one_pole
from headsync.core.rates import FRAME_RATE_HZ

FIR_TAPS = 201  # 2 s of band-pass: sharp enough to keep > 5 Hz power below 0.1 %
GENERATE_FRAMES = 512  # unit processes are made ahead this many frames at a time
_AXES = 3


@dataclass(frozen=True)
class GestureParams:
    """The fitted gains of one regressor (its card's ``gestures`` table)."""

    mean_gain: tuple[float, float, float]  # the filtered mean motion is scaled by this
    drift_deg: tuple[float, float, float]
    drift_tau_s: float
    gesture_deg: tuple[float, float, float]
    band_hz: tuple[float, float]
    activity_mean: float  # mean predicted activity (deg/s) on validation speech

    @classmethod
    def from_card(cls, table: Any, path: Path | str) -> GestureParams:
        """Read and check a card's ``gestures`` table; errors name the card and key."""
        def numbers(key: str, n: int) -> list[float]:
            value = table.get(key) if isinstance(table, dict) else None
            vals = value if isinstance(value, list) else [value]
            good = [float(v) for v in vals if isinstance(v, (int, float))
                    and not isinstance(v, bool) and math.isfinite(v) and v >= 0]
            if len(vals) != n or len(good) != n:
                raise InputError(f"{path}: card key gestures.{key} must be {n} number(s) "
                                 f">= 0, got {value!r}")
            return good

        lo, hi = numbers("band_hz", 2)
        if not 0 < lo < hi < FRAME_RATE_HZ / 2:
            raise InputError(f"{path}: card key gestures.band_hz must be 0 < low < high < "
                             f"{FRAME_RATE_HZ / 2:g}, got {[lo, hi]}")
        tau = numbers("drift_tau_s", 1)[0]
        mean = numbers("activity_mean", 1)[0]
        if tau <= 0 or mean <= 0:
            raise InputError(f"{path}: card keys gestures.drift_tau_s and activity_mean must "
                             f"be > 0, got {tau} and {mean}")
        drift, gesture = numbers("drift_deg", _AXES), numbers("gesture_deg", _AXES)
        gain = numbers("mean_gain", _AXES)
        return cls(mean_gain=(gain[0], gain[1], gain[2]),
                   drift_deg=(drift[0], drift[1], drift[2]), drift_tau_s=tau,
                   gesture_deg=(gesture[0], gesture[1], gesture[2]), band_hz=(lo, hi),
                   activity_mean=mean)

    def to_card(self) -> dict[str, Any]:
        """The card's ``gestures`` table."""
        return {"mean_gain": list(self.mean_gain), "drift_deg": list(self.drift_deg),
                "drift_tau_s": self.drift_tau_s, "gesture_deg": list(self.gesture_deg),
                "band_hz": list(self.band_hz), "activity_mean": self.activity_mean}


def band_pass_taps(band_hz: tuple[float, float], taps: int = FIR_TAPS,
                   fs: float = FRAME_RATE_HZ) -> np.ndarray:
    """Hann-windowed sinc band-pass, scaled so that unit white noise comes out unit std."""
    n = np.arange(taps) - (taps - 1) / 2
    lo, hi = (2.0 * f / fs for f in band_hz)
    h = (hi * np.sinc(hi * n) - lo * np.sinc(lo * n)) * np.hanning(taps)
    return h / np.sqrt(np.sum(h ** 2))


def drift_pole(tau_s: float, fs: float = FRAME_RATE_HZ) -> float:
    """Pole of each of the drift's two one-pole stages."""
    return math.exp(-1.0 / (tau_s * fs))


def drift_unit_gain(pole: float) -> float:
    """Input gain that makes two cascaded one-poles of ``pole`` output unit std white noise."""
    # The cascade's impulse response is (k + 1) pole^k; its energy in closed form.
    a2 = pole * pole
    return math.sqrt((1.0 - a2) ** 3 / (1.0 + a2))


class GestureSampler:
    """Streaming stage: ``push(motion, activity)`` -> ``mean_gain * motion`` + samples.

    ``motion`` (m, 3) is the filtered mean motion (rotation vectors, rad), ``activity`` (m,)
    the regressor's predicted activity for the same frames (deg/s).

    Args:
        params: the fitted gains (from the regressor card).
        seed: the random seed; the same seed and activity give the same motion.
        scale: how much of the fitted compensation to apply: 1 = all of it (the fitted
            spread), 0 = none (the mean motion as it is, no samples).
    """

    latency_frames = 0

    def __init__(self, params: GestureParams, seed: int = 0, scale: float = 1.0) -> None:
        self.params = params
        self.seed = seed
        self.scale = scale
        self._taps = band_pass_taps(params.band_hz)[::-1].copy()  # for correlation order
        self._pole = drift_pole(params.drift_tau_s)
        self._gain_in = drift_unit_gain(self._pole)
        self._mean_gain = 1.0 + (np.asarray(params.mean_gain) - 1.0) * scale
        self._drift_deg = np.asarray(params.drift_deg) * scale
        self._gesture_deg = np.asarray(params.gesture_deg) * scale / params.activity_mean
        self.reset()

    def reset(self) -> None:
        """Start a new stream: the same seed again, both processes at rest."""
        self._rng = np.random.default_rng(self.seed)
        # At rest, not drawn stationary: a stream starts with the head where the mean puts
        # it, and the sway grows in over about a second, instead of a jump of a few degrees
        # to a random pose at the first frame.
        self._history = np.zeros((FIR_TAPS - 1, _AXES))
        self._stage1 = np.zeros(_AXES)
        self._stage2 = np.zeros(_AXES)
        self._ready = np.zeros((0, 2 * _AXES))  # drift (3) and band (3) made ahead

    def _generate(self, m: int) -> None:
        """Append the next ``m`` frames of both unit processes to the ready buffer."""
        white = self._rng.standard_normal((m, 2 * _AXES))
        band_in = np.concatenate([self._history, white[:, :_AXES]])
        band = np.stack([np.convolve(band_in[:, k], self._taps, mode="valid")
                         for k in range(_AXES)], axis=1)
        self._history = band_in[-(FIR_TAPS - 1):]
        s1 = one_pole(white[:, _AXES:] * self._gain_in, self._pole, self._stage1)
        s2 = one_pole(s1, self._pole, self._stage2)
        self._stage1, self._stage2 = s1[-1].copy(), s2[-1].copy()
        self._ready = np.concatenate([self._ready, np.hstack([s2, band])])

    def push(self, motion: np.ndarray, activity: np.ndarray) -> np.ndarray:
        """The next ``len(activity)`` frames: the scaled motion plus the samples (rad)."""
        a = np.asarray(activity, dtype=np.float64).reshape(-1)
        m = len(a)
        x = np.asarray(motion, dtype=np.float64).reshape(m, _AXES)
        if m == 0:
            return np.zeros((0, _AXES))
        # The processes do not depend on the input, so they are made ahead in fixed blocks:
        # a live run's 2-frame pushes only slice them (and the frames are the same whatever
        # the chunking, since the blocks are).
        while len(self._ready) < m:
            self._generate(GENERATE_FRAMES)
        unit, self._ready = self._ready[:m], self._ready[m:]
        deg = unit[:, :_AXES] * self._drift_deg
        deg += unit[:, _AXES:] * (np.maximum(a, 0.0)[:, None] * self._gesture_deg)
        return x * self._mean_gain + np.deg2rad(deg)

    def flush(self) -> np.ndarray:
        """End of the stream: nothing is held back; reset for the next one."""
        self.reset()
        return np.zeros((0, _AXES))

    def offline(self, motion: np.ndarray, activity: np.ndarray) -> np.ndarray:
        """The offline twin: a whole track from a fresh stream."""
        twin = GestureSampler(self.params, self.seed, self.scale)
        return twin.push(motion, activity)


__all__ = ["GestureParams", "GestureSampler", "band_pass_taps", "drift_pole",
           "drift_unit_gain"]
