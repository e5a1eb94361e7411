"""The autoencoder post-filter: windows, kept rows, overlap-add, streaming = offline; the
low-pass design (fixed Gaussian low-pass + residual network inside the ONNX graph) starts as
the linear filter; the shipped graphs still load and follow the window contract."""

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


def reference(module, card: dict, x: np.ndarray, forward=torch_forward) -> np.ndarray:
    """The contract written out window by window, from scratch; ``forward(module, z)`` maps
    normalised (1, W*3) rows to the reconstructed window."""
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
        y = np.asarray(forward(module, z), dtype=float).reshape(w, 3) * out_s + out_m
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


def _shipped(mode: str) -> AutoencoderFilter:
    cfg = load_config()
    _, path = model_paths(cfg, mode)
    if not path.is_file():
        pytest.skip(f"shipped model not trained yet: {path}")
    return AutoencoderFilter.from_config(cfg, mode)


@pytest.mark.parametrize("mode", ["paper", "low-latency"])
def test_shipped_postfilter_streams_like_offline(mode):
    filt = _shipped(mode)
    x = motion(523)
    np.testing.assert_allclose(run_stream(filt, split_chunks(x, [1, 10, 37, 4] * 20)),
                               filt.offline(x), atol=1e-6)


@pytest.mark.parametrize("mode", ["paper", "low-latency"])
def test_shipped_postfilter_graphs_still_follow_the_window_contract(mode):
    """The shipped graphs (trained before the low-pass design) load and run unchanged: the
    runtime's batched windows and overlap-add give what running their graph on each window
    alone gives, and a live push of one hop at a time gives the same."""
    filt = _shipped(mode)
    x = motion(160, seed=3)
    expected = reference(filt.model, filt.model.card.raw, x,
                         forward=lambda m, z: m.run(z.astype(np.float32)))
    np.testing.assert_allclose(filt.offline(x), expected, atol=2e-6)
    live = run_stream(filt, split_chunks(x, [filt.hop] * 100))
    np.testing.assert_allclose(live, expected, atol=2e-6)


# --- the low-pass design ---------------------------------------------------------------------

PAPER_LAYOUT, LOW_LATENCY_LAYOUT = (50, 25, 0, 50), (50, 2, 44, 50)


def write_lowpass_postfilter(folder, name: str, layout: tuple[int, int, int, int],
                             sigma: float, *, perturb: float = 0.0, seed: int = 0):
    """A low-pass design (tiny residual network) exported by the training code with its card.

    ``perturb`` moves the residual off its zero start (a trained model); returns the filter,
    the torch model and the card.
    """
    import torch

    from headsync.models.training import export
    from headsync.models.training.autoencoder import AESpec, DenoisingAE

    w, hop, ks, ke = layout
    rng = np.random.default_rng(seed)
    norm = {"mean": rng.normal(0, 0.02, 3).tolist(), "std": rng.uniform(0.03, 0.1, 3).tolist()}
    drop_value = ((0.0 - np.array(norm["mean"])) / np.array(norm["std"])).astype(np.float32)
    torch.manual_seed(seed)
    spec = AESpec(encoder=(w * 3, 24, 8), lowpass=True, lowpass_sigma=sigma, label=name)
    model = DenoisingAE(spec, drop_value).eval()
    if perturb:
        with torch.no_grad():
            for prm in model.net.parameters():
                prm.add_(perturb * torch.randn_like(prm))
    path = export.export_onnx(model, folder / f"{name}.onnx", w * 3)
    card = export.postfilter_card(architecture=spec.describe(), window=w, hop=hop,
                                  keep_start=ks, keep_stop=ke, norm=norm,
                                  training_data="none (test model)", metrics={}, seed=seed,
                                  selection="test", structure=spec.structure())
    export.write_card(path, card)
    return AutoencoderFilter(OnnxModel(path, "postfilter")), model, card


def smoothed(card: dict, sigma: float, dropped: np.ndarray | None = None):
    """A ``forward`` for :func:`reference`: the edge-normalised Gaussian of each window, a
    normalised convolution over the real frames (those not flagged in ``dropped``, which
    maps a normalised window to its per-frame drop flags)."""
    from headsync.controller.filters.fir import edge_normalised_gaussian_matrix

    w = card["window_frames"]
    g = edge_normalised_gaussian_matrix(w, sigma)

    def forward(_module, z: np.ndarray) -> np.ndarray:
        frames = z.reshape(w, 3).astype(float)
        keep = np.ones(w) if dropped is None else (~dropped(frames)).astype(float)
        return (g @ (frames * keep[:, None])) / (g @ keep)[:, None]
    return forward


@pytest.mark.parametrize("layout", [PAPER_LAYOUT, LOW_LATENCY_LAYOUT], ids=["paper", "ll"])
def test_lowpass_design_at_initialisation_is_the_edge_normalised_gaussian(tmp_path, layout):
    """Before training the low-pass design's graph is exactly its fixed linear low-pass
    (one-sided at the window's end, where the low-latency layout keeps its rows), so
    training starts from the linear filter."""
    sigma = 2.5
    filt, model, card = write_lowpass_postfilter(tmp_path, "lp", layout, sigma)
    from headsync.controller.filters.fir import edge_normalised_gaussian_matrix

    z = np.random.default_rng(1).normal(size=(16, 150)).astype(np.float32)
    g = edge_normalised_gaussian_matrix(50, sigma)
    expected = np.einsum("ij,bjk->bik", g, z.reshape(16, 50, 3).astype(float)).reshape(16, -1)
    np.testing.assert_allclose(torch_forward(model, z), expected, atol=1e-5)
    x = motion(237, seed=4)
    np.testing.assert_allclose(filt.offline(x), reference(None, card, x, smoothed(card, sigma)),
                               atol=2e-6)


