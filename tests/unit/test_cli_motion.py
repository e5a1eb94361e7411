"""`headsync filter / noise / evaluate`: the motion tools as a user runs them."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest
import soundfile as sf

from headsync.controller.cli import main
from headsync.controller.motion_io import read_motion_csv, write_motion_csv, write_vad_csv
from tests.helpers import head_motion


@pytest.fixture
def motion_csv(tmp_path):
    m = head_motion(6.0) + 0.01 * np.random.default_rng(0).normal(size=(600, 3))
    path = tmp_path / "ref.csv"
    write_motion_csv(path, m)
    return path


@pytest.mark.parametrize("argv", [["--help"], ["filter", "--help"], ["evaluate", "--help"],
                                  ["noise", "--help"], ["config", "check", "--help"]])
def test_help_works(argv):
    proc = subprocess.run([sys.executable, "-m", "headsync.controller.cli", *argv],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and "usage: headsync" in proc.stdout


@pytest.mark.parametrize("method", ["mva", "gaussian", "savgol", "one_euro", "none"])
def test_filter_writes_smoother_motion(tmp_path, motion_csv, method):
    out = tmp_path / "out.csv"
    assert main(["filter", "--method", method, str(motion_csv), str(out)]) == 0
    raw, filtered = read_motion_csv(motion_csv), read_motion_csv(out)
    assert filtered.shape == raw.shape
    jitter = lambda m: np.abs(np.diff(m, 2, axis=0)).mean()  # noqa: E731
    if method == "none":
        assert np.allclose(filtered, raw, atol=1e-8)
    else:
        assert jitter(filtered) < 0.5 * jitter(raw)


def test_filter_parameters_from_flags(tmp_path, motion_csv):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    main(["filter", "--method", "gaussian", "--sigma", "1", str(motion_csv), str(a)])
    main(["filter", "--method", "gaussian", "--sigma", "10", str(motion_csv), str(b)])
    assert np.abs(np.diff(read_motion_csv(b), axis=0)).mean() < \
        np.abs(np.diff(read_motion_csv(a), axis=0)).mean()


def test_match_hf(tmp_path, motion_csv, capsys):
    smoothed = tmp_path / "smoothed.csv"
    main(["filter", "--method", "gaussian", "--sigma", "4", str(motion_csv), str(smoothed)])
    capsys.readouterr()
    assert main(["filter", str(motion_csv), "--match-hf-of", str(smoothed), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["gaussian_sigma"] == pytest.approx(4.0, rel=0.05)


def test_noise_and_evaluate(tmp_path, motion_csv, capsys):
    noisy = tmp_path / "noisy.csv"
    assert main(["noise", "--kind", "gaussian", "--seed", "1", str(motion_csv), str(noisy)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(motion_csv), str(motion_csv), "--json"]) == 0
    same = json.loads(capsys.readouterr().out)
    assert same["mse"] == 0 and same["local_cca"] == pytest.approx(1.0)
    assert same["symmetrised_kl"] == 0
    vad = tmp_path / "vad.csv"
    write_vad_csv(vad, np.r_[np.zeros(100), np.ones(500)])
    assert main(["evaluate", str(motion_csv), str(noisy), "--vad", str(vad)]) == 0
    table = capsys.readouterr().out
    assert "local_cca" in table and re.search(r"frames\s+500\n", table)


SR = 16000


def _bursts(seconds: float, seed: int = 0) -> np.ndarray:
    """Loudness per 10 ms frame: syllable-like bursts of random level with pauses."""
    rng = np.random.default_rng(seed)
    env: list[float] = []
    while len(env) < seconds * 100:
        env += [rng.uniform(0.05, 0.5)] * int(rng.integers(25, 75))
        env += [0.0] * int(rng.integers(10, 40))
    return np.array(env[:int(seconds * 100)])


def _speech_wav(path, env: np.ndarray, rate: int = 22050) -> None:
    """A 22.05 kHz stereo tone following ``env``: evaluate resamples and downmixes it."""
    n = int(len(env) / 100 * rate)
    amp = np.interp(np.arange(n) / rate, np.arange(len(env)) / 100, env)
    tone = amp * np.sin(2 * np.pi * 180 * np.arange(n) / rate)
    sf.write(path, np.stack([tone, tone], 1), rate)


def _shake_following(env: np.ndarray) -> np.ndarray:
    """Yaw back and forth at 1.5 Hz, faster when ``env`` is louder (rotation vectors, rad)."""
    speed = 40.0 * np.convolve(env, np.ones(15) / 15, mode="same")
    direction = np.sign(np.sin(2 * np.pi * 1.5 * (np.arange(len(env)) + 0.5) / 100))
    motion = 0.002 * np.random.default_rng(1).normal(size=(len(env), 3))
    motion[:, 1] = np.radians(np.cumsum(speed * direction) / 100)
    return motion


def test_evaluate_with_audio_reports_how_each_motion_follows_the_speech(tmp_path, capsys):
    env = _bursts(8.0)
    wav = tmp_path / "speech.wav"
    _speech_wav(wav, env)
    ref, pred = tmp_path / "ref.csv", tmp_path / "pred.csv"
    write_motion_csv(ref, _shake_following(env))
    write_motion_csv(pred, head_motion(8.0, seed=3))  # moves, but whatever the speech does
    assert main(["evaluate", str(ref), str(ref), "--audio", str(wav), "--json"]) == 0
    same = json.loads(capsys.readouterr().out)
    assert same["speed_envelope_corr"] == pytest.approx(1.0)
    assert same["loudness_speed_corr_reference"] > 0.7
    assert same["loudness_speed_corr_prediction"] == same["loudness_speed_corr_reference"]
    assert 0.5 < same["speaking_share"] < 0.9
    for key in ("angle_std_deg", "velocity_std_deg_s", "pause_over_speaking_velocity_std",
                "power_share_above_5hz_percent"):
        assert len(same[f"{key}_reference"]) == 3 and len(same[f"{key}_prediction"]) == 3
    assert same["velocity_std_deg_s_reference"][1] > 5.0  # the yaw shake, in deg/s
    assert main(["evaluate", str(ref), str(pred), "--audio", str(wav)]) == 0
    table = capsys.readouterr().out
    assert re.search(r"loudness_speed_corr_reference\s+0\.[7-9]", table)
    assert re.search(r"angle_std_deg_prediction\s+\S+ / \S+ / \S+\n", table)
    corr = float(re.search(r"speed_envelope_corr\s+(\S+)", table).group(1))
    assert abs(corr) < 0.5


def test_evaluate_with_audio_without_pauses_gives_null_ratios_in_json(tmp_path, capsys):
    wav = tmp_path / "steady.wav"
    _speech_wav(wav, np.full(600, 0.3))  # a steady tone: every frame is speaking
    ref = tmp_path / "ref.csv"
    write_motion_csv(ref, head_motion(6.0))
    assert main(["evaluate", str(ref), str(ref), "--audio", str(wav), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)  # strict JSON: no NaN
    assert result["pause_over_speaking_velocity_std_reference"] == [None, None, None]
    assert result["speaking_share"] == 1.0


@pytest.mark.parametrize("argv, culprit", [
    (["filter", "--method", "mva", "MISSING.csv", "out.csv"], "MISSING.csv: file not found"),
    (["filter", "--method", "savgol", "--window", "10", "REF", "out.csv"], "savgol"),
    (["filter", "--method", "mva", "--window", "0", "REF", "out.csv"], "filter.mva.window"),
    (["noise", "--kind", "dropout", "--rate", "1.5", "REF", "out.csv"], "dropout rate"),
    (["evaluate", "REF", "SHORT"], "differ by more than 1 s"),
    (["evaluate", "REF", "REF", "--vad", "SILENT"], "no speaking region"),
    (["filter", "--method", "mva", "BAD", "out.csv"], "BAD.csv:3: column 'ry'"),
    (["evaluate", "REF", "REF", "--audio", "NOTAUDIO"], "NOTAUDIO.wav: unreadable WAV file"),
    (["evaluate", "REF", "REF", "--audio", "SHORTWAV"], "SHORTWAV.wav: 2.01 s of audio, but "
     "the motion is 6.00 s"),
    (["evaluate", "REF", "REF", "--audio", "MISSING.wav"], "MISSING.wav: no such file"),
])
def test_bad_input_exits_2_naming_the_culprit(tmp_path, motion_csv, capsys, argv, culprit):
    write_motion_csv(tmp_path / "SHORT.csv", head_motion(2.0))
    write_vad_csv(tmp_path / "SILENT.csv", np.zeros(600))
    (tmp_path / "BAD.csv").write_text("time,rx,ry,rz\n0,0,0,0\n0.01,0,nan,0\n")
    (tmp_path / "NOTAUDIO.wav").write_text("time,rx,ry,rz\n0,0,0,0\n")  # a CSV named .wav
    sf.write(tmp_path / "SHORTWAV.wav", 0.1 * np.ones(32000), SR)  # 2 s for a 6 s motion
    subst = {"REF": str(motion_csv), "SHORT": str(tmp_path / "SHORT.csv"),
             "SILENT": str(tmp_path / "SILENT.csv"), "BAD": str(tmp_path / "BAD.csv"),
             "out.csv": str(tmp_path / "out.csv"), "MISSING.csv": str(tmp_path / "MISSING.csv"),
             "NOTAUDIO": str(tmp_path / "NOTAUDIO.wav"),
             "SHORTWAV": str(tmp_path / "SHORTWAV.wav"),
             "MISSING.wav": str(tmp_path / "MISSING.wav")}
    assert main([subst.get(a, a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert culprit in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out.csv").exists()
