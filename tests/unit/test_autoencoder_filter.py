"""The autoencoder post-filter: windows, kept rows, overlap-add, streaming = offline."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from headsync.controller.cli import main as cli_main
from headsync.controller.config import load_config
from headsync.controller.filters import make_filter
from headsync.controller.filters.autoencoder import WEIGHT_FLOOR, AutoencoderFilter, overlap_weights
from headsync.controller.inference import OnnxModel, model_paths
from headsync.controller.motion_io import read_motion_csv, write_motion_csv
from headsync.controller.stream import run_stream, split_chunks
from headsync.core.errors import InputError
from tests.model_factory import torch_forward, write_config, write_postfilter, write_regressor

# (window, hop, keep_start, keep_stop): paper-like, low-latency-like, and an uneven layout.
LAYOUTS = {
    "paper": (10, 5, 0, 10),
    "low_latency": (12, 2, 8, 10),
    "uneven": (9, 3, 2, 7),
}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pf")
    out = {}
    for name, (w, h, ks, ke) in LAYOUTS.items():
        path, module, card = write_postfilter(folder, name, window=w, hop=h, keep=(ks, ke),
                                              seed=len(out))
        out[name] = (AutoencoderFilter(OnnxModel(path, "postfilter")), module, card)
    path, _, _ = write_postfilter(folder, "identity", window=10, hop=5, identity=True)
    out["identity"] = (AutoencoderFilter(OnnxModel(path)), None, None)
    path, _, _ = write_postfilter(folder, "identity_ll", window=12, hop=2, keep=(8, 10),
                                  identity=True)
    out["identity_ll"] = (AutoencoderFilter(OnnxModel(path)), None, None)
    return out


def motion(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 100.0
    smooth = 0.1 * np.sin(2 * np.pi * np.array([0.4, 0.7, 0.3]) * t[:, None] + [0, 1, 2])
    return smooth + rng.normal(0, 0.02, (n, 3))


def reference(module, card: dict, x: np.ndarray) -> np.ndarray:
    """The contract written out window by window, from scratch."""
    w, hop, ks, ke = (card[k] for k in ("window_frames", "hop_frames", "keep_start",
                                        "keep_stop"))
    n = len(x)
    in_m, in_s = (np.asarray(card["input_norm"][k]) for k in ("mean", "std"))
    out_m, out_s = (np.asarray(card["output_norm"][k]) for k in ("mean", "std"))
    weights = [0.5 - 0.5 * np.cos(2 * np.pi * (i + 0.5) / (ke - ks)) + WEIGHT_FLOOR
               for i in range(ke - ks)]
    num, den = np.zeros((n, 3)), np.zeros(n)
    k = 0
    while k * hop + ke - 1 >= 0:  # back to the first window whose kept rows reach frame 0
        k -= 1
    k += 1
    while k * hop + ks <= n - 1:  # every window whose kept rows touch [0, n)
        rows = [x[min(max(k * hop + j, 0), n - 1)] for j in range(w)]  # edge padding
        z = ((np.array(rows) - in_m) / in_s).reshape(1, -1)
        y = torch_forward(module, z).reshape(w, 3) * out_s + out_m
        for i in range(ks, ke):
            t = k * hop + i
            if 0 <= t < n:
                num[t] += weights[i - ks] * y[i]
                den[t] += weights[i - ks]
        k += 1
    assert np.all(den > 0), "every frame must be covered by a kept row"
    return num / den[:, None]


@pytest.mark.parametrize("name", list(LAYOUTS))
@pytest.mark.parametrize("n", [1, 7, 23, 61])
def test_offline_matches_the_contract_window_by_window(built, name, n):
    filt, module, card = built[name]
    x = motion(n, seed=n)
    np.testing.assert_allclose(filt.offline(x), reference(module, card, x), atol=2e-6)


@pytest.mark.parametrize("name", ["identity", "identity_ll"])
def test_a_perfect_autoencoder_returns_the_motion_unchanged(built, name):
    filt = built[name][0]
    x = motion(97)
    np.testing.assert_allclose(filt.offline(x), x, atol=1e-6)
    np.testing.assert_allclose(run_stream(filt, split_chunks(x, [3, 11, 1, 40])), x, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(name=st.sampled_from(list(LAYOUTS)), n=st.integers(1, 90),
       sizes=st.lists(st.integers(0, 30), min_size=1, max_size=25))
def test_streaming_equals_offline_to_1e6_for_any_chunking(built, name, n, sizes):
    filt = built[name][0]
    x = motion(n, seed=n + 1)
    streamed = run_stream(filt, split_chunks(x, sizes))
    assert streamed.shape == (n, 3)
    np.testing.assert_allclose(streamed, filt.offline(x), atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_look_ahead_is_window_minus_one_minus_keep_start_and_is_reached(built, name):
    filt = built[name][0]
    w, _, ks, _ = LAYOUTS[name]
    assert filt.latency_frames == w - 1 - ks
    x = motion(60)
    released, behind = 0, []
    for i in range(len(x)):
        released += len(filt.push(x[i:i + 1]))
        behind.append(i + 1 - released)  # frames pushed but not yet final
    released += len(filt.flush())
    assert released == len(x)
    # Never more than the stated look-ahead behind, and the worst case does occur.
    assert max(behind) == filt.latency_frames


def test_paper_layout_weights_add_up_across_the_two_overlapping_windows():
    w = overlap_weights(50)
    assert np.all(w > 0)
    np.testing.assert_allclose(w[:25] + w[25:], 1.0 + 2 * WEIGHT_FLOOR, atol=1e-12)


def test_card_with_gaps_between_kept_rows_is_refused(tmp_path):
    path, _, card = write_postfilter(tmp_path, window=10, hop=5, keep=(6, 9))
    with pytest.raises(InputError, match=r"hop_frames 5 is longer than the kept rows \[6, 9\)"):
        OnnxModel(path, "postfilter")
    card["keep_stop"] = 11
    path.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(InputError, match=r"keep_stop.*out of range"):
        OnnxModel(path, "postfilter")


def _cfg(tmp_path, pf_paper, pf_low):
    reg, _, _ = write_regressor(tmp_path / "reg")
    return load_config(write_config(tmp_path / "cfg.toml", (reg, pf_paper), (reg, pf_low)))


def test_registry_builds_the_autoencoder_of_each_mode(tmp_path):
    paper, _, _ = write_postfilter(tmp_path, "paper", window=10, hop=5)
    low, _, _ = write_postfilter(tmp_path, "low", window=12, hop=2, keep=(8, 10))
    cfg = _cfg(tmp_path, paper, low)
    f_paper = make_filter(cfg, "ae", "paper")
    f_low = make_filter(cfg, "ae", "low-latency")
    assert isinstance(f_paper, AutoencoderFilter) and isinstance(f_low, AutoencoderFilter)
    assert (f_paper.latency_frames, f_low.latency_frames) == (9, 3)


def test_missing_postfilter_is_an_input_error_naming_the_file(tmp_path):
    paper, _, _ = write_postfilter(tmp_path, "paper")
    cfg = _cfg(tmp_path, tmp_path / "gone.onnx", paper)
    with pytest.raises(InputError, match=r"gone\.onnx: model file not found"):
        AutoencoderFilter.from_config(cfg, "paper")


def test_headsync_filter_method_ae_writes_the_filtered_csv(tmp_path, capsys):
    paper, _, _ = write_postfilter(tmp_path, "paper", window=10, hop=5)
    low, _, _ = write_postfilter(tmp_path, "low", window=12, hop=2, keep=(8, 10))
    cfg = _cfg(tmp_path, paper, low)
    src, dst = tmp_path / "in.csv", tmp_path / "out.csv"
    x = motion(150)
    write_motion_csv(src, x)
    code = cli_main(["filter", str(src), str(dst), "--method", "ae", "--mode", "low-latency",
                     "--config", str(tmp_path / "cfg.toml")])
    assert code == 0
    expected = run_stream(make_filter(cfg, "ae", "low-latency"), split_chunks(x, [7] * 30))
    np.testing.assert_allclose(read_motion_csv(dst), expected, atol=1e-6)


@pytest.mark.parametrize("mode", ["paper", "low-latency"])
def test_shipped_postfilter_streams_like_offline(mode):
    cfg = load_config()
    _, path = model_paths(cfg, mode)
    if not path.is_file():
        pytest.skip(f"shipped model not trained yet: {path}")
    filt = AutoencoderFilter.from_config(cfg, mode)
    x = motion(523)
    np.testing.assert_allclose(run_stream(filt, split_chunks(x, [1, 10, 37, 4] * 20)),
                               filt.offline(x), atol=1e-6)
