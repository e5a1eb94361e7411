"""``headsync sim`` end to end: MP4 (H.264 + AAC in sync), PNG plot, metrics, --compare,
motion CSV input, --viewer without a display. Short clips at low resolution."""

from __future__ import annotations

import json

import numpy as np
import pytest

from headsync.controller.cli import main
from headsync.core.rates import SAMPLE_RATE_HZ
from tests.helpers import REPO_ROOT
from tests.sim_helpers import (
    RECORDED_MOTION,
    config_toml,
    mp4_audio,
    mp4_streams,
    shipped_models_config,
    speech_clip,
)

SMALL = ["--width", "160", "--height", "128"]


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """2.5 s of the shipped speech (a phrase start) and a config naming the shipped models."""
    d = tmp_path_factory.mktemp("sim_clip")
    config = shipped_models_config()
    wav, audio = speech_clip(d / "clip.wav", start_s=5.6, seconds=2.5)
    return wav, audio, config_toml(d / "models.toml", config)


@pytest.fixture(scope="module")
def speech_run(clip, tmp_path_factory):
    wav, audio, cfg = clip
    out = tmp_path_factory.mktemp("sim_out")
    code = main(["sim", str(wav), "--out", str(out), "--config", str(cfg), *SMALL])
    assert code == 0
    return out, audio


