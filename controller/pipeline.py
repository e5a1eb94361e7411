"""The whole motion pipeline: audio blocks in, joint targets out, one streaming object.

    audio ─► StreamingMfcc ─► RegressorStage ─► motion filter ─► GestureSampler ─► HeadMapper
                                    └──────── activity ────────────────┘

Each push returns the frames that became final, with every per-frame quantity aligned on the
same frame numbers (:class:`Frames`): the capture time of the audio sample at the frame's
centre, the frame's log energy and speaking flag, the regressor's raw rotation vector, the
filtered rotation vector (with the gesture sampler applied) and the joint targets. Raw
motion, activity and energy are held until the filter releases the same frame, so the
runtime and the telemetry never re-align anything.

Capture time: ``push(samples, t_capture)`` gives the capture time of the block's first
sample; frame t is centred on sample ``t * hop``, so its time is the capture time of that
sample. Blocks without a time continue the clock of the previous block (or start at 0 s),
which is what offline runs use.

Look-ahead: :meth:`Pipeline.lookahead_breakdown` gives each stage's algorithmic look-ahead in
ms (MFCC window past the frame centre, regressor future context, filter window) and
:attr:`Pipeline.lookahead_ms` their sum; the mapper adds none.

:func:`predict_wav` runs the same streaming objects over an audio file as fast as possible;
:class:`AudioFileStream` streams a file through them in bounded memory (``headsync predict``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from bisect import bisect_right
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from headsync.controller.audio.conditioning import InputConditioner, exact_block_samples
from headsync.controller.audio.ingest import AudioReader, read_conditioned
from headsync.controller.config import MODES
from headsync.controller.features import StreamingMfcc
from headsync.controller.filters import make_filter
from headsync.controller.gestures import GestureParams, GestureSampler
from headsync.controller.inference import RegressorStage, load_regressor
from headsync.controller.mapping import HeadMapper
from headsync.core.errors import InputError
from headsync.core.profile import load_profile
from headsync.core.rates import FRAME_RATE_HZ, SAMPLE_RATE_HZ
from headsync.core.resources import resolve_path

if TYPE_CHECKING:
    from headsync.controller.config import GestureConfig, PipelineConfig
    from headsync.controller.stream import Stage
    from headsync.core.profile import RobotProfile

log = logging.getLogger(__name__)

STAGES = ("mfcc", "regressor", "filter", "gestures", "mapper")
# predict_wav pushes ten seconds at a time: the same streaming code as a live run, with
# blocks large enough that per-call overheads vanish (a quarter less time than one-second
# blocks on 5 minutes) and memory stays bounded (about 20 MB of temporaries).
PREDICT_BLOCK_SAMPLES = 10 * SAMPLE_RATE_HZ
# Up to this many frames per push (a live hop) per-frame bookkeeping runs on Python lists:
# cheaper than numpy's per-call overhead at that size.
_FEW_FRAMES = 8


@dataclass
class Frames:
    """Frames released by one push or flush; all arrays have the same length ``n``.

    Attributes:
        index: (n,) frame numbers (frame i is centred on audio sample i * hop).
        t_capture: (n,) capture time (s) of the audio sample at each frame's centre.
        energy: (n,) log energy (dB) of each frame's audio.
        speaking: (n,) the voice-activity flag the mapper used.
        raw: (n, 3) regressor output, rotation vectors (rad).
        filtered: (n, 3) after the motion filter and the gesture sampler (rad): the head
            motion the mapper maps.
        targets: (n, 3) joint targets pan, tilt, roll (rad).
    """

    index: np.ndarray
    t_capture: np.ndarray
    energy: np.ndarray
    speaking: np.ndarray
    raw: np.ndarray
    filtered: np.ndarray
    targets: np.ndarray

    def __len__(self) -> int:
        return len(self.index)

    @staticmethod
    def empty() -> Frames:
        """A zero-length :class:`Frames` (what a push returns when nothing is ready)."""
        z3 = np.zeros((0, 3))
        return Frames(np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.float32),
                      np.zeros(0, bool), z3, z3, z3)

    @staticmethod
    def concat(parts: list[Frames]) -> Frames:
        """Join consecutive outputs into one."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return Frames.empty()
        return Frames(*(np.concatenate([getattr(p, f.name) for p in parts])
                        for f in dataclasses.fields(Frames)))


