"""Corpora that users bring: BVH, OpenFace and motion CSV files with their WAVs.

Every file here is written by the test. The checks are what a user would notice: the head
rotation that comes out of each format (angles, axes, rate), the speaker-disjoint splits, and
bad files reported one by one with the reason while the good ones are still used.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.io import wavfile
from scipy.spatial.transform import Rotation

from headsync.controller.motion_io import write_motion_csv
from headsync.core.errors import InputError
from tests.helpers import head_motion

pytest.importorskip("bvhio", reason="bvhio is part of the 'train' extra (make setup)")

from headsync.models.training.loaders import (
    MAX_DURATION_MISMATCH_S,
    auto_splits,
    load_corpus,
    read_bvh_head,
    read_wav,
)

SR = 16000


def write_wav(path: Path, seconds: float, rate: int = SR, channels: int = 1,
              seed: int = 0) -> None:
    """Speech-like audio: a 150 Hz tone with a 4 Hz syllable envelope, plus a little noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    x = 0.3 * np.sin(2 * np.pi * 150 * t) * np.clip(np.sin(2 * np.pi * 4 * t), 0, None)
    x = x + 1e-3 * rng.normal(size=len(t))
    data = (x * 32767).astype(np.int16)
    if channels > 1:
        data = np.stack([data] * channels, axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    wavfile.write(path, rate, data)


BVH_HEADER = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Neck
    {
      OFFSET 0 10 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT Head
      {
        OFFSET 0 5 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        End Site
        {
          OFFSET 0 5 0
        }
      }
    }
  }
}
MOTION
"""


def write_bvh(path: Path, neck_zxy_deg: np.ndarray, head_zxy_deg: np.ndarray,
              fs: float = 100.0, hips_yaw_deg: float = 30.0) -> None:
    """A Hips-Spine-Neck-Head skeleton; the whole body turned by ``hips_yaw_deg``."""
    n = len(head_zxy_deg)
    lines = [BVH_HEADER.rstrip("\n"), f"Frames: {n}", f"Frame Time: {1.0 / fs:.8f}"]
    for k in range(n):
        values = [0.0, 90.0, 0.0, 0.0, 0.0, hips_yaw_deg, 0.0, 0.0, 0.0,
                  *neck_zxy_deg[k], *head_zxy_deg[k]]
        lines.append(" ".join(f"{v:.6f}" for v in values))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def write_openface(path: Path, euler_rad: np.ndarray, fs: float = 30.0,
                   success: np.ndarray | None = None) -> None:
    """An OpenFace 2 style CSV (padded header, a few of its usual columns)."""
    n = len(euler_rad)
    success = np.ones(n, dtype=int) if success is None else success
    lines = ["frame, face_id, timestamp, confidence, success, pose_Tx, pose_Ty, pose_Tz, "
             "pose_Rx, pose_Ry, pose_Rz"]
    for k in range(n):
        rx, ry, rz = euler_rad[k]
        lines.append(f"{k + 1}, 0, {k / fs:.3f}, 0.98, {int(success[k])}, 10.0, -5.0, 600.0, "
                     f"{rx:.6f}, {ry:.6f}, {rz:.6f}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def nod_track(n: int, fs: float) -> np.ndarray:
    """A nod (pitch) with a little yaw, in degrees: (n, 2) = (pitch, yaw)."""
    t = np.arange(n) / fs
    return np.stack([8.0 * np.sin(2 * np.pi * 0.5 * t), 3.0 * np.sin(2 * np.pi * 0.2 * t)], 1)


# --- BVH ------------------------------------------------------------------------------------


def test_bvh_head_rotation_composes_neck_and_head_and_ignores_the_body(tmp_path):
    fs, n = 100.0, 300
    track = nod_track(n, fs)
    neck = np.zeros((n, 3))
    neck[:, 2] = track[:, 1]  # neck turns (Y = yaw)
    head = np.zeros((n, 3))
    head[:, 1] = track[:, 0]  # head nods (X = pitch)
    write_bvh(tmp_path / "a.bvh", neck, head, fs=fs, hips_yaw_deg=30.0)
    got = read_bvh_head(tmp_path / "a.bvh")
    # BVH channel order Z X Y is the intrinsic rotation Rz * Rx * Ry
    expect = (Rotation.from_euler("ZXY", neck, degrees=True)
              * Rotation.from_euler("ZXY", head, degrees=True)).as_rotvec()
    assert got.shape == (n, 3)
    np.testing.assert_allclose(got, expect, atol=1e-5)
    # the nod is on rx (pitch), the turn on ry (yaw); the 30 degree body turn is not there
    assert np.rad2deg(np.ptp(got[:, 0])) == pytest.approx(np.ptp(track[:, 0]), abs=0.3)
    assert np.rad2deg(np.ptp(got[:, 1])) == pytest.approx(np.ptp(track[:, 1]), abs=0.3)
    assert np.rad2deg(np.abs(got[:, 1]).max()) < 3.5  # no 30 degree offset
    assert np.rad2deg(np.abs(got[:, 2]).max()) < 0.5


def test_bvh_at_30_fps_is_resampled_to_100_hz(tmp_path):
    fs, n = 30.0, 90  # 3 s
    head = np.zeros((n, 3))
    head[:, 1] = nod_track(n, fs)[:, 0]
    write_bvh(tmp_path / "a.bvh", np.zeros((n, 3)), head, fs=fs)
    got = read_bvh_head(tmp_path / "a.bvh")
    assert abs(len(got) - 300) <= 1
    t = np.arange(len(got)) / 100.0
    inner = (t > 0.2) & (t < 2.7)
    expect = np.deg2rad(8.0 * np.sin(2 * np.pi * 0.5 * t[inner]))
    np.testing.assert_allclose(got[inner, 0], expect, atol=np.deg2rad(0.2))


def test_bvh_without_a_head_or_neck_joint_names_the_joints(tmp_path):
    text = BVH_HEADER.replace("JOINT Neck", "JOINT Chest").replace("JOINT Head", "JOINT Arm")
    n = 5
    rows = [" ".join(["0"] * 15)] * n
    (tmp_path / "x.bvh").write_text(text + f"Frames: {n}\nFrame Time: 0.01\n" + "\n".join(rows))
    with pytest.raises(InputError, match=r"x\.bvh.*no head or neck joint.*Chest"):
        read_bvh_head(tmp_path / "x.bvh")


# --- the three formats in one corpus --------------------------------------------------------


def make_user_corpus(root: Path, seconds: float = 4.0) -> dict[str, np.ndarray]:
    """Three speakers, one per format, two utterances each; returns the expected motion."""
    expected = {}
    fs_bvh, fs_of = 50.0, 30.0
    for k in range(2):
        # speaker "anna": motion CSV at 100 Hz
        m = head_motion(seconds, seed=k)
        write_motion_csv(root / "anna" / f"take{k}.csv", m)
        write_wav(root / "anna" / f"take{k}.wav", seconds, seed=k)
        expected[f"anna/take{k}"] = m
        # speaker "ben": BVH at 50 fps, WAV at 44.1 kHz stereo
        n = int(seconds * fs_bvh)
        head = np.zeros((n, 3))
        head[:, 1:] = nod_track(n, fs_bvh) * (1 + k)
        write_bvh(root / "ben" / f"take{k}.bvh", np.zeros((n, 3)), head, fs=fs_bvh)
        write_wav(root / "ben" / f"take{k}.wav", seconds, rate=44100, channels=2, seed=k)
        expected[f"ben/take{k}"] = Rotation.from_euler("ZXY", head, degrees=True).as_rotvec()
        # speaker "cleo": OpenFace at 30 fps
        n = int(seconds * fs_of)
        euler = np.zeros((n, 3))
        euler[:, :2] = np.deg2rad(nod_track(n, fs_of)) * (1 + k)
        write_openface(root / "cleo" / f"take{k}.openface.csv", euler, fs=fs_of)
        write_wav(root / "cleo" / f"take{k}.wav", seconds, seed=k)
        expected[f"cleo/take{k}"] = Rotation.from_euler("XYZ", euler).as_rotvec()
    return expected


def test_corpus_of_bvh_openface_and_motion_csv_loads_every_file(tmp_path):
    make_user_corpus(tmp_path)
    raw = load_corpus(tmp_path)
    assert raw.problems == []
    by_key = {f"{r.speaker}/{r.name}": r for r in raw.recordings}
    assert sorted(by_key) == [f"{s}/take{k}" for s in ("anna", "ben", "cleo") for k in (0, 1)]
    assert {r.source for r in raw.recordings} == {"csv", "bvh", "openface"}
    for r in raw.recordings:
        # 16 kHz mono audio and 100 Hz motion of the same length (one 160-sample hop a frame)
        assert r.audio.ndim == 1 and r.audio.dtype == np.float32
        assert abs(len(r.audio) / SR - 4.0) < 0.05
        assert abs(len(r.motion) - 400) <= 2
        # one motion frame per MFCC frame (1 + samples // 160 at a 160-sample hop)
        assert 398 <= len(r.motion) <= 1 + len(r.audio) // 160


def test_loaded_motion_matches_what_each_format_holds(tmp_path):
    expected = make_user_corpus(tmp_path)
    raw = load_corpus(tmp_path)
    for r in raw.recordings:
        want = expected[f"{r.speaker}/{r.name}"]
        if r.source != "csv":  # 50 / 30 Hz sources: compare on the 100 Hz time axis
            fs = 50.0 if r.source == "bvh" else 30.0
            t_src = np.arange(len(want)) / fs
            t = np.arange(len(r.motion)) / 100.0
            want = np.stack([np.interp(t, t_src, want[:, a]) for a in range(3)], 1)
        inner = slice(30, len(r.motion) - 30)  # resampling edges aside
        err = np.abs(r.motion[inner] - want[inner]).max()
        assert np.rad2deg(err) < 0.3, (r.speaker, r.name, np.rad2deg(err))


def test_user_corpus_splits_are_speaker_disjoint_and_corpus_json_is_honoured(tmp_path):
    make_user_corpus(tmp_path)
    raw = load_corpus(tmp_path)
    s = raw.splits
    assert sorted(s["train"] + s["val"] + s["test"]) == ["anna", "ben", "cleo"]
    assert all(len(v) == 1 for v in s.values())
    (tmp_path / "corpus.json").write_text(json.dumps(
        {"name": "mine", "splits": {"train": ["cleo"], "val": ["anna"], "test": ["ben"]}}))
    raw = load_corpus(tmp_path)
    assert raw.name == "mine"
    assert raw.splits == {"train": ["cleo"], "val": ["anna"], "test": ["ben"]}


def test_auto_splits_of_many_speakers_are_disjoint_and_cover_everyone():
    speakers = [f"s{i:02d}" for i in range(13)]
    s = auto_splits(speakers, [])
    parts = [set(s[k]) for k in ("train", "val", "test")]
    assert set().union(*parts) == set(speakers)
    assert sum(len(p) for p in parts) == len(speakers)  # no speaker in two splits
    assert len(parts[1]) >= 1 and len(parts[2]) >= 1 and len(parts[0]) > len(parts[2])


def test_stereo_44k_wav_is_converted_to_16k_mono(tmp_path):
    write_wav(tmp_path / "a.wav", 1.0, rate=44100, channels=2)
    audio = read_wav(tmp_path / "a.wav")
    assert audio.ndim == 1 and len(audio) == 16000
    assert 0.1 < np.abs(audio).max() <= 0.31


# --- bad input --------------------------------------------------------------------------------


def test_bad_files_are_reported_one_by_one_and_the_good_ones_still_load(tmp_path):
    make_user_corpus(tmp_path)
    anna = tmp_path / "anna"
    # missing WAV
    write_motion_csv(anna / "lonely.csv", head_motion(4.0))
    # durations mismatched by more than 1 s
    write_motion_csv(anna / "long.csv", head_motion(6.5))
    write_wav(anna / "long.wav", 4.0)
    # NaN motion
    m = head_motion(4.0)
    write_motion_csv(anna / "nan.csv", m)
    text = (anna / "nan.csv").read_text().splitlines()
    text[11] = text[11].split(",")[0] + ",nan,0,0"
    (anna / "nan.csv").write_text("\n".join(text) + "\n")
    write_wav(anna / "nan.wav", 4.0)
    # unreadable WAV and unreadable BVH
    write_motion_csv(anna / "badwav.csv", head_motion(4.0))
    (anna / "badwav.wav").write_bytes(b"RIFF but not really a wave file")
    (tmp_path / "ben" / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n")
    write_wav(tmp_path / "ben" / "broken.wav", 4.0)
    # NaN inside a BVH
    n = 200
    head = np.zeros((n, 3))
    write_bvh(tmp_path / "ben" / "nanbvh.bvh", np.zeros((n, 3)), head, fs=50.0)
    lines = (tmp_path / "ben" / "nanbvh.bvh").read_text().splitlines()
    lines[-5] = " ".join(["nan"] * 15)
    (tmp_path / "ben" / "nanbvh.bvh").write_text("\n".join(lines) + "\n")
    write_wav(tmp_path / "ben" / "nanbvh.wav", 4.0)
    # a WAV whose motion file is missing
    write_wav(tmp_path / "cleo" / "orphan.wav", 4.0)

    raw = load_corpus(tmp_path)
    reasons = {Path(p.path).name: p.reason for p in raw.problems}
    assert set(reasons) == {"lonely.csv", "long.csv", "nan.csv", "badwav.csv", "broken.bvh",
                            "nanbvh.bvh", "orphan.wav"}, reasons
    assert "missing WAV lonely.wav" in reasons["lonely.csv"]
    assert "durations differ" in reasons["long.csv"]
    assert "6.50 s" in reasons["long.csv"] and "4.00 s" in reasons["long.csv"]
    assert "nan is not allowed" in reasons["nan.csv"] and "12" in reasons["nan.csv"]
    assert "unreadable WAV" in reasons["badwav.csv"] and "badwav.wav" in reasons["badwav.csv"]
    assert "unreadable BVH" in reasons["broken.bvh"]
    assert "nan" in reasons["nanbvh.bvh"].lower()
    assert "without a motion file" in reasons["orphan.wav"]
    # every problem names its file
    assert all(Path(p.path).exists() for p in raw.problems)
    # the six good utterances are all there, nothing bad slipped in
    assert sorted(f"{r.speaker}/{r.name}" for r in raw.recordings) == \
        [f"{s}/take{k}" for s in ("anna", "ben", "cleo") for k in (0, 1)]
    assert all(np.isfinite(r.motion).all() for r in raw.recordings)


def test_a_mismatch_just_under_the_limit_is_accepted_and_trimmed(tmp_path):
    seconds = 4.0
    write_motion_csv(tmp_path / "s" / "a.csv", head_motion(seconds + MAX_DURATION_MISMATCH_S
                                                           - 0.1))
    write_wav(tmp_path / "s" / "a.wav", seconds)
    for name in ("b", "c"):
        write_motion_csv(tmp_path / "s" / f"{name}.csv", head_motion(seconds))
        write_wav(tmp_path / "s" / f"{name}.wav", seconds)
    raw = load_corpus(tmp_path)
    assert raw.problems == []
    rec = next(r for r in raw.recordings if r.name == "a")
    # motion trimmed to the audio: one frame per MFCC frame of the 4 s WAV
    assert len(rec.audio) == 64000 and len(rec.motion) == 1 + 64000 // 160


def test_corpus_with_nothing_usable_stops_with_a_message_listing_the_problems(tmp_path):
    write_motion_csv(tmp_path / "s" / "a.csv", head_motion(3.0))
    (tmp_path / "s" / "b.bvh").write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n")
    write_wav(tmp_path / "s" / "b.wav", 3.0)
    with pytest.raises(InputError) as exc:
        load_corpus(tmp_path)
    msg = str(exc.value)
    assert "no usable recordings" in msg
    assert "a.csv" in msg and "missing WAV" in msg and "b.bvh" in msg


def test_missing_corpus_folder_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="corpus folder not found"):
        load_corpus(tmp_path / "nope")


@pytest.mark.parametrize("content, reason", [
    ("not a bvh\n", "not a BVH file"),
    ("", "not a BVH file"),
    (BVH_HEADER + "Frames: 5\nFrame Time: 0.01\n" + "0 " * 15 + "\n", "ends early"),
    (BVH_HEADER.split("MOTION")[0], "ends early"),
], ids=["text", "empty", "fewer-frames-than-declared", "no-motion-section"])
def test_broken_bvh_files_are_reported_quickly_instead_of_hanging(tmp_path, content, reason):
    # bvhio on its own loops forever at the end of a truncated file
    (tmp_path / "x.bvh").write_text(content)
    with pytest.raises(InputError, match=rf"x\.bvh: .*{reason}"):
        read_bvh_head(tmp_path / "x.bvh")


def test_binary_garbage_named_bvh_is_unreadable_not_a_crash(tmp_path):
    (tmp_path / "x.bvh").write_bytes(bytes(range(256)) * 4)
    with pytest.raises(InputError, match=r"x\.bvh: .*(unreadable|not a BVH)"):
        read_bvh_head(tmp_path / "x.bvh")
