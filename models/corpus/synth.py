"""Speech for the synthesised corpus: sentences from a small grammar, spoken by espeak-ng,
flite or festival.

An utterance is a sequence of phrases (one synthesiser call each, so their timing is known)
separated by pauses of at least 200 ms, with longer "listening" silences now and then, on a
faint noise floor. Everything is drawn from a numpy Generator, so an utterance is a pure
function of its seed; the engines are deterministic for a given text, voice and settings.
"""

from __future__ import annotations

import io
import logging
import shutil
import subprocess
import wave
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from headsync.controller.audio.ingest import read_audio
from headsync.core.errors import InputError, RuntimeFailure
from headsync.core.rates import FRAME_RATE_HZ, HOP_SAMPLES, SAMPLE_RATE_HZ
from headsync.models.corpus.speakers import ESPEAK_NG, FESTIVAL, FLITE, SpeakerStyle

log = logging.getLogger(__name__)

ESPEAK = "espeak-ng"
# the Debian packages each engine needs (festival's voices are packages of their own)
DEBIAN_PACKAGES = {ESPEAK_NG: ("espeak-ng",), FLITE: ("flite",),
                   FESTIVAL: ("festival", "festvox-kallpc16k", "festvox-kdlpc16k",
                              "festvox-us-slt-hts")}
ENGINE_RATE_WPM = 170.0  # about the speaking rate of the flite and festival voices
# Mean F0 (Hz) of the voices whose F0 target can be set; the others (flite's rms, the HTS
# voice) keep their own F0, and their speaker's warp moves it.
VOICE_F0_HZ = {"kal16": 95.0, "awb": 120.0, "slt": 164.0, "kal_diphone": 105.0,
               "ked_diphone": 105.0}
MIN_PAUSE_S = 0.2  # shortest pause between phrases: a phrase boundary

# --- a tiny grammar ----------------------------------------------------------------------

NAMES = ("Anna", "David", "Maria", "Thomas", "Sarah", "Peter", "Laura", "James", "Emma",
         "Robert", "Nina", "Oliver", "Clara", "Martin", "Sophie", "Daniel")
NOUNS = ("house", "garden", "river", "teacher", "problem", "answer", "city", "window",
         "letter", "company", "morning", "music", "project", "kitchen", "doctor", "market",
         "train", "picture", "question", "computer", "weekend", "village", "island", "robot",
         "meeting", "story", "mountain", "street", "student", "engine", "forest", "camera",
         "holiday", "office", "idea", "bicycle", "museum", "evening", "paper", "journey",
         "bridge", "festival", "neighbour", "library", "experiment", "concert", "machine",
         "season", "harbour", "report")
VERBS_T = ("found", "built", "painted", "visited", "explained", "changed", "moved", "opened",
           "watched", "repaired", "described", "remembered", "followed", "discovered",
           "finished", "carried", "noticed", "designed", "bought", "cleaned", "tested",
           "planned", "liked", "missed", "measured", "shared")
VERBS_I = ("arrived", "stopped", "laughed", "waited", "started", "disappeared", "worked",
           "travelled", "agreed", "listened", "returned", "improved", "happened", "slept")
ADJECTIVES = ("old", "new", "small", "enormous", "quiet", "bright", "strange", "famous",
              "beautiful", "difficult", "simple", "expensive", "wooden", "modern", "little",
              "wonderful", "empty", "busy", "careful", "different", "important", "green",
              "terrible", "lovely", "ancient", "local")
ADVERBS = ("quickly", "slowly", "finally", "suddenly", "carefully", "really", "actually",
           "honestly", "probably", "certainly", "usually", "almost", "nearly", "happily")
PLACES = ("in the garden", "near the station", "at the office", "on the island",
          "by the river", "in the city", "after the meeting", "during the summer",
          "before lunch", "at the market", "on the bridge", "in the kitchen",
          "behind the museum", "across the street", "under the old bridge")
TIMES = ("yesterday", "last week", "this morning", "every day", "on Monday", "in the evening",
         "a few years ago", "last summer", "tomorrow", "right now", "once again")
OPENERS = ("Well", "So", "You know", "Actually", "I mean", "Honestly", "Of course", "Anyway",
           "Right", "And then", "But", "Now")
LINKS = ("and", "but", "because", "so", "although", "while", "when", "until")
STANCES = ("I think that", "I am sure that", "she said that", "he told me that",
           "we noticed that", "it seems that", "they believe that", "I heard that")


