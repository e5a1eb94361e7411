"""Small real ONNX models with cards, written by the tests themselves.

The tests of inference, the post-filter and ``headsync predict`` must not depend on the
shipped weights (they change while training improves), so they export small torch MLPs with
``torch.onnx.export`` and write cards in the shipped card format. Each builder returns
the model file and the torch module, so a test can compute the expected output with torch
directly, independent of the runtime's stacking and overlap-add code.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np


def _mlp(in_dim: int, out_dim: int, hidden: int, seed: int, identity: bool = False):
    import torch

    torch.manual_seed(seed)
    if identity:
        lin = torch.nn.Linear(in_dim, out_dim)
        with torch.no_grad():
            lin.weight.copy_(torch.eye(out_dim, in_dim))
            lin.bias.zero_()
        return lin.eval()
    return torch.nn.Sequential(torch.nn.Linear(in_dim, hidden), torch.nn.ReLU(),
                               torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
                               torch.nn.Linear(hidden, out_dim)).eval()


def export(module, in_dim: int, path: Path) -> None:
    """Export ``module`` as x [N, in_dim] -> y [N, out], opset 17, batch axis dynamic."""
    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter announces its deprecation
        torch.onnx.export(module, (torch.zeros(2, in_dim),), str(path), input_names=["x"],
                          output_names=["y"], dynamic_axes={"x": {0: "N"}, "y": {0: "N"}},
                          opset_version=17, dynamo=False)


def torch_forward(module, x: np.ndarray) -> np.ndarray:
    """The module's output on float32 rows, as float64."""
    import torch

    with torch.no_grad():
        return module(torch.from_numpy(np.ascontiguousarray(x, np.float32))).double().numpy()


def write_regressor(folder: Path, name: str = "regressor", *, n_mfcc: int = 13, past: int = 3,
                    future: int = 2, hidden: int = 32, seed: int = 0,
                    features: dict | None = None, activity: bool = False):
    """A regressor ONNX + card; returns (onnx path, torch module, card dict).

    ``activity=True`` adds the 4th output (motion activity) and a card ``gestures`` table.
    """
    from headsync.controller.config import FeatureConfig

    folder.mkdir(parents=True, exist_ok=True)
    width = (past + 1 + future) * n_mfcc
    module = _mlp(width, 4 if activity else 3, hidden, seed)
    path = folder / f"{name}.onnx"
    export(module, width, path)
    rng = np.random.default_rng(seed)
    if features is None:
        features = asdict(FeatureConfig())
        features["n_mfcc"] = n_mfcc
    card = {
        "name": name, "kind": "regressor", "version": "0.0.1-test",
        "architecture": f"{width}-{hidden}-{hidden}-3, ReLU hidden, linear output",
        "onnx": {"input": "x", "output": "y", "opset": 17},
        "input_layout": f"{past + 1 + future} frames (t-{past}..t+{future}) x {n_mfcc} MFCC",
        "output_layout": "rx, ry, rz",
        "input_norm": {"mean": rng.normal(0, 5, n_mfcc).tolist(),
                       "std": rng.uniform(2, 20, n_mfcc).tolist()},
        "output_norm": {"mean": rng.normal(0, 0.02, 3).tolist(),
                        "std": rng.uniform(0.03, 0.1, 3).tolist()},
        "context_past": past, "context_future": future, "n_mfcc": n_mfcc,
        "features": features, "training_data": "none (test model)", "metrics": {},
        "seed": seed, "created": "2026-01-01", "torch": "test",
    }
    if activity:
        card["activity_norm"] = {"mean": [1.5], "std": [0.5]}
        card["gestures"] = {"mean_gain": [1.5, 1.2, 2.0], "drift_deg": [1.0, 1.5, 1.2],
                            "drift_tau_s": 2.0, "gesture_deg": [0.8, 1.0, 0.6],
                            "band_hz": [0.5, 3.0], "activity_mean": 4.0}
    path.with_suffix(".json").write_text(json.dumps(card, indent=1))
    return path, module, card


