"""Head motion for a synthesised utterance: speech-locked gestures plus unlocked motion.

Calibrated against how people's heads follow their own speech
(models/reference/speech_coupling.json: per clip, angle std 1.8/3.0/3.1 deg and 5 Hz
low-passed velocity std 8/13/7 deg/s for pitch/yaw/roll, block loudness/speed Spearman
+0.27, pauses nearly as lively as speech: velocity std ratio 0.96/0.83/0.84).

Locked to the audio (what a regressor on MFCCs can learn):
- nods (pitch) on pitch accents: 0.5-4 deg, 250-600 ms, minimum-jerk down-and-back shapes,
  often with a small rebound, apex leading or lagging the accent by up to 100 ms; each nod
  carries a little roll and yaw (cross-axis coupling);
- small pitch bobs on unaccented syllable nuclei;
- posture shifts (yaw turns, roll tilts) at phrase starts and yaw shakes at phrase ends;
- movement in pauses: listening nods, glances aside and back, posture shifts;
- a slow posture that follows the voice within speech: the head rises on the louder
  stretches, turns with the timbre and tilts with the loudness slope and F0 (head motion
  and F0 are strongly correlated in Yehia, Kuratate & Vatikiotis-Bateson 2002). The drives
  are taken about their mean over speech and are 0 in pauses, and the gestures are
  balanced the same way (``_speaking_pose``), so the head holds no different pose in
  pauses than in speech.

Not locked (what no regressor can predict, and a post-filter must not remove):
- slow drift per axis (an Ornstein-Uhlenbeck process, smoothed to be differentiable),
- breathing-rate sway, a little 1.5-5 Hz micro-motion and a fainter 5-9 Hz tremor.

Angles are built in degrees and returned in radians as (n, 3) rotation vectors (x pitch,
y yaw, z roll) at 100 Hz. Everything comes from the Generator passed in.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, lfilter, sosfilt
from scipy.spatial.transform import Rotation

from headsync.core.rates import FRAME_RATE_HZ
from headsync.models.corpus.prosody import Prosody
from headsync.models.corpus.speakers import SpeakerStyle

FS = float(FRAME_RATE_HZ)
NOD_DEG = (0.5, 4.0)      # nod amplitude range
NOD_S = (0.25, 0.6)       # nod duration range
MAX_LEAD_S = 0.1          # gestures lead or lag their accent by at most this
# std (pitch, yaw, roll) of the faint 5-9 Hz tremor: people's heads keep about 0.6 % of
# their pitch and yaw angle power (0.3 % of roll) above 5 Hz (speech_coupling reference)
TREMOR_DEG = (0.05, 0.12, 0.04)
LISTEN_MIN_S = 0.6  # pauses at least this long get listening nods and shifts
PAUSE_KINDS = (0.45, 0.3, 0.25)  # shares of pause nods, glances and posture shifts
PAUSE_STEP_S = (0.3, 0.8)  # time from one pause movement to the next
MICRO_AXES = (0.8, 1.0, 0.7)  # roll micro-motion is fainter (less roll power above 5 Hz)


def min_jerk(u: np.ndarray) -> np.ndarray:
    """Minimum-jerk position profile 0 -> 1 for u in [0, 1] (clipped outside)."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u ** 2)


def bump(n: int, centre: float, rise_s: float, fall_s: float) -> tuple[int, np.ndarray]:
    """A 0 -> 1 -> 0 minimum-jerk excursion peaking at frame ``centre``.

    Returns:
        (first frame, values) of the bump, clipped to [0, n).
    """
    start = centre - rise_s * FS
    stop = centre + fall_s * FS
    i0 = max(0, int(np.floor(start)))
    i1 = min(n, int(np.ceil(stop)) + 1)
    if i1 <= i0:
        return i0, np.zeros(0)
    t = np.arange(i0, i1, dtype=float)
    up = min_jerk((t - start) / max(centre - start, 1e-9))
    down = 1.0 - min_jerk((t - centre) / max(stop - centre, 1e-9))
    return i0, np.where(t <= centre, up, down)