def _pick(rng: np.random.Generator, items: tuple[str, ...]) -> str:
    return items[int(rng.integers(len(items)))]


def _noun_phrase(rng: np.random.Generator) -> str:
    if rng.random() < 0.2:
        return _pick(rng, NAMES)
    det = _pick(rng, ("the", "the", "a", "my", "our", "this", "that", "their"))
    adj = f"{_pick(rng, ADJECTIVES)} " if rng.random() < 0.5 else ""
    noun = _pick(rng, NOUNS)
    if det == "a" and (adj or noun)[0] in "aeiou":
        det = "an"
    return f"{det} {adj}{noun}"


def _clause(rng: np.random.Generator) -> str:
    subject = _noun_phrase(rng)
    r = rng.random()
    if r < 0.55:
        core = f"{subject} {_pick(rng, VERBS_T)} {_noun_phrase(rng)}"
    elif r < 0.8:
        core = f"{subject} {_pick(rng, VERBS_I)}"
    else:
        core = f"{subject} {_pick(rng, ('was', 'seemed', 'looked', 'became'))} " \
               f"{_pick(rng, ('very ', 'quite ', 'rather ', ''))}{_pick(rng, ADJECTIVES)}"
    if rng.random() < 0.3:
        core = f"{core} {_pick(rng, ADVERBS)}"
    if rng.random() < 0.4:
        core = f"{core} {_pick(rng, PLACES)}"
    if rng.random() < 0.25:
        core = f"{core} {_pick(rng, TIMES)}"
    return core


def make_phrase(rng: np.random.Generator, words_mean: float) -> str:
    """One spoken phrase (a sentence, sometimes a question), about ``words_mean`` words.

    Args:
        rng: random generator (the phrase is a pure function of its state).
        words_mean: mean number of words; actual lengths vary from 2 to about 3x this.

    Returns:
        The sentence text with punctuation (commas give espeak-ng short intra-phrase pauses).
    """
    target = max(2, int(rng.poisson(words_mean)))
    kind = rng.random()
    if kind < 0.08:  # short reactions, as in conversation
        return _pick(rng, ("Yes, exactly.", "No, not really.", "Oh, I see.", "Right.",
                           "That is true.", "Really?", "Absolutely.", "I do not know.",
                           "Maybe, maybe not.", "Good question."))
    question = rng.random() < 0.15
    parts: list[str] = []
    if question:
        parts.append(_pick(rng, ("did you know that", "is it true that", "do you think")))
    else:
        if rng.random() < 0.3:
            parts.append(_pick(rng, OPENERS) + ",")
        if rng.random() < 0.25:
            parts.append(_pick(rng, STANCES))
    parts.append(_clause(rng))
    n_words = sum(len(p.split()) for p in parts)
    while n_words < target:
        clause = f"{_pick(rng, LINKS)} {_clause(rng)}"
        if rng.random() < 0.5:
            parts[-1] += ","
        parts.append(clause)
        n_words += len(clause.split())
    text = " ".join(parts)
    end = "?" if question else "!" if rng.random() < 0.05 else "."
    return text[0].upper() + text[1:] + end


# --- the engines ---------------------------------------------------------------------------

def missing_engines(engines: set[str]) -> list[str]:
    """The Debian packages to install for those of ``engines`` whose program is missing."""
    return [pkg for engine in sorted(engines) if shutil.which(engine) is None
            for pkg in DEBIAN_PACKAGES[engine]]


def _run_engine(cmd: list[str], engine: str, voice: str, stdin: bytes | None = None
                ) -> np.ndarray:
    """Run a synthesiser that writes a WAV to stdout; return float32 samples at 16 kHz.

    Raises:
        RuntimeFailure: the program is missing, fails or writes no readable WAV.
    """
    if shutil.which(cmd[0]) is None:
        raise RuntimeFailure(f"{engine} is not installed (Debian: apt-get install "
                             f"{' '.join(DEBIAN_PACKAGES[engine])})")
    proc = subprocess.run(cmd, input=stdin, capture_output=True, check=False)
    if proc.returncode != 0 or not proc.stdout:
        raise RuntimeFailure(f"{engine} failed ({proc.returncode}) for voice {voice}: "
                             f"{proc.stderr.decode(errors='replace').strip()[-300:]} "
                             f"(Debian: apt-get install {' '.join(DEBIAN_PACKAGES[engine])})")
    # A WAV on a pipe may have no true sizes (espeak-ng cannot seek back); the ingest reads
    # it to its end and converts any rate (22.05, 32 kHz) to 16 kHz as it converts any file.
    try:
        samples, _ = read_audio(io.BytesIO(proc.stdout), name=f"{engine} ({voice})",
                                log_level=logging.DEBUG)
    except InputError as exc:
        raise RuntimeFailure(f"{engine} did not return a readable WAV stream: {exc}") from None
    return samples