def write_postfilter(folder: Path, name: str = "postfilter", *, window: int = 10, hop: int = 5,
                     keep: tuple[int, int] | None = None, hidden: int = 32, seed: int = 0,
                     identity: bool = False):
    """A post-filter ONNX + card; returns (onnx path, torch module, card dict).

    ``identity=True`` exports y = x exactly (a perfect autoencoder).
    """
    folder.mkdir(parents=True, exist_ok=True)
    keep = keep or (0, window)
    dim = window * 3
    module = _mlp(dim, dim, hidden, seed, identity=identity)
    path = folder / f"{name}.onnx"
    export(module, dim, path)
    rng = np.random.default_rng(seed + 1000)
    card = {
        "name": name, "kind": "postfilter", "version": "0.0.1-test",
        "architecture": "identity" if identity else f"{dim}-{hidden}-{hidden}-{dim}",
        "onnx": {"input": "x", "output": "y", "opset": 17},
        "input_layout": f"{window} rows x (rx, ry, rz)", "output_layout": "same",
        "input_norm": {"mean": rng.normal(0, 0.02, 3).tolist(),
                       "std": rng.uniform(0.03, 0.1, 3).tolist()},
        "output_norm": {"mean": rng.normal(0, 0.02, 3).tolist(),
                        "std": rng.uniform(0.03, 0.1, 3).tolist()},
        "window_frames": window, "hop_frames": hop, "keep_start": keep[0], "keep_stop": keep[1],
        "training_data": "none (test model)", "metrics": {}, "seed": seed,
        "created": "2026-01-01", "torch": "test",
    }
    if identity:  # same normalisation in and out, so the whole filter is the identity
        card["output_norm"] = card["input_norm"]
    path.with_suffix(".json").write_text(json.dumps(card, indent=1))
    return path, module, card


def write_config(path: Path, paper: tuple[Path, Path], low: tuple[Path, Path],
                 extra: str = "") -> Path:
    """A pipeline config TOML pointing both modes at the given (regressor, postfilter)."""
    # ``extra`` goes first so that its top-level keys (mode = ...) stay top-level.
    path.write_text(
        extra + "\n"
        f'[models.paper]\nregressor = "{paper[0]}"\npostfilter = "{paper[1]}"\n'
        f'[models.low_latency]\nregressor = "{low[0]}"\npostfilter = "{low[1]}"\n')
    return path


def write_test_models_config(folder: Path, extra: str = "") -> Path:
    """A config whose paper and low-latency models are small test models of the real shapes:
    paper (51 frames, AE window 50 hop 25) and low-latency (future 2, AE hop 4 keep 44..48)."""
    reg = write_regressor(folder, "reg", past=25, future=25, hidden=16)[0]
    pf = write_postfilter(folder, "pf", window=50, hop=25, hidden=16)[0]
    reg_ll = write_regressor(folder, "reg_ll", past=25, future=2, hidden=16, seed=1)[0]
    pf_ll = write_postfilter(folder, "pf_ll", window=50, hop=4, keep=(44, 48), hidden=16,
                             seed=1)[0]
    return write_config(folder / "config.toml", (reg, pf), (reg_ll, pf_ll), extra=extra)


def speechlike(seconds: float, seed: int = 0, rate: int = 16000) -> np.ndarray:
    """Voiced bursts (150 Hz harmonics, 4 Hz syllable rate) with pauses and a little noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    voiced = sum(np.sin(2 * np.pi * 150 * k * t) / k for k in range(1, 8))
    envelope = np.clip(np.sin(2 * np.pi * 4 * t), 0, None) * (np.sin(2 * np.pi * 0.7 * t) > -0.3)
    return (0.3 * voiced * envelope + 0.003 * rng.standard_normal(len(t))).astype(np.float32)