@dataclass
class _Clock:
    """Capture time of audio samples, from (first sample, time) records of the blocks."""

    hop: int
    rate: int
    starts: list[int] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    n_samples: int = 0

    def add(self, n: int, t_capture: float | None) -> None:
        if n == 0:
            return  # an empty block holds no sample to time
        if t_capture is None:
            t_capture = (self.times[-1] + (self.n_samples - self.starts[-1]) / self.rate
                         if self.starts else self.n_samples / self.rate)
        self.starts.append(self.n_samples)
        self.times.append(float(t_capture))
        self.n_samples += n

    def frame_times(self, first: int, count: int) -> np.ndarray:
        """Capture times of frames ``first .. first + count - 1`` (their centre samples)."""
        if count <= 0:
            return np.zeros(0)
        # The block holding each sample; a centre past the last sample (the end padding)
        # extends the last block's clock.
        last_block = len(self.starts) - 1
        if count <= _FEW_FRAMES:
            # A live hop: bisect on the lists (the same floats as the arrays below).
            which_list = [min(max(bisect_right(self.starts, s) - 1, 0), last_block)
                          for s in range(first * self.hop, (first + count) * self.hop, self.hop)]
            out = np.array([self.times[b] + ((first + i) * self.hop - self.starts[b]) / self.rate
                            for i, b in enumerate(which_list)])
            keep = which_list[-1]
        else:
            samples = (first + np.arange(count)) * self.hop
            starts = np.asarray(self.starts)
            which = np.clip(np.searchsorted(starts, samples, side="right") - 1, 0, last_block)
            out = np.asarray(self.times)[which] + (samples - starts[which]) / self.rate
            keep = int(which[-1])
        # Forget blocks before the oldest sample still to be timed.
        del self.starts[:keep], self.times[:keep]
        return out


