"""Audio input for the controller: microphone, audio file and text-to-speech sources behind one
interface (:class:`AudioSource` yielding :class:`AudioBlock`), the file ingest (read, downmix,
resample, condition: :mod:`~headsync.controller.audio.ingest`), input conditioning,
resampling and audio-synchronous playback.

``open_input(spec)`` turns a ``--input`` value into a source: ``mic``, an audio file (WAV,
FLAC, OGG/Opus, MP3) or ``tts:TEXT`` (``tts:VOICE:TEXT`` is not parsed; use
:class:`TtsSource` for a voice).
sounddevice is imported only by the microphone and the player.
"""

from __future__ import annotations

from pathlib import Path

from headsync.controller.audio.base import AudioBlock, AudioSource, ConditionedSource, SourceStats
from headsync.controller.audio.conditioning import InputConditioner, condition
from headsync.controller.audio.ingest import AudioInfo, read_audio, read_conditioned
from headsync.controller.audio.wav import WavSource, load_wav
from headsync.controller.config import AudioConfig
from headsync.core.errors import InputError


def open_input(spec: str, cfg: AudioConfig | None = None, realtime: bool = True,
               voice: str = "en-us") -> AudioSource:
    """Make the audio source named by a ``--input`` value.

    Args:
        spec: ``"mic"`` (the configured device), ``"tts:some text"`` or an audio file path.
        cfg: audio settings (block length, queue, device); defaults if None.
        realtime: pace files and speech in real time (a microphone always is).
        voice: espeak-ng voice for ``tts:``.

    Raises:
        InputError: a missing or unreadable file, an unknown device or voice, empty text.
        RuntimeFailure: PortAudio or espeak-ng missing.
    """
    cfg = cfg or AudioConfig()
    if spec == "mic":
        from headsync.controller.audio.mic import MicSource

        return MicSource(cfg.device, block_ms=cfg.block_ms, queue_blocks=cfg.queue_blocks)
    if spec.startswith("tts:"):
        from headsync.controller.audio.tts import TtsSource

        return TtsSource(spec[4:], voice=voice, realtime=realtime, block_ms=cfg.block_ms)
    path = Path(spec)
    if not path.exists():
        raise InputError(f"--input {spec!r}: no such file (expected mic, an audio file "
                         "(WAV, FLAC, OGG, MP3) or tts:TEXT)")
    return WavSource(path, realtime=realtime, block_ms=cfg.block_ms)


__all__ = ["AudioBlock", "AudioInfo", "AudioSource", "ConditionedSource", "InputConditioner",
           "SourceStats", "WavSource", "condition", "load_wav", "open_input", "read_audio",
           "read_conditioned"]