def _add(track: np.ndarray, i0: int, values: np.ndarray, scale: float) -> None:
    track[i0:i0 + len(values)] += scale * values


def smooth_ou(n: int, std: float, tau_s: float, rng: np.random.Generator,
              smooth_hz: float = 0.8, warmup_s: float = 20.0) -> np.ndarray:
    """Stationary Ornstein-Uhlenbeck drift, low-passed so that it is smooth (has a velocity).

    A raw OU path is rough (white velocity); real drift is slow and smooth, so the path goes
    through a 2nd-order low-pass. ``std`` is the stationary std after smoothing.
    """
    warm = int(warmup_s * FS)
    a = np.exp(-1.0 / (tau_s * FS))
    sos = butter(2, smooth_hz, fs=FS, output="sos")
    # Exact stationary std of the filtered unit process, from its impulse response.
    impulse = np.zeros(int(12 * tau_s * FS) + 500)
    impulse[0] = np.sqrt(1.0 - a * a)
    unit_std = np.sqrt(np.sum(sosfilt(sos, lfilter([1.0], [1.0, -a], impulse)) ** 2))
    w = rng.standard_normal(n + warm) * np.sqrt(1.0 - a * a)
    x = sosfilt(sos, lfilter([1.0], [1.0, -a], w))[warm:]
    return (std / unit_std) * x


def band_noise(n: int, lo_hz: float, hi_hz: float, rng: np.random.Generator) -> np.ndarray:
    """Unit-std band-limited noise (causal Butterworth band-pass of white noise)."""
    warm = 200
    sos = butter(2, [lo_hz, hi_hz], btype="bandpass", fs=FS, output="sos")
    x = sosfilt(sos, rng.standard_normal(n + warm))[warm:]
    return x / (np.std(x) + 1e-12)


def _activity(prosody: Prosody, pause_activity: float) -> np.ndarray:
    """1 in speech, ``pause_activity`` in pauses, with 300 ms smooth transitions."""
    act = np.where(prosody.active, 1.0, pause_activity)
    k = np.hanning(31)
    k /= k.sum()
    return np.convolve(np.pad(act, 15, mode="edge"), k, mode="valid")


SPEAKING_DB = 30.0  # frames within this of the file's 95th-percentile level are speaking


def speaking(prosody: Prosody) -> np.ndarray:
    """Frames that are speaking as the people's reference counts them (bool, per frame).

    Frames within ``SPEAKING_DB`` of the file's 95th-percentile level (the definition of
    ``speech_coupling.json``): the gaps between words, which ``prosody.active`` bridges, are
    not speaking. The speech-locked pose is balanced over this mask, so that it holds no
    offset between speaking and the rest however short the pauses.
    """
    level = prosody.loudness_db
    return level > np.percentile(level, 95) - SPEAKING_DB


def _speaking_pose(gestures: np.ndarray, prosody: Prosody) -> np.ndarray:
    """The pose shift (n, 3) that gives speech-locked tracks the same mean in speech and pauses.

    Emphasis gestures go one way (nods down, a speaker's turns and tilts to their side) and
    come mostly while speaking, listening nods only in pauses; left alone they would hold
    the head lower (or turned) in speech than in pauses. People gesture about their resting
    pose instead, so the speaking pose sits a little the other way: the returned shift
    follows the smoothed :func:`speaking` mask (300 ms) and is subtracted from the tracks
    (gestures and voice-following posture).
    """
    active = speaking(prosody)
    step = _centred_mean(active.astype(float), 0.3)
    if active.all() or not active.any():
        return np.zeros_like(gestures)
    gap = gestures[active].mean(axis=0) - gestures[~active].mean(axis=0)
    step_gap = float(step[active].mean() - step[~active].mean())
    return step[:, None] * (gap / max(step_gap, 1e-6))[None, :]