class Pipeline:
    """MFCC -> regressor -> motion filter -> head mapper, as one streaming object.

    Use :func:`build_pipeline` to make one from a config.

    Args:
        mfcc: the streaming MFCC stage.
        regressor: the streaming regressor.
        motion_filter: any motion filter stage (``controller.filters``).
        mapper: the head mapper.
        gestures: the gesture sampler, applied to the filtered motion (``None``: none);
            it needs a regressor with the activity output.
        speech_threshold_db: frame log energy above which a frame counts as speech.
        mode: "paper" or "low-latency" (reported only).
        filter_name: the filter's name (reported only).
        timing: accumulate each stage's CPU time in :attr:`stage_cpu_s` (benchmarks).
    """

    def __init__(self, mfcc: StreamingMfcc, regressor: RegressorStage, motion_filter: Stage,
                 mapper: HeadMapper, *, gestures: GestureSampler | None = None,
                 speech_threshold_db: float = -45.0,
                 mode: str = "paper", filter_name: str = "", timing: bool = False) -> None:
        self.mfcc = mfcc
        self.regressor = regressor
        self.filter = motion_filter
        self.mapper = mapper
        if gestures is not None and not regressor.predicts_activity:
            raise InputError(f"{regressor.model.path}: this regressor has no activity output, "
                             "so gestures cannot be sampled (set gestures.enabled = false)")
        self.gestures = gestures
        self.speech_threshold_db = speech_threshold_db
        self.mode = mode
        self.filter_name = filter_name
        self.timing = timing
        self.stage_cpu_s = dict.fromkeys(STAGES, 0.0)
        self.latency_frames = (mfcc.latency_frames + regressor.latency_frames
                               + motion_filter.latency_frames + mapper.latency_frames)
        self.nonfinite_samples = 0
        self._reset()

    def _reset(self) -> None:
        self._clock = _Clock(self.mfcc.hop_samples, SAMPLE_RATE_HZ)
        self._next_frame = 0  # next frame the mapper will release
        # Per-frame values waiting for the filter to release their frame, from _next_frame on.
        self._energy = np.zeros(0, np.float32)
        self._raw = np.zeros((0, 3))
        self._activity = np.zeros(0)
        # Audio held back from the MFCC until the filter needs its frames (see push).
        self._audio_wait: list[np.ndarray] = []
        self._audio_waiting = 0
        # MFCC rows held back from the regressor until the filter needs them (see _regress).
        self._mfcc_wait: list[np.ndarray] = []
        self._mfcc_waiting = 0
        self._mfcc_pushed = 0

    # --- look-ahead ------------------------------------------------------------------------

    def lookahead_breakdown(self) -> dict[str, float]:
        """Algorithmic look-ahead of each stage in milliseconds."""
        frame_ms = 1000.0 / FRAME_RATE_HZ
        return {"mfcc": float(self.mfcc.lookahead_ms),
                "regressor": self.regressor.latency_frames * frame_ms,
                "filter": self.filter.latency_frames * frame_ms,
                "mapper": self.mapper.latency_frames * frame_ms}

    @property
    def lookahead_ms(self) -> float:
        """Total look-ahead: how far past a frame's centre the audio must reach."""
        return float(sum(self.lookahead_breakdown().values()))

    # --- streaming -------------------------------------------------------------------------

    def _tick(self, stage: str, t0: float) -> float:
        t1 = time.thread_time()
        self.stage_cpu_s[stage] += t1 - t0
        return t1

    def _samples(self, samples: np.ndarray) -> np.ndarray:
        x = np.asarray(samples, dtype=np.float32).reshape(-1)
        finite = np.isfinite(x)
        if not finite.all():
            # A broken device or file must not poison the features (and the head): silence.
            if self.nonfinite_samples == 0:
                log.warning("audio contains NaN or inf samples; treating them as silence")
            self.nonfinite_samples += int((~finite).sum())
            x = np.where(finite, x, np.float32(0.0))
        return x

    def _regress(self, mfcc_rows: np.ndarray, final: bool) -> tuple[np.ndarray, np.ndarray]:
        """Push MFCC rows to the regressor, batched up to what the filter needs next.

        Returns the motion rows now final and their predicted activity (empty for a
        regressor without the activity output).

        A filter that says how many input frames it needs before it can release more output
        (the autoencoder: the end of its next window) gets the regressor's frames in one
        onnxruntime call per window instead of one per 10 ms block: the same frames at the
        same time, at a fraction of the per-call cost (4 calls per second instead of 100 in
        paper mode).
        """
        need_fn = getattr(self.filter, "input_frames_needed", None)
        if need_fn is None:
            return self.regressor.push(mfcc_rows), self.regressor.last_activity
        if len(mfcc_rows):
            self._mfcc_wait.append(mfcc_rows)
            self._mfcc_waiting += len(mfcc_rows)
        reachable = self._mfcc_pushed + self._mfcc_waiting - self.regressor.latency_frames
        if not final and reachable < need_fn():
            return np.empty((0, 3)), np.zeros(0)
        rows = (np.concatenate(self._mfcc_wait) if len(self._mfcc_wait) > 1 else
                self._mfcc_wait[0]) if self._mfcc_wait else mfcc_rows[:0]
        self._mfcc_wait, self._mfcc_waiting = [], 0
        self._mfcc_pushed += len(rows)
        return self.regressor.push(rows), self.regressor.last_activity

    def _motion(self, mfcc_rows: np.ndarray, energy: np.ndarray, final: bool,
                t0: float) -> Frames:
        """Run MFCC rows through regressor, filter, gestures and mapper; assemble the frames."""
        if len(energy):
            self._energy = np.concatenate([self._energy, energy])
        raw, activity = self._regress(mfcc_rows, final)
        if final:
            tail = self.regressor.flush()
            raw = np.concatenate([raw, tail]) if len(tail) else raw
            activity = np.concatenate([activity, self.regressor.last_activity])
        if self.timing:
            t0 = self._tick("regressor", t0)
        if not len(raw) and not final:
            # Most 10 ms blocks of a live run end here (the regressor's work is batched per
            # filter window): nothing new for the filter or the mapper.
            if self.timing:
                self._tick("filter", t0)
            return Frames.empty()
        self._raw = np.concatenate([self._raw, raw])
        if self.gestures is not None:
            self._activity = np.concatenate([self._activity, activity])
        filtered = self.filter.push(raw)
        if final:
            tail = self.filter.flush()
            filtered = np.concatenate([filtered, tail]) if len(tail) else filtered
        if self.timing:
            t0 = self._tick("filter", t0)
        n = len(filtered)
        energy_n, self._energy = self._energy[:n], self._energy[n:]
        raw_n, self._raw = self._raw[:n], self._raw[n:]
        filtered = np.asarray(filtered, dtype=float)
        if self.gestures is not None:
            activity_n, self._activity = self._activity[:n], self._activity[n:]
            filtered = self.gestures.push(filtered, activity_n)
            if final:
                self.gestures.flush()
        if self.timing:
            t0 = self._tick("gestures", t0)
        speaking = energy_n > self.speech_threshold_db
        targets = self.mapper.push(filtered, speaking)
        if final:
            self.mapper.flush()
        if self.timing:
            self._tick("mapper", t0)
        first = self._next_frame
        self._next_frame += n
        return Frames(np.arange(first, first + n), self._clock.frame_times(first, n),
                      energy_n, speaking, raw_n, filtered, targets)

    def push(self, samples: np.ndarray, t_capture: float | None = None) -> Frames:
        """Consume one block of 16 kHz mono samples; return the frames now final.

        Args:
            samples: 1-D float samples (NaN/inf are counted and treated as silence).
            t_capture: capture time (s) of the block's first sample; ``None`` continues the
                previous block's clock.
        """
        t0 = time.thread_time() if self.timing else 0.0
        x = self._samples(samples)
        self._clock.add(len(x), t_capture)
        need_fn = getattr(self.filter, "input_frames_needed", None)
        if need_fn is not None:
            # Batch the MFCC too (see _regress): hold the samples until the regressor frames
            # the filter needs next can be computed, i.e. MFCC frames 0 .. need + future - 1.
            if len(x):
                self._audio_wait.append(x)
                self._audio_waiting += len(x)
            needed = self.samples_for_next_output()
            if needed is None:  # cannot happen: the filter batches (need_fn is set)
                raise RuntimeError("samples_for_next_output() is None for a batching filter")
            if self.mfcc.samples_pushed + self._audio_waiting < needed:
                if self.timing:
                    self._tick("mfcc", t0)
                return Frames.empty()
            x = self._take_audio()
        rows = self.mfcc.push(x)
        energy = self.mfcc.last_log_energy
        if self.timing:
            t0 = self._tick("mfcc", t0)
        return self._motion(rows, energy, False, t0)

    @property
    def batch_frames(self) -> int:
        """Frames released together (the post-filter's hop when it batches; else 1)."""
        if getattr(self.filter, "input_frames_needed", None) is None:
            return 1
        return int(getattr(self.filter, "hop", 1))

    def samples_for_next_output(self) -> int | None:
        """Stream samples (counted from the start) that must have been pushed before the
        next push can release frames; None when any push may (a filter that does not batch).
        The runtime uses it to wake up for audio only when there is work to do."""
        need_fn = getattr(self.filter, "input_frames_needed", None)
        if need_fn is None:
            return None
        count = need_fn() + self.regressor.latency_frames
        return (count - 1) * self.mfcc.hop_samples + self.mfcc.lookahead_samples

    def _take_audio(self) -> np.ndarray:
        """The samples held back by :meth:`push`, joined (and forgotten)."""
        parts = self._audio_wait
        self._audio_wait, self._audio_waiting = [], 0
        if not parts:
            return np.zeros(0, np.float32)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def flush(self) -> Frames:
        """End of the stream: zero pad the audio, release the remaining frames, reset."""
        t0 = time.thread_time() if self.timing else 0.0
        head = self.mfcc.push(self._take_audio())
        head_energy = self.mfcc.last_log_energy
        rows = self.mfcc.flush()
        energy = self.mfcc.last_log_energy
        if len(head):
            rows = np.concatenate([head, rows])
            energy = np.concatenate([head_energy, energy])
        if self.timing:
            t0 = self._tick("mfcc", t0)
        out = self._motion(rows, energy, True, t0)
        self._reset()
        return out

    def run(self, audio: np.ndarray, block_samples: int = PREDICT_BLOCK_SAMPLES) -> Frames:
        """Stream a whole signal through (push in blocks, then flush) and join the output."""
        audio = np.asarray(audio).reshape(-1)
        parts = [self.push(audio[i:i + block_samples])
                 for i in range(0, len(audio), block_samples)]
        parts.append(self.flush())
        return Frames.concat(parts)