def espeak(text: str, voice: str, rate_wpm: int, pitch: int, pitch_range_pct: int,
           word_gap: int) -> np.ndarray:
    """Speak ``text`` with espeak-ng; return float32 samples at 16 kHz.

    Raises:
        RuntimeFailure: espeak-ng is missing or fails.
    """
    ssml = f'<speak><prosody range="{pitch_range_pct}%">{escape(text)}</prosody></speak>'
    cmd = [ESPEAK, "-v", voice, "-s", str(rate_wpm), "-p", str(pitch), "-g", str(word_gap),
           "-m", "-z", "--stdout", ssml]
    return _run_engine(cmd, ESPEAK_NG, voice)


def _f0_target(voice: str, pitch: int) -> float | None:
    """Mean F0 for espeak-style ``pitch`` 0..99 (50: the voice's own; +-20: +-4 semitones)."""
    base = VOICE_F0_HZ.get(voice)
    return None if base is None else base * 2.0 ** ((pitch - 50) / 60.0)


def flite(text: str, voice: str, rate_wpm: int, pitch: int) -> np.ndarray:
    """Speak ``text`` with flite (durations stretched to ``rate_wpm``); 16 kHz float32.

    Raises:
        RuntimeFailure: flite is missing or fails.
    """
    cmd = [FLITE, "-voice", voice, "--setf", f"duration_stretch={ENGINE_RATE_WPM / rate_wpm:.3f}"]
    f0 = _f0_target(voice, pitch)
    if f0 is not None:
        cmd += ["--setf", f"int_f0_target_mean={f0:.1f}"]
    return _run_engine([*cmd, "-t", text, "-o", "/dev/stdout"], FLITE, voice)


def festival(text: str, voice: str, rate_wpm: int, pitch: int, pitch_range_pct: int
             ) -> np.ndarray:
    """Speak ``text`` with a festival voice (rate, and F0 where the voice takes targets).

    Raises:
        RuntimeFailure: festival or the voice is missing, or synthesis fails.
    """
    quoted = text.replace("\\", " ").replace('"', " ")
    lines = [f"(voice_{voice})",
             f"(Parameter.set 'Duration_Stretch {ENGINE_RATE_WPM / rate_wpm:.3f})"]
    f0 = _f0_target(voice, pitch)
    if f0 is not None:  # the diphone voices' linear-regression F0 model takes a target
        lines.append(f"(set! int_lr_params '((target_f0_mean {f0:.1f}) (target_f0_std "
                     f"{0.14 * f0 * pitch_range_pct / 100:.1f}) (model_f0_mean 170) "
                     "(model_f0_std 34)))")
    if voice.endswith("_hts"):  # HTS voices predict their own durations: set the speed
        lines.append("(set! hts_engine_params (append hts_engine_params "
                     f'(list (list "-r" {rate_wpm / ENGINE_RATE_WPM:.3f}))))')
    lines.append(f'(utt.save.wave (utt.synth (Utterance Text "{quoted}")) "-" \'riff)')
    script = "\n".join(lines) + "\n"
    return _run_engine([FESTIVAL, "--pipe"], FESTIVAL, voice, stdin=script.encode())


def warp(audio: np.ndarray, factor: float) -> np.ndarray:
    """Scale all frequencies by ``factor`` (pitch and formants; duration by 1/factor).

    Played at the same rate, a resampled voice sounds like a speaker with a shorter
    (``factor`` > 1) or longer vocal tract: one more voice from each recorded one.
    """
    if abs(factor - 1.0) < 1e-3:
        return audio
    from scipy.signal import resample_poly

    down = 200
    up = round(down / factor)
    return resample_poly(audio, up, down).astype(np.float32)


