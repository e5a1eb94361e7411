"""How head motion follows speech: the measures of ``models/reference/speech_coupling.json``.

That file holds people's numbers measured with these definitions (quoted by each function):
loudness per 10 ms frame, speed of the 5 Hz low-passed motion, both averaged over 250 ms
blocks and rank-correlated per clip; the speaking frames are those within 30 dB of the
clip's 95th-percentile level. :func:`speech_coupling` gives them all for one clip.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable

import numpy as np
from scipy.signal import butter, sosfiltfilt

from headsync.controller.metrics.paper import _pair, hf_power_share
from headsync.core.rates import FRAME_RATE_HZ, HOP_SAMPLES

SPEECH_COUPLING_REFERENCE = "models/reference/speech_coupling.json"
LOWPASS_HZ = 5.0
LOWPASS_ORDER = 4
BLOCK_FRAMES = 25  # 250 ms at 100 Hz
SPEAKING_RANGE_DB = 30.0
SPEAKING_PERCENTILE = 95.0
# A rank or linear correlation of two or three points says nothing: a clip needs at least
# this many blocks (0.75 s) for its correlations to be measured at all.
MIN_CORRELATION_BLOCKS = 3
# Frame levels are floored here before taking dB (digital silence is -200 dB, not -inf).
LEVEL_FLOOR = 1e-10
# A block series whose spread is below these is constant up to rounding (a motionless head
# low-passed gives speeds of 1e-30 deg/s whose ranks are noise): it correlates with nothing.
_STILL_SPEED_DEG_S = 1e-6
_FLAT_RTOL = 1e-6


def stream_frame_loudness(chunks: Iterable[np.ndarray], n_frames: int | None = None,
                          hop: int = HOP_SAMPLES) -> np.ndarray:
    """:func:`frame_loudness` of a signal given in consecutive chunks of any length.

    Only one chunk and the per-frame sums are held, so a long file streams through in
    bounded memory (``headsync evaluate --audio``).

    Args:
        chunks: consecutive blocks of 16 kHz mono float samples.
        n_frames: frames wanted; default ``1 + samples // hop``.
        hop: samples per frame (160: 10 ms at 16 kHz).

    Returns:
        (n_frames,) RMS per frame, in the samples' units (full scale = 1).
    """
    half = hop // 2
    carry = np.zeros(half)  # frame t starts half a frame before sample t * hop
    sums: list[np.ndarray] = []
    total = 0
    for chunk in chunks:
        x = np.asarray(chunk, dtype=np.float64).ravel()
        total += len(x)
        buf = np.concatenate([carry, x])
        full = len(buf) - len(buf) % hop
        sums.append(np.square(buf[:full]).reshape(-1, hop).sum(axis=1))
        carry = buf[full:]
    if len(carry):
        sums.append(np.array([np.square(carry).sum()]))
    squares = np.concatenate(sums) if sums else np.zeros(0)
    want = 1 + total // hop if n_frames is None else int(n_frames)
    out = np.zeros(max(want, 0))
    m = min(len(out), len(squares))
    out[:m] = squares[:m]
    return np.sqrt(out / hop)


def frame_loudness(audio: np.ndarray, n_frames: int | None = None,
                   hop: int = HOP_SAMPLES) -> np.ndarray:
    """Loudness per motion frame: "RMS of the audio in 10 ms frames (one per motion frame)".

    Frame ``t`` is the ``hop`` samples centred on sample ``t * hop`` (samples
    ``t * hop - hop // 2`` .. ``t * hop + hop // 2 - 1``), the project's convention that
    frame t is centred on sample t * 160 (controller/features.py), so loudness frame t and
    motion frame t are the same 10 ms. Samples before the start and past the end count as
    zeros (the features' zero padding); frames past the end of the audio are 0.

    Args:
        audio: 16 kHz mono float samples (1-D).
        n_frames: frames wanted, normally the motion's length; default ``1 + len // hop``,
            the number of feature (and predicted motion) frames of the audio.
        hop: samples per frame (160: 10 ms at 16 kHz).

    Returns:
        (n_frames,) RMS per frame.

    Raises:
        ValueError: the audio is not one channel.
    """
    x = np.asarray(audio)
    if x.ndim == 2 and x.shape[1] == 1:
        x = x[:, 0]
    if x.ndim != 1:
        raise ValueError(f"audio of shape {x.shape}: expected mono samples (1-D)")
    return stream_frame_loudness([x], n_frames, hop)


def frame_level_db(loudness: np.ndarray) -> np.ndarray:
    """Frame levels in dB full scale, ``20 log10(RMS)``, floored at ``LEVEL_FLOOR``."""
    return 20.0 * np.log10(np.maximum(np.asarray(loudness, dtype=float), LEVEL_FLOOR))


def speaking_mask(loudness: np.ndarray, range_db: float = SPEAKING_RANGE_DB,
                  percentile: float = SPEAKING_PERCENTILE) -> np.ndarray:
    """Speaking frames: "10 ms frames within 30 dB of the clip's 95th-percentile frame level".

    A frame speaks when its level (:func:`frame_level_db` of :func:`frame_loudness`) is at
    least the clip's 95th-percentile level minus 30 dB, so the threshold follows the clip's
    own loudness, not an absolute one. An all-silent clip has every frame at the floor and
    so every frame "speaking" (it then has no pause).

    Returns:
        Boolean mask, one per frame.
    """
    level = frame_level_db(loudness)
    if not level.size:
        return np.zeros(0, dtype=bool)
    return level >= np.percentile(level, percentile) - range_db


@functools.lru_cache(maxsize=8)
def _lowpass_sos(fs: float, cutoff_hz: float, order: int) -> np.ndarray:
    return butter(order, cutoff_hz, btype="low", fs=fs, output="sos")


def _angles_deg(motion: np.ndarray) -> np.ndarray:
    """(n, d) rotation-vector components in radians as degrees (pitch=rx, yaw=ry, roll=rz)."""
    x = np.asarray(motion, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"motion of shape {x.shape}: expected (frames, axes)")
    if not np.all(np.isfinite(x)):
        raise ValueError("the motion holds NaN or infinite values")
    return np.degrees(x)


def lowpass_angles_deg(motion: np.ndarray, fs: float = FRAME_RATE_HZ,
                       cutoff_hz: float = LOWPASS_HZ, order: int = LOWPASS_ORDER
                       ) -> np.ndarray:
    """The motion as angles per axis (deg), its mean removed, "low-passed at 5 Hz (4th-order
    Butterworth, zero phase)".

    Rotation vectors (rad) become degrees per axis (pitch = rx, yaw = ry, roll = rz), the
    clip's mean pose is removed, and each axis is filtered forward and backward with
    ``sosfiltfilt`` (so no delay; the padding is shortened for clips under 16 frames).
    """
    deg = _angles_deg(motion)
    deg = deg - deg.mean(axis=0) if len(deg) else deg
    if len(deg) < 2:
        return deg
    sos = _lowpass_sos(float(fs), float(cutoff_hz), int(order))
    padlen = min(3 * (2 * len(sos) + 1), len(deg) - 1)  # scipy's default when long enough
    return sosfiltfilt(sos, deg, axis=0, padlen=padlen)


def angular_velocity_deg_s(motion: np.ndarray, fs: float = FRAME_RATE_HZ) -> np.ndarray:
    """Per-axis angular velocity (deg/s) of the 5 Hz low-passed motion, one row per frame.

    Central differences (``np.gradient``) of :func:`lowpass_angles_deg`, so row t is the
    velocity at frame t, aligned with loudness frame t. A motion under two frames has 0.
    """
    deg = lowpass_angles_deg(motion, fs)
    if len(deg) < 2:
        return np.zeros_like(deg)
    return np.gradient(deg, axis=0) * fs


def motion_speed_deg_s(motion: np.ndarray, fs: float = FRAME_RATE_HZ) -> np.ndarray:
    """Speed: "norm of the angular velocity of the motion low-passed at 5 Hz (4th-order
    Butterworth, zero phase), deg/s", one value per frame (:func:`angular_velocity_deg_s`)."""
    return np.linalg.norm(angular_velocity_deg_s(motion, fs), axis=1)