def build_pipeline(config: PipelineConfig, mode: str | None = None, *,
                   filter_method: str | None = None, profile: RobotProfile | None = None,
                   timing: bool = False) -> Pipeline:
    """Build the streaming pipeline of ``config``.

    Args:
        config: the pipeline configuration.
        mode: "paper" or "low-latency"; default ``config.mode``. Selects the model pair.
        filter_method: a filter name (``controller.filters.FILTERS``); default
            ``config.filter.method``.
        profile: the robot profile for the mapper; default the file ``config.runtime.profile``.
        timing: record per-stage CPU time (see :attr:`Pipeline.stage_cpu_s`).

    Raises:
        InputError: unknown mode or filter, missing or mismatching model files, bad profile.
    """
    mode = mode or config.mode
    if mode not in MODES:
        raise InputError(f"unknown mode {mode!r} (choose from {', '.join(MODES)})")
    method = filter_method or config.filter.method
    mfcc = StreamingMfcc(config.features)
    regressor = RegressorStage(load_regressor(config, mode))
    motion_filter = make_filter(config, method, mode)
    if profile is None:
        profile = load_profile(resolve_path(config.runtime.profile))
    mapper = HeadMapper(config.mapping, profile, config.runtime.control_rate_hz)
    pipeline = Pipeline(mfcc, regressor, motion_filter, mapper,
                        gestures=make_gesture_sampler(config.gestures, regressor),
                        speech_threshold_db=config.mapping.idle.speech_threshold_db,
                        mode=mode, filter_name=method, timing=timing)
    log.debug("pipeline %s/%s: look-ahead %s", mode, method, pipeline.lookahead_breakdown())
    return pipeline