VOICE_SMOOTH_S = 0.5  # the voice-following posture averages the voice over +-250 ms
# the posture follows the voice more slowly than the drives change (pitch, yaw, roll): the
# fast share of pitch is the nods', and a quick roll would move roll faster than people do
VOICE_AXIS_SMOOTH_S = (0.6, 0.6, 1.2)
VOICE_FLOOR_DB = 30.0  # loudness below the utterance's speech level that counts as silence
# Typical std of each drive over a corpus file (loudness on a 0..1 scale about its speech
# mean, F0 semitones, timbre dB, loudness slope 1/s): a speaker's follow coefficients are in
# degrees per typical std, so livelier speech moves the head more.
DRIVE_STD = np.array([0.071, 1.45, 1.59, 0.34])


def _centred_mean(x: np.ndarray, seconds: float) -> np.ndarray:
    k = np.hanning(2 * round(seconds * FS / 2) + 3)[1:-1]  # odd length, no zero ends
    k /= k.sum()
    h = len(k) // 2
    return np.convolve(np.pad(x, h, mode="edge"), k, mode="valid")


def _about_speech(x: np.ndarray, active: np.ndarray) -> np.ndarray:
    """``x`` about its mean over the speech frames, 0 in pauses.

    A voice-following posture built from such drives is, on average, the same pose in
    speech and in pauses: people do not hold their head higher (or turned) while they talk
    than while they pause, and a step between the two would teach a regressor to move the
    head whenever speech stops rather than with what is said.
    """
    if not active.any():
        return np.zeros(len(x))
    return np.where(active, x - float(np.mean(x[active])), 0.0)


def voice_drive(prosody: Prosody) -> np.ndarray:
    """Slow tracks of the voice that the voice-following posture is built from.

    Returns:
        (n, 4) drives in units of their typical std (``DRIVE_STD``): loudness relative to
        the utterance's speech level, F0 in semitones, the vowel-band share of the energy in
        dB (what is being said: open vowels against consonants), and the slope of the
        loudness (rising into a stressed stretch, falling out of it). The first three are
        taken about their mean over speech and are 0 in pauses (``_about_speech``), so they
        follow what is said inside phrases without a pose step at every pause. All are
        averaged over a centred 500 ms Hann window, so the audio within a regressor's
        +-250 ms context determines them, and they are nearly uncorrelated at zero lag, so
        each axis can follow its own mix.
    """
    level = prosody.loudness_db
    active = prosody.active
    speech = level[active]
    ref = float(np.median(speech)) if speech.size else float(level.max())
    loud = np.clip((level - (ref - VOICE_FLOOR_DB)) / VOICE_FLOOR_DB, 0.0, 1.3)
    f0 = prosody.f0_hz
    semis = np.zeros(len(f0))
    voiced = f0 > 0
    if voiced.sum() > 1:
        st = 12.0 * np.log2(f0[voiced] / np.median(f0[voiced]))
        semis = np.interp(np.arange(len(f0)), np.flatnonzero(voiced), np.clip(st, -8, 8))
    # outliers (a fricative's band share) are clipped so that one frame cannot swing the head
    timbre = np.clip(_about_speech(prosody.band_db - level, speaking(prosody)), -10.0, 10.0)
    talking = speaking(prosody)
    loud, semis, timbre = (_centred_mean(_about_speech(x, talking), VOICE_SMOOTH_S)
                           for x in (loud, semis, timbre))
    slope = _centred_mean(np.gradient(loud) * FS, VOICE_SMOOTH_S)
    drives = np.stack([loud, semis, timbre, slope], axis=1)
    return drives / DRIVE_STD


def _lead(style: SpeakerStyle, rng: np.random.Generator, extra: float = 0.0) -> float:
    """Gesture-to-accent offset in seconds (positive: gesture first), within +-100 ms."""
    return float(np.clip(rng.normal(style.lead_s + extra, style.lead_jitter_s),
                         -MAX_LEAD_S, MAX_LEAD_S))