def block_means(x: np.ndarray, block: int = BLOCK_FRAMES) -> np.ndarray:
    """Means over "consecutive 250 ms blocks (25 frames)"; a trailing partial block is dropped.

    Args:
        x: per-frame values, (n,) or (n, ...).
        block: frames per block.

    Returns:
        (n // block, ...) block means; empty when x is shorter than one block.
    """
    if block < 1:
        raise ValueError(f"block of {block} frames: must be >= 1")
    x = np.asarray(x, dtype=float)
    m = len(x) // block
    return x[:m * block].reshape(m, block, *x.shape[1:]).mean(axis=1)


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n, ties given their average rank (as ``scipy.stats.rankdata``)."""
    order = np.argsort(x, kind="mergesort")
    sorted_x = x[order]
    first = np.r_[True, sorted_x[1:] != sorted_x[:-1]]
    group = np.cumsum(first) - 1
    bounds = np.r_[np.flatnonzero(first), len(x)]
    ranks = np.empty(len(x))
    ranks[order] = 0.5 * (bounds[group] + bounds[group + 1] + 1)
    return ranks


def _flat(x: np.ndarray, atol: float) -> bool:
    return bool(np.ptp(x) <= atol + _FLAT_RTOL * np.abs(x).max())


def _block_correlation(a: np.ndarray, b: np.ndarray, *, rank: bool, atol_a: float = 0.0,
                       atol_b: float = 0.0) -> float:
    """Pearson (or with ``rank`` Spearman) correlation of two block series.

    NaN under ``MIN_CORRELATION_BLOCKS`` blocks (too short to measure); 0.0 when either
    series is constant (within ``atol`` plus ``_FLAT_RTOL`` of its level): a constant has no
    correlation with anything, and counts as no coupling.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if len(a) != len(b):
        raise ValueError(f"{len(a)} and {len(b)} blocks: the series differ in length")
    if len(a) < MIN_CORRELATION_BLOCKS:
        return float("nan")
    if _flat(a, atol_a) or _flat(b, atol_b):
        return 0.0
    if rank:
        a, b = _ranks(a), _ranks(b)
    a = a - a.mean()
    b = b - b.mean()
    return float(np.clip(np.dot(a, b) / np.sqrt(np.dot(a, a) * np.dot(b, b)), -1.0, 1.0))