def make_gesture_sampler(config: GestureConfig, regressor: RegressorStage
                         ) -> GestureSampler | None:
    """The sampler the regressor's card describes, or None (disabled, or a card without
    gestures: a regressor trained before the activity output moves as it always did)."""
    card = regressor.model.card.raw
    if not config.enabled or "gestures" not in card or not regressor.predicts_activity:
        return None
    params = GestureParams.from_card(card["gestures"], regressor.model.card.path)
    return GestureSampler(params, seed=config.seed, scale=config.scale)


# --- audio files -----------------------------------------------------------------------------

# The pipeline's input is the ingest's: an audio file read, downmixed, resampled and
# conditioned exactly as ``headsync run`` conditions its source.
read_wav = read_conditioned


def _reblock(chunks: Iterable[np.ndarray], size: int) -> Iterator[np.ndarray]:
    """The samples of ``chunks`` again, in blocks of exactly ``size`` (the last may be short)."""
    pending: list[np.ndarray] = []
    held = 0
    for chunk in chunks:
        pending.append(chunk)
        held += len(chunk)
        if held < size:
            continue
        buf = np.concatenate(pending) if len(pending) > 1 else pending[0]
        stop = len(buf) - len(buf) % size
        for i in range(0, stop, size):
            yield buf[i:i + size]
        pending, held = ([buf[stop:]], len(buf) - stop) if stop < len(buf) else ([], 0)
    if held:
        yield np.concatenate(pending)