def speak(text: str, style: SpeakerStyle, rate_wpm: int, pitch: int, pitch_range_pct: int
          ) -> np.ndarray:
    """Speak ``text`` with the speaker's engine and voice; 16 kHz float32 samples.

    Raises:
        RuntimeFailure: the engine is missing or fails.
        InputError: the speaker names an engine that does not exist.
    """
    if style.engine == ESPEAK_NG:
        audio = espeak(text, style.voice, rate_wpm, pitch, pitch_range_pct, style.word_gap)
    elif style.engine == FLITE:
        audio = flite(text, style.voice, rate_wpm, pitch)
    elif style.engine == FESTIVAL:
        audio = festival(text, style.voice, rate_wpm, pitch, pitch_range_pct)
    else:
        raise InputError(f"speaker {style.name}: unknown speech engine {style.engine!r} "
                         f"(known: {', '.join(DEBIAN_PACKAGES)})")
    return warp(audio, style.warp)


def _trim(audio: np.ndarray, rel_db: float = -45.0, margin_s: float = 0.02) -> np.ndarray:
    """Cut the engine's leading and trailing silence (so our pauses are what we insert)."""
    hop = HOP_SAMPLES
    n = len(audio) // hop
    if n == 0:
        return audio
    rms = np.sqrt(np.mean(audio[:n * hop].reshape(n, hop) ** 2, axis=1) + 1e-12)
    on = np.flatnonzero(20 * np.log10(rms / rms.max()) > rel_db)
    if on.size == 0:
        return audio[:0]
    margin = int(margin_s * SAMPLE_RATE_HZ)
    start = max(0, on[0] * hop - margin)
    stop = min(len(audio), (on[-1] + 1) * hop + margin)
    return audio[start:stop]


# --- utterances ------------------------------------------------------------------------------

@dataclass
class Utterance:
    """A synthesised file: 16 kHz audio, its phrases and a 100 Hz voice-activity track.

    Attributes:
        audio: float32 samples at 16 kHz in [-1, 1].
        phrases: (start_s, end_s, text) of each spoken phrase.
        vad: uint8 per motion frame (n_frames = 1 + len(audio) // 160): 1 while speaking.
    """

    audio: np.ndarray
    phrases: list[tuple[float, float, str]]
    vad: np.ndarray

    @property
    def duration_s(self) -> float:
        """Length of the audio in seconds."""
        return len(self.audio) / SAMPLE_RATE_HZ

    @property
    def n_frames(self) -> int:
        """Number of 100 Hz frames over the audio (frame 0 at sample 0)."""
        return 1 + len(self.audio) // HOP_SAMPLES


def _pause_s(style: SpeakerStyle, rng: np.random.Generator) -> float:
    if rng.random() < style.listen_prob:
        return float(rng.uniform(1.5, 4.5))  # "listening": the other person talks
    return MIN_PAUSE_S + float(rng.gamma(2.0, max(style.pause_s - MIN_PAUSE_S, 0.05) / 2.0))