class _Posture:
    """Piecewise posture: mean-reverting targets joined by minimum-jerk transitions."""

    RHO = 0.5  # each shift keeps half of the previous offset: postures revert to neutral

    def __init__(self, n: int, std: np.ndarray, rng: np.random.Generator) -> None:
        self.track = np.zeros((n, 3))
        self.level = np.zeros(3)
        self.std = np.asarray(std, dtype=float)
        self.rng = rng

    def shift(self, axis: int, centre: float, dur_s: float, scale: float = 1.0,
              extra: np.ndarray | None = None) -> float:
        """Move ``axis`` to a new level around frame ``centre``; return the change.

        ``extra`` (3,) adds coupled changes on the other axes per unit change of ``axis``.
        """
        target = self.RHO * self.level[axis] + self.rng.normal(
            0.0, scale * self.std[axis] * np.sqrt(1.0 - self.RHO ** 2))
        delta = np.zeros(3)
        delta[axis] = target - self.level[axis]
        if extra is not None:
            delta += extra * delta[axis]
        start = centre - 0.5 * dur_s * FS
        i0 = max(0, int(np.floor(start)))
        t = np.arange(i0, len(self.track), dtype=float)
        self.track[i0:] += min_jerk((t - start) / (dur_s * FS))[:, None] * delta[None, :]
        self.level += delta
        return float(delta[axis])


