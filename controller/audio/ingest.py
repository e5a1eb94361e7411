"""Audio ingest: the one way a speech file becomes the 16 kHz mono samples headsync works on.

``headsync run`` (through :class:`~headsync.controller.audio.WavSource`), ``headsync predict``,
the simulator, training and the synthetic corpus all read audio here, so they all get the
same samples from the same file:

1. read with libsndfile (``soundfile``): WAV (PCM 8/16/24/32-bit, float), FLAC, OGG Vorbis,
   OGG Opus and MP3, so people's recordings work as they are, without a conversion step;
2. replace NaN/inf by 0, before resampling would smear one bad sample over the filter length;
3. downmix by averaging the channels;
4. resample to 16 kHz with ``scipy.signal.resample_poly`` (or its exact streaming twin for
   block-wise reading), logging each conversion;
5. condition (:mod:`~headsync.controller.audio.conditioning`: NaN/inf count, clip limit, DC
   blocker), as every live source does.

:func:`read_audio` does steps 1-4 on a whole file, :func:`read_conditioned` all five;
:class:`AudioReader` does 1-4 one block at a time, so a long file streams without being held
in memory, and gives the same samples as :func:`read_audio` (up to float32 rounding).

A file that cannot be read faithfully (missing, empty, header only, truncated, not audio, a
format libsndfile lacks) raises :class:`~headsync.core.errors.InputError` naming the file and
the problem, before a robot starts moving.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import numpy as np

from headsync.controller.audio.conditioning import LOG_INTERVAL_S, condition
from headsync.controller.audio.resample import StreamingResampler, resample
from headsync.core.errors import InputError
from headsync.core.rates import SAMPLE_RATE_HZ

if TYPE_CHECKING:
    import soundfile as sf

log = logging.getLogger(__name__)

# What the file name says it is, for messages; libsndfile itself goes by the content.
AUDIO_SUFFIXES = {".wav": "WAV", ".flac": "FLAC", ".ogg": "OGG", ".oga": "OGG",
                  ".opus": "OGG/Opus", ".mp3": "MP3"}
READABLE = "WAV, FLAC, OGG (Vorbis, Opus) or MP3"

# libsndfile subtypes under the names headsync reports (and always has for WAV).
_FORMAT_NAMES = {"PCM_S8": "PCM8", "PCM_U8": "PCM8", "PCM_16": "PCM16", "PCM_24": "PCM24",
                 "PCM_32": "PCM32", "FLOAT": "float32", "DOUBLE": "float64",
                 "MPEG_LAYER_III": "MP3", "VORBIS": "Vorbis", "OPUS": "Opus"}

# A WAV written to a pipe cannot seek back to fill in its sizes; writers (espeak-ng, sox,
# ffmpeg) put 0x7ffff000, 0x7fffffff or 0xffffffff there. Such a size means "up to the end
# of the file", not a file cut short.
_UNKNOWN_SIZE = 0x7FFF0000
_DATA_SIZE = re.compile(r"^data\s*:\s*(\d+)\s*\(should be (\d+)\)", re.MULTILINE)

# Frames per libsndfile read when streaming: about a second, so decoding costs one call per
# second of audio yet holds no more than a second in memory.
_CHUNK_S = 1.0
# libsndfile reads 16-bit PCM as float by multiplying each sample by 2**-15 (pcm.c), so the
# int16 samples scaled here are the same floats; libsndfile's own conversion took more than
# half the decoding time of a 16 kHz WAV.
_PCM16_SCALE = 1.0 / 32768.0
_PCM16_CONTAINERS = ("WAV", "WAVEX")


@dataclass(frozen=True)
class AudioInfo:
    """What the file held and what was done to it.

    Attributes:
        path: the file (or the name given for an in-memory stream).
        container: "WAV", "FLAC", "OGG", "MP3", ... (libsndfile's major format).
        sample_rate: the file's rate in Hz.
        channels: the file's channel count.
        format: sample format: "PCM8", "PCM16", "PCM24", "PCM32", "float32", "float64",
            "MP3", "Vorbis", "Opus", or libsndfile's subtype name for anything else.
        frames: samples per channel the header promises (an estimate for MP3).
        duration_s: frames / sample_rate.
        conversions: human-readable list of what was converted (empty = used as is).
        nonfinite: NaN/inf samples replaced by 0 (known once the file has been read).
    """

    path: str
    container: str
    sample_rate: int
    channels: int
    format: str
    frames: int
    duration_s: float
    conversions: tuple[str, ...] = ()
    nonfinite: int = 0


def _label(name: str) -> str:
    """What the file claims to be, from its suffix (for error messages)."""
    return AUDIO_SUFFIXES.get(Path(name).suffix.lower(), "audio")


def _check_path(p: Path) -> None:
    if not p.exists():
        raise InputError(f"{p}: no such file")
    if not p.is_file():
        raise InputError(f"{p}: not a file")
    if p.stat().st_size == 0:
        raise InputError(f"{p}: empty file (0 bytes)")


@contextlib.contextmanager
def _native_stderr_to_log(name: str) -> Iterator[None]:
    """Catch what the C decoders print straight to file descriptor 2 while opening a file.

    libmpg123 writes "Note: Illegal Audio-MPEG-Header ..." lines on stderr for a damaged MP3;
    the user should see one line from us instead, so the notes go to the debug log.
    """
    with tempfile.TemporaryFile(mode="w+b") as capture:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(capture.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            notes = capture.read().decode("utf-8", "replace").strip()
            if notes:
                log.debug("%s: decoder said: %s", name, " | ".join(notes.splitlines()))


def _open(source: str | Path | BinaryIO, name: str) -> sf.SoundFile:
    """Open with libsndfile; every failure an InputError naming the file."""
    # Imported on first use: a microphone run never loads libsndfile.
    import soundfile as sf

    try:
        with _native_stderr_to_log(name):
            return sf.SoundFile(source)
    except sf.LibsndfileError as exc:
        reason = str(getattr(exc, "error_string", exc)).strip()
        if "does not exist" in reason and Path(name).is_file():
            # libsndfile's message for a file whose format it does not recognise
            reason = "format not recognised"
        raise InputError(f"{name}: unreadable {_label(name)} file: not a readable {READABLE} "
                         f"file (libsndfile: {reason})") from None
    except (OSError, RuntimeError, TypeError) as exc:
        raise InputError(f"{name}: unreadable {_label(name)} file ({exc})") from None


def _describe(f: sf.SoundFile, name: str, sample_rate: int) -> AudioInfo:
    """Check the opened file's header and say what will be converted.

    Raises:
        InputError: truncated, no samples, a nonsensical rate or channel count.
    """
    container, subtype = f.format, f.subtype
    fmt = _FORMAT_NAMES.get(subtype, subtype)
    if container in ("WAV", "WAVEX", "RF64", "W64"):
        # libsndfile reads what is there of a file cut short and notes the sizes in its log;
        # a recorder killed mid-write should not pass as a shorter recording.
        for declared, actual in _DATA_SIZE.findall(f.extra_info):
            if int(actual) < int(declared) < _UNKNOWN_SIZE:
                raise InputError(
                    f"{name}: truncated WAV: the header promises {int(declared)} bytes of "
                    f"audio, the file holds {int(actual)} (repair it with "
                    f"`sox --ignore-length {Path(name).name} fixed.wav`)")
    if f.samplerate <= 0:
        raise InputError(f"{name}: invalid sample rate {f.samplerate} Hz in the header")
    if f.channels <= 0:
        raise InputError(f"{name}: invalid channel count {f.channels} in the header")
    if f.frames <= 0:
        raise InputError(f"{name}: the file holds no audio samples")
    if container == "FLAC" and f.seekable():
        # FLAC's header states the exact length; a file cut short fails to seek near its
        # end. Checking that here reports it before anything runs, not in the middle.
        try:
            f.seek(f.frames - 1)
            tail = f.read(1, dtype="float64")
            f.seek(0)
        except RuntimeError as exc:  # soundfile.LibsndfileError is one
            raise InputError(f"{name}: truncated or corrupt FLAC: the header promises "
                             f"{f.frames} frames, they cannot all be decoded ({exc})") from None
        if not len(tail):
            raise InputError(f"{name}: truncated FLAC: fewer than the {f.frames} frames the "
                             "header promises")
    conversions = []
    if container in ("MP3", "OGG"):
        conversions.append(f"{fmt} decoded -> float32")
    elif fmt != "PCM16":
        conversions.append(f"{fmt} -> float32")
    if f.channels > 1:
        conversions.append(f"{f.channels} channels -> mono (average)")
    if f.samplerate != sample_rate:
        conversions.append(f"{f.samplerate} Hz -> {sample_rate} Hz (resample_poly)")
    return AudioInfo(name, container, int(f.samplerate), int(f.channels), fmt, int(f.frames),
                     f.frames / f.samplerate, tuple(conversions))


def _repair_and_downmix(data: np.ndarray) -> tuple[np.ndarray, int]:
    """(frames, channels) float64 -> mono float64 with NaN/inf replaced by 0, and the count.

    The repair comes first: averaging would spread one NaN channel into the mix, and
    resampling one NaN over the whole filter length.
    """
    bad = 0
    if not np.isfinite(data).all():
        finite = np.isfinite(data)
        bad = int(data.size - np.count_nonzero(finite))
        data = np.where(finite, data, 0.0)
    mono = data[:, 0] if data.shape[1] == 1 else data.mean(axis=1)
    return mono, bad


# Warn when the mono mix keeps less than this share of the channels' mean energy: channels in
# antiphase (left = -right) cancel to near silence, and the head would stay still.
DOWNMIX_MIN_ENERGY_SHARE = 0.1


def _downmix_energy(data: np.ndarray, mono: np.ndarray) -> tuple[float, float]:
    """(mean energy of the channels, energy of the mono mix) of one block (repaired data)."""
    if data.shape[1] == 1:
        return 0.0, 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        return float(np.mean(np.sum(data * data, axis=0))), float(np.dot(mono, mono))


def _warn_downmix_loss(name: str, channels: int, channel_energy: float,
                       mono_energy: float) -> None:
    """Log a warning if averaging the channels cancelled most of their energy."""
    if channels < 2 or not channel_energy > 0 or not math.isfinite(channel_energy):
        return
    share = mono_energy / channel_energy
    if share < DOWNMIX_MIN_ENERGY_SHARE:
        log.warning("%s: averaging its %d channels to mono kept %.1f%% of their energy (the "
                    "channels cancel: out of phase?); the motion follows a near-silent mix. "
                    "Use one channel, e.g. `sox %s left.wav remix 1`", name, channels,
                    100 * share, Path(name).name)


def _read_error(name: str, exc: Exception) -> InputError:
    return InputError(f"{name}: the file cannot be decoded to its end (truncated or corrupt "
                      f"{_label(name)}: {exc})")


def read_audio(source: str | Path | BinaryIO, sample_rate: int = SAMPLE_RATE_HZ, *,
               name: str | None = None, log_level: int = logging.INFO
               ) -> tuple[np.ndarray, AudioInfo]:
    """Read a whole audio file as float32 mono at ``sample_rate`` (not conditioned).

    Args:
        source: a path, or a binary file object holding a whole file (e.g. ``io.BytesIO``).
        sample_rate: the rate wanted (the pipeline's 16 kHz by default).
        name: what to call the audio in messages (default: the path).
        log_level: level of the "what was converted" line (tools that read many files pass
            ``logging.DEBUG``).

    Returns:
        (samples float32 1-D, :class:`AudioInfo`).

    Raises:
        InputError: the file is missing, empty, truncated, not audio, or holds no samples.
    """
    name = _source_name(source, name)
    if isinstance(source, str | Path):
        _check_path(Path(source))
    with _open(source, name) as f:
        info = _describe(f, name, sample_rate)
        try:
            data = f.read(dtype="float64", always_2d=True)
        except RuntimeError as exc:  # soundfile.LibsndfileError is one
            raise _read_error(name, exc) from None
    if not len(data):
        raise InputError(f"{name}: the file holds no audio samples")
    x, nonfinite = _repair_and_downmix(data)
    _warn_downmix_loss(name, info.channels, *_downmix_energy(np.nan_to_num(data, nan=0.0,
                       posinf=0.0, neginf=0.0) if nonfinite else data, x))
    conversions = list(info.conversions)
    if nonfinite:
        conversions.insert(0, f"{nonfinite} NaN/inf samples -> 0")
        log.warning("%s: replaced %d NaN/inf samples by 0", name, nonfinite)
    x = resample(x, info.sample_rate, sample_rate)
    if conversions:
        log.log(log_level, "%s: %s", name, "; ".join(conversions))
    info = AudioInfo(info.path, info.container, info.sample_rate, info.channels, info.format,
                     len(data), len(data) / info.sample_rate, tuple(conversions), nonfinite)
    return x.astype(np.float32), info


def read_conditioned(source: str | Path | BinaryIO, *, name: str | None = None,
                     dc_block: bool = True) -> np.ndarray:
    """An audio file as 16 kHz mono float32, conditioned as ``headsync run`` conditions it.

    :func:`read_audio` followed by the offline twin of the input conditioning a
    :class:`~headsync.controller.audio.WavSource` applies block by block, so ``predict``,
    ``run``, the simulator and training all see the same samples.

    Args:
        source: a path or a binary file object holding a whole file.
        name: what to call the audio in messages (default: the file name).
        dc_block: run the DC blocker of the conditioning.

    Raises:
        InputError: as :func:`read_audio`.
    """
    audio, info = read_audio(source, name=name)
    samples, _ = condition(audio, name=Path(info.path).name, dc_block=dc_block)
    return samples


def _source_name(source: str | Path | BinaryIO, name: str | None) -> str:
    if name is not None:
        return name
    if isinstance(source, str | Path):
        return str(source)
    return str(getattr(source, "name", "<audio stream>"))


class AudioReader:
    """An audio file opened for block-wise reading at 16 kHz mono (steps 1-4 of the module).

    The header is checked when the reader is made, so a bad file fails before a stream
    starts; the samples are decoded a second at a time by :meth:`chunks`. The file stays
    open until :meth:`close` (so a temporary file may be deleted once the reader exists).

    Args:
        path: the audio file.
        sample_rate: the rate wanted.

    Raises:
        InputError: as :func:`read_audio`, for everything the header shows.
    """

    def __init__(self, path: str | Path, sample_rate: int = SAMPLE_RATE_HZ) -> None:
        self.path = Path(path)
        self.sample_rate = int(sample_rate)
        _check_path(self.path)
        self._file = _open(self.path, str(self.path))
        try:
            self.info = _describe(self._file, str(self.path), self.sample_rate)
        except InputError:
            self._file.close()
            raise
        if self.info.conversions:
            log.info("%s: %s", self.path, "; ".join(self.info.conversions))
        # close() may come from another thread while chunks() is decoding; libsndfile must
        # not have the file closed under a read.
        self._lock = threading.Lock()
        self.nonfinite = 0
        self._pending_nonfinite = 0
        self._last_log = -math.inf

    @property
    def closed(self) -> bool:
        """Whether the underlying file has been closed."""
        return self._file.closed

    def close(self) -> None:
        """Close the file; a running :meth:`chunks` then ends. Safe to call twice."""
        with self._lock:
            if not self._file.closed:
                self._file.close()

    def __enter__(self) -> AudioReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def chunks(self) -> Iterator[np.ndarray]:
        """Decode the file from its start; yield float32 mono samples at ``sample_rate``.

        Chunk sizes vary (about a second each); joined they equal :func:`read_audio`'s
        samples up to float32 rounding, because the streaming resampler computes what
        ``resample_poly`` computes. NaN/inf samples are replaced by 0, counted in
        :attr:`nonfinite` and logged at most once a second, with the total at the end.

        Raises:
            InputError: the file cannot be decoded to its end (truncated or corrupt).
        """
        resampler = StreamingResampler(self.info.sample_rate, self.sample_rate)
        block = max(1024, round(_CHUNK_S * self.info.sample_rate))
        pcm16 = self.info.container in _PCM16_CONTAINERS and self.info.format == "PCM16"
        self.nonfinite = self._pending_nonfinite = 0
        read_any = False
        channel_energy = mono_energy = 0.0
        with self._lock:
            if self._file.closed:
                return
            self._file.seek(0)
        while True:
            with self._lock:
                if self._file.closed:
                    return
                try:
                    data = self._file.read(block, dtype="int16" if pcm16 else "float64",
                                           always_2d=True)
                except RuntimeError as exc:  # soundfile.LibsndfileError is one
                    raise _read_error(str(self.path), exc) from None
            if not len(data):
                break
            read_any = True
            if pcm16:
                data = data * _PCM16_SCALE
            x, bad = _repair_and_downmix(data)
            if data.shape[1] > 1:
                ch, mo = _downmix_energy(np.where(np.isfinite(data), data, 0.0) if bad
                                         else data, x)
                channel_energy += ch
                mono_energy += mo
            if bad:
                self.nonfinite += bad
                self._pending_nonfinite += bad
                self._maybe_log(final=False)
            y = resampler.push(x)
            if len(y):
                yield y.astype(np.float32)
        if not read_any:
            raise InputError(f"{self.path}: the file holds no audio samples")
        tail = resampler.flush()
        self._maybe_log(final=True)
        _warn_downmix_loss(str(self.path), self.info.channels, channel_energy, mono_energy)
        if len(tail):
            yield tail.astype(np.float32)

    def _maybe_log(self, final: bool) -> None:
        if not self._pending_nonfinite:
            return
        now = time.monotonic()
        if final or now - self._last_log >= LOG_INTERVAL_S:
            self._last_log = now
            log.warning("%s: replaced %d NaN/inf samples by 0 (%d in total)", self.path,
                        self._pending_nonfinite, self.nonfinite)
            self._pending_nonfinite = 0


__all__ = ["AUDIO_SUFFIXES", "READABLE", "AudioInfo", "AudioReader", "condition", "read_audio",
           "read_conditioned"]
