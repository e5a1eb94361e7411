"""Training end to end: corpus -> training -> ONNX + cards -> the runtime's inference.

``headsync train --synth --quick`` (a 1-minute, 4-speaker corpus and 1-2 epochs) runs once per
session; the tests then check what a user gets from it: the four model files with their
cards, onnxruntime agreeing with torch, and ``headsync predict`` running the trained models.
``headsync train --corpus DIR`` is run on a small user corpus of BVH, OpenFace and motion CSV
files written by the tests.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from headsync.controller.cli import main as cli_main
from headsync.controller.config import FeatureConfig
from headsync.controller.inference import OnnxModel
from headsync.controller.motion_io import read_motion_csv, write_motion_csv
from headsync.core.errors import RuntimeFailure
from tests.conftest import require_executable
from tests.model_factory import write_config

torch = pytest.importorskip("torch", reason="torch is the 'train' extra (make setup)")
pytest.importorskip("bvhio", reason="bvhio is part of the 'train' extra (make setup)")

from headsync.models.training import export  # noqa: E402
from headsync.models.training.autoencoder import AESpec, DenoisingAE, torch_dropout  # noqa: E402
from headsync.models.training.regressor import FrameRegressor, RegSpec  # noqa: E402

SHIPPED = ("regressor", "postfilter", "regressor_lowlatency", "postfilter_lowlatency")
# docs/design.md, "Conventions": the fields of every model card
CARD_FIELDS = ("architecture", "input_layout", "output_layout", "input_norm", "output_norm",
               "training_data", "metrics", "seed", "version")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    """``headsync train --synth --quick`` into a temporary models folder."""
    require_executable("espeak-ng")
    root = tmp_path_factory.mktemp("quick")
    out = root / "models"
    torch_threads = torch.get_num_threads()
    # one torch thread: on a busy 2-core machine two threads contend and take twice as long
    code = cli_main(["train", "--synth", "--quick", "--out", str(out), "--no-progress",
                     "--threads", "1"])
    torch.set_num_threads(torch_threads)
    assert code == 0
    corpus = root / "out" / "corpus_quick"
    return {"out": out, "corpus": corpus,
            "training": json.loads((out / "report_data" / "training.json").read_text()),
            "corpus_meta": json.loads((corpus / "corpus.json").read_text())}


def card(folder: Path, name: str) -> dict:
    return json.loads((folder / f"{name}.json").read_text())


# --- the quick path -----------------------------------------------------------------------


def test_quick_training_writes_four_models_cards_and_a_report(quick):
    out = quick["out"]
    for name in SHIPPED:
        assert (out / f"{name}.onnx").stat().st_size > 1000, name
        assert (out / f"{name}.json").exists(), name
    report = (out / "REPORT.md").read_text()
    assert "Tables 3 and 4" in report and "ProposedF" in report
    # the spread of each output is reported, and a variance-compensated ProposedF row with
    # gains measured on the validation speakers shows the MSE / distribution trade-off
    assert "spread p/y/r" in report and "| ProposedF+GV |" in report
    results = json.loads((out / "report_data" / "results.json").read_text())
    gain = np.asarray(results["variance_gain"])
    assert gain.shape == (3,) and np.isfinite(gain).all() and (gain > 0).all()
    # denoising is checked again on test motion sharpened to people's share above 2 Hz
    sharper = results["denoising_sharper"]
    np.testing.assert_allclose(sharper["share_reference"], [0.087488, 0.082674, 0.05307])
    assert set(sharper["rows"]) == {"dropout", "gaussian"}
    assert "### On motion with people's high-frequency content" in report
    assert sorted(p.name for p in (out / "figures").glob("*.png"))  # figures beside it
    # the corpus was generated where the CLI says, with speaker-disjoint splits
    assert quick["corpus_meta"]["minutes"] >= 1.0
    assert len(quick["corpus_meta"]["speakers"]) == 4


@pytest.mark.parametrize("name", SHIPPED)
def test_model_cards_have_the_design_fields_and_fit_their_graphs(quick, name):
    c = card(quick["out"], name)
    missing = [f for f in CARD_FIELDS if f not in c]
    assert not missing, f"{name}.json lacks {missing}"
    for key in ("input_norm", "output_norm"):
        assert set(c[key]) >= {"mean", "std"}
        assert all(s > 0 for s in c[key]["std"])
    if c["kind"] == "regressor":
        # window/hop of the features the model was trained on, and its MFCC context
        assert c["features"]["win_ms"] == 25.0 and c["features"]["hop_ms"] == 10.0
        assert c["n_mfcc"] == 13 and len(c["input_norm"]["mean"]) == 13
        assert len(c["output_norm"]["mean"]) == 3
    else:
        assert c["window_frames"] == 50 and c["hop_frames"] in (25, 2)
        assert len(c["input_norm"]["mean"]) == 3
    assert "train speakers" in c["training_data"] and "test" in c["training_data"]
    # the runtime loads it, and the graph's sizes match the card
    model = OnnxModel(quick["out"] / f"{name}.onnx", c["kind"])
    if c["kind"] == "regressor":
        assert model.card.input_size == (c["context_past"] + 1 + c["context_future"]) * 13
    else:
        assert model.card.input_size == model.card.output_size == 150


def test_regressor_card_normalisation_is_the_mfcc_statistics_of_the_train_speakers(quick):
    from headsync.models.training.data import featurise
    from headsync.models.training.loaders import augment_corpus, load_corpus

    c = card(quick["out"], "regressor")
    train = quick["corpus_meta"]["splits"]["train"]
    # the train speakers' recordings and the one augmented copy of each that --quick adds
    raw = augment_corpus(load_corpus(quick["corpus"]), 1, seed=0)
    feats = np.concatenate([featurise(r, FeatureConfig()).mfcc for r in raw.recordings
                            if r.speaker in train])
    np.testing.assert_allclose(c["input_norm"]["mean"], feats.mean(axis=0), rtol=1e-3,
                               atol=1e-3)
    np.testing.assert_allclose(c["input_norm"]["std"], feats.std(axis=0), rtol=1e-2)
    # no test speaker's data in the statistics: the card says which speakers were used
    for s in quick["corpus_meta"]["splits"]["test"]:
        assert s in c["training_data"].split("test")[-1]


def test_every_full_training_candidate_fits_the_predict_speed_budget():
    from headsync.models.training.train import REGRESSOR_MACS_BUDGET, Plan

    for spec in Plan().reg_candidates:
        assert spec.macs_per_frame() <= REGRESSOR_MACS_BUDGET, spec.label


@pytest.mark.parametrize("name", ["regressor", "regressor_lowlatency"])
def test_regressor_cards_carry_the_activity_output_and_the_fitted_gesture_sampler(quick, name):
    from headsync.controller.gestures import GestureParams

    c = card(quick["out"], name)
    assert OnnxModel(quick["out"] / f"{name}.onnx", "regressor").card.output_size == 4
    params = GestureParams.from_card(c["gestures"], name)
    assert max(params.drift_deg + params.gesture_deg) > 0.1  # the residual was not nothing
    assert c["gestures"]["fit"]["truth_std_deg"]


@pytest.mark.parametrize("name", SHIPPED)
def test_export_checks_recorded_in_the_cards_are_within_1e5(quick, name):
    diffs = card(quick["out"], name)["metrics"]["onnx_vs_torch_max_abs"]
    assert set(diffs) == {"random", "real"}
    assert max(diffs.values()) <= 1e-5


def test_trained_models_drive_headsync_predict_in_both_modes(quick, tmp_path, capsys):
    out = quick["out"]
    cfg = write_config(tmp_path / "cfg.toml", (out / "regressor.onnx", out / "postfilter.onnx"),
                       (out / "regressor_lowlatency.onnx", out / "postfilter_lowlatency.onnx"))
    test_speaker = quick["corpus_meta"]["splits"]["test"][0]
    wav = sorted((quick["corpus"] / test_speaker).glob("*.wav"))[0]
    truth = read_motion_csv(wav.with_suffix(".csv"))
    for mode in ("paper", "low-latency"):
        motion_csv = tmp_path / f"{mode}.csv"
        raw_csv = tmp_path / f"{mode}_raw.csv"
        code = cli_main(["predict", str(wav), str(motion_csv), "--config", str(cfg),
                         "--mode", mode, "--raw", str(raw_csv)])
        assert code == 0
        assert "filter ae" in capsys.readouterr().out
        motion, raw = read_motion_csv(motion_csv), read_motion_csv(raw_csv)
        # one frame per 10 ms of the test speaker's speech, finite, a moving head
        assert abs(len(motion) - len(truth)) <= 2
        assert np.isfinite(motion).all()
        assert np.rad2deg(motion.std(axis=0)).min() > 0.01
        assert np.rad2deg(np.abs(motion).max()) < 45.0
        # the post-filter changed the regressor's output, and did not invent a new offset
        assert np.abs(motion - raw).max() > 1e-6
        assert np.rad2deg(np.abs(motion.mean(0) - raw.mean(0)).max()) < 3.0


# --- ONNX export of the real model classes --------------------------------------------------


def real_mfcc_contexts(past: int, future: int, n: int = 300) -> np.ndarray:
    """Stacked MFCC contexts of real speech (espeak-ng), normalised per coefficient."""
    from headsync.controller.features import mfcc
    from headsync.models.corpus import synth
    from headsync.models.training.data import stack_context

    utt = synth.sample_speech(seed=3, max_s=4.0)
    feats = mfcc(utt.audio)
    feats = (feats - feats.mean(0)) / feats.std(0)
    return stack_context(feats, past, future)[:n]


def real_motion_windows(n: int = 200) -> np.ndarray:
    from tests.helpers import head_motion

    m = head_motion(12.0, seed=4)
    m = (m - m.mean(0)) / m.std(0)
    starts = np.arange(0, len(m) - 50, 5)[:n]
    return np.stack([m[s:s + 50].reshape(-1) for s in starts]).astype(np.float32)


def ort_run(path: Path, x: np.ndarray) -> np.ndarray:
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(["y"], {"x": np.ascontiguousarray(x, np.float32)})[0]


def torch_run(model, x: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model.eval()(torch.from_numpy(np.ascontiguousarray(x, np.float32))).numpy()


@pytest.mark.parametrize("spec", [
    RegSpec("mlp", (128, 128), 0.2, past=25, future=25, label="mlp"),
    RegSpec("conv", (64,), 0.2, channels=16, past=25, future=25, label="conv"),
    RegSpec("conv", (64,), 0.2, channels=16, past=40, future=2, label="conv-ll")],
    ids=lambda s: s.label)
def test_regressor_onnx_matches_torch_on_random_and_real_inputs(tmp_path, spec):
    require_executable("espeak-ng")
    torch.manual_seed(0)
    model = FrameRegressor(spec, 13).eval()
    dim = (spec.past + 1 + spec.future) * 13
    path = export.export_onnx(model, tmp_path / "r.onnx", dim)
    rand = np.random.default_rng(0).normal(0, 1, (64, dim)).astype(np.float32)
    real = real_mfcc_contexts(spec.past, spec.future)
    for x in (rand, real):
        y = ort_run(path, x)
        assert y.shape == (len(x), spec.outputs)
        assert np.abs(y - torch_run(model, x)).max() <= 1e-5


@pytest.mark.parametrize("residual", [False, True], ids=["paper", "residual"])
def test_postfilter_onnx_matches_torch_on_random_real_and_dropped_windows(tmp_path, residual):
    torch.manual_seed(1)
    drop_value = np.array([-0.3, 0.1, 0.2], dtype=np.float32)
    spec = AESpec(encoder=(150, 3000, 180), residual=residual)
    model = DenoisingAE(spec, drop_value).eval()
    if residual:  # move the network off its zero start so both paths matter
        with torch.no_grad():
            for p in model.net.parameters():
                p.add_(0.01 * torch.randn_like(p))
    path = export.export_onnx(model, tmp_path / "p.onnx", 150)
    real = real_motion_windows()
    gen = torch.Generator().manual_seed(2)
    dropped = torch_dropout(torch.from_numpy(real.reshape(-1, 50, 3)),
                            torch.from_numpy(drop_value), gen).reshape(-1, 150).numpy()
    rand = np.random.default_rng(0).normal(0, 1, (64, 150)).astype(np.float32)
    for x in (rand, real, dropped):
        assert np.abs(ort_run(path, x) - torch_run(model, x)).max() <= 1e-5
    diffs = export.verify_export(model, path, real)
    assert max(diffs.values()) <= export.MAX_ABS_DIFF


def test_export_check_fails_loudly_when_the_graph_differs_from_torch(tmp_path):
    torch.manual_seed(0)
    model = FrameRegressor(RegSpec("mlp", (32,), 0.0, past=2, future=2), 13).eval()
    path = export.export_onnx(model, tmp_path / "r.onnx", 65)
    with torch.no_grad():
        model.head[-1].bias.add_(1e-3)  # the torch model moved on after the export
    with pytest.raises(RuntimeFailure, match=r"r\.onnx.*differ"):
        export.verify_export(model, path, np.zeros((8, 65), np.float32))


# --- headsync train --corpus DIR --------------------------------------------------------------


def test_train_on_a_user_corpus_of_bvh_openface_and_csv_skips_the_bad_file(tmp_path, capsys):
    from tests.training.test_loaders import make_user_corpus, write_wav

    corpus = tmp_path / "mycorpus"
    make_user_corpus(corpus, seconds=5.0)
    m = np.zeros((500, 3))
    write_motion_csv(corpus / "anna" / "broken.csv", m)
    lines = (corpus / "anna" / "broken.csv").read_text().splitlines()
    lines[100] = lines[100].split(",")[0] + ",nan,0,0"
    (corpus / "anna" / "broken.csv").write_text("\n".join(lines) + "\n")
    write_wav(corpus / "anna" / "broken.wav", 5.0)
    out = tmp_path / "models"
    threads = torch.get_num_threads()
    code = cli_main(["train", "--corpus", str(corpus), "--out", str(out), "--quick",
                     "--no-report", "--no-progress", "--epochs", "1", "--threads", "1"])
    torch.set_num_threads(threads)
    assert code == 0
    printed = capsys.readouterr().out
    assert f"skipped {corpus / 'anna' / 'broken.csv'}: " in printed
    assert "1 file(s) skipped" in printed
    training = json.loads((out / "report_data" / "training.json").read_text())
    assert len(training["problems"]) == 1 and "broken.csv" in training["problems"][0]
    for name in SHIPPED:
        OnnxModel(out / f"{name}.onnx")  # loads and matches its card
    assert "mycorpus" in card(out, "regressor")["training_data"]


def test_train_on_a_corpus_with_nothing_usable_stops_with_exit_2(tmp_path, capsys):
    corpus = tmp_path / "c"
    write_motion_csv(corpus / "s1" / "a.csv", np.zeros((300, 3)))  # no WAV
    (corpus / "s2").mkdir()
    (corpus / "s2" / "b.wav").write_bytes(b"")  # WAV, no motion
    code = cli_main(["train", "--corpus", str(corpus), "--out", str(tmp_path / "m"),
                     "--quick", "--no-progress"])
    assert code == 2
    err = capsys.readouterr().err
    assert "no usable recordings" in err and "a.csv" in err and "missing WAV" in err
    assert not (tmp_path / "m" / "regressor.onnx").exists()


def test_train_needs_a_corpus_or_synth(tmp_path, capsys):
    code = cli_main(["train", "--out", str(tmp_path / "m")])
    assert code == 2
    assert "--corpus" in capsys.readouterr().err