def generate_motion(prosody: Prosody, style: SpeakerStyle, rng: np.random.Generator
                    ) -> np.ndarray:
    """Head motion (n, 3) in radians for an utterance with the given prosody and speaker.

    Args:
        prosody: events measured from the utterance's audio.
        style: the speaker (fixed across the speaker's files).
        rng: random generator; the motion is a pure function of its state.

    Returns:
        Rotation vectors (rx pitch, ry yaw, rz roll) in radians at 100 Hz, n = prosody frames.
    """
    n = prosody.n_frames
    deg = np.zeros((n, 3))
    ex = style.expressivity
    wp, wy, _wr = style.axis_weights
    weights = np.asarray(style.axis_weights) / np.sum(style.axis_weights)
    posture = _Posture(n, np.asarray(style.posture_deg) * ex, rng)
    # Posture coupling: turning the head drags roll (and a little pitch) with it; raising the
    # head tilts it slightly (signs chosen to match the reference's pooled correlations).
    yaw_coupling = np.array([rng.uniform(0.0, 0.3), 0.0, style.yaw_roll])
    pitch_coupling = np.array([0.0, 0.0, -rng.uniform(0.2, 0.5)])
    coupling = {0: pitch_coupling, 1: yaw_coupling, 2: None}

    def shift_dur() -> float:
        return float(np.clip(style.shift_dur_s * np.exp(rng.normal(0.0, 0.45)), 0.35, 2.5))

    # --- nods on pitch accents, sometimes with a posture shift --------------------------
    for t, s in zip(prosody.accents, prosody.accent_strength, strict=True):
        if rng.random() < style.accent_shift_prob:
            axis = int(rng.choice(3, p=weights))
            posture.shift(axis, t - _lead(style, rng) * FS, shift_dur(), extra=coupling[axis])
        for axis, prob, size, dur_range in (
                (0, 0.25, 0.8 * style.nod_deg * wp, (0.6, 1.3)),
                (1, style.yaw_gesture_prob, style.yaw_gesture_deg, (0.35, 0.8)),
                (2, style.roll_gesture_prob, style.roll_gesture_deg, (0.45, 1.0))):
            if rng.random() < prob:  # raise, turn or tilt and back, apex near the accent
                amp = size * ex * (0.6 + 0.8 * s) * np.exp(rng.normal(0.0, 0.3))
                gdur = rng.uniform(*dur_range)
                i0, shape = bump(n, t - _lead(style, rng) * FS, 0.45 * gdur, 0.55 * gdur)
                # a speaker's emphasis gestures go one way (their habit), so speech
                # predicts them; random signs would average to nothing under MSE
                sign = (1.0, style.yaw_gesture_sign, style.roll_gesture_sign)[axis]
                _add(deg[:, axis], i0, shape, sign * amp)
        if rng.random() > style.nod_prob:
            continue
        amp = style.nod_deg * ex * wp * (0.55 + 0.9 * s) * np.exp(rng.normal(0.0, 0.3))
        amp = float(np.clip(amp, *NOD_DEG))
        dur = float(np.clip(style.nod_dur_s * np.exp(rng.normal(0.0, 0.18)), *NOD_S))
        apex = t - _lead(style, rng) * FS
        sign = 1.0  # nods go down
        rise = dur * rng.uniform(0.35, 0.5)           # down quickly, back more slowly
        i0, shape = bump(n, apex, rise, dur - rise)
        _add(deg[:, 0], i0, shape, sign * amp)
        # Cross-axis coupling: a nod drags a little roll and yaw, slightly delayed.
        j0, bc = bump(n, apex + 2.0, rise, dur - rise)
        _add(deg[:, 2], j0, bc, sign * amp * style.nod_roll * rng.uniform(0.6, 1.4))
        _add(deg[:, 1], j0, bc, sign * amp * style.nod_yaw * rng.uniform(0.6, 1.4))
        if rng.random() < style.rebound_prob:
            rdur = 0.6 * dur
            k0, rb = bump(n, apex + (dur - rise) * FS + 0.45 * rdur * FS, 0.45 * rdur,
                          0.55 * rdur)
            _add(deg[:, 0], k0, rb, -sign * amp * rng.uniform(0.15, 0.35))

    # --- small bobs on the other syllable nuclei -------------------------------------------
    accent_set = set(prosody.accents.tolist())
    for t, s in zip(prosody.nuclei, prosody.nucleus_strength, strict=True):
        if int(t) in accent_set or rng.random() > 0.5:
            continue
        amp = style.syllable_deg * ex * (0.4 + 0.8 * s) * np.exp(rng.normal(0.0, 0.3))
        dur = rng.uniform(0.16, 0.26)
        i0, shape = bump(n, t - _lead(style, rng) * FS, 0.45 * dur, 0.55 * dur)
        _add(deg[:, 0], i0, shape, amp)
        _add(deg[:, 1], i0, shape, amp * 0.4 * rng.normal())
        _add(deg[:, 2], i0, shape, amp * 0.4 * rng.normal())

    # --- posture shifts at phrase starts, shakes and relaxing at phrase ends ---------------
    for a, b in prosody.phrases:
        # Shifts start in the pause and settle as the phrase begins (speakers reorient
        # before they speak).
        onset = a - (_lead(style, rng, 0.05) + 0.15) * FS
        for axis, prob in ((0, 0.5), (1, style.turn_prob), (2, style.tilt_prob)):
            if rng.random() < prob:
                posture.shift(axis, onset, shift_dur(), extra=coupling[axis])
        if rng.random() < style.shake_prob:  # a yaw shake closing the phrase
            f = rng.uniform(1.6, 2.8)
            cycles = rng.choice([1.0, 1.5, 2.0])
            length = cycles / f
            amp = rng.uniform(1.5, 3.5) * wy * ex
            c0 = b - 0.5 * length * FS
            tt = np.arange(max(0, int(c0)), min(n, int(c0 + length * FS) + 1), dtype=float)
            u = (tt - c0) / (length * FS)
            window = np.sin(np.pi * np.clip(u, 0, 1)) ** 2
            deg[tt.astype(int), 1] += amp * window * np.sin(2 * np.pi * f * (tt - c0) / FS)
        if rng.random() < 0.5:  # phrase-final nod, running into the pause
            amp = float(np.clip(style.nod_deg * ex * wp * np.exp(rng.normal(0.0, 0.3)),
                                *NOD_DEG))
            fdur = rng.uniform(0.5, 0.9)
            i0, bb = bump(n, b + 0.1 * FS, 0.4 * fdur, 0.6 * fdur)
            _add(deg[:, 0], i0, bb, amp)
        if rng.random() < 0.3:  # settling back after the phrase
            axis = int(rng.choice(3, p=weights))
            posture.shift(axis, b + 0.3 * FS, shift_dur(), scale=0.5)

    # --- pauses: nods, glances and shifts (people move about as much when they pause) -----
    for a, b in _pauses(prosody, min_s=LISTEN_MIN_S):
        t = a + rng.uniform(0.15, 0.5) * FS
        while t < b - 0.3 * FS:
            kind = rng.choice(3, p=PAUSE_KINDS)
            if kind == 2:
                posture.shift(int(rng.choice(3, p=weights)), t, shift_dur(),
                              scale=style.pause_activity)
            else:
                _pause_gesture(deg, int(t), int(kind), style, rng)
            t += rng.uniform(*PAUSE_STEP_S) * FS

    # --- the voice-following posture ------------------------------------------------------
    follow = np.array([style.loud_follow_deg, style.f0_follow_deg, style.timbre_follow_deg,
                       style.slope_follow_deg])
    voice = ex * voice_drive(prosody) @ follow
    for axis, seconds in enumerate(VOICE_AXIS_SMOOTH_S):
        voice[:, axis] = _centred_mean(voice[:, axis], seconds)
    deg += voice
    # balance everything locked to speech and pauses (posture targets have random signs)
    deg -= _speaking_pose(deg, prosody)
    deg += posture.track

    # --- unlocked: drift, breathing, micro-motion ------------------------------------------
    act = _activity(prosody, style.pause_activity)
    for k in range(3):
        deg[:, k] += smooth_ou(n, style.drift_deg[k], style.drift_tau_s, rng)
        deg[:, k] += MICRO_AXES[k] * style.micro_deg * ex * band_noise(n, 1.5, 5.0, rng) * act
        deg[:, k] += TREMOR_DEG[k] * ex * band_noise(n, 5.0, 9.0, rng) * act
    phase = rng.uniform(0, 2 * np.pi) + np.cumsum(
        2 * np.pi * style.breath_hz * (1.0 + 0.1 * band_noise(n, 0.02, 0.1, rng))) / FS
    deg[:, 0] += style.breath_deg * np.sin(phase)
    deg[:, 2] += 0.3 * style.breath_deg * np.sin(phase + 0.5)
    return deg_to_rotvec(deg)


