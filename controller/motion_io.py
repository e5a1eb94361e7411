"""Motion files: the fixed motion CSV (``time,rx,ry,rz``) and OpenFace CSVs.

Everything inside headsync is 100 Hz rotation vectors in radians, shape (n, 3), columns
rx (pitch), ry (yaw), rz (roll). Readers accept any constant rate and resample to 100 Hz.
"""

from __future__ import annotations

import csv
import logging
import math
from pathlib import Path

import numpy as np

from headsync.core.errors import InputError
from headsync.core.rates import FRAME_RATE_HZ

log = logging.getLogger(__name__)
MOTION_HEADER = ("time", "rx", "ry", "rz")
# A time step may differ from the file's mean step by 2 %, or by 1.1 ms for files whose
# timestamps are rounded to the millisecond (OpenFace writes 0.033, 0.067, 0.100, ...).
RATE_TOLERANCE = 0.02
TIME_ROUNDING_S = 0.0011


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
    times = t0 + np.arange(len(motion)) / fs
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(MOTION_HEADER)
        for t, (rx, ry, rz) in zip(times, motion, strict=True):
            w.writerow([f"{t:.6f}", f"{rx:.9g}", f"{ry:.9g}", f"{rz:.9g}"])


def _parse_float(text: str, path: Path, line: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"{path}:{line}: column {column!r}: not a number: {text!r}") from None
    if not math.isfinite(value):
        raise InputError(f"{path}:{line}: column {column!r}: {text.strip()} is not allowed")
    return value


def _read_columns(path: Path, columns: tuple[str, ...], strip_header: bool = False
                  ) -> tuple[dict[str, np.ndarray], list[int]]:
    try:
        fh = path.open(newline="")
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror}") from None
    with fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise InputError(f"{path}: empty file (expected header {','.join(columns)})")
        names = [h.strip() if strip_header else h for h in header]
        missing = [c for c in columns if c not in names]
        if missing:
            raise InputError(f"{path}:1: missing column(s) {', '.join(missing)} "
                             f"(header is {','.join(names)})")
        index = {c: names.index(c) for c in columns}
        values: dict[str, list[float]] = {c: [] for c in columns}
        lines: list[int] = []
        for row in reader:
            line = reader.line_num
            if not row or all(not cell.strip() for cell in row):
                continue
            if len(row) < len(names):
                raise InputError(f"{path}:{line}: expected {len(names)} fields, got {len(row)}")
            for c in columns:
                values[c].append(_parse_float(row[index[c]], path, line, c))
            lines.append(line)
    if not lines:
        raise InputError(f"{path}: no data rows after the header")
    return {c: np.asarray(v) for c, v in values.items()}, lines


def _check_times(times: np.ndarray, lines: list[int], path: Path) -> float:
    """Check strictly increasing, constant-rate times; return the rate in Hz."""
    steps = np.diff(times)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = bad[0] + 1
        raise InputError(f"{path}:{lines[i]}: time {times[i]:g} is not after the previous "
                         f"{times[i - 1]:g} (time must increase)")
    if steps.size == 0:
        return float(FRAME_RATE_HZ)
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
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("time", "speaking"))
        for i, s in enumerate(np.asarray(speaking, dtype=bool)):
            w.writerow([f"{i / fs:.6f}", int(s)])
