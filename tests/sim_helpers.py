"""Shared set-up of the simulated-head tests (tests/system/test_sim_*.py,
tests/hil/test_sim_hil.py)."""

from __future__ import annotations

import dataclasses
import wave
from pathlib import Path

import numpy as np
import pytest

from headsync.controller.config import load_config
from headsync.core.head import JOINT_ORDER
from headsync.core.profile import load_profile
from headsync.core.resources import resolve_path
from tests.helpers import REPO_ROOT

XL430_PROFILE = REPO_ROOT / "config/robots/xl430_head.toml"
RECORDED_MOTION = Path(__file__).resolve().parent / "data" / "sim_recorded_motion.csv"
SAMPLE_SPEECH = REPO_ROOT / "sim/assets/sample_speech.wav"
# The XL430-W250 head with the stiffer, damped position loop that follows within 30 ms
XL430_STIFF_PROFILE = REPO_ROOT / "config/robots/xl430_head_stiff.toml"


def tuned_xl430(p_gain: int | None = None):
    """The shipped stiff XL430-W250 head profile; with ``p_gain``, that P and no D instead."""
    profile = load_profile(XL430_STIFF_PROFILE)
    if p_gain is None:
        return profile
    joints = {n: dataclasses.replace(profile.joint(n), p_gain=p_gain, d_gain=0)
              for n in JOINT_ORDER}
    return dataclasses.replace(profile, joints=joints)


def shipped_models_config(overrides: dict | None = None):
    """The default config when the shipped models exist, else a skip naming the missing file
    (a failure under HEADSYNC_NO_SKIP=1)."""
    config = load_config(overrides=overrides)
    for pair in (config.models.paper, config.models.low_latency):
        for rel in (pair.regressor, pair.postfilter):
            path = resolve_path(rel)
            if not path.is_file():
                pytest.skip(f"{path} missing: the shipped models come from `make train`")
    return config


def speech_clip(out: Path, start_s: float, seconds: float, lead_silence_s: float = 0.0
                ) -> tuple[Path, np.ndarray]:
    """Write ``seconds`` of the shipped speech sample from ``start_s``, after
    ``lead_silence_s`` of silence, as a 16 kHz mono WAV; return its path and samples."""
    with wave.open(str(SAMPLE_SPEECH), "rb") as w:
        rate = w.getframerate()
        assert rate == 16000 and w.getnchannels() == 1 and w.getsampwidth() == 2
        pcm = np.frombuffer(w.readframes(w.getnframes()), dtype="<i2")
    seg = pcm[int(start_s * rate): int((start_s + seconds) * rate)]
    seg = np.concatenate([np.zeros(int(lead_silence_s * rate), dtype="<i2"), seg])
    with wave.open(str(out), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(seg.tobytes())
    return out, seg.astype(np.float32) / 32768.0


def speech_onsets(audio: np.ndarray, rate: int = 16000, min_silence_s: float = 0.5,
                  threshold: float = 0.02) -> list[float]:
    """Times (s) where sound starts after at least ``min_silence_s`` of near silence."""
    hop = rate // 100
    env = np.array([np.max(np.abs(audio[i:i + hop])) for i in range(0, len(audio) - hop, hop)])
    loud = env > threshold
    onsets, quiet = [], int(min_silence_s * 100)
    run = quiet
    for k, on in enumerate(loud):
        if on and run >= quiet:
            onsets.append(k / 100)
        run = 0 if on else run + 1
    return onsets


def config_toml(path: Path, config, extra: str = "") -> Path:
    """A user config for ``headsync sim --config`` naming ``config``'s model files."""
    lines = []
    models = config.models
    for section, pair in (("paper", models.paper), ("low_latency", models.low_latency)):
        lines += [f"[models.{section}]", f'regressor = "{resolve_path(pair.regressor)}"',
                  f'postfilter = "{resolve_path(pair.postfilter)}"', ""]
    path.write_text("\n".join(lines) + extra)
    return path


def mp4_streams(path: Path) -> dict[str, dict]:
    """Codec, start, duration (s) and frame count of each stream of an MP4 (PyAV)."""
    av = pytest.importorskip("av", reason="PyAV (the sim extra) reads the MP4's streams")
    out = {}
    with av.open(str(path)) as container:
        for s in container.streams:
            tb = float(s.time_base)
            out[s.type] = {"codec": s.codec_context.name,
                           "start_s": (s.start_time or 0) * tb,
                           "duration_s": s.duration * tb if s.duration else float("nan"),
                           "frames": s.frames,
                           "rate": s.codec_context.sample_rate if s.type == "audio"
                           else float(s.average_rate)}
    return out


def mp4_audio(path: Path) -> tuple[np.ndarray, int]:
    """The audio track of an MP4 decoded to mono float samples, and its rate."""
    av = pytest.importorskip("av", reason="PyAV (the sim extra) decodes the MP4's audio")
    chunks, rate = [], 0
    with av.open(str(path)) as container:
        for frame in container.decode(audio=0):
            rate = frame.sample_rate
            chunks.append(frame.to_ndarray().astype(np.float64).mean(axis=0))
    return np.concatenate(chunks), rate
