"""The shipped models on speakers they were not trained on, through ``headsync predict``.

The synthesised corpus is regenerated small (6 minutes, the same 12 speakers as the training
corpus, seed 0) and the held-out test speakers' WAVs go through the user's command; the
predicted motion is compared with the corpus' own motion for that speech. A regressor that
learned nothing predicts the mean pose: nMSE 1.0 per axis. Accuracy is the regressor's mean
(gestures off: the gesture sampler's samples are by design not the truth's); spread is what
a user sees, with the gestures on.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from headsync.controller.cli import main as cli_main
from headsync.controller.motion_io import read_motion_csv
from tests.conftest import require_executable

pytestmark = pytest.mark.system  # espeak-ng


@pytest.fixture(scope="module")
def test_speakers(tmp_path_factory) -> list[Path]:
    require_executable("espeak-ng")
    from headsync.models.corpus.generate import generate_corpus

    root = tmp_path_factory.mktemp("heldout") / "corpus"
    generate_corpus(root, minutes=6.0, n_speakers=12, seed=0, jobs=2)
    splits = json.loads((root / "corpus.json").read_text())["splits"]
    return sorted(w for spk in splits["test"] for w in (root / spk).glob("*.wav"))


def predicted_against_truth(wavs: list[Path], mode: str, tmp: Path, gestures: bool = True
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis nMSE (each file about its mean pose) and output/truth spread, pooled."""
    err, var, spread = np.zeros(3), np.zeros(3), []
    config = tmp / f"gestures_{gestures}.toml"
    config.write_text(f"[gestures]\nenabled = {str(gestures).lower()}\n")
    for wav in wavs:
        out = tmp / f"{wav.stem}_{mode}_{gestures}.csv"
        assert cli_main(["predict", str(wav), str(out), "--mode", mode,
                         "--config", str(config)]) == 0
        truth, pred = read_motion_csv(wav.with_suffix(".csv")), read_motion_csv(out)
        n = min(len(truth), len(pred))
        assert abs(len(truth) - len(pred)) <= 2, wav  # one frame per 10 ms of the same audio
        t, p = truth[:n] - truth[:n].mean(0), pred[:n] - pred[:n].mean(0)
        err += ((p - t) ** 2).sum(0)
        var += (t ** 2).sum(0)
        spread.append(p.std(0) / t.std(0))
    return err / var, np.mean(spread, axis=0)


def test_paper_mode_mean_motion_predicts_unseen_speakers_better_than_the_mean_pose(
        test_speakers, tmp_path):
    nmse, _ = predicted_against_truth(test_speakers, "paper", tmp_path, gestures=False)
    assert nmse.mean() < 0.95, nmse  # measured 0.90 (0.90 / 0.86 / 0.93)
    assert nmse.max() < 1.0, nmse


def test_low_latency_mean_motion_still_beats_the_mean_pose_on_pitch(test_speakers, tmp_path):
    # 20 ms of look-ahead: pitch (nods on accents) still follows; roll barely can
    nmse, _ = predicted_against_truth(test_speakers, "low-latency", tmp_path, gestures=False)
    assert nmse.mean() < 1.0, nmse  # measured 0.96 (0.93 / 0.92 / 1.03)
    assert nmse[0] < 0.95, nmse


@pytest.mark.parametrize("mode", ["paper", "low-latency"])
def test_with_gestures_the_head_moves_as_much_as_the_speakers_did(test_speakers, tmp_path,
                                                                  mode):
    _, spread = predicted_against_truth(test_speakers, mode, tmp_path)
    # measured 1.33 / 1.03 / 1.17 (paper), 1.21 / 0.89 / 1.16 (low-latency)
    assert np.all((spread > 0.7) & (spread < 1.5)), spread


@pytest.mark.parametrize("mode", ["paper", "low-latency"])
def test_a_still_input_leaves_the_head_still(mode):
    """Any shape the autoencoder gives a still window repeats every hop: the head would
    wobble while it should rest (the paper-mode design once kept a 0.5 degree wobble)."""
    from headsync.controller.config import PipelineConfig
    from headsync.controller.filters.autoencoder import AutoencoderFilter

    ae = AutoencoderFilter.from_config(PipelineConfig(), mode)
    pose = np.radians([4.0, -3.0, 2.0])
    out = ae.offline(np.tile(pose, (600, 1)))[100:-100]
    wobble = np.degrees(out.max(axis=0) - out.min(axis=0))
    assert (wobble < 0.25).all(), wobble
