"""The assembled pipeline (controller/pipeline.py) and ``headsync predict``."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from scipy.io import wavfile

from headsync.controller.cli import main as cli_main
from headsync.controller.config import load_config
from headsync.controller.features import log_energy, mfcc
from headsync.controller.filters import make_filter
from headsync.controller.filters.autoencoder import AutoencoderFilter
from headsync.controller.inference import OnnxModel, RegressorStage
from headsync.controller.mapping import HeadMapper
from headsync.controller.motion_io import read_motion_csv
from headsync.controller.pipeline import build_pipeline, predict_wav, read_wav
from headsync.core.profile import load_profile
from headsync.core.resources import resolve_path
from tests.model_factory import write_config, write_postfilter, write_regressor

SR = 16000


def speech_like(seconds: float, seed: int = 0) -> np.ndarray:
    """Voiced bursts (harmonics with a syllable-rate envelope), pauses, and a silent tail."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * SR)) / SR
    f0 = 120 + 30 * np.sin(2 * np.pi * 0.7 * t)
    phase = 2 * np.pi * np.cumsum(f0) / SR
    voiced = sum(np.sin(k * phase) / k for k in range(1, 8))
    envelope = np.clip(np.sin(2 * np.pi * 4 * t), 0, None) ** 2
    envelope *= (np.sin(2 * np.pi * 0.4 * t) > -0.3)  # pauses between "phrases"
    envelope[t > seconds - 1.6] = 0.0                  # silent end: the idle motion starts
    return (0.2 * voiced * envelope + 1e-4 * rng.normal(size=len(t))).astype(np.float32)


def write_wav(path, audio: np.ndarray, rate: int = SR) -> None:
    wavfile.write(path, rate, (np.clip(audio, -1, 1) * 32767).astype(np.int16))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("predict")
    reg, _, _ = write_regressor(d, "reg", past=4, future=3)
    reg_ll, _, _ = write_regressor(d, "reg_ll", past=6, future=0, seed=5)
    pf, _, _ = write_postfilter(d, "pf", window=10, hop=5)
    pf_ll, _, _ = write_postfilter(d, "pf_ll", window=12, hop=2, keep=(8, 10), seed=7)
    cfg_path = write_config(d / "cfg.toml", (reg, pf), (reg_ll, pf_ll),
                            "[mapping.idle]\nsilence_s = 0.5\n")
    wav = d / "speech.wav"
    write_wav(wav, speech_like(4.0))
    return {"dir": d, "cfg_path": cfg_path, "cfg": load_config(cfg_path), "wav": wav,
            "reg": reg, "pf": pf, "reg_ll": reg_ll, "pf_ll": pf_ll}


def offline_chain(setup, reg, pf, filter_method: str = "ae"):
    """Each stage's offline twin over the whole file, composed by hand."""
    cfg = setup["cfg"]
    audio = read_wav(setup["wav"])
    feats = mfcc(audio, cfg.features)
    speaking = log_energy(audio, cfg.features) > cfg.mapping.idle.speech_threshold_db
    raw = RegressorStage(OnnxModel(reg)).offline(feats)
    filt = (AutoencoderFilter(OnnxModel(pf)) if filter_method == "ae"
            else make_filter(cfg, filter_method)).offline(raw)
    profile = load_profile(resolve_path(cfg.runtime.profile))
    joints = HeadMapper(cfg.mapping, profile).offline(filt, speaking)
    return raw, filt, joints, speaking


def read_joints(path) -> np.ndarray:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["time", "pan", "tilt", "roll"]
    return np.array(rows[1:], dtype=float)


