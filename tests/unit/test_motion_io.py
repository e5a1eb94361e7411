"""Motion CSV and OpenFace readers: round trip, resampling, errors naming file and line."""

import csv
import io

import numpy as np
import pytest

from headsync.controller.motion_io import (
    MotionCsvWriter,
    read_motion_csv,
    read_openface_csv,
    read_vad_csv,
    write_motion_csv,
    write_vad_csv,
)
from headsync.core.errors import InputError
from tests.helpers import head_motion


def test_round_trip(tmp_path):
    m = head_motion(3.0)
    write_motion_csv(tmp_path / "m.csv", m)
    assert np.allclose(read_motion_csv(tmp_path / "m.csv"), m, atol=1e-8)
    assert (tmp_path / "m.csv").read_text().splitlines()[0] == "time,rx,ry,rz"


def _csv_rows_text(values: np.ndarray, header: tuple[str, ...], fs: float, t0: float) -> str:
    """The text row-by-row csv.writer gives (how MotionCsvWriter wrote it before)."""
    fh = io.StringIO()
    w = csv.writer(fh)
    w.writerow(header)
    times = t0 + np.arange(len(values)) / fs
    w.writerows([f"{t:.6f}", f"{a:.9g}", f"{b:.9g}", f"{c:.9g}"]
                for t, (a, b, c) in zip(times.tolist(), values.tolist(), strict=True))
    return fh.getvalue()


@pytest.mark.parametrize("sizes, fs, t0", [
    ([100] * 30, 100.0, 0.0),
    ([1, 0, 7, 5000, 3], 100.0, 12.345),  # a block longer than one format call
    ([33, 67], 30.0, -1.5),
])
def test_writer_text_is_csv_writers_text_for_any_blocks(sizes, fs, t0):
    rng = np.random.default_rng(len(sizes))
    values = rng.normal(0, 0.2, (sum(sizes), 3))
    edge = [0.0, -0.0, 1.0, -1e-300, 5e-324, 1.7976931348623157e308, 999999999.5, 1e-5,
            123456789.0, 0.1, -2.5e-7, 3.0]
    values.flat[:len(edge)] = edge
    header = ("time", "pan", "tilt", "roll")
    fh = io.StringIO()
    w = MotionCsvWriter(fh, header=header, fs=fs, t0=t0)
    start = 0
    for n in sizes:
        w.write(values[start:start + n])
        start += n
    assert w.rows == len(values)
    # Row times continue from block to block exactly as one array's times would, so the
    # reference is one csv.writer call over the whole array.
    assert fh.getvalue() == _csv_rows_text(values, header, fs, t0)


def test_other_rates_are_resampled_to_100_hz(tmp_path):
    m100 = head_motion(4.0)
    t = np.arange(0, 4.0, 1 / 30)
    m30 = np.stack([np.interp(t, np.arange(len(m100)) / 100, m100[:, k]) for k in range(3)], 1)
    write_motion_csv(tmp_path / "m30.csv", m30, fs=30.0)
    out = read_motion_csv(tmp_path / "m30.csv")
    assert abs(len(out) - 400) <= 1
    assert np.abs(out[20:-20] - m100[20:len(out) - 20]).max() < 2e-3


@pytest.mark.parametrize("body, culprit", [
    ("", "empty file"),
    ("time,rx,ry\n0,0,0\n", "missing column(s) rz"),
    ("time,rx,ry,rz\n", "no data rows"),
    ("time,rx,ry,rz\n0,0,0,0\n0.01,nan,0,0\n", ":3: column 'rx'"),
    ("time,rx,ry,rz\n0,0,0,0\n0.01,0,inf,0\n", ":3: column 'ry'"),
    ("time,rx,ry,rz\n0,0,0,0\n0.01,0,0,0\n0.01,0,0,0\n", ":4: time 0.01 is not after"),
    ("time,rx,ry,rz\n0,0,0,0\n0.01,x,0,0\n", "not a number"),
    ("time,rx,ry,rz\n0,0,0,0\n0.01,0,0\n", ":3: expected 4 fields"),
    ("time,rx,ry,rz\n0,0,0,0\n0.01,0,0,0\n0.05,0,0,0\n", "constant rate"),
])
def test_bad_motion_csv(tmp_path, body, culprit):
    p = tmp_path / "bad.csv"
    p.write_text(body)
    with pytest.raises(InputError) as err:
        read_motion_csv(p)
    assert str(p) in str(err.value) and culprit in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_motion_csv(tmp_path / "nope.csv")


def test_openface_failed_frames_are_interpolated_not_used(tmp_path, caplog):
    n = 60
    t = np.arange(n) / 30
    rx = 0.1 * np.sin(2 * np.pi * 0.5 * t)
    success = np.ones(n, dtype=int)
    success[20:25] = 0
    rows = ["frame, face_id, timestamp, confidence, success, pose_Tx, pose_Rx, pose_Ry, pose_Rz"]
    for i in range(n):
        garbage = 9.0 if not success[i] else rx[i]  # what a lost track reports
        rows.append(f"{i + 1}, 0, {t[i]:.3f}, 0.9, {success[i]}, 1.0, {garbage:.6f}, 0.0, 0.0")
    p = tmp_path / "of.csv"
    p.write_text("\n".join(rows) + "\n")
    out = read_openface_csv(p)
    assert abs(len(out) - 200) <= 1
    assert np.abs(out[:, 0]).max() < 0.11  # the 9.0 rad garbage never made it through
    assert "success = 0" in caplog.text and "5 of 60" in caplog.text


def test_openface_never_tracked(tmp_path):
    p = tmp_path / "of.csv"
    p.write_text("timestamp,success,pose_Rx,pose_Ry,pose_Rz\n0,0,0,0,0\n0.033,0,0,0,0\n")
    with pytest.raises(InputError, match="never tracked"):
        read_openface_csv(p)


def test_vad_round_trip(tmp_path):
    mask = np.r_[np.zeros(30), np.ones(50), np.zeros(20)].astype(bool)
    write_vad_csv(tmp_path / "v.csv", mask)
    assert np.array_equal(read_vad_csv(tmp_path / "v.csv"), mask)
