"""ONNX model loading, card checks and the streaming regressor (controller/inference.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from headsync.controller.config import load_config
from headsync.controller.inference import (
    OnnxModel,
    RegressorStage,
    load_postfilter,
    load_regressor,
    model_paths,
)
from headsync.controller.stream import run_stream, split_chunks
from headsync.core.errors import InputError
from tests.helpers import REPO_ROOT
from tests.model_factory import torch_forward, write_config, write_postfilter, write_regressor

PAST, FUTURE = 3, 2


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    reg_path, reg_module, reg_card = write_regressor(folder, past=PAST, future=FUTURE)
    pf_path, _, _ = write_postfilter(folder)
    return {"folder": folder, "reg": reg_path, "reg_module": reg_module, "reg_card": reg_card,
            "pf": pf_path}


@pytest.fixture(scope="module")
def stage(models):
    return RegressorStage(OnnxModel(models["reg"], "regressor"))


def reference(models, mfcc: np.ndarray) -> np.ndarray:
    """Frame by frame, written out plainly: clamp the context indices, normalise, run torch."""
    card = models["reg_card"]
    mean = np.asarray(card["input_norm"]["mean"])
    std = np.asarray(card["input_norm"]["std"])
    n = len(mfcc)
    rows = []
    for t in range(n):
        idx = [min(max(t + d, 0), n - 1) for d in range(-PAST, FUTURE + 1)]
        rows.append(((mfcc[idx] - mean) / std).reshape(-1))
    y = torch_forward(models["reg_module"], np.array(rows))
    return y * np.asarray(card["output_norm"]["std"]) + np.asarray(card["output_norm"]["mean"])


def random_mfcc(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.normal(0, 10, (n, 13)) + np.linspace(0, 5, n)[:, None]).astype(np.float32)


def test_offline_regression_matches_torch_frame_by_frame(models, stage):
    mfcc = random_mfcc(40)
    np.testing.assert_allclose(stage.offline(mfcc), reference(models, mfcc), atol=2e-6)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 70), sizes=st.lists(st.integers(0, 25), min_size=1, max_size=30))
def test_streaming_equals_offline_for_any_chunking(stage, n, sizes):
    mfcc = random_mfcc(n, seed=n)
    streamed = run_stream(stage, split_chunks(mfcc, sizes))
    assert streamed.shape == (n, 3)
    np.testing.assert_allclose(streamed, stage.offline(mfcc), atol=1e-6)


def test_first_output_waits_for_the_future_context_and_repeats_the_first_frame(models, stage):
    mfcc = random_mfcc(12)
    counts = [len(stage.push(mfcc[i:i + 1])) for i in range(len(mfcc))]
    tail = stage.flush()
    # Look-ahead of `future` frames: nothing for the first two pushes, then one row each.
    assert stage.latency_frames == FUTURE
    assert counts == [0] * FUTURE + [1] * (12 - FUTURE)
    assert len(tail) == FUTURE
    # Start-up: frame 0's past context is frame 0 repeated (edge padding), not zeros.
    card = models["reg_card"]
    ctx = np.concatenate([np.repeat(mfcc[:1], PAST, axis=0), mfcc[:FUTURE + 1]])
    z = ((ctx - np.asarray(card["input_norm"]["mean"])) / np.asarray(card["input_norm"]["std"]))
    y0 = torch_forward(models["reg_module"], z.reshape(1, -1))[0]
    expected = y0 * np.asarray(card["output_norm"]["std"]) + np.asarray(card["output_norm"]["mean"])
    first = RegressorStage(stage.model).offline(mfcc)[0]
    np.testing.assert_allclose(first, expected, atol=2e-6)


def test_all_frames_ready_in_one_push_go_to_onnxruntime_in_one_call(models):
    model = OnnxModel(models["reg"], "regressor")
    calls = []
    run = model.run
    model.run = lambda x: calls.append(len(x)) or run(x)
    stage = RegressorStage(model)
    stage.push(random_mfcc(30))
    stage.push(random_mfcc(1))
    stage.flush()
    assert calls == [30 - FUTURE, 1, FUTURE]


def test_flush_resets_for_a_new_stream(stage):
    a, b = random_mfcc(20, seed=3), random_mfcc(15, seed=4)
    run_stream(stage, [a])
    np.testing.assert_allclose(run_stream(stage, [b]), stage.offline(b), atol=1e-6)
    assert len(stage.flush()) == 0  # flushing an empty stream gives nothing


def test_wrong_mfcc_width_is_an_input_error(stage):
    with pytest.raises(InputError, match=r"\(n, 13\)"):
        stage.push(np.zeros((4, 12), np.float32))


# --- start-up checks ------------------------------------------------------------------------


def _config(tmp_path: Path, reg: Path, pf: Path, extra: str = ""):
    return load_config(write_config(tmp_path / "cfg.toml", (reg, pf), (reg, pf), extra))


def test_missing_model_file_names_the_file(tmp_path, models):
    cfg = _config(tmp_path, tmp_path / "nowhere.onnx", models["pf"])
    with pytest.raises(InputError, match=r"nowhere\.onnx: model file not found"):
        load_regressor(cfg)


def test_missing_card_names_the_card(tmp_path, models):
    lonely = tmp_path / "lonely.onnx"
    lonely.write_bytes(models["reg"].read_bytes())
    with pytest.raises(InputError, match=r"lonely\.json: model card not found"):
        OnnxModel(lonely, "regressor")


def test_model_with_other_mfcc_count_than_config_is_refused_with_sizes(tmp_path, models):
    cfg = _config(tmp_path, models["reg"], models["pf"], "[features]\nn_mfcc = 20\n")
    with pytest.raises(InputError) as err:
        load_regressor(cfg)
    msg = str(err.value)
    assert str(models["reg"]) in msg
    assert "13 MFCC" in msg and "input size 78 = 6 frames x 13" in msg
    assert "features.n_mfcc = 20" in msg and "input size 120" in msg


def test_card_that_does_not_match_the_graph_is_refused_with_both_sizes(tmp_path, models):
    folder = tmp_path / "m"
    path, _, card = write_regressor(folder, past=PAST, future=FUTURE)
    card["context_future"] = 5  # the card now describes 9 frames = 117 inputs; graph has 78
    path.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(InputError, match=r"shape \['N', 78\].*\[N, 117\]"):
        OnnxModel(path, "regressor")


def test_postfilter_in_the_regressor_slot_is_refused(tmp_path, models):
    cfg = _config(tmp_path, models["pf"], models["pf"])
    with pytest.raises(InputError, match="this is a postfilter model, expected a regressor"):
        load_regressor(cfg)


def test_model_trained_on_other_features_is_refused(tmp_path):
    folder = tmp_path / "m"
    features = {"n_mfcc": 13, "n_mels": 64, "win_ms": 25.0}
    path, _, _ = write_regressor(folder, features=features)
    pf, _, _ = write_postfilter(folder)
    cfg = _config(tmp_path, path, pf)
    with pytest.raises(InputError, match=r"features\.n_mels = 64.*features\.n_mels = 40"):
        load_regressor(cfg)


def test_a_model_from_before_the_cepstral_mean_is_refused_with_the_setting_to_use(tmp_path):
    """Its card records no cmn_time_s: it was trained on plain MFCCs, which the default
    config no longer computes, so it must not run on them silently."""
    from dataclasses import asdict

    from headsync.controller.config import FeatureConfig

    folder = tmp_path / "m"
    features = asdict(FeatureConfig())
    del features["cmn_time_s"]
    path, _, _ = write_regressor(folder, features=features)
    pf, _, _ = write_postfilter(folder)
    with pytest.raises(InputError, match=r"trained with features\.cmn_time_s = 0\.0, the "
                                         r"config has features\.cmn_time_s = 3\.0"):
        load_regressor(_config(tmp_path, path, pf))
    assert load_regressor(_config(tmp_path, path, pf, "[features]\ncmn_time_s = 0.0\n"))


def test_broken_card_values_are_named(tmp_path):
    folder = tmp_path / "m"
    path, _, card = write_regressor(folder)
    card["input_norm"]["std"][4] = 0.0
    path.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(InputError, match=r"input_norm\.std must be > 0"):
        OnnxModel(path)
    card["input_norm"]["std"] = [1.0] * 12
    path.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(InputError, match=r"input_norm\.std has 12 values, expected 13"):
        OnnxModel(path)
    path.with_suffix(".json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        OnnxModel(path)


def test_file_that_is_not_onnx_is_an_input_error(tmp_path, models):
    bogus = tmp_path / "bogus.onnx"
    bogus.write_bytes(b"this is not a protobuf")
    bogus.with_suffix(".json").write_text(models["reg"].with_suffix(".json").read_text())
    with pytest.raises(InputError, match=r"bogus\.onnx: cannot load ONNX model"):
        OnnxModel(bogus)


# --- the shipped models ---------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["paper", "low-latency"])
def test_shipped_models_match_the_default_config(mode):
    cfg = load_config()
    reg_path, pf_path = model_paths(cfg, mode)
    missing = [p for p in (reg_path, pf_path) if not p.is_file()]
    if missing:
        pytest.skip(f"shipped model not trained yet: {', '.join(map(str, missing))}")
    reg = load_regressor(cfg, mode)  # raises on any card/graph/config mismatch
    pf = load_postfilter(cfg, mode)
    assert reg.card.n_mfcc == cfg.features.n_mfcc
    assert pf.card.window_frames * 3 == pf.card.input_size
    lookahead = pf.card.window_frames - 1 - pf.card.keep_start
    if mode == "paper":
        assert (reg.card.context_past, reg.card.context_future) == (25, 25)
        assert (pf.card.window_frames, pf.card.hop_frames) == (50, 25)
    else:
        assert reg.card.context_future <= 2
        assert lookahead <= 6  # low-latency post-filter goal <= 60 ms (docs/design.md)
    # The models run on one batch of real-shaped input and give finite rotations.
    out = RegressorStage(reg).offline(np.zeros((60, cfg.features.n_mfcc), np.float32) - 50.0)
    assert out.shape == (60, 3) and np.all(np.isfinite(out))


def test_shipped_models_fit_the_size_budget():
    files = [REPO_ROOT / "models" / f"{n}.onnx" for n in
             ("regressor", "postfilter", "regressor_lowlatency", "postfilter_lowlatency")]
    present = [f for f in files if f.is_file()]
    if len(present) < len(files):
        pytest.skip("not all four shipped models are trained yet")
    assert sum(f.stat().st_size for f in present) <= 25 * 1024 * 1024
