"""Motion files: the fixed motion CSV (``time,rx,ry,rz``) and OpenFace CSVs.

Everything inside headsync is 100 Hz rotation vectors in radians, shape (n, 3), columns
rx (pitch), ry (yaw), rz (roll). Readers accept any constant rate and resample to 100 Hz.
"""

from __future__ import annotations

import contextlib
import csv
import logging
import math
from array import array
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import numpy as np

from headsync.core.errors import InputError
from headsync.core.files import atomic_output
from headsync.core.rates import FRAME_RATE_HZ

log = logging.getLogger(__name__)
MOTION_HEADER = ("time", "rx", "ry", "rz")
# A time step may differ from the file's mean step by 2 %, or by 1.1 ms for files whose
# timestamps are rounded to the millisecond (OpenFace writes 0.033, 0.067, 0.100, ...).
RATE_TOLERANCE = 0.02
TIME_ROUNDING_S = 0.0011
# Largest rotation-vector component a motion file may hold (16 turns; a head turns < 1).
MAX_ROTATION_RAD = 100.0
# One row as csv.writer writes it (default dialect: "\r\n" ends a row; numbers need no
# quotes). "%" formats floats as format() does, so the text is the same as row-by-row
# csv.writer with f-strings, at a fraction of the cost: one format over a block of rows.
_ROW_FORMAT = "%.6f,%.9g,%.9g,%.9g\r\n"
_WRITE_BLOCK_ROWS = 4096  # rows per format call: bounds the text held for a long array


class MotionCsvWriter:
    """Rows of a motion CSV (or any ``time`` + three columns CSV) written block by block.

    The header is written at once; each :meth:`write` appends its rows with the times
    continuing from the rows before, so a long run is written as it comes instead of held.

    Args:
        fh: a text file opened with ``newline=""``.
        name: what to call the file in messages.
        header: the four column names (default ``time,rx,ry,rz``).
        fs: rows per second (the time column is ``t0 + i / fs``).
        t0: time of the first row.
    """

    def __init__(self, fh: IO[str], name: str | Path = "motion CSV",
                 header: tuple[str, ...] = MOTION_HEADER, fs: float = FRAME_RATE_HZ,
                 t0: float = 0.0) -> None:
        self.name = str(name)
        self.fs = float(fs)
        self.t0 = t0
        self.rows = 0
        self._fh = fh
        csv.writer(fh).writerow(header)

    def write(self, values: np.ndarray) -> None:
        """Append (n, 3) values (radians) as the next n rows.

        Raises:
            InputError: wrong shape, or NaN/inf values (nothing of the block is written).
        """
        values = np.asarray(values, dtype=float)
        if values.ndim != 2 or values.shape[1] != 3:
            raise InputError(f"{self.name}: motion must have shape (n, 3), got {values.shape}")
        if not np.all(np.isfinite(values)):
            raise InputError(f"{self.name}: refusing to write NaN or inf motion")
        for start in range(0, len(values), _WRITE_BLOCK_ROWS):
            block = values[start:start + _WRITE_BLOCK_ROWS]
            rows = np.empty((len(block), 4))
            rows[:, 0] = self.t0 + (self.rows + np.arange(len(block))) / self.fs
            rows[:, 1:] = block
            self._fh.write((_ROW_FORMAT * len(block)) % tuple(rows.ravel().tolist()))
            self.rows += len(block)


@contextlib.contextmanager
def motion_csv_output(path: str | Path, header: tuple[str, ...] = MOTION_HEADER,
                      fs: float = FRAME_RATE_HZ, t0: float = 0.0
                      ) -> Iterator[MotionCsvWriter]:
    """A :class:`MotionCsvWriter` on ``path``, written atomically.

    The rows go to a temporary file beside ``path`` (:func:`~headsync.core.files.atomic_output`)
    that replaces ``path`` only when the ``with`` block ends without an error, so a failed or
    interrupted run leaves no half file.
    """
    with atomic_output(path, "w", newline="", encoding="utf-8") as fh:
        yield MotionCsvWriter(fh, path, header, fs, t0)


