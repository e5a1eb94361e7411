"""Speakers of the synthesised corpus: a voice and a head-motion style each.

A speaker's parameters are drawn once from the corpus seed and stay fixed across all of the
speaker's files, so that speaker-disjoint splits test generalisation to a new person's style
(the paper's splits are speaker-disjoint too). Voices come from three engines: espeak-ng
variants, and flite and festival voices built from recordings of people. The motion ranges
are set so that the per-file statistics of the generated motion land near people's
(models/reference/speech_coupling.json: amplitude, velocity, loudness/speed coupling, calm
but not frozen pauses), while individual speakers differ in expressivity, preferred axes
and gesture rate as people do.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

ESPEAK_NG, FLITE, FESTIVAL = "espeak-ng", "flite", "festival"  # the speech engines

# espeak-ng English voices (all ship with the Debian package) and voice variants. Variants
# change formants, pitch and breathiness; combining both gives clearly different voices.
VOICE_BASES = ("en-us", "en-gb", "en-gb-x-rp", "en-gb-scotland", "en-029", "en-gb-x-gbclan",
               "en-gb-x-gbcwmd")
MALE_VARIANTS = ("m1", "m2", "m3", "m4", "m5", "m6", "m7")
FEMALE_VARIANTS = ("f1", "f2", "f3", "f4")
# Voices recorded from people (diphones, clustergen and HTS models of real speakers; Debian
# packages flite, festival, festvox-kallpc16k, festvox-kdlpc16k, festvox-us-slt-hts). They
# sound less like a formant synthesiser than any espeak-ng variant, so a model trained on
# them is nearer to real voices. Grouped by the person recorded: kal and slt are each in
# both engines. flite's kal (8 kHz) and awb_time (a talking clock) are left out; the
# bandwidth of telephone speech is the augmentation's business.
PAIRED_VOICES = (((FLITE, "kal16"), (FESTIVAL, "kal_diphone")),
                 ((FLITE, "slt"), (FESTIVAL, "cmu_us_slt_arctic_hts")))
SINGLE_VOICES = ((FLITE, "awb"), (FLITE, "rms"), (FESTIVAL, "ked_diphone"))
WARP_RANGE = (0.92, 1.08)  # vocal-tract and pitch scaling of the recorded voices (resampling)


@dataclass(frozen=True)
class SpeakerStyle:
    """Voice and motion style of one synthetic speaker (angles in degrees, times in seconds).

    Attributes:
        name: speaker id, also the folder name in the corpus.
        voice: the engine's voice: an espeak-ng voice with variant (``en-gb+f2``), a flite
            voice (``slt``) or a festival voice (``ked_diphone``).
        rate_wpm: speaking rate (espeak ``-s``; the other engines stretch durations to it).
        pitch: base pitch 0..99 (espeak ``-p``; 50 is the voice's own F0 elsewhere).
        pitch_range_pct: intonation range in percent (SSML prosody range; festival's
            diphone voices scale their F0 spread by it, the others keep theirs).
        word_gap: extra gap between words in 10 ms units (espeak ``-g``; espeak-ng only).
        gain: peak level of the speech, fraction of full scale.
        noise_dbfs: level of the background noise floor (so silence is not digital zero).
        words_per_phrase: mean phrase length in words.
        pause_s: mean pause between phrases (phrase boundaries are >= 0.2 s).
        listen_prob: chance that a phrase is followed by a long "listening" silence.
        expressivity: overall gesture amplitude scale.
        nod_prob: chance that a pitch accent gets a nod (gesture rate).
        nod_deg: median nod amplitude before expressivity.
        nod_dur_s: median nod duration.
        rebound_prob: chance that a nod has a small opposite rebound.
        lead_s: mean time by which gestures lead (+) or lag (-) their accent.
        lead_jitter_s: spread of that offset per gesture.
        axis_weights: gesture amplitude weights for pitch, yaw, roll.
        yaw_gesture_prob: chance that a pitch accent gets a yaw turn-and-back gesture.
        yaw_gesture_deg: median amplitude of those yaw gestures.
        roll_gesture_prob: chance that a pitch accent gets a roll tilt-and-back gesture.
        roll_gesture_deg: median amplitude of those roll gestures.
        shake_prob: chance of a yaw shake at a phrase end.
        turn_prob: chance of a yaw re-orientation at a phrase start.
        tilt_prob: chance of a roll tilt at a phrase start.
        posture_deg: stationary std of posture shifts per axis (pitch, yaw, roll).
        shift_dur_s: median duration of a posture shift.
        accent_shift_prob: chance that a pitch accent also starts a posture shift.
        yaw_roll: roll carried by a yaw posture shift, per unit of yaw (signed).
        nod_roll: roll carried by a nod, per unit of pitch (signed).
        nod_yaw: yaw carried by a nod, per unit of pitch (signed).
        syllable_deg: small pitch bob on unaccented syllable nuclei.
        drift_deg: stationary std of the slow drift per axis.
        drift_tau_s: time constant of the drift (Ornstein-Uhlenbeck).
        breath_hz: breathing rate.
        breath_deg: breathing sway amplitude (pitch).
        pause_activity: scale of gesture and jitter activity in pauses relative to speech.
        micro_deg: std of the small 1.5-5 Hz micro-motion while speaking.
        yaw_gesture_sign, roll_gesture_sign: the direction (+1/-1) of the speaker's yaw
            and roll emphasis gestures.
        loud_follow_deg, f0_follow_deg, timbre_follow_deg, slope_follow_deg: posture
            change (pitch, yaw, roll) per typical std of the voice's slow loudness, F0,
            timbre and loudness slope (``motion.voice_drive``).
        engine: the speech engine (``ESPEAK_NG``, ``FLITE`` or ``FESTIVAL``).
        warp: frequency scale applied to the engine's audio by resampling (pitch and
            formants together, as a longer or shorter vocal tract); 1 for espeak-ng, whose
            variants vary the voice already.
    """

    name: str
    voice: str
    rate_wpm: int
    pitch: int
    pitch_range_pct: int
    word_gap: int
    gain: float
    noise_dbfs: float
    words_per_phrase: float
    pause_s: float
    listen_prob: float
    expressivity: float
    nod_prob: float
    nod_deg: float
    nod_dur_s: float
    rebound_prob: float
    lead_s: float
    lead_jitter_s: float
    axis_weights: tuple[float, float, float]
    yaw_gesture_prob: float
    yaw_gesture_deg: float
    roll_gesture_prob: float
    roll_gesture_deg: float
    shake_prob: float
    turn_prob: float
    tilt_prob: float
    posture_deg: tuple[float, float, float]
    shift_dur_s: float
    accent_shift_prob: float
    yaw_roll: float
    nod_roll: float
    nod_yaw: float
    syllable_deg: float
    drift_deg: tuple[float, float, float]
    drift_tau_s: float
    breath_hz: float
    breath_deg: float
    pause_activity: float
    micro_deg: float
    yaw_gesture_sign: float
    roll_gesture_sign: float
    loud_follow_deg: tuple[float, float, float]
    f0_follow_deg: tuple[float, float, float]
    timbre_follow_deg: tuple[float, float, float]
    slope_follow_deg: tuple[float, float, float]
    engine: str = ESPEAK_NG
    warp: float = 1.0

    def to_dict(self) -> dict:
        """Plain JSON-ready dict (tuples become lists)."""
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict) -> SpeakerStyle:
        """Inverse of :meth:`to_dict` (fields with defaults may be missing: older corpora)."""
        kwargs = {f.name: data[f.name] for f in dataclasses.fields(cls)
                  if f.name in data or f.default is dataclasses.MISSING}
        for key in ("axis_weights", "drift_deg", "posture_deg", "loud_follow_deg",
                    "f0_follow_deg", "timbre_follow_deg", "slope_follow_deg"):
            kwargs[key] = tuple(float(v) for v in kwargs[key])
        return cls(**kwargs)


def _espeak_voices(n: int, rng: np.random.Generator) -> list[str]:
    """``n`` distinct espeak-ng voice+variant combinations: bases round-robin, a third female."""
    if n > len(VOICE_BASES) * (len(MALE_VARIANTS) + len(FEMALE_VARIANTS)):
        raise ValueError(f"at most {len(VOICE_BASES) * 11} distinct voices are available")
    bases = [VOICE_BASES[i] for i in rng.permutation(len(VOICE_BASES))]
    male = [MALE_VARIANTS[i] for i in rng.permutation(len(MALE_VARIANTS))]
    female = [FEMALE_VARIANTS[i] for i in rng.permutation(len(FEMALE_VARIANTS))]
    voices: list[str] = []
    i = 0
    while len(voices) < n:
        k = len(voices)
        variants = female if k % 3 == 1 else male
        voice = f"{bases[i % len(bases)]}+{variants[(i // 3) % len(variants)]}"
        if voice not in voices:
            voices.append(voice)
        i += 1
    return voices


def _recorded_voices(rng: np.random.Generator) -> list[tuple[str, str]]:
    """The flite and festival voices as (engine, voice) in the order speakers get them.

    The voices of the two people recorded in both engines come first, so that both land in
    the training split; the validation and test speakers, which come last, get voices of
    people no other speaker shares.
    """
    paired = [v for i in rng.permutation(len(PAIRED_VOICES))
              for v in (PAIRED_VOICES[i] if rng.random() < 0.5 else PAIRED_VOICES[i][::-1])]
    single = [SINGLE_VOICES[i] for i in rng.permutation(len(SINGLE_VOICES))]
    return paired + single


def _voices(n: int, rng: np.random.Generator) -> list[tuple[str, str, float]]:
    """``n`` distinct voices as (engine, voice, warp).

    Every second speaker (spk02, spk04, ...) gets a flite or festival voice while there are
    some left, so that each split of :func:`make_splits` hears both kinds; the others, and
    all beyond, get espeak-ng voices. The espeak-ng voices are drawn first, as they were
    before there were other engines: the first speaker of a seed (the demo sample's) keeps
    its voice.
    """
    n_other = min(len(PAIRED_VOICES) * 2 + len(SINGLE_VOICES), n // 2)
    espeak = iter(_espeak_voices(n - n_other, rng))
    others = _recorded_voices(rng)
    warps = [round(float(rng.uniform(*WARP_RANGE)), 3) for _ in others]
    voices: list[tuple[str, str, float]] = []
    for i in range(n):
        k = i // 2
        if i % 2 == 1 and k < n_other:
            voices.append((*others[k], warps[k]))
        else:
            voices.append((ESPEAK_NG, next(espeak), 1.0))
    return voices


def _xyz(values: Iterable[float]) -> tuple[float, float, float]:
    """The three per-axis values (pitch, yaw, roll) of ``values`` as a tuple.

    Raises:
        ValueError: ``values`` does not hold exactly three numbers.
    """
    pitch, yaw, roll = values
    return pitch, yaw, roll


def _follow(pitch: float, yaw: float, roll: float) -> dict[str, tuple[float, float, float]]:
    """Voice-following coefficients from the per-axis amplitudes (degrees per drive std).

    Louder: the head comes up (pitch < 0 is up). Yaw follows the timbre, roll a mix of the
    loudness slope, loudness and F0. The signs are shared, so the habit carries over to new
    speakers, and the mixes give about the reference's cross-axis correlations.
    """
    def r(v: float) -> float:
        return round(float(v), 4)

    return {"loud_follow_deg": (r(-pitch), r(0.2 * yaw), r(0.3 * roll)),
            "f0_follow_deg": (r(-0.5 * pitch), 0.0, r(0.65 * roll)),
            "timbre_follow_deg": (0.0, r(yaw), 0.0),
            "slope_follow_deg": (0.0, 0.0, r(0.4 * roll))}


def make_speakers(n: int, seed: int) -> list[SpeakerStyle]:
    """Draw ``n`` speakers deterministically from ``seed``.

    Args:
        n: number of speakers (>= 1).
        seed: corpus seed; the same seed gives the same speakers.

    Returns:
        Speakers named ``spk01``, ``spk02``, ... with distinct voices.
    """
    voices = _voices(n, np.random.default_rng(np.random.SeedSequence([seed, 7001])))
    speakers = []
    for i in range(n):
        rng = np.random.default_rng(np.random.SeedSequence([seed, 7002, i]))
        u = rng.uniform
        # Preferred axes: each speaker leans on one or two axes (weights average about 1).
        weights = rng.dirichlet([4.0, 4.0, 4.0]) * 3.0
        weights = 0.55 + 0.45 * weights
        drift_scale = u(0.8, 1.25)
        ex_post = u(0.85, 1.15)
        speakers.append(SpeakerStyle(
            name=f"spk{i + 1:02d}",
            engine=voices[i][0],
            voice=voices[i][1],
            warp=voices[i][2],
            rate_wpm=int(rng.integers(135, 186)),
            pitch=int(rng.integers(30, 71)),
            pitch_range_pct=int(rng.integers(70, 171)),
            word_gap=int(rng.integers(0, 4)),
            gain=round(float(u(0.45, 0.9)), 4),
            noise_dbfs=round(float(u(-68.0, -56.0)), 2),
            words_per_phrase=round(float(u(5.0, 10.0)), 3),
            pause_s=round(float(u(0.4, 0.9)), 4),
            listen_prob=round(float(u(0.12, 0.25)), 4),
            expressivity=round(float(np.exp(rng.normal(0.0, 0.2))), 4),
            nod_prob=round(float(u(0.65, 0.8)), 4),
            nod_deg=round(float(u(0.9, 1.3)), 4),
            nod_dur_s=round(float(u(0.45, 0.6)), 4),
            rebound_prob=round(float(u(0.3, 0.7)), 4),
            lead_s=round(float(u(-0.04, 0.08)), 4),
            lead_jitter_s=round(float(u(0.02, 0.04)), 4),
            axis_weights=_xyz(round(float(w), 4) for w in weights),
            yaw_gesture_prob=round(float(u(0.3, 0.6)), 4),
            yaw_gesture_deg=round(float(weights[1] * u(2.2, 3.5)), 4),
            roll_gesture_prob=round(float(u(0.2, 0.4)), 4),
            roll_gesture_deg=round(float(weights[2] * u(1.2, 2.0)), 4),
            shake_prob=round(float(u(0.3, 0.6)), 4),
            turn_prob=round(float(u(0.35, 0.7)), 4),
            tilt_prob=round(float(u(0.35, 0.7)), 4),
            posture_deg=_xyz(round(float(ex_post * w * u(lo, hi)), 4)
                             for w, (lo, hi) in zip(weights, ((1.0, 1.4), (1.5, 2.1),
                                                              (1.0, 1.4)), strict=True)),
            shift_dur_s=round(float(u(0.7, 1.1)), 4),
            accent_shift_prob=round(float(u(0.15, 0.35)), 4),
            yaw_roll=round(float(u(-0.9, -0.3)), 4),
            nod_roll=round(float(rng.choice([-1.0, 1.0], p=[0.2, 0.8]) * u(0.3, 0.55)), 4),
            nod_yaw=round(float(rng.choice([-1.0, 1.0]) * u(0.05, 0.2)), 4),
            syllable_deg=round(float(u(0.2, 0.4)), 4),
            drift_deg=_xyz(round(float(drift_scale * u(lo, hi)), 4)
                           for lo, hi in ((0.6, 0.9), (1.1, 1.75), (1.6, 2.4))),
            drift_tau_s=round(float(u(2.0, 5.0)), 4),
            breath_hz=round(float(u(0.2, 0.33)), 4),
            breath_deg=round(float(u(0.2, 0.5)), 4),
            pause_activity=round(float(u(0.85, 1.0)), 4),
            micro_deg=round(float(u(0.14, 0.22)), 4),
            yaw_gesture_sign=float(rng.choice([-1.0, 1.0])),
            roll_gesture_sign=float(rng.choice([-1.0, 1.0])),
            **_follow(u(0.8, 1.4), u(1.3, 2.0), u(2.2, 3.3)),
        ))
    return speakers


def make_splits(names: list[str]) -> dict[str, list[str]]:
    """Speaker-disjoint splits: about 2/3 train, 1/6 validation, 1/6 test (12 -> 8/2/2).

    With fewer than three speakers the validation split (and for one speaker the test
    split) is empty; training tools then fall back to what is there.
    """
    n = len(names)
    if n == 1:
        return {"train": list(names), "val": [], "test": []}
    if n == 2:
        return {"train": [names[0]], "val": [], "test": [names[1]]}
    n_test = max(1, round(n / 6))
    n_val = max(1, round(n / 6))
    n_train = n - n_val - n_test
    return {"train": list(names[:n_train]), "val": list(names[n_train:n_train + n_val]),
            "test": list(names[n_train + n_val:])}