def test_predict_writes_motion_equal_to_the_offline_stages(setup, tmp_path, capsys):
    out, joints_csv = tmp_path / "motion.csv", tmp_path / "joints.csv"
    code = cli_main(["predict", str(setup["wav"]), str(out), "--config", str(setup["cfg_path"]),
                     "--joints", str(joints_csv)])
    assert code == 0
    n_samples = len(read_wav(setup["wav"]))
    motion = read_motion_csv(out)
    assert motion.shape == (1 + n_samples // 160, 3)  # one frame per 10 ms, same duration
    _, filt, joints, speaking = offline_chain(setup, setup["reg"], setup["pf"])
    np.testing.assert_allclose(motion, filt, atol=1e-6)
    jt = read_joints(joints_csv)
    np.testing.assert_allclose(jt[:, 0], np.arange(len(jt)) / 100.0, atol=1e-9)
    np.testing.assert_allclose(jt[:, 1:], joints, atol=1e-6)
    # The file has speech and a silent tail: both paths of the mapper were exercised.
    assert speaking[:200].any() and not speaking[-100:].any()
    printed = capsys.readouterr().out
    assert f"{len(motion)} frames" in printed and "paper" in printed
    # look-ahead = MFCC 12.5 ms + regressor 3 frames + post-filter 10-1-0 frames
    assert "look-ahead 132.5 ms" in printed


def test_low_latency_mode_uses_its_own_models(setup, tmp_path, capsys):
    out = tmp_path / "ll.csv"
    assert cli_main(["predict", str(setup["wav"]), str(out), "--config", str(setup["cfg_path"]),
                     "--mode", "low-latency"]) == 0
    _, filt, _, _ = offline_chain(setup, setup["reg_ll"], setup["pf_ll"])
    np.testing.assert_allclose(read_motion_csv(out), filt, atol=1e-6)
    assert "look-ahead 42.5 ms" in capsys.readouterr().out  # 12.5 + 0 + (12-1-8) frames


def test_filter_option_switches_to_a_classical_filter(setup, tmp_path):
    out = tmp_path / "mva.csv"
    assert cli_main(["predict", str(setup["wav"]), str(out), "--config", str(setup["cfg_path"]),
                     "--filter", "mva"]) == 0
    _, filt, _, _ = offline_chain(setup, setup["reg"], setup["pf"], "mva")
    np.testing.assert_allclose(read_motion_csv(out), filt, atol=1e-6)


def test_realtime_sized_blocks_give_the_same_motion_as_predict(setup):
    cfg = setup["cfg"]
    audio = read_wav(setup["wav"])
    pipeline = build_pipeline(cfg)
    parts = [pipeline.push(audio[i:i + 160], t_capture=i / SR) for i in range(0, len(audio), 160)]
    parts.append(pipeline.flush())
    streamed = np.concatenate([p.filtered for p in parts])
    np.testing.assert_allclose(streamed, predict_wav(setup["wav"], cfg), atol=1e-6)


def test_live_blocks_call_the_regressor_once_per_post_filter_window(setup):
    """With the autoencoder, MFCC and regressor work waits for the filter's next window:
    one onnxruntime call per window (hop 5 frames here) instead of one per 10 ms block."""
    cfg = setup["cfg"]
    audio = read_wav(setup["wav"])
    pipeline = build_pipeline(cfg)
    calls = []
    run = pipeline.regressor.model.run
    pipeline.regressor.model.run = lambda x: calls.append(len(x)) or run(x)
    blocks = range(0, len(audio), 160)
    for i in blocks:
        pipeline.push(audio[i:i + 160], t_capture=i / SR)
    hop = pipeline.filter.hop
    assert len(calls) <= len(blocks) / hop + 2
    assert np.median(calls) == hop


def test_frames_carry_aligned_values_and_capture_times(setup):
    cfg = setup["cfg"]
    audio = read_wav(setup["wav"])
    pipeline = build_pipeline(cfg)
    rng = np.random.default_rng(0)
    t0, start, parts = 1000.0, 0, []
    while start < len(audio):
        n = int(rng.integers(1, 700))
        # Capture times with a small per-block clock error, as a sound card reports them.
        t_block = t0 + start / SR + rng.normal(0, 1e-4)
        frames = pipeline.push(audio[start:start + n], t_block)
        # A frame is released only once its centre sample has been pushed.
        assert np.all(frames.index * 160 < start + n)
        parts.append((frames, start, t_block, n))
        start += n
    tail = pipeline.flush()
    frames_all = [p[0] for p in parts] + [tail]
    index = np.concatenate([f.index for f in frames_all])
    np.testing.assert_array_equal(index, np.arange(1 + len(audio) // 160))
    # Timestamps: every frame maps to the block holding its centre sample.
    blocks = [(s, tb) for _, s, tb, _ in parts]
    starts = np.array([s for s, _ in blocks])
    times = np.array([tb for _, tb in blocks])
    centre = index * 160
    which = np.clip(np.searchsorted(starts, centre, side="right") - 1, 0, len(starts) - 1)
    expected_t = times[which] + (centre - starts[which]) / SR
    got_t = np.concatenate([f.t_capture for f in frames_all])
    np.testing.assert_allclose(got_t, expected_t, atol=1e-9)
    # Per-frame values are aligned on the same frame numbers.
    raw, filt, joints, speaking = offline_chain(setup, setup["reg"], setup["pf"])
    np.testing.assert_allclose(np.concatenate([f.raw for f in frames_all]), raw, atol=1e-6)
    np.testing.assert_allclose(np.concatenate([f.filtered for f in frames_all]), filt, atol=1e-6)
    np.testing.assert_allclose(np.concatenate([f.targets for f in frames_all]), joints,
                               atol=1e-6)
    np.testing.assert_array_equal(np.concatenate([f.speaking for f in frames_all]), speaking)
    np.testing.assert_allclose(np.concatenate([f.energy for f in frames_all]),
                               log_energy(audio, cfg.features), atol=1e-4)


def test_frames_wait_exactly_for_the_stated_look_ahead(setup):
    pipeline = build_pipeline(setup["cfg"])
    assert pipeline.lookahead_breakdown() == {"mfcc": 12.5, "regressor": 30.0, "filter": 90.0,
                                              "mapper": 0.0}
    assert pipeline.lookahead_ms == pytest.approx(132.5)
    audio = read_wav(setup["wav"])
    released = 0
    worst = 0.0
    for i in range(0, len(audio), 160):
        released += len(pipeline.push(audio[i:i + 160]))
        pushed_ms = (i + 160) / 16.0
        if released:
            # The newest released frame's centre is at most look-ahead + one block old.
            newest_centre_ms = (released - 1) * 10.0
            worst = max(worst, pushed_ms - newest_centre_ms)
    assert worst <= pipeline.lookahead_ms + 10.0 + 1e-9
    assert worst >= pipeline.lookahead_ms  # the look-ahead is real, not overstated


def test_nan_samples_become_silence_and_the_targets_stay_finite(setup):
    pipeline = build_pipeline(setup["cfg"])
    audio = read_wav(setup["wav"])[:8000].copy()
    audio[1000:1500] = np.nan
    audio[3000] = np.inf
    frames = pipeline.run(audio, block_samples=320)
    assert pipeline.nonfinite_samples == 501
    assert np.all(np.isfinite(frames.targets)) and len(frames) == 1 + 8000 // 160


def test_stereo_44k_wav_is_converted(setup, tmp_path):
    audio = speech_like(1.0, seed=3)
    t = np.arange(int(44100 * 1.0))
    mono = np.interp(t / 44100, np.arange(len(audio)) / SR, audio)
    path = tmp_path / "stereo.wav"
    wavfile.write(path, 44100, (np.stack([mono, mono], 1) * 32767).astype(np.int16))
    motion = predict_wav(path, setup["cfg"])
    assert motion.shape == (1 + len(read_wav(path)) // 160, 3) and np.all(np.isfinite(motion))
    assert abs(len(motion) - 101) <= 1


def _run_cli(args, capsys):
    code = cli_main(args)
    return code, capsys.readouterr().err


def test_bad_inputs_exit_2_naming_the_culprit(setup, tmp_path, capsys):
    out = str(tmp_path / "o.csv")
    cfg = str(setup["cfg_path"])
    bogus = tmp_path / "bogus.wav"
    bogus.write_bytes(b"RIFF....not really a wave file at all")
    code, err = _run_cli(["predict", str(bogus), out, "--config", cfg], capsys)
    assert code == 2 and "bogus.wav" in err
    code, err = _run_cli(["predict", str(tmp_path / "none.wav"), out, "--config", cfg], capsys)
    assert code == 2 and "none.wav" in err
    missing = write_config(tmp_path / "missing.toml", (tmp_path / "gone.onnx", setup["pf"]),
                           (setup["reg_ll"], setup["pf_ll"]))
    code, err = _run_cli(["predict", str(setup["wav"]), out, "--config", str(missing)], capsys)
    assert code == 2 and "gone.onnx: model file not found" in err
    wrong = write_config(tmp_path / "wrong.toml", (setup["reg"], setup["pf"]),
                         (setup["reg_ll"], setup["pf_ll"]), "[features]\nn_mfcc = 20\n")
    code, err = _run_cli(["predict", str(setup["wav"]), out, "--config", str(wrong)], capsys)
    assert code == 2 and "reg.onnx" in err and "features.n_mfcc = 20" in err
    assert not (tmp_path / "o.csv").exists()  # nothing half-written
