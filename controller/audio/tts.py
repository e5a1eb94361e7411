"""Text-to-speech with espeak-ng as an audio source (the robot speaking its own lines)."""

from __future__ import annotations

import logging
import shutil
import subprocess
import tempfile
from pathlib import Path

from headsync.controller.audio.wav import WavSource
from headsync.core.errors import InputError, RuntimeFailure

log = logging.getLogger(__name__)

ESPEAK = "espeak-ng"
SYNTH_TIMEOUT_S = 60.0


def synthesize(text: str, out: str | Path, voice: str = "en-us", words_per_minute: int = 160,
               pitch: int = 50) -> Path:
    """Speak ``text`` into the WAV file ``out`` with espeak-ng (22.05 kHz mono PCM16).

    Raises:
        InputError: empty text, or a voice espeak-ng does not know.
        RuntimeFailure: espeak-ng is not installed or fails.
    """
    if not text.strip():
        raise InputError("tts: the text to speak is empty")
    exe = shutil.which(ESPEAK)
    if exe is None:
        raise RuntimeFailure("tts needs espeak-ng, which is not installed: "
                             "apt-get install espeak-ng")
    out = Path(out)
    # Text on stdin, not argv: a text starting with "-" must not be read as an option.
    cmd = [exe, "-v", voice, "-s", str(words_per_minute), "-p", str(pitch), "-w", str(out),
           "--stdin"]
    try:
        proc = subprocess.run(cmd, input=text.encode(), capture_output=True,
                              timeout=SYNTH_TIMEOUT_S, check=False)
    except subprocess.TimeoutExpired as exc:
        raise RuntimeFailure(f"espeak-ng took longer than {SYNTH_TIMEOUT_S:.0f} s") from exc
    err = proc.stderr.decode(errors="replace").strip()
    if proc.returncode != 0 or not out.exists() or out.stat().st_size <= 44:
        if "voice" in err.lower() or "not found" in err.lower():
            raise InputError(f"tts: espeak-ng does not know the voice {voice!r} ({err}); "
                             f"list voices with `espeak-ng --voices`")
        raise RuntimeFailure(f"espeak-ng failed (exit {proc.returncode}): {err or 'no output'}")
    return out


class TtsSource(WavSource):
    """espeak-ng speech as a source: synthesised to a temporary WAV, then as :class:`WavSource`.

    Args:
        text: what to say.
        voice: espeak-ng voice (``espeak-ng --voices``).
        realtime: pace in real time (True) or as fast as possible.
        block_ms: block length.
        words_per_minute: speaking rate.
    """

    def __init__(self, text: str, voice: str = "en-us", realtime: bool = True,
                 block_ms: float = 10.0, words_per_minute: int = 160) -> None:
        self.text = text
        self.voice = voice
        with tempfile.TemporaryDirectory(prefix="headsync_tts_") as tmp:
            wav = synthesize(text, Path(tmp) / "tts.wav", voice, words_per_minute)
            super().__init__(wav, realtime=realtime, block_ms=block_ms)
        self.name = f"tts:{voice}"
        self.conditioner.name = self.name
        log.info("tts: %.2f s of speech from %d characters (voice %s)", self.duration_s,
                 len(text), voice)