def loudness_speed_corr(loudness: np.ndarray, motion: np.ndarray, fs: float = FRAME_RATE_HZ
                        ) -> float:
    """"Spearman rank correlation of block loudness with block speed, per clip".

    Block loudness is the 250 ms :func:`block_means` of :func:`frame_loudness` (linear RMS;
    a rank correlation is the same for dB), block speed those of :func:`motion_speed_deg_s`.
    Positive when the head moves faster while the voice is louder.

    Args:
        loudness: (n,) frame loudness (:func:`frame_loudness` with ``n_frames = n``).
        motion: (n, 3) rotation vectors (rad) at ``fs``.

    Returns:
        In [-1, 1]; 0.0 for a motionless head or constant loudness (no correlation); NaN
        for a clip of fewer than ``MIN_CORRELATION_BLOCKS`` blocks (under 0.75 s).

    Raises:
        ValueError: loudness and motion differ in length.
    """
    loudness = np.asarray(loudness, dtype=float).ravel()
    if len(loudness) != len(motion):
        raise ValueError(f"{len(loudness)} loudness frames and {len(motion)} motion frames: "
                         "expected one loudness frame per motion frame")
    return _block_correlation(block_means(loudness), block_means(motion_speed_deg_s(motion, fs)),
                              rank=True, atol_b=_STILL_SPEED_DEG_S)


def speed_envelope_corr(reference: np.ndarray, prediction: np.ndarray,
                        fs: float = FRAME_RATE_HZ) -> float:
    """"Pearson correlation of the predicted motion's block speed with the real person's
    block speed for the same speech, per clip".

    Block speed: 250 ms :func:`block_means` of :func:`motion_speed_deg_s`. A motion compared
    with itself gives 1.0; the reference file quotes about 0.02 for another clip's motion.

    Returns:
        In [-1, 1]; 0.0 when either head is motionless (no correlation); NaN under
        ``MIN_CORRELATION_BLOCKS`` blocks.

    Raises:
        ValueError: the two motions differ in shape.
    """
    ref, pred = _pair(reference, prediction)
    return _block_correlation(block_means(motion_speed_deg_s(ref, fs)),
                              block_means(motion_speed_deg_s(pred, fs)), rank=False,
                              atol_a=_STILL_SPEED_DEG_S, atol_b=_STILL_SPEED_DEG_S)


def _std_ratio(num: np.ndarray, den: np.ndarray) -> list[float]:
    """Per-axis std(num) / std(den); NaN where either has under two frames or den is still."""
    if len(num) < 2 or len(den) < 2:
        return [float("nan")] * num.shape[1]
    s_num, s_den = num.std(axis=0), den.std(axis=0)
    out = np.full(num.shape[1], np.nan)
    np.divide(s_num, s_den, out=out, where=s_den > 0)
    return out.tolist()