def write_motion_csv(path: str | Path, motion: np.ndarray, fs: float = FRAME_RATE_HZ,
                     t0: float = 0.0) -> None:
    """Write (n, 3) rotation vectors in radians as a motion CSV at rate ``fs``."""
    motion = np.asarray(motion, dtype=float)
    if motion.ndim != 2 or motion.shape[1] != 3:
        raise InputError(f"{path}: motion must have shape (n, 3), got {motion.shape}")
    if not np.all(np.isfinite(motion)):
        raise InputError(f"{path}: refusing to write NaN or inf motion")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, "w", newline="") as fh:
        MotionCsvWriter(fh, path, fs=fs, t0=t0).write(motion)


def _parse_float(text: str, path: Path, line: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"{path}:{line}: column {column!r}: not a number: {text!r}") from None
    if not math.isfinite(value):
        raise InputError(f"{path}:{line}: column {column!r}: {text.strip()} is not allowed")
    return value


@contextlib.contextmanager
def _text_errors(path: Path) -> Iterator[None]:
    """Turn a CSV that is not UTF-8 text, or fails part-way, into an InputError naming it."""
    try:
        yield
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text (byte {exc.object[exc.start]:#04x}); save "
                         "the CSV as UTF-8") from None
    except csv.Error as exc:
        raise InputError(f"{path}: not a readable CSV file: {exc}") from None
    except OSError as exc:  # a folder, or a read error part-way
        raise InputError(f"{path}: cannot read: {exc.strerror}") from None


def _read_columns(path: Path, columns: tuple[str, ...], strip_header: bool = False
                  ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The named columns as float64 arrays, and each data row's line number.

    Values are gathered in typed arrays (8 bytes each), not lists of Python floats, so a
    file of n rows costs (columns + 1) * 8 * n bytes however long it is.
    """
    try:
        # utf-8-sig: a spreadsheet's byte-order mark is not part of the first column's name
        fh = path.open(newline="", encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror}") from None
    with _text_errors(path), fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise InputError(f"{path}: empty file (expected header {','.join(columns)})")
        names = [h.strip() if strip_header else h for h in header]
        missing = [c for c in columns if c not in names]
        if missing:
            raise InputError(f"{path}:1: missing column(s) {', '.join(missing)} "
                             f"(header is {','.join(names)})")
        picks = [(names.index(c), c, array("d")) for c in columns]
        lines = array("q")
        width = len(names)
        for row in reader:
            line = reader.line_num
            if not row or all(not cell.strip() for cell in row):
                continue
            if len(row) < width:
                raise InputError(f"{path}:{line}: expected {width} fields, got {len(row)}")
            for i, c, values in picks:
                values.append(_parse_float(row[i], path, line, c))
            lines.append(line)
    if not lines:
        raise InputError(f"{path}: no data rows after the header")
    return ({c: np.frombuffer(values, dtype=np.float64) for _, c, values in picks},
            np.frombuffer(lines, dtype=np.int64))


def _check_times(times: np.ndarray, lines: np.ndarray, path: Path) -> float:
    """Check strictly increasing, constant-rate times; return the rate in Hz."""
    steps = np.diff(times)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = bad[0] + 1
        raise InputError(f"{path}:{lines[i]}: time {times[i]:g} is not after the previous "
                         f"{times[i - 1]:g} (time must increase)")
    if steps.size == 0:
        raise InputError(f"{path}: one frame only; a motion needs at least two (one row has "
                         "no rate)")
    step = float((times[-1] - times[0]) / (len(times) - 1))
    off = np.flatnonzero(np.abs(steps - step) > max(RATE_TOLERANCE * step, TIME_ROUNDING_S))
    if off.size:
        i = off[0] + 1
        raise InputError(f"{path}:{lines[i]}: time step {steps[i - 1]:g} s differs from the "
                         f"file's rate ({step:g} s); resample to a constant rate first")
    return 1.0 / step


def resample_to_frame_rate(x: np.ndarray, fs: float) -> np.ndarray:
    """Resample (n, d) samples at ``fs`` to 100 Hz (polyphase; rational approximation)."""
    if abs(fs - FRAME_RATE_HZ) < 1e-6 * FRAME_RATE_HZ:
        return np.asarray(x, dtype=float)
    from fractions import Fraction

    # scipy.signal costs about 0.8 s to import; writers (headsync predict) never need it.
    from scipy.signal import resample_poly

    ratio = Fraction(FRAME_RATE_HZ / fs).limit_denominator(1000)
    log.info("resampling motion from %.4g Hz to %d Hz (x %s)", fs, FRAME_RATE_HZ, ratio)
    return resample_poly(np.asarray(x, float), ratio.numerator, ratio.denominator, axis=0,
                         padtype="line")


def read_motion_csv(path: str | Path) -> np.ndarray:
    """Read a motion CSV into (n, 3) rotation vectors at 100 Hz.

    Raises:
        InputError: empty file, missing columns, NaN/inf or non-numeric values, time that does
            not increase or is not at a constant rate; the message names file and line.
    """
    path = Path(path)
    cols, lines = _read_columns(path, MOTION_HEADER)
    fs = _check_times(cols["time"], lines, path)
    motion = np.stack([cols["rx"], cols["ry"], cols["rz"]], axis=1)
    # A rotation vector's length is an angle: values of many turns are no head pose (and
    # beyond ~1e154 its length overflows, so the rotation maths cannot even start).
    huge = np.flatnonzero(np.abs(motion).max(axis=1) > MAX_ROTATION_RAD)
    if huge.size:
        i = int(huge[0])
        k = int(np.argmax(np.abs(motion[i])))
        raise InputError(f"{path}:{lines[i]}: column {MOTION_HEADER[k + 1]!r}: "
                         f"{motion[i, k]:g} rad is not a head rotation (|value| must be <= "
                         f"{MAX_ROTATION_RAD:g} rad; motion CSVs are in radians)")
    return resample_to_frame_rate(motion, fs)


def read_openface_csv(path: str | Path) -> np.ndarray:
    """Read head pose from an OpenFace 2 CSV into 100 Hz rotation vectors (head frame).

    OpenFace gives Euler angles ``pose_Rx, pose_Ry, pose_Rz`` (radians, R = Rx Ry Rz) in the
    camera frame; they are converted to rotation vectors. Frames with ``success`` 0 (tracking
    lost) are logged and linearly interpolated from their valid neighbours, never used as is.
    """
    path = Path(path)
    columns = ("timestamp", "success", "pose_Rx", "pose_Ry", "pose_Rz")
    cols, lines = _read_columns(path, columns, strip_header=True)  # OpenFace pads with spaces
    fs = _check_times(cols["timestamp"], lines, path)
    ok = cols["success"] > 0.5
    if not ok.any():
        raise InputError(f"{path}: no frame has success = 1 (face never tracked)")
    euler = np.stack([cols["pose_Rx"], cols["pose_Ry"], cols["pose_Rz"]], axis=1)
    if not ok.all():
        bad = np.flatnonzero(~ok)
        log.warning("%s: %d of %d frames have success = 0 (first at line %d); interpolating",
                    path, bad.size, ok.size, lines[bad[0]])
        idx = np.arange(len(euler))
        for k in range(3):
            euler[~ok, k] = np.interp(idx[~ok], idx[ok], euler[ok, k])
    from scipy.spatial.transform import Rotation

    rotvec = Rotation.from_euler("XYZ", euler).as_rotvec()
    return resample_to_frame_rate(rotvec, fs)


def read_vad_csv(path: str | Path) -> np.ndarray:
    """Read a voice-activity CSV (``time,speaking``, 0/1) as a boolean mask at 100 Hz."""
    path = Path(path)
    cols, lines = _read_columns(path, ("time", "speaking"))
    fs = _check_times(cols["time"], lines, path)
    speaking = cols["speaking"]
    if abs(fs - FRAME_RATE_HZ) > 1e-6 * FRAME_RATE_HZ:  # nearest sample: a mask stays 0/1
        n_out = round(len(speaking) * FRAME_RATE_HZ / fs)
        idx = np.round(np.arange(n_out) * fs / FRAME_RATE_HZ).astype(int)
        speaking = speaking[np.minimum(idx, len(speaking) - 1)]
    return speaking > 0.5


def write_vad_csv(path: str | Path, speaking: np.ndarray, fs: float = FRAME_RATE_HZ) -> None:
    """Write a voice-activity mask as ``time,speaking`` rows."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(("time", "speaking"))
        for i, s in enumerate(np.asarray(speaking, dtype=bool)):
            w.writerow([f"{i / fs:.6f}", int(s)])
