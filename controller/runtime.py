"""The real-time control loop of ``headsync run``: audio in, joint targets out at 100 Hz.

Threads and queues:

- An audio thread iterates the audio source and puts blocks into a bounded queue
  (``audio.queue_blocks``). If the control loop stops draining it, the oldest block is
  dropped and counted (``audio_overflows``): audio is never queued without bound.
- The control loop (the calling thread) ticks on ``time.monotonic`` with absolute deadlines
  ``t0 + k / rate``: it sleeps until the next deadline, so errors never accumulate (no drift).
  A tick that wakes more than a whole period late skips the missed deadlines (``overruns``)
  instead of bursting to catch up.

Audio is pushed through the pipeline as soon as it arrives (the loop waits for the next
deadline on the feeder's "arrived" event, not in a plain sleep), so a post-filter window's
batch of work is done before the frames it completes are due; each tick then writes one
target. Motion frames are scheduled by
presentation time: frame *i* is due at ``capture time of its centre sample + D``, where the
presentation delay ``D = look-ahead of the stages + one audio block + the source's delivery
margin (``delivery_margin_s``: 0 for files, one block for a microphone) +
runtime.latency_margin_ms``
is the earliest time every frame can be ready. The tick grid is phase-aligned to the frames'
presentation times when the first audio block arrives, so the measured latency is ``D`` plus
the wake-up jitter, and ``--play-audio`` can delay the sound by exactly ``D``.

A frame not ready by its tick is *late* (counted). ``runtime.late_policy``:

- ``skip``: a late frame is dropped; the head holds the last target meanwhile.
- ``hold``: the head holds the last target at the missed tick and the late frame is written at
  the next tick (only the newest of several late frames; the older ones are dropped).

A tick with no due frame re-sends the last target in both policies, which keeps a bus
watchdog fed while the pipeline fills at the start. Dropped frames still get a telemetry row.

Safety: start-up ramps from the current pose to neutral (``runtime.ramp_s``) before audio
starts; SIGINT, SIGTERM, the end of the input, ``--duration`` and any failure (pipeline,
audio device, driver) ramp back to neutral and call ``driver.stop()``; telemetry and the
summary are written in every case. Failures are re-raised as
:class:`~headsync.core.errors.RuntimeFailure` (exit 1).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from headsync.controller.status import StatusLine, StatusSnapshot
from headsync.controller.telemetry import TelemetryWriter, TickRow
from headsync.core.errors import InputError, RuntimeFailure
from headsync.core.head import JOINT_ORDER, JointState
from headsync.core.servo_lag import lead_ticks

if TYPE_CHECKING:
    from headsync.controller.config import PipelineConfig
    from headsync.controller.pipeline import Frames
    from headsync.core.head import HeadDriver
    from headsync.core.profile import RobotProfile

log = logging.getLogger(__name__)

# Latencies kept for the live status line (the summary uses every frame).
STATUS_WINDOW_FRAMES = 300


class RuntimeObserver(Protocol):
    """Something that watches a run live (a dashboard, a streaming client's session).

    Both methods are called in the control loop's thread and must return at once (hand the
    data to another thread); an observer that raises is logged and detached, never stopping
    the head.
    """

    def on_tick(self, row: TickRow, runtime: Runtime) -> None:
        """One control tick was written (every phase: ramp_in, run, hold, ramp_out, dropped).
        ``runtime`` gives the counters (``late_frames``, ``driver.stats``, ``last_state``)."""
        ...

    def on_state(self, state: str, detail: str) -> None:
        """The run entered ``state``: starting, ramp_in, streaming, ramp_out, fault, stopped
        (``detail`` says why, e.g. the error or the stop reason)."""
        ...


class MotionPipeline(Protocol):
    """What the runtime needs from the pipeline (:class:`controller.pipeline.Pipeline`)."""

    @property
    def lookahead_ms(self) -> float:
        """Look-ahead of the whole pipeline in ms (read only: Pipeline computes it)."""
        ...

    def lookahead_breakdown(self) -> dict[str, float]:
        """Look-ahead of each stage in ms."""
        ...

    def push(self, samples: np.ndarray, t_capture: float) -> Frames:
        """Consume one audio block captured from ``t_capture``; return the frames now final."""
        ...

    def flush(self) -> Frames:
        """End of the stream: return the remaining frames."""
        ...


@dataclass
class _Pending:
    """One frame waiting for its presentation time."""

    index: int
    t_capture: float
    pts: float
    energy: float
    raw: np.ndarray
    filtered: np.ndarray
    target: np.ndarray
    late: bool
    written: bool = False  # written to at least one joint


class AudioFeeder:
    """Runs an audio source in a thread and hands its blocks over through a bounded queue.

    Args:
        source: Object with ``blocks()`` yielding blocks with ``samples`` and ``t_capture``.
        maxsize: Queue bound in blocks; when full the oldest block is dropped and counted.
        on_block: Called in the audio thread with each block (audio playback hooks here so
            that sound is scheduled as early as possible).
    """

    def __init__(self, source: Any, maxsize: int, on_block: Callable[[Any], None] | None = None
                 ) -> None:
        self.source = source
        self.queue: queue.Queue = queue.Queue(maxsize=maxsize)
        self.on_block = on_block
        self.overflows = 0
        self.blocks_in = 0
        self.error: BaseException | None = None
        self.finished = threading.Event()
        self.arrived = threading.Event()  # set when the loop has work (see wake_at_sample)
        # Set the event only once the stream has reached this many samples (the pipeline's
        # next batch of work); None = on every block. Written by the control loop.
        self.wake_at_sample: int | None = None
        self.samples_in = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="headsync-audio", daemon=True)

    def start(self) -> None:
        """Start the background thread that reads the source into the queue."""
        self._thread.start()

    def _run(self) -> None:
        try:
            for block in self.source.blocks():
                if self._stop.is_set():
                    break
                self.blocks_in += 1
                if self.on_block is not None:
                    self.on_block(block)
                try:
                    self.queue.put_nowait(block)
                except queue.Full:
                    # The loop has stalled: keep the newest audio, drop the oldest.
                    with contextlib.suppress(queue.Empty):
                        self.queue.get_nowait()
                    self.overflows += 1
                    self.queue.put_nowait(block)
                self.samples_in = int(block.start_sample) + len(block.samples)
                wake_at = self.wake_at_sample
                if wake_at is None or self.samples_in >= wake_at:
                    self.arrived.set()
        except BaseException as exc:  # reported to the control loop, which goes to safe pose
            self.error = exc
        finally:
            self.finished.set()
            self.arrived.set()

    def drain(self) -> list:
        """Every block queued so far (non-blocking)."""
        out = []
        while True:
            try:
                out.append(self.queue.get_nowait())
            except queue.Empty:
                return out

    @property
    def exhausted(self) -> bool:
        """The source has ended and every block has been taken."""
        return self.finished.is_set() and self.queue.empty()

    def stop(self, timeout: float = 1.0) -> None:
        """Ask the thread to end, close the source if it can be closed, and wait a little."""
        self._stop.set()
        close = getattr(self.source, "close", None)
        if callable(close):
            try:
                close()
            except Exception:  # closing a broken device must not mask the real error
                log.debug("closing the audio source failed", exc_info=True)
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout)


def _pct(values: list[float] | np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def _stats(values: list[float] | np.ndarray) -> dict[str, float | None]:
    return {"p50": _pct(values, 50), "p99": _pct(values, 99),
            "max": float(np.max(values)) if len(values) else None}


class Runtime:
    """The control loop: see the module docstring for the scheduling rules.

    Args:
        config: Pipeline configuration (rates, runtime section).
        profile: Robot profile (neutral pose).
        driver: The head backend (not yet started).
        pipeline: A :class:`MotionPipeline`.
        source: Audio source (``blocks()``), started by the runtime after the start-up ramp.
        meta: Run description for the summary and telemetry (mode, backend, input, filter).
        telemetry_path: CSV telemetry file, or None.
        summary_path: Summary JSON written at exit, or None.
        player: Optional delayed audio player with ``push(block)``, ``start()`` and
            ``close()``; it is fed every block in the audio thread.
        duration_s: Stop after this long of streaming (None: until the input ends or a signal).
        status: Status line (default: stderr).
        observers: :class:`RuntimeObserver` objects told of every tick and state change.
    """

    def __init__(self, config: PipelineConfig, profile: RobotProfile, driver: HeadDriver,
                 pipeline: MotionPipeline, source: Any, *, meta: dict | None = None,
                 telemetry_path: str | Path | None = None,
                 summary_path: str | Path | None = None, player: Any = None,
                 duration_s: float | None = None, status: StatusLine | None = None,
                 observers: list[RuntimeObserver] | None = None) -> None:
        self.config = config
        self.profile = profile
        self.driver = driver
        self.pipeline = pipeline
        self.source = source
        self.meta = dict(meta or {})
        self.player = player
        self.duration_s = duration_s
        self.summary_path = Path(summary_path) if summary_path else None
        self.status = status if status is not None else StatusLine()
        self.observers: list[RuntimeObserver] = list(observers or [])
        self.last_state: JointState | None = None  # the latest read-back, for observers
        rt = config.runtime
        self.dt = 1.0 / rt.control_rate_hz
        self.policy = rt.late_policy
        self.neutral = np.array([profile.joint(j).neutral_rad for j in JOINT_ORDER])
        self.lookahead_ms = float(pipeline.lookahead_ms)
        self.breakdown = {k: float(v) for k, v in pipeline.lookahead_breakdown().items()}
        # The source's own delivery latency beyond one block (a microphone's blocks arrive a
        # few ms after their last sample was captured; a file's at once).
        source_ms = 1e3 * float(getattr(source, "delivery_margin_s", 0.0) or 0.0)
        self.delay_breakdown = {"lookahead": self.lookahead_ms, "block": config.audio.block_ms,
                                "source": source_ms, "margin": rt.latency_margin_ms}
        # Capture -> the earliest time a frame is ready and can be written (its first write).
        self.command_delay_s = sum(self.delay_breakdown.values()) / 1e3
        # Lag compensation: joint j is written lead_ticks[j] ticks before the frame's
        # presentation time, its servo lag (profile lag_ms) rounded to ticks, so that the
        # head *arrives* at the presentation time. No frame is ready earlier than
        # command_delay_s after its capture (the worst-placed frame of every filter batch
        # needs the whole look-ahead), so the lead is added to the presentation delay.
        self.servo_lag_ms = np.array([float(getattr(profile.joint(j), "lag_ms", 0.0) or 0.0)
                                      for j in JOINT_ORDER])
        self.lead_ticks = lead_ticks(self.servo_lag_ms, rt.control_rate_hz)
        self._lead_s = self.lead_ticks * self.dt
        self._lead_max_s = float(self._lead_s.max())
        self.delay_breakdown["servo_lead"] = self._lead_max_s * 1e3
        # Presentation delay D: capture -> the head at the frame's pose; the sound is delayed
        # by this much with --play-audio.
        self.delay_s = self.command_delay_s + self._lead_max_s
        self.meta.setdefault("late_policy", self.policy)
        self._telemetry = None
        if telemetry_path:
            self._telemetry = TelemetryWriter(telemetry_path, {
                **self.meta, "lookahead_ms": self.lookahead_ms,
                "lookahead_breakdown_ms": self.breakdown,
                "presentation_delay_ms": self.delay_s * 1e3,
                "command_delay_ms": self.command_delay_s * 1e3,
                "servo_lead_ms": (self._lead_s * 1e3).tolist(),
                "control_rate_hz": rt.control_rate_hz})
        self.feeder = AudioFeeder(source, config.audio.queue_blocks,
                                  on_block=player.push if player is not None else None)
        # --- state ---
        self._stop_reason: str | None = None
        self._deadline = 0.0
        self._shift: float | None = None
        self._tick = 0
        self._last_wake: float | None = None
        self._skip_period = False
        self._pending: deque[_Pending] = deque()
        # Frames already written to the joints with the longest lead, not yet to all.
        self._active: deque[_Pending] = deque()
        self._caught_up = True  # every joint shows the newest frame written
        self._max_pending = math.ceil(self.delay_s / self.dt) + config.audio.queue_blocks + 50
        self._last_target = self.neutral.copy()
        self._last_sent = self.neutral.copy()
        self._stream_start: float | None = None
        self._t_start = 0.0
        # --- counters ---
        self.frames_written = 0
        self.frames_produced = 0
        self.late_frames = 0
        self.dropped_frames = 0
        self.dropped_by: dict[str, int] = {}  # late, superseded, overflow, stop
        self.held_ticks = 0
        self.overruns = 0
        self.latencies_ms: list[float] = []
        self.periods_ms: list[float] = []
        self.compute_ms: list[float] = []
        self.bus_ms: list[float] = []
        self._recent_lat: deque[float] = deque(maxlen=STATUS_WINDOW_FRAMES)
        self._status_next = 0.0
        self._status_ticks = 0
        self._status_t = 0.0
        self.summary: dict | None = None
        self.realtime = False

    # --- public ---------------------------------------------------------------------------

    def request_stop(self, reason: str) -> None:
        """Ask the loop to ramp to neutral and stop at the next tick (signal-safe)."""
        if self._stop_reason is None:
            self._stop_reason = reason

    def run(self) -> dict:
        """Start the head, ramp in, stream until the end, ramp out, stop; return the summary.

        Raises:
            RuntimeFailure: the head could not be started, or the pipeline, the audio input or
                the driver failed mid-run (the head was brought to neutral and stopped first,
                telemetry and summary were written).
            InputError: the driver refused its configuration at start-up.
        """
        old_handlers = self._install_signals()
        error: BaseException | None = None
        started = False
        old_sched = None
        self._t_start = time.monotonic()
        self._notify_state("starting", str(self.meta.get("backend", "")))
        try:
            try:
                state = self.driver.start()
            except (InputError, RuntimeFailure):
                raise
            except Exception as exc:
                raise RuntimeFailure(f"cannot start the head: {exc}") from exc
            started = True
            # After driver.start(): threads the driver started (the Dynamixel read thread
            # busy-waits on the bus) must not inherit a real-time policy; the audio feeder
            # and the player, started later, do.
            old_sched = _request_realtime(self.config.runtime.control_rate_hz)
            pose = np.asarray(state.position_rad, dtype=float).reshape(3)
            if not np.all(np.isfinite(pose)):
                raise RuntimeFailure(f"the head reported a non-finite pose {pose.tolist()}")
            self._last_sent = pose.copy()
            self._deadline = time.monotonic()
            self._ramp(pose, self.neutral, "ramp_in")
            if self._stop_reason is None:
                self._stream()
        except KeyboardInterrupt:
            self.request_stop("SIGINT")
        except BaseException as exc:
            error = exc
            log.error("run failed: %s; bringing the head to its safe pose", exc)
            self._notify_state("fault", str(exc))
        finally:
            self.feeder.stop()
            self._discard_pending()
            if started:
                self._shutdown(error)
            self._restore_signals(old_handlers)
            _restore_scheduler(old_sched)
            self.realtime = old_sched is not None
            self.status.close()
            self.summary = self._summary(error)
            if self._telemetry is not None:
                self._telemetry.close(self.summary)
            if self.player is not None:
                _close_quietly(self.player)
            if self.summary_path is not None:
                self._write_summary()
            self._notify_state("stopped", self.summary["stopped_by"] if error is None
                               else f"error: {error}")
        # A head that may still be under torque fails the run (exit 1) whatever else happened,
        # and the last line says which servos (the driver's report, core/head.py).
        unsafe = self._unsafe_shutdown()
        if error is not None:
            if unsafe:
                raise RuntimeFailure(f"{error}; {unsafe}") from error
            if isinstance(error, InputError | RuntimeFailure):
                raise error
            raise RuntimeFailure(f"{type(error).__name__}: {error}") from error
        if unsafe:
            raise RuntimeFailure(unsafe)
        return self.summary

    def _unsafe_shutdown(self) -> str:
        """The driver's line naming servos not confirmed safe at stop ('' if none or unknown)."""
        report = getattr(self.driver, "shutdown_report", None)
        return "" if report is None or report.safe else report.message()

    # --- phases -----------------------------------------------------------------------------

    def _shutdown(self, error: BaseException | None) -> None:
        """Ramp to neutral from the last pose sent, then stop the driver (always)."""
        try:
            if not isinstance(error, _DriverError):
                self._deadline = max(self._deadline, time.monotonic())
                self._ramp(self._last_sent, self.neutral, "ramp_out")
        except Exception:
            log.exception("ramp to neutral failed")
        finally:
            try:
                self.driver.stop()
            except Exception:
                log.exception("driver.stop() failed")

    def _ramp(self, start: np.ndarray, end: np.ndarray, phase: str) -> None:
        """A raised-cosine move from ``start`` to ``end`` over ``runtime.ramp_s``."""
        self._notify_state(phase, self._stop_reason or "")
        n = max(1, round(self.config.runtime.ramp_s / self.dt))
        for k in range(1, n + 1):
            wake = self._wait()
            s = 0.5 - 0.5 * math.cos(math.pi * k / n)
            target = start + (end - start) * s
            t_written, sent = self._write(target)
            self._record(TickRow(tick=self._tick, t=t_written, phase=phase, target=target,
                                 sent=sent, read=self._read(),
                                 wake_late_ms=(wake - self._deadline) * 1e3))
            self._advance()
            if phase == "ramp_in" and self._stop_reason is not None:
                return

    def _stream(self) -> None:
        self.feeder.start()
        if self.player is not None:
            self.player.start()
        self._notify_state("streaming", "")
        flushed = False
        self._stream_start = time.monotonic()
        # Batches are computed as soon as their audio arrives, in the slack before they are
        # due: computed in the due tick, a 2-frame batch of the low-latency mode had 5 ms
        # for wake-up and compute, and 82 of 1764 frames came late on a loaded machine (8
        # so; medians of 3 runs). Except on a bus whose driver thread busy-waits in this
        # interpreter: waking for every 2-frame batch cost 24 bus errors in 3 s on the
        # Dynamixel bus, so there only big batches (the paper mode's 25-frame windows) are
        # computed on arrival.
        early = not getattr(self.driver, "wake_on_ticks_only", False) or \
            int(getattr(self.pipeline, "batch_frames", 1)) >= EARLY_BATCH_FRAMES
        while True:
            wake = self._wait(process_audio=early)
            if self._stop_reason is not None:
                return
            self._process_audio()
            if self.feeder.error is not None:
                raise AudioInputError(f"audio input failed: {self.feeder.error}")
            if not flushed and self.feeder.exhausted:
                t0 = time.monotonic()
                self._enqueue(self._safe(self.pipeline.flush))
                self.compute_ms.append((time.monotonic() - t0) * 1e3)
                flushed = True
            self._play_tick(wake)
            if flushed and not self._pending and self._caught_up:
                self._stop_reason = self._stop_reason or "end of input"
                return
            if self.duration_s is not None and time.monotonic() - self._stream_start \
                    >= self.duration_s:
                self._stop_reason = "duration"
                return
            self._advance()

    # --- one tick ---------------------------------------------------------------------------

    def _push_block(self, block: Any) -> None:
        # NaN/inf samples are counted and silenced by the source and again by the pipeline.
        samples = np.asarray(block.samples, dtype=np.float32).reshape(-1)
        t_capture = float(block.t_capture)
        if self._shift is None:
            # Phase-align the tick grid with the presentation times (frame 0 centred here).
            first_pts = t_capture + self.delay_s
            offset = (first_pts - self._deadline) % self.dt
            self._shift = offset if offset >= self.dt / 2 else offset + self.dt
        frames = self._safe(lambda: self.pipeline.push(samples, t_capture))
        self._enqueue(frames)

    def _safe(self, fn: Callable[[], Frames]) -> Frames:
        try:
            frames = fn()
        except (InputError, RuntimeFailure):
            raise
        except Exception as exc:
            raise RuntimeFailure(f"pipeline failed: {type(exc).__name__}: {exc}") from exc
        return frames

    def _enqueue(self, frames: Frames) -> None:
        # A frame that arrives after its tick's slot has ended is late (missed its tick).
        late_before = time.monotonic() - self.dt / 2
        for i in range(len(frames)):
            target = np.asarray(frames.targets[i], dtype=float)
            if not np.all(np.isfinite(target)):
                # Never send NaN to a head: treat the frame as lost, hold the last target.
                log.warning("pipeline produced a non-finite target for frame %d; holding",
                            int(frames.index[i]))
                target = self._last_target.copy()
            pts = float(frames.t_capture[i]) + self.delay_s
            late = pts - self._lead_max_s <= late_before  # missed its first (earliest) write
            self.frames_produced += 1
            if late:
                self.late_frames += 1
            self._pending.append(_Pending(int(frames.index[i]), float(frames.t_capture[i]), pts,
                                          float(frames.energy[i]), np.asarray(frames.raw[i]),
                                          np.asarray(frames.filtered[i]), target, late))
        while len(self._pending) > self._max_pending:
            self._drop(self._pending.popleft(), "overflow")

    def _play_tick(self, wake: float) -> None:
        """Write this tick's frame (or hold) and record it.

        Joint j shows frame i from the tick nearest to ``pts_i - lead_j`` (its servo lag
        early, see ``__init__``); with no lag every joint shows it at ``pts_i``. The frame a
        row and its latency refer to is the one newly written to the joints with the
        longest lead (its first write).
        """
        due: list[_Pending] = []
        # Frames due by the nearest tick. After a late wake-up the frame nearest to *now* is
        # the right one to show (latency stays at the presentation delay); the ones before
        # it are superseded.
        horizon = max(self._deadline, time.monotonic()) + self.dt / 2
        while self._pending and self._pending[0].pts - self._lead_max_s <= horizon:
            due.append(self._pending.popleft())
        if self.policy == "skip":
            for f in due:
                if f.late:
                    self._drop(f, "late")
            due = [f for f in due if not f.late]
        self._active.extend(due)
        target = self._last_target.copy()
        # The joints with the longest lead first: a frame they skip (several due at once) is
        # superseded for every joint, so each frame is written to all joints or to none.
        order = np.argsort(-self._lead_s, kind="stable")
        newest: list[_Pending | None] = [None] * len(order)
        for rank, j in enumerate(order):
            lead = self._lead_s[j]
            pick = None
            for f in self._active:
                if f.pts - lead > horizon:
                    break
                pick = f
            newest[j] = pick
            if pick is not None:
                target[j] = pick.target[j]
            if rank == 0 and pick is not None:
                kept: deque[_Pending] = deque()
                for f in self._active:
                    if f is not pick and not f.written and f.pts <= pick.pts:
                        self._drop(f, "superseded")
                    else:
                        kept.append(f)
                self._active = kept
        first = newest[int(order[0])]
        chosen = first if first is not None and not first.written else None
        if first is not None:
            first.written = True
        # Frames older than what the last-written joint shows are done with.
        last = newest[int(order[-1])]
        while last is not None and self._active and self._active[0] is not last:
            f = self._active.popleft()
            if not f.written:
                self._drop(f, "superseded")
        self._caught_up = not self._active or self._active[-1] is last
        t_written, sent = self._write(target)
        row = TickRow(tick=self._tick, t=t_written, phase="hold", target=target, sent=sent,
                      read=self._read(), wake_late_ms=(wake - self._deadline) * 1e3)
        self._last_target = target
        if chosen is None:
            self.held_ticks += 1
        else:
            latency = (t_written - chosen.t_capture) * 1e3
            self.latencies_ms.append(latency)
            self._recent_lat.append(latency)
            self.frames_written += 1
            row.phase, row.frame, row.t_capture, row.energy = ("run", chosen.index,
                                                               chosen.t_capture, chosen.energy)
            row.raw, row.filt, row.latency_ms, row.late = (chosen.raw, chosen.filtered, latency,
                                                           int(chosen.late))
        self._record(row)
        self._maybe_status(t_written)

    def _discard_pending(self) -> None:
        """Frames still waiting when the run stops are recorded as dropped ("stop")."""
        while self._pending:
            self._drop(self._pending.popleft(), "stop")
        while self._active:
            f = self._active.popleft()
            if not f.written:
                self._drop(f, "stop")

    def _drop(self, f: _Pending, why: str) -> None:
        self.dropped_frames += 1
        self.dropped_by[why] = self.dropped_by.get(why, 0) + 1
        log.debug("dropped frame %d (%s)", f.index, why)
        self._record(TickRow(tick=self._tick, t=time.monotonic(), phase="dropped", frame=f.index,
                             t_capture=f.t_capture, energy=f.energy, raw=f.raw, filt=f.filtered,
                             target=f.target, late=int(f.late)))

    def _write(self, target: np.ndarray) -> tuple[float, np.ndarray]:
        t0 = time.monotonic()
        try:
            sent = self.driver.write_targets(np.asarray(target, dtype=float))
        except Exception as exc:
            raise _DriverError(f"writing targets to the head failed: {exc}") from exc
        t1 = time.monotonic()
        self.bus_ms.append((t1 - t0) * 1e3)
        sent = np.asarray(sent, dtype=float).reshape(3)
        self._last_sent = sent
        return t1, sent

    def _read(self) -> np.ndarray:
        state = self.driver.read_state()
        if state is None:
            return np.full(3, np.nan)
        self.last_state = state
        return np.asarray(state.position_rad, dtype=float).reshape(3)

    def _record(self, row: TickRow) -> None:
        if self._telemetry is not None:
            self._telemetry.write(row)
        for obs in list(self.observers):
            try:
                obs.on_tick(row, self)
            except Exception:
                self._detach(obs)

    def _notify_state(self, state: str, detail: str) -> None:
        for obs in list(self.observers):
            try:
                obs.on_state(state, detail)
            except Exception:
                self._detach(obs)

    def _detach(self, obs: RuntimeObserver) -> None:
        # A watcher's bug must never stop or delay the head: it is dropped, once, loudly.
        log.exception("runtime observer %r failed; detached", obs)
        with contextlib.suppress(ValueError):
            self.observers.remove(obs)

    # --- clock ------------------------------------------------------------------------------

    def _process_audio(self) -> None:
        """Push every block that has arrived through the pipeline (frames are queued for
        their presentation times)."""
        blocks = self.feeder.drain()
        if not blocks:
            return
        t0 = time.monotonic()
        for block in blocks:
            self._push_block(block)
        self.compute_ms.append((time.monotonic() - t0) * 1e3)
        # Wake early again only when a block completes the pipeline's next batch: fewer
        # wake-ups of this (real-time) thread leave a driver's bus thread alone.
        need = getattr(self.pipeline, "samples_for_next_output", None)
        self.feeder.wake_at_sample = need() if callable(need) else None

    def _wait(self, process_audio: bool = False) -> float:
        """Sleep until the current deadline; return the wake-up time.

        With ``process_audio``, audio arriving before the deadline is processed at once
        rather than at the next tick: the frames a block completes are computed while the
        loop waits, so a tick only writes, and the compute time (a post-filter window's
        batch: MFCC, regressor and autoencoder) never delays a write or makes a frame late.
        """
        while True:
            remaining = self._deadline - time.monotonic()
            if remaining <= 0:
                break
            if not process_audio:
                time.sleep(remaining)
                break
            if not self.feeder.arrived.wait(remaining):
                break
            self.feeder.arrived.clear()
            if self.feeder.error is not None:
                break  # the caller goes to the safe pose at once
            self._process_audio()
        wake = time.monotonic()
        if self._last_wake is not None and not self._skip_period:
            self.periods_ms.append((wake - self._last_wake) * 1e3)
        self._skip_period = False
        self._last_wake = wake
        return wake

    def _advance(self) -> None:
        """Move to the next absolute deadline, skipping the ones already missed."""
        self._tick += 1
        self._status_ticks += 1
        if self._shift is not None and self._shift > 0:
            self._deadline += self._shift
            self._shift = 0.0
            self._skip_period = True  # the one deliberately shorter/longer period
        else:
            self._deadline += self.dt
        missed = math.floor((time.monotonic() - self._deadline) / self.dt)
        if missed >= 1:
            self.overruns += missed
            self._deadline += missed * self.dt
            self._tick += missed  # tick numbers stay grid slots: t = t0 + tick / rate
            self._skip_period = True

    # --- status, signals, summary -------------------------------------------------------

    def _maybe_status(self, now: float) -> None:
        if now < self._status_next:
            return
        interval = self.config.runtime.status_interval_s
        rate = self._status_ticks / (now - self._status_t) if self._status_t else 0.0
        if self._status_t:
            self.status.update(StatusSnapshot(
                elapsed_s=now - (self._stream_start or now), frames=self.frames_written,
                latency_ms=np.array(self._recent_lat), loop_rate_hz=rate,
                late_frames=self.late_frames, bus_errors=self.driver.stats.bus_errors,
                audio_overflows=self.audio_overflows))
        self._status_t, self._status_ticks = now, 0
        self._status_next = now + interval
        if self._telemetry is not None:
            self._telemetry.flush()

    @property
    def audio_overflows(self) -> int:
        """Audio lost: device overflows, source dropouts and blocks dropped by the feeder."""
        stats = getattr(self.source, "stats", None)
        own = (getattr(stats, "overflows", 0) or 0) + (getattr(stats, "dropouts", 0) or 0)
        return self.feeder.overflows + int(own)

    @property
    def bad_samples(self) -> int:
        """NaN or inf samples replaced by silence (by the source or the pipeline)."""
        stats = getattr(self.source, "stats", None)
        return int(getattr(stats, "nonfinite", 0) or 0) + int(
            getattr(self.pipeline, "nonfinite_samples", 0) or 0)

    def _install_signals(self) -> dict:
        if threading.current_thread() is not threading.main_thread():
            return {}
        old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda signum, _f: self.request_stop(
                signal.Signals(signum).name))
        return old

    @staticmethod
    def _restore_signals(old: dict) -> None:
        for sig, handler in old.items():
            signal.signal(sig, handler)

    def _summary(self, error: BaseException | None) -> dict:
        periods = np.array(self.periods_ms)
        jitter = np.abs(periods - self.dt * 1e3) if len(periods) else periods
        stats = self.driver.stats
        elapsed = time.monotonic() - self._t_start
        return {
            **self.meta,
            "frames": self.frames_written,
            "frames_produced": self.frames_produced,
            "late_frames": self.late_frames,
            "dropped_frames": self.dropped_frames,
            "dropped_by": dict(self.dropped_by),
            "held_ticks": self.held_ticks,
            "overruns": self.overruns,
            "ticks": self._tick,
            "lookahead_ms": self.lookahead_ms,
            "lookahead_breakdown_ms": self.breakdown,
            "presentation_delay_ms": self.delay_s * 1e3,
            "presentation_delay_breakdown_ms": self.delay_breakdown,
            **self.head_latency(),
            "latency_ms": _stats(self.latencies_ms),
            "loop_jitter_ms": _stats(jitter),
            "loop_period_ms": {"mean": float(periods.mean()) if len(periods) else None},
            "compute_ms": _stats(self.compute_ms),
            "bus_ms": _stats(self.bus_ms),
            "bus_errors": stats.bus_errors,
            "driver": asdict(stats),
            "realtime_priority": self.realtime,
            "audio_overflows": self.audio_overflows,
            "bad_samples": self.bad_samples,
            "duration_s": elapsed,
            "stopped_by": "error" if error is not None else (self._stop_reason or "end of input"),
            "error": None if error is None else str(error),
            "telemetry": str(self._telemetry.path) if self._telemetry is not None else None,
            # Per servo, how the head was left ("torque off, confirmed", ...); drivers without
            # a bus to confirm on report none.
            "shutdown": _shutdown_outcome(self.driver),
        }

    def head_latency(self) -> dict[str, Any]:
        """When the sound plays and when the head gets there, next to the command latency.

        ``latency_ms`` (measured) is capture -> the frame's first write (the joints with the
        longest lead); joint j is written ``lead_max - lead_j`` later and arrives its
        ``lag_ms`` after that. ``speech_to_motion_ms`` is that arrival, measured latency p50
        plus the profile's lag (the mean over the joints; per joint in ``..._by_joint``), the
        same as ``audio_delay_ms`` up to the rounding of each lag to whole ticks. With no lag
        in the profile (``servo_lag_known`` false) it is the command latency only.
        """
        lat = _pct(self.latencies_ms, 50)
        first = self.command_delay_s * 1e3 if lat is None else lat
        lead = self._lead_s * 1e3
        arrive = first + (self._lead_max_s * 1e3 - lead) + self.servo_lag_ms
        return {
            "audio_delay_ms": self.delay_s * 1e3,
            "command_delay_ms": self.command_delay_s * 1e3,
            "servo_lag_ms": dict(zip(JOINT_ORDER, self.servo_lag_ms.tolist(), strict=True)),
            "servo_lead_ms": dict(zip(JOINT_ORDER, lead.tolist(), strict=True)),
            "servo_lag_known": bool(np.all(self.servo_lag_ms > 0)),
            "speech_to_motion_ms": float(np.mean(arrive)),
            "speech_to_motion_by_joint_ms": dict(zip(JOINT_ORDER, arrive.tolist(), strict=True)),
        }

    def _write_summary(self) -> None:
        path = self.summary_path
        if path is None:  # no --summary-json
            return
        from headsync.core.errors import InputError
        from headsync.core.files import write_text_atomically

        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomically(path, json.dumps(self.summary, indent=2) + "\n")
        except OSError as exc:
            log.error("cannot write the summary %s: %s", self.summary_path, exc.strerror)
        except InputError as exc:
            log.error("cannot write the summary: %s", exc)