def _pause_gesture(deg: np.ndarray, t: int, kind: int, style: SpeakerStyle,
                   rng: np.random.Generator) -> None:
    """Add a nod (``kind`` 0) or a glance aside and back (1) centred on frame ``t``.

    Nods go down like a listener's; glances (looking away while thinking) turn either way
    and drag a little roll, as yaw posture shifts do.
    """
    ex = style.expressivity
    wp, wy, _ = style.axis_weights
    if kind == 0:
        dur = rng.uniform(0.35, 0.7)
        i0, bb = bump(len(deg), t, 0.45 * dur, 0.55 * dur)
        _add(deg[:, 0], i0, bb, rng.uniform(1.2, 3.0) * ex * wp)
        return
    dur = rng.uniform(0.4, 0.9)
    amp = rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 2.5) * ex * wy
    i0, bb = bump(len(deg), t, 0.4 * dur, 0.6 * dur)
    _add(deg[:, 1], i0, bb, amp)
    _add(deg[:, 2], i0, bb, amp * style.yaw_roll * 0.5)


def _pauses(prosody: Prosody, min_s: float) -> list[tuple[int, int]]:
    """Silences between (and around) phrases longer than ``min_s``."""
    edges = [0] + [x for ab in prosody.phrases for x in ab] + [prosody.n_frames]
    out = []
    for a, b in zip(edges[0::2], edges[1::2], strict=True):
        if b - a >= min_s * FS:
            out.append((a, b))
    return out


def deg_to_rotvec(deg: np.ndarray) -> np.ndarray:
    """Small-angle composed head rotation (deg per axis) as a rotation vector in radians.

    The three angles are built as rotation-vector components; at these amplitudes (< 15 deg)
    treating them as the rotation vector itself is the natural choice (no Euler order).
    """
    rad = np.deg2rad(deg)
    # Round trip through Rotation to normalise any component beyond pi (never at head angles).
    return Rotation.from_rotvec(rad).as_rotvec()