def speech_activity(audio: np.ndarray, phrases: list[tuple[float, float, str]],
                    n_frames: int, close_gap_s: float = 0.15) -> np.ndarray:
    """Voice activity per 100 Hz frame from the known phrase spans and the energy inside.

    Inside each phrase, frames whose 30 ms energy is within 35 dB of the phrase peak count as
    speaking; gaps shorter than ``close_gap_s`` (stop closures, word gaps) are closed, as a
    voice-activity detector with hangover would. Everything outside phrases is silence.
    """
    vad = np.zeros(n_frames, dtype=np.uint8)
    win = int(0.03 * SAMPLE_RATE_HZ)
    for start_s, end_s, _ in phrases:
        f0 = int(np.ceil(start_s * FRAME_RATE_HZ))
        f1 = min(n_frames, int(np.floor(end_s * FRAME_RATE_HZ)) + 1)
        if f1 <= f0:
            continue
        centres = np.arange(f0, f1) * HOP_SAMPLES
        energy = np.array([np.mean(audio[max(0, c - win // 2):c + win // 2] ** 2) + 1e-12
                           for c in centres])
        active = 10 * np.log10(energy / energy.max()) > -35.0
        idx = np.flatnonzero(active)
        if idx.size == 0:
            continue
        seg = np.zeros(f1 - f0, dtype=bool)
        seg[idx[0]:idx[-1] + 1] = True
        gaps = np.flatnonzero(~active[idx[0]:idx[-1] + 1])
        if gaps.size:  # reopen only gaps longer than close_gap_s
            runs = np.split(gaps, np.flatnonzero(np.diff(gaps) > 1) + 1)
            for run in runs:
                if len(run) > close_gap_s * FRAME_RATE_HZ:
                    seg[idx[0] + run[0]:idx[0] + run[-1] + 1] = False
        vad[f0:f1] = seg
    return vad


def synth_utterance(style: SpeakerStyle, target_s: float, rng: np.random.Generator
                    ) -> Utterance:
    """Synthesise one file of at least ``target_s`` seconds for ``style``.

    Args:
        style: the speaker.
        target_s: minimum duration; phrases are added until it is reached.
        rng: random generator; the utterance is a pure function of its state.

    Returns:
        The utterance (audio with noise floor, phrase times, voice activity).
    """
    pieces: list[np.ndarray] = []
    phrases: list[tuple[float, float, str]] = []
    t = float(rng.uniform(0.4, 1.5))  # leading silence: listening before speaking
    pieces.append(np.zeros(round(t * SAMPLE_RATE_HZ), dtype=np.float32))
    n = len(pieces[0])
    while n / SAMPLE_RATE_HZ < target_s:
        text = make_phrase(rng, style.words_per_phrase)
        # Small phrase-to-phrase variation of rate and pitch, as a person's prosody varies.
        rate = int(np.clip(style.rate_wpm * rng.uniform(0.92, 1.08), 80, 400))
        pitch = int(np.clip(style.pitch + rng.integers(-6, 7), 0, 99))
        prange = int(np.clip(style.pitch_range_pct * rng.uniform(0.85, 1.15), 20, 200))
        audio = _trim(speak(text, style, rate, pitch, prange))
        if audio.size == 0:
            continue
        start = n / SAMPLE_RATE_HZ
        pieces.append(audio)
        n += len(audio)
        phrases.append((start, n / SAMPLE_RATE_HZ, text))
        gap = round(_pause_s(style, rng) * SAMPLE_RATE_HZ)
        pieces.append(np.zeros(gap, dtype=np.float32))
        n += gap
    tail = round(rng.uniform(0.3, 1.0) * SAMPLE_RATE_HZ)
    pieces.append(np.zeros(tail, dtype=np.float32))
    audio = np.concatenate(pieces)
    peak = float(np.max(np.abs(audio))) or 1.0
    audio = audio * (style.gain / peak)
    noise_std = 10 ** (style.noise_dbfs / 20.0)
    audio = audio + noise_std * rng.standard_normal(len(audio)).astype(np.float32)
    audio = np.clip(audio, -1.0, 32767 / 32768).astype(np.float32)
    n_frames = 1 + len(audio) // HOP_SAMPLES
    vad = speech_activity(audio, phrases, n_frames)
    return Utterance(audio=audio, phrases=phrases, vad=vad)


# --- WAV output (reading is controller.audio.ingest) -----------------------------------------

def to_pcm16(audio: np.ndarray) -> np.ndarray:
    """Float samples in [-1, 1] to int16 (rounded, clipped)."""
    return np.clip(np.round(np.asarray(audio) * 32768.0), -32768, 32767).astype("<i2")


def write_wav(path: str | Path, audio: np.ndarray, rate: int = SAMPLE_RATE_HZ) -> None:
    """Write mono PCM16."""
    from headsync.core.files import atomic_output

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, "wb") as fh, wave.open(fh, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(to_pcm16(audio).tobytes())


def sample_speech(seed: int = 0, max_s: float = 18.0) -> Utterance:
    """A short demo utterance (for ``make sim``): the first speaker of ``seed``, <= ``max_s``.

    Phrases are added while they fit in ``max_s``; shorter than a corpus file, no long
    listening silence, so a demo shows mostly speech-driven motion.
    """
    from headsync.models.corpus.speakers import make_speakers

    style = make_speakers(1, seed)[0]
    style = SpeakerStyle.from_dict({**style.to_dict(), "listen_prob": 0.0})
    for attempt in range(20):
        utt = synth_utterance(style, max_s - 4.0,
                              np.random.default_rng(np.random.SeedSequence([seed, 9001, attempt])))
        if utt.duration_s <= max_s:
            return utt
    raise RuntimeFailure(f"could not fit a sample utterance into {max_s} s")