def test_sim_writes_video_plot_and_metrics_and_prints_their_paths(speech_run, capsys) -> None:
    out, _ = speech_run
    for name in ("sim.mp4", "sim.png", "metrics.json", "metrics.md"):
        assert (out / name).stat().st_size > 1000 or name == "metrics.md", name
    assert (out / "sim.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = json.loads((out / "metrics.json").read_text())
    head = metrics["heads"][0]
    assert set(head["joints"]) == {"pan", "tilt", "roll"}
    for j in head["joints"].values():
        assert np.isfinite([j["sparc_simulated"], j["rms_error_deg"], j["lag_ms"]]).all()
        assert j["sparc_simulated"] < 0
    lat = head["latency"]
    assert lat["pipeline_lookahead_ms"] > 250  # paper mode: regressor alone looks 250 ms ahead
    table = (out / "metrics.md").read_text()
    assert "SPARC sim" in table and "lag (ms)" in table and "speech to motion" in table


def test_mp4_has_h264_video_and_aac_audio_of_the_speech_duration(speech_run) -> None:
    out, audio = speech_run
    duration = len(audio) / SAMPLE_RATE_HZ
    streams = mp4_streams(out / "sim.mp4")
    video, sound = streams["video"], streams["audio"]
    assert video["codec"] == "h264" and sound["codec"] == "aac"
    assert video["rate"] == pytest.approx(50.0)
    assert video["frames"] == round(duration * 50)
    assert video["duration_s"] == pytest.approx(duration, abs=0.021)
    assert sound["duration_s"] == pytest.approx(duration, abs=0.07)   # one AAC frame
    assert video["start_s"] == pytest.approx(sound["start_s"], abs=1e-3)  # in sync


def test_mp4_audio_is_the_speech_at_the_same_instants(speech_run) -> None:
    # Timestamps can agree while the samples are shifted (encoder priming, padding): compare
    # the decoded loudness envelope with the WAV's, 10 ms frames, and find their offset.
    from scipy.signal import resample_poly

    from headsync.core.servo_lag import xcorr_lag_s

    out, audio = speech_run
    decoded, rate = mp4_audio(out / "sim.mp4")
    if rate != SAMPLE_RATE_HZ:
        decoded = resample_poly(decoded, SAMPLE_RATE_HZ, rate)

    def envelope(x):
        n = len(x) // 160
        return np.sqrt(np.mean(x[: n * 160].reshape(n, 160) ** 2, axis=1))

    a, b = envelope(audio), envelope(decoded)
    n = min(len(a), len(b))
    offset_ms = 1000 * xcorr_lag_s(a[:n], b[:n], 100.0, max_lag_s=0.2)
    assert abs(offset_ms) <= 12.0
    assert np.corrcoef(a[:n], b[:n])[0, 1] > 0.95


def test_compare_renders_one_labelled_head_per_filter(clip, tmp_path) -> None:
    wav, _, cfg = clip
    code = main(["sim", str(wav), "--out", str(tmp_path), "--config", str(cfg), *SMALL,
                 "--compare", "ae,mva,none"])
    assert code == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert [h["label"] for h in metrics["heads"]] == ["ae", "mva", "none"]
    assert metrics["video"]["width"] == 3 * 160
    av = pytest.importorskip("av")
    with av.open(str(tmp_path / "sim.mp4")) as c:
        frame = next(c.decode(video=0)).to_ndarray(format="rgb24")
    assert frame.shape == (128, 480, 3)
    # each tile carries a dark label strip with light text at its top
    for k in range(3):
        strip = frame[2:26, k * 160 + 8: k * 160 + 60].astype(int)
        assert strip.mean() < 90 and strip.max() > 150, f"tile {k} has no label"
    # the AE head and the unfiltered head move differently
    heads = {h["label"]: h for h in metrics["heads"]}
    assert heads["ae"]["sparc_angular_speed"] != heads["none"]["sparc_angular_speed"]


def test_motion_csv_plays_on_its_own_without_models(tmp_path, capsys) -> None:
    # no audio, no models: the recorded motion drives the head; video without a sound track
    code = main(["sim", str(RECORDED_MOTION), "--out", str(tmp_path), *SMALL, "--fps", "25",
                 "--config", str(_no_models(tmp_path))])
    assert code == 0
    printed = capsys.readouterr().out
    assert str(tmp_path / "sim.mp4") in printed and str(tmp_path / "sim.png") in printed
    streams = mp4_streams(tmp_path / "sim.mp4")
    assert set(streams) == {"video"}
    n_frames = sum(1 for _ in RECORDED_MOTION.open()) - 1
    assert streams["video"]["duration_s"] == pytest.approx(n_frames / 100, abs=0.041)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["heads"][0]["label"] == "recorded"


def test_a_real_voice_in_mp3_plays_with_its_sound_track(tmp_path) -> None:
    # people's files as they are: a 5 s LibriSpeech reader, MP3 at 16 kHz
    mp3 = REPO_ROOT / "sim" / "assets" / "speech" / "1320_00000.mp3"
    assert main(["sim", str(mp3), "--out", str(tmp_path), *SMALL, "--fps", "25"]) == 0
    streams = mp4_streams(tmp_path / "sim.mp4")
    assert set(streams) == {"video", "audio"}
    assert streams["audio"]["duration_s"] == pytest.approx(5.0, abs=0.1)
    head = json.loads((tmp_path / "metrics.json").read_text())["heads"][0]
    assert head["duration_s"] == pytest.approx(5.0, abs=0.05)


def _no_models(tmp_path):
    path = tmp_path / "no_models.toml"
    path.write_text('[models.paper]\nregressor = "/nonexistent/r.onnx"\n'
                    'postfilter = "/nonexistent/p.onnx"\n')
    return path


def test_viewer_without_a_display_says_why(monkeypatch, capsys) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    code = main(["sim", str(RECORDED_MOTION), "--viewer"])
    assert code == 1
    err = capsys.readouterr().err
    assert "--viewer" in err and "no display" in err and "DISPLAY" in err


def test_bad_input_names_the_file(tmp_path, capsys) -> None:
    bad = tmp_path / "motion.txt"
    bad.write_text("x")
    assert main(["sim", str(bad), "--out", str(tmp_path)]) == 2
    assert str(bad) in capsys.readouterr().err


@pytest.mark.system
def test_software_rendering_fallback_osmesa_writes_the_video(tmp_path) -> None:
    # The fallback when EGL is missing: OSMesa, chosen before mujoco is imported.
    import ctypes.util
    import os
    import subprocess
    import sys
    from pathlib import Path

    if ctypes.util.find_library("OSMesa") is None:
        pytest.skip("libOSMesa not installed (make setup installs libosmesa6)")
    headsync = Path(sys.executable).with_name("headsync")
    env = {**os.environ, "MUJOCO_GL": "osmesa"}
    env.pop("PYOPENGL_PLATFORM", None)
    proc = subprocess.run([str(headsync), "sim", str(RECORDED_MOTION), "--out", str(tmp_path),
                           *SMALL, "--fps", "10"], env=env, capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "MUJOCO_GL=osmesa" in proc.stdout
    assert json.loads((tmp_path / "metrics.json").read_text())["video"]["gl_backend"] == "osmesa"
    assert mp4_streams(tmp_path / "sim.mp4")["video"]["codec"] == "h264"


def test_progress_bar_while_rendering_on_a_terminal(tmp_path) -> None:
    # headsync sim on a terminal (a pty with a window size, as a real one has) shows a
    # progress bar of the frames while it renders
    import fcntl
    import os
    import pty
    import struct
    import sys
    import termios
    from pathlib import Path

    from headsync.controller.motion_io import read_motion_csv, write_motion_csv

    csv = tmp_path / "short.csv"
    write_motion_csv(csv, read_motion_csv(RECORDED_MOTION)[:300])
    headsync = str(Path(sys.executable).with_name("headsync"))
    pid, fd = pty.fork()
    if pid == 0:  # child: becomes headsync
        os.execv(headsync, [headsync, "sim", str(csv), "--out", str(tmp_path), *SMALL])
    fcntl.ioctl(fd, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    chunks = []
    while True:
        try:
            data = os.read(fd, 4096)
        except OSError:  # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    _, status = os.waitpid(pid, 0)
    os.close(fd)
    text = b"".join(chunks).decode(errors="replace").replace("\r", "\n")
    assert os.waitstatus_to_exitcode(status) == 0, text[-2000:]
    bars = [line for line in text.splitlines() if line.startswith("rendering:")]
    # 3 s at 50 fps: the bar counts up to the 150 frames (it is cleared when done)
    counts = [int(b.split("|")[2].split("/")[0]) for b in bars if "/150" in b]
    assert len(counts) >= 2 and counts == sorted(counts) and counts[-1] > 75, text[-2000:]
