"""ONNX export (opset 17, dynamic batch) and the JSON model card beside each model.

The graph works on normalised data (input ``x``, output ``y``); the card carries the
normalisation and the layout facts the runtime needs (models/README.md, "Model cards").
Every export is checked: onnxruntime and torch must agree to ``MAX_ABS_DIFF`` on random
inputs and on real ones, else the export fails loudly.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from headsync.core.errors import RuntimeFailure

log = logging.getLogger(__name__)

OPSET = 17
MAX_ABS_DIFF = 1e-5
CARD_VERSION = "1.0.0"


def export_onnx(model: nn.Module, path: str | Path, input_dim: int) -> Path:
    """Write ``model`` (eval mode) as ONNX with input ``x`` [N, input_dim] and output ``y``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    dummy = torch.zeros(2, input_dim, dtype=torch.float32)
    with warnings.catch_warnings():
        # torch >= 2.9 flags the TorchScript exporter as legacy; it needs no onnxscript and
        # writes plain opset-17 graphs, which is all the runtime asks for
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (dummy,), str(path), input_names=["x"], output_names=["y"],
                          opset_version=OPSET, dynamo=False,
                          dynamic_axes={"x": {0: "N"}, "y": {0: "N"}})
    return path


def onnx_vs_torch(model: nn.Module, path: str | Path, inputs: np.ndarray) -> float:
    """Max abs difference between onnxruntime and torch outputs on ``inputs``."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    x = np.ascontiguousarray(inputs, dtype=np.float32)
    y_ort = sess.run(["y"], {"x": x})[0]
    with torch.no_grad():
        y_torch = model.eval()(torch.from_numpy(x)).numpy()
    return float(np.max(np.abs(y_ort - y_torch)))


def verify_export(model: nn.Module, path: str | Path, real_inputs: np.ndarray,
                  seed: int = 0) -> dict[str, float]:
    """Check the exported graph on random and real inputs.

    Raises:
        RuntimeFailure: a difference above :data:`MAX_ABS_DIFF`.
    """
    rng = np.random.default_rng(seed)
    dim = real_inputs.shape[1]
    random_x = rng.normal(0.0, 1.0, size=(64, dim)).astype(np.float32)
    diffs = {"random": onnx_vs_torch(model, path, random_x),
             "real": onnx_vs_torch(model, path, real_inputs[:512])}
    if max(diffs.values()) > MAX_ABS_DIFF:
        raise RuntimeFailure(f"{path}: onnxruntime and torch differ by {diffs} "
                             f"(limit {MAX_ABS_DIFF:g})")
    return diffs


def write_card(onnx_path: str | Path, card: dict) -> Path:
    """Write the card JSON beside the model (same name, ``.json``), adding common fields."""
    onnx_path = Path(onnx_path)
    full = {"name": onnx_path.stem, "version": CARD_VERSION,
            "onnx": {"input": "x", "output": "y", "opset": OPSET}}
    full.update(card)
    full.setdefault("created", _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"))
    full.setdefault("torch", torch.__version__.split("+")[0])
    path = onnx_path.with_suffix(".json")
    path.write_text(json.dumps(full, indent=1) + "\n")
    return path


def regressor_card(*, architecture: str, past: int, future: int, n_mfcc: int, features: dict,
                   input_norm: dict, output_norm: dict, training_data: str, metrics: dict,
                   seed: int, selection: str, activity_norm: dict | None = None,
                   gestures: dict | None = None) -> dict:
    """The card fields of a regressor (models/README.md, "Model cards").

    ``activity_norm`` (the 4th output's normalisation) and ``gestures`` (the gesture
    sampler's fitted gains, controller/gestures.py) go together: a regressor with the
    activity output."""
    ctx = past + 1 + future
    extra: dict = {}
    layout = ("[N, 3]: rotation vector (rx pitch, ry yaw, rz roll) of frame t, normalised; "
              "motion = y * output_norm.std + output_norm.mean (rad)")
    if activity_norm is not None:
        layout = ("[N, 4]: columns 0-2 the rotation vector (rx pitch, ry yaw, rz roll) of "
                  "frame t, normalised, motion = y * output_norm.std + output_norm.mean "
                  "(rad); column 3 the motion activity, speed = expm1(y * activity_norm.std "
                  "+ activity_norm.mean) (deg/s, the 250 ms mean speed of the 5 Hz low-passed "
                  "motion)")
        extra = {"activity_norm": activity_norm, "gestures": gestures}
    return {
        "kind": "regressor",
        "architecture": architecture,
        "input_layout": f"[N, {ctx * n_mfcc}]: {ctx} MFCC frames t-{past}..t+{future} in time "
                        f"order, {n_mfcc} coefficients each, normalised by input_norm "
                        "(per coefficient); edge-padded at stream start and end",
        "output_layout": layout,
        "input_norm": input_norm, "output_norm": output_norm, **extra,
        "context_past": past, "context_future": future, "n_mfcc": n_mfcc,
        "features": features, "training_data": training_data, "metrics": metrics,
        "selection": selection, "seed": seed,
    }


def postfilter_card(*, architecture: str, window: int, hop: int, keep_start: int,
                    keep_stop: int, norm: dict, training_data: str, metrics: dict, seed: int,
                    selection: str, structure: dict | None = None) -> dict:
    """The card fields of a post-filter (models/README.md, "Model cards").

    ``structure`` (optional, e.g. :meth:`AESpec.structure`) is written as
    ``architecture_detail``: the layer widths and, for the low-pass design, the fixed
    smoother inside the graph (its sigma), so a reader need not open the ONNX file. The
    runtime does not read it: the graph maps a window to a window whatever its inside.
    """
    card = {
        "kind": "postfilter",
        "architecture": architecture,
        "input_layout": f"[N, {window * 3}]: {window} motion rows in time order, each "
                        "(rx, ry, rz), normalised per axis by input_norm",
        "output_layout": f"[N, {window * 3}]: the reconstructed window, same layout, "
                         "de-normalised with output_norm",
        "input_norm": norm, "output_norm": norm,
        "window_frames": window, "hop_frames": hop, "keep_start": keep_start,
        "keep_stop": keep_stop, "lookahead_frames": window - 1 - keep_start,
        "training_data": training_data, "metrics": metrics, "selection": selection,
        "seed": seed,
    }
    if structure is not None:
        card["architecture_detail"] = structure
    return card
