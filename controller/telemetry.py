"""Run telemetry: one CSV row per control tick, flushed as it goes.

The file survives a ``kill -9`` up to the last flush (at most ``flush_interval_s``, 1 s by
default, is lost): rows go to the operating system at least once a second, and the reader
ignores a partly written last line. Layout::

    # headsync telemetry {"version": 1, "mode": ..., ...}      <- JSON metadata
    tick,t,phase,frame,t_capture,energy,raw_rx,...                <- header
    0,12.345678,ramp_in,-1,nan,nan,...                            <- one row per tick
    # summary {...}                                               <- written at a clean exit

Times are ``time.monotonic()`` seconds. ``t_capture`` is the capture time of the audio
sample at the frame's centre; ``latency_ms`` is the write time minus that capture time.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from headsync.core.errors import InputError

log = logging.getLogger(__name__)
MAGIC = "# headsync telemetry "
SUMMARY = "# summary "
COLUMNS = (
    "tick", "t", "phase", "frame", "t_capture", "energy",
    "raw_rx", "raw_ry", "raw_rz", "filt_rx", "filt_ry", "filt_rz",
    "target_pan", "target_tilt", "target_roll",
    "sent_pan", "sent_tilt", "sent_roll",
    "read_pan", "read_tilt", "read_roll",
    "latency_ms", "late", "wake_late_ms",
)
TEXT_COLUMNS = ("phase",)
INT_COLUMNS = ("tick", "frame", "late")
NAN3 = (math.nan, math.nan, math.nan)


@dataclass
class Telemetry:
    """A telemetry file read back: metadata, columns as arrays, and the summary if any."""

    meta: dict
    columns: dict[str, np.ndarray]
    summary: dict | None = None
    truncated: bool = False
    path: str = ""

    def __len__(self) -> int:
        return len(self.columns["tick"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def triple(self, prefix: str) -> np.ndarray:
        """Three columns as (n, 3): ``raw``/``filt`` -> rx ry rz, ``target``/``sent``/``read``
        -> pan tilt roll."""
        names = ("rx", "ry", "rz") if prefix in ("raw", "filt") else ("pan", "tilt", "roll")
        return np.column_stack([self.columns[f"{prefix}_{n}"] for n in names])


@dataclass
class TickRow:
    """One control tick as the runtime records it (NaN where a value does not apply)."""

    tick: int
    t: float
    phase: str
    frame: int = -1
    t_capture: float = math.nan
    energy: float = math.nan
    raw: tuple | np.ndarray = NAN3
    filt: tuple | np.ndarray = NAN3
    target: tuple | np.ndarray = NAN3
    sent: tuple | np.ndarray = NAN3
    read: tuple | np.ndarray = NAN3
    latency_ms: float = math.nan
    late: int = 0
    wake_late_ms: float = math.nan


def _g(v: float) -> str:
    return "nan" if not math.isfinite(v) else f"{v:.7g}"


class TelemetryWriter:
    """Append tick rows to a CSV file, handing them to the OS at least every second.

    Args:
        path: File to create (its folder is created too).
        meta: JSON-serialisable run metadata written in the first line.
        flush_interval_s: Longest time rows may sit in the process's buffer.
    """

    def __init__(self, path: str | Path, meta: dict, flush_interval_s: float = 1.0) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh: TextIO | None = self.path.open("w", buffering=1 << 16)
        except OSError as exc:
            raise InputError(f"telemetry file {self.path}: {exc.strerror}") from None
        self.flush_interval_s = flush_interval_s
        self.rows = 0
        self._fh.write(MAGIC + json.dumps({"version": 1, **meta}) + "\n")
        self._fh.write(",".join(COLUMNS) + "\n")
        self._fh.flush()
        self._last_flush = time.monotonic()

    def write(self, row: TickRow) -> None:
        """Append one row; flush if the last flush is older than ``flush_interval_s``."""
        if self._fh is None:
            return
        r, f, tg, s, rd = row.raw, row.filt, row.target, row.sent, row.read
        self._fh.write(
            f"{row.tick},{row.t:.6f},{row.phase},{row.frame},{row.t_capture:.6f},"
            f"{_g(row.energy)},{_g(r[0])},{_g(r[1])},{_g(r[2])},{_g(f[0])},{_g(f[1])},"
            f"{_g(f[2])},{_g(tg[0])},{_g(tg[1])},{_g(tg[2])},{_g(s[0])},{_g(s[1])},{_g(s[2])},"
            f"{_g(rd[0])},{_g(rd[1])},{_g(rd[2])},{_g(row.latency_ms)},{row.late},"
            f"{_g(row.wake_late_ms)}\n")
        self.rows += 1
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Hand buffered rows to the OS (enough to survive the process being killed)."""
        if self._fh is not None:
            self._fh.flush()
            self._last_flush = time.monotonic()

    def close(self, summary: dict | None = None) -> None:
        """Write the summary line (if given), flush and close. Safe to call twice."""
        if self._fh is None:
            return
        if summary is not None:
            self._fh.write(SUMMARY + json.dumps(summary) + "\n")
        self._fh.close()
        self._fh = None


def _parses(kind: type, text: str) -> bool:
    try:
        kind(text)
    except ValueError:
        return False
    return True


def read_telemetry(path: str | Path) -> Telemetry:
    """Read a telemetry CSV, including one cut short by a crash.

    Raises:
        InputError: The file is missing or is not a headsync telemetry file.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset "
                         f"{exc.start}), so not a headsync telemetry file") from None
    except OSError as exc:
        raise InputError(f"telemetry file {path}: {exc.strerror}") from None
    lines = text.split("\n")
    # A file killed mid-write may end without a newline: that last line is incomplete.
    truncated = bool(lines) and lines[-1] != ""
    complete = lines[:-1]
    if len(complete) < 2 or not complete[0].startswith(MAGIC):
        raise InputError(f"{path}: not a headsync telemetry file")
    try:
        meta = json.loads(complete[0][len(MAGIC):])
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: bad metadata line: {exc}") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}:1: bad metadata line: expected a JSON object, got "
                         f"{type(meta).__name__}")
    header = complete[1].split(",")
    if tuple(header) != COLUMNS:
        raise InputError(f"{path}: unexpected columns {header[:4]}...")
    summary = None
    rows: list[list[str]] = []
    line_nos: list[int] = []
    for line_no, line in enumerate(complete[2:], start=3):
        if line.startswith(SUMMARY):
            try:
                summary = json.loads(line[len(SUMMARY):])
            except json.JSONDecodeError as exc:
                raise InputError(f"{path}:{line_no}: bad summary line: {exc}") from None
            continue
        parts = line.split(",")
        if len(parts) == len(COLUMNS):
            rows.append(parts)
            line_nos.append(line_no)
    cols: dict[str, np.ndarray] = {}
    table = list(zip(*rows, strict=True)) if rows else [()] * len(COLUMNS)
    for name, values in zip(COLUMNS, table, strict=True):
        if name in TEXT_COLUMNS:
            cols[name] = np.array(values, dtype=str)
            continue
        kind = int if name in INT_COLUMNS else float
        try:
            cols[name] = np.array([kind(v) for v in values],
                                  dtype=np.int64 if kind is int else float)
        except ValueError:
            i = next(i for i, v in enumerate(values) if not _parses(kind, v))
            raise InputError(f"{path}:{line_nos[i]}: column {name!r}: not "
                             f"{'an integer' if kind is int else 'a number'}: "
                             f"{values[i]!r}") from None
    return Telemetry(meta=meta, columns=cols, summary=summary, truncated=truncated,
                     path=str(path))