def motion_statistics(motion: np.ndarray, speaking: np.ndarray, fs: float = FRAME_RATE_HZ
                      ) -> dict[str, list[float]]:
    """Per-clip motion statistics per axis (pitch, yaw, roll), as the people's in
    speech_coupling.json:

    - ``angle_std_deg``: std of the angle (deg) over the clip, its mean pose removed;
    - ``velocity_std_deg_s``: std of the angular velocity of the 5 Hz low-passed motion
      (:func:`angular_velocity_deg_s`), deg/s;
    - ``pause_over_speaking_velocity_std``: that velocity's std over pause frames divided
      by its std over speaking frames (``speaking``); NaN when the clip has fewer than two
      pause or speaking frames, or the head is still while speaking;
    - ``power_share_above_5hz_percent``: :func:`hf_power_share` of each axis, in percent.

    Args:
        motion: (n, d) rotation vectors (rad) at ``fs``.
        speaking: (n,) speaking mask (:func:`speaking_mask`).

    Raises:
        ValueError: the mask's length is not the motion's.
    """
    deg = _angles_deg(motion)
    speaking = np.asarray(speaking, dtype=bool).ravel()
    if len(speaking) != len(deg):
        raise ValueError(f"speaking mask of {len(speaking)} frames for {len(deg)} motion "
                         "frames")
    vel = angular_velocity_deg_s(motion, fs)
    return {
        "angle_std_deg": deg.std(axis=0).tolist() if len(deg) else [float("nan")] * deg.shape[1],
        "velocity_std_deg_s": vel.std(axis=0).tolist() if len(vel) else
        [float("nan")] * deg.shape[1],
        "pause_over_speaking_velocity_std": _std_ratio(vel[~speaking], vel[speaking]),
        "power_share_above_5hz_percent": [100.0 * hf_power_share(deg[:, k], fs)
                                          if len(deg) > 1 else 0.0
                                          for k in range(deg.shape[1])],
    }


def speech_coupling_from_loudness(loudness: np.ndarray, motion: np.ndarray,
                                  fs: float = FRAME_RATE_HZ) -> dict:
    """:func:`speech_coupling` from the frame loudness (one value per motion frame).

    Raises:
        ValueError: loudness and motion differ in length, or the motion is not finite.
    """
    loudness = np.asarray(loudness, dtype=float).ravel()
    if len(loudness) != len(motion):
        raise ValueError(f"{len(loudness)} loudness frames and {len(motion)} motion frames: "
                         "expected one loudness frame per motion frame")
    speaking = speaking_mask(loudness)
    return {
        "frames": len(loudness),
        "blocks": len(loudness) // BLOCK_FRAMES,
        "speaking_share": float(speaking.mean()) if len(speaking) else float("nan"),
        "loudness_speed_corr": loudness_speed_corr(loudness, motion, fs),
        **motion_statistics(motion, speaking, fs),
    }


def speech_coupling(audio: np.ndarray, motion: np.ndarray, fs: float = FRAME_RATE_HZ) -> dict:
    """How one clip's head motion follows its speech, as models/reference/speech_coupling.json
    measures it for people.

    Loudness is :func:`frame_loudness` (one 10 ms RMS per motion frame), speed
    :func:`motion_speed_deg_s` (5 Hz low-passed), both averaged over 250 ms blocks;
    speaking frames are those within 30 dB of the clip's 95th-percentile level.

    Args:
        audio: the clip's 16 kHz mono float samples (as ``read_conditioned`` gives them).
        motion: (n, 3) rotation vectors (rad) at ``fs`` for that audio, frame t at t / fs.

    Returns:
        ``frames``, ``blocks``, ``speaking_share`` (share of speaking frames),
        ``loudness_speed_corr`` (:func:`loudness_speed_corr`: 0.0 for a motionless head,
        NaN under three blocks), and per axis [pitch, yaw, roll] the
        :func:`motion_statistics`: ``angle_std_deg``, ``velocity_std_deg_s``,
        ``pause_over_speaking_velocity_std`` (NaN for a clip without pauses) and
        ``power_share_above_5hz_percent``.

    Raises:
        ValueError: audio not mono, or motion not finite.
    """
    return speech_coupling_from_loudness(frame_loudness(audio, len(motion)), motion, fs)
