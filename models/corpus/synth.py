"""Speech for the synthesised corpus: sentences from a small grammar, spoken by espeak-ng.

An utterance is a sequence of phrases (one espeak-ng call each, so their timing is known)
separated by pauses of at least 200 ms, with longer "listening" silences now and then, on a
faint noise floor. Everything is drawn from a numpy Generator, so an utterance is a pure
function of its seed; espeak-ng itself is deterministic for a given text and voice.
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
from headsync.models.corpus.speakers import SpeakerStyle

log = logging.getLogger(__name__)

ESPEAK = "espeak-ng"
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


# --- espeak-ng -----------------------------------------------------------------------------

def espeak_available() -> bool:
    """Whether the espeak-ng program is on PATH."""
    return shutil.which(ESPEAK) is not None


def espeak(text: str, voice: str, rate_wpm: int, pitch: int, pitch_range_pct: int,
           word_gap: int) -> np.ndarray:
    """Speak ``text`` with espeak-ng; return float32 samples at 16 kHz.

    Raises:
        RuntimeFailure: espeak-ng is missing or fails.
    """
    if not espeak_available():
        raise RuntimeFailure("espeak-ng is not installed (Debian: apt-get install espeak-ng)")
    ssml = f'<speak><prosody range="{pitch_range_pct}%">{escape(text)}</prosody></speak>'
    cmd = [ESPEAK, "-v", voice, "-s", str(rate_wpm), "-p", str(pitch), "-g", str(word_gap),
           "-m", "-z", "--stdout", ssml]
    proc = subprocess.run(cmd, capture_output=True, check=False)
    if proc.returncode != 0:
        raise RuntimeFailure(f"espeak-ng failed ({proc.returncode}) for voice {voice}: "
                             f"{proc.stderr.decode(errors='replace').strip()}")
    # The WAV on the pipe has no true sizes (espeak-ng cannot seek back); the ingest reads
    # it to its end and converts 22.05 kHz to 16 kHz as it converts any file.
    try:
        samples, _ = read_audio(io.BytesIO(proc.stdout), name=f"espeak-ng ({voice})",
                                log_level=logging.DEBUG)
    except InputError as exc:
        raise RuntimeFailure(f"espeak-ng did not return a readable WAV stream: {exc}") from None
    return samples


def _trim(audio: np.ndarray, rel_db: float = -45.0, margin_s: float = 0.02) -> np.ndarray:
    """Cut espeak's leading and trailing silence (so our pauses are what we insert)."""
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
        audio = _trim(espeak(text, style.voice, rate, pitch, prange, style.word_gap))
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