class AudioFileStream:
    """An audio file streamed through a pipeline block by block, in bounded memory.

    The batch twin of :class:`~headsync.controller.audio.WavSource`: the file is decoded a
    second at a time (:class:`~headsync.controller.audio.ingest.AudioReader`), conditioned as
    :func:`read_wav` conditions it (in blocks of a multiple of
    :func:`~headsync.controller.audio.conditioning.exact_block_samples`, so the samples are
    bit for bit :func:`read_wav`'s) and pushed in blocks of ``block_samples`` as
    :meth:`Pipeline.run` pushes them. So :meth:`frames` gives exactly the frames of
    ``pipeline.run(read_wav(path))``, while memory holds a few seconds of audio however long
    the file is.

    The header is checked when the stream is made (a bad file fails before any output is
    opened); the file is closed when :meth:`frames` ends or by :meth:`close`.

    Args:
        path: the audio file (WAV, FLAC, OGG/Opus, MP3; any rate or channel count).
        block_samples: samples per push.
        dc_block: run the DC blocker of the input conditioning.

    Raises:
        InputError: as :func:`read_wav`, for everything the header shows.
    """

    def __init__(self, path: str | Path, block_samples: int = PREDICT_BLOCK_SAMPLES, *,
                 dc_block: bool = True) -> None:
        self.reader = AudioReader(path, SAMPLE_RATE_HZ)
        self.block_samples = int(block_samples)
        self.dc_block = dc_block
        self.samples = 0  # 16 kHz samples pushed so far

    def close(self) -> None:
        """Close the file (safe to call twice)."""
        self.reader.close()

    def frames(self, pipeline: Pipeline) -> Iterator[Frames]:
        """Push the whole file through ``pipeline``; yield each push's frames, then the flush's.

        Raises:
            InputError: the file cannot be decoded to its end (truncated or corrupt).
        """
        conditioner = InputConditioner(name=self.reader.path.name, dc_block=self.dc_block,
                                       warn_silence=False)
        step = exact_block_samples(SAMPLE_RATE_HZ)
        exact = max(1, round(self.block_samples / step)) * step
        self.samples = 0
        try:
            conditioned = (conditioner.process(b)
                           for b in _reblock(self.reader.chunks(), exact))
            for block in _reblock(conditioned, self.block_samples):
                self.samples += len(block)
                frames = pipeline.push(block)
                if len(frames):
                    yield frames
        finally:
            self.close()
        conditioner.warn_if_all_silent()
        yield pipeline.flush()


def run_wav(path: str | Path, config: PipelineConfig, mode: str | None = None,
            filter_method: str | None = None, profile: RobotProfile | None = None) -> Frames:
    """Run the streaming pipeline over an audio file as fast as possible; all frames out.

    The audio is streamed (:class:`AudioFileStream`); only the frames are held.

    Raises:
        InputError: bad audio file (WAV, FLAC, OGG, MP3), model or config.
    """
    stream = AudioFileStream(path)
    try:
        pipeline = build_pipeline(config, mode, filter_method=filter_method, profile=profile)
    except BaseException:
        stream.close()
        raise
    return Frames.concat(list(stream.frames(pipeline)))


def predict_wav(path: str | Path, config: PipelineConfig, mode: str | None = None,
                filter_method: str | None = None) -> np.ndarray:
    """Filtered head motion (n, 3) rotation vectors at 100 Hz for an audio file.

    n = 1 + samples // 160, frame t at time t / 100 s (the motion CSV convention).

    Raises:
        InputError: bad audio file (WAV, FLAC, OGG, MP3), model or config.
    """
    return run_wav(path, config, mode, filter_method).filtered


__all__ = ["AudioFileStream", "Frames", "Pipeline", "build_pipeline", "predict_wav", "read_wav",
           "run_wav"]