def test_lowpass_design_interpolates_dropped_frames_before_any_training(tmp_path):
    """Frames dropped to the zero pose are left out of the low-pass averages (normalised
    convolution), so the untrained filter already repairs dropout instead of averaging the
    zeros in as a plain smoother does."""
    from headsync.controller.noise import dropout_noise

    sigma = 2.5
    filt, _, card = write_lowpass_postfilter(tmp_path, "lp", PAPER_LAYOUT, sigma)
    t = np.arange(400) / 100.0
    x = 0.1 * np.sin(2 * np.pi * np.array([0.4, 0.7, 0.3]) * t[:, None] + [0, 1, 2])
    noisy = dropout_noise(x, np.random.default_rng(0))
    drop_norm = (0.0 - np.array(card["input_norm"]["mean"])) / np.array(card["input_norm"]["std"])

    def dropped(frames: np.ndarray) -> np.ndarray:
        return np.abs(frames - drop_norm).max(axis=1) <= 1e-5

    out = filt.offline(noisy)
    np.testing.assert_allclose(out, reference(None, card, noisy, smoothed(card, sigma, dropped)),
                               atol=2e-6)
    plain = reference(None, card, noisy, smoothed(card, sigma))
    err, err_plain = (float(np.mean((y - x) ** 2)) for y in (out, plain))
    assert err < 0.02 * err_plain


@settings(max_examples=25, deadline=None)
@given(ll=st.booleans(), n=st.integers(1, 160),
       sizes=st.lists(st.integers(0, 60), min_size=1, max_size=25))
def test_trained_lowpass_design_streams_like_its_offline_twin(tmp_path_factory, ll, n, sizes):
    filt = _trained_lowpass(tmp_path_factory, ll)
    x = motion(n, seed=n + 2)
    streamed = run_stream(filt, split_chunks(x, sizes))
    assert streamed.shape == (n, 3)
    np.testing.assert_allclose(streamed, filt.offline(x), atol=1e-6, rtol=0)


_TRAINED: dict[bool, AutoencoderFilter] = {}


def _trained_lowpass(tmp_path_factory, ll: bool) -> AutoencoderFilter:
    """A low-pass design with its residual moved off zero (one per layout, built once)."""
    if ll not in _TRAINED:
        layout = LOW_LATENCY_LAYOUT if ll else PAPER_LAYOUT
        _TRAINED[ll] = write_lowpass_postfilter(tmp_path_factory.mktemp("lp"), "lp", layout,
                                                2.0, perturb=0.05, seed=int(ll))[0]
    return _TRAINED[ll]


def test_lowpass_card_describes_the_fixed_low_pass(tmp_path):
    _, _, card = write_lowpass_postfilter(tmp_path, "lp", LOW_LATENCY_LAYOUT, 1.75)
    detail = json.loads((tmp_path / "lp.json").read_text())["architecture_detail"]
    assert detail == card["architecture_detail"]
    assert detail["form"] == "lowpass+residual"
    assert detail["lowpass"]["sigma_frames"] == 1.75
    assert detail["lowpass"]["edge_normalised"] and detail["lowpass"]["dropped_frames_masked"]
    assert "sigma 1.75 frames" in card["architecture"]


def _window_data(seed: int):
    """Train and validation windows of smooth synthetic motion (normalised), the zero pose."""
    from headsync.models.training.autoencoder import fixed_sets
    from headsync.models.training.data import WindowTable, fit_norm

    rng = np.random.default_rng(seed)
    t = np.arange(1500) / 100.0

    def utt() -> np.ndarray:
        f = rng.uniform(0.2, 1.5, 3)
        return 0.05 * np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 6, 3))

    train_m, val_m = [utt() for _ in range(4)], [utt() for _ in range(2)]
    norm = fit_norm(train_m)
    drop_value = ((0.0 - norm.mean) / norm.std).astype(np.float32)
    train = WindowTable(train_m, norm, 50)
    val_sets = fixed_sets(WindowTable(val_m, norm, 50), ["dropout", "gaussian"], drop_value,
                          hop=10, seed=seed)
    return train, val_sets, drop_value


@pytest.mark.parametrize("lr, worse", [(3.0, True), (1e-3, False)], ids=["diverging", "sane"])
def test_lowpass_training_never_keeps_an_epoch_worse_than_its_linear_start(lr, worse):
    """The untrained low-pass design (the tuned linear filter) competes as epoch 0 and an
    epoch worse than it on any validation noise kind is never kept: a training run that
    only makes things worse returns the linear filter itself."""
    import torch

    from headsync.models.training.autoencoder import (
        START_TOLERANCE,
        AESpec,
        Budget,
        train_autoencoder,
    )

    torch.set_num_threads(1)
    train, val_sets, drop_value = _window_data(3)
    spec = AESpec(encoder=(150, 32, 8), lowpass=True, label="lp")
    budget = Budget(max_epochs=3, max_seconds=60, patience=3, batch_size=64, lr=lr,
                    examples_per_epoch=512)
    res = train_autoencoder(spec, train, val_sets, drop_value, budget, seed=0)
    assert res.model.spec.lowpass_sigma is not None  # tuned on the Gaussian-noise set
    start = {k[4:]: v for k, v in res.initial.items() if k.startswith("val_")}
    best = {k[4:]: v for k, v in res.best_record().items() if k.startswith("val_")}
    assert all(best[k] <= start[k] * (1 + START_TOLERANCE) for k in start)
    if worse:
        assert res.best_epoch == 0
        z = val_sets[0].noisy[:8]
        with torch.no_grad():
            np.testing.assert_allclose(res.model(z).numpy(), res.model.lowpass(z).numpy(),
                                       atol=1e-6)