def _shutdown_outcome(driver: Any) -> dict[str, str] | None:
    """``{joint: outcome}`` of the driver's safe-state sequence, or None without one."""
    report = getattr(driver, "shutdown_report", None)
    return None if report is None else report.as_dict()


class _DriverError(RuntimeFailure):
    """The driver failed while writing: do not try to ramp on it again."""


class AudioInputError(RuntimeFailure):
    """The audio source failed mid-run (device gone, read error)."""


# With a driver that wakes on ticks only: process audio on arrival (between ticks) when the
# pipeline releases this many frames at once.
EARLY_BATCH_FRAMES = 10
# SCHED_FIFO priority of the control loop: above every normal process, below the kernel's own
# real-time threads (50) and audio servers (typically 20 or more).
REALTIME_PRIORITY = 10


def _request_realtime(rate_hz: float) -> tuple[int, int] | None:
    """Put the calling thread on SCHED_FIFO when the OS allows it; return what to restore.

    On this 2-core machine with a training job in the background, plain sleeps wake up to
    13 ms late (loop jitter p99 2.8-4.2 ms at nice 10); a real-time policy is the standard
    cure. The loop sleeps most of each 10 ms tick, so it cannot starve the machine. Without
    the permission (no root, no CAP_SYS_NICE, no rtprio limit) the run continues as before.
    """
    if not hasattr(os, "sched_setscheduler"):
        return None
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(REALTIME_PRIORITY))
    except (OSError, AttributeError) as exc:
        log.debug("no real-time scheduling for the %g Hz loop: %s", rate_hz, exc)
        return None
    log.debug("control loop on SCHED_FIFO priority %d", REALTIME_PRIORITY)
    return old


def _restore_scheduler(old: tuple[int, int] | None) -> None:
    if old is None:
        return
    try:
        os.sched_setscheduler(0, old[0], os.sched_param(old[1]))
    except OSError:
        log.debug("could not restore the scheduling policy", exc_info=True)


def _close_quietly(obj: Any) -> None:
    try:
        obj.close()
    except Exception:
        log.debug("closing %r failed", obj, exc_info=True)
