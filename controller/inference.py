"""ONNX models with their JSON cards, and the streaming regressor stage.

A model ships as ``NAME.onnx`` with ``NAME.json`` beside it (models/README.md, "Model
cards"). The ONNX graph works on normalised data; the card carries the normalisation and the
shape facts (context for the regressor, window/hop/keep for the post-filter). Loading checks
that the card, the graph and the pipeline config agree, so a wrong or missing model stops the
controller at start-up with a message naming the file and the sizes, never mid-run.

Inference uses onnxruntime with one intra-op thread: the controller shares a small machine
with the audio callback and the bus, and the models are small enough that a second thread
buys nothing but jitter.

The regressor maps ``past + 1 + future`` stacked MFCC frames to one rotation-vector frame.
:class:`RegressorStage` runs it frame by frame in meaning but batches all frames made ready by
one ``push`` into a single onnxruntime call.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from headsync.core.arrays import overlapping_rows
from headsync.core.errors import InputError, RuntimeFailure

if TYPE_CHECKING:
    from headsync.controller.config import FeatureConfig, PipelineConfig

log = logging.getLogger(__name__)

KINDS = ("regressor", "postfilter")
MOTION_DIM = 3
# Offline runs are cut into blocks of this many rows so that an hour of audio never builds
# one (360000, 663) input (950 MB); the result does not depend on the block size.
OFFLINE_BLOCK_ROWS = 8192


@dataclass(frozen=True)
class ModelCard:
    """The facts of a model card that the runtime uses (the full JSON stays in ``raw``)."""

    path: Path
    name: str
    kind: str
    version: str
    input_name: str
    output_name: str
    input_mean: np.ndarray
    input_std: np.ndarray
    output_mean: np.ndarray
    output_std: np.ndarray
    context_past: int = 0
    context_future: int = 0
    n_mfcc: int = 0
    features: dict[str, Any] = field(default_factory=dict)
    window_frames: int = 0
    hop_frames: int = 0
    keep_start: int = 0
    keep_stop: int = 0
    # regressor only: normalisation of the optional 4th output, the motion activity
    # (log1p of the head's speed in deg/s); None for a regressor with 3 outputs
    activity_norm: tuple[float, float] | None = None
    raw: dict[str, Any] = field(default_factory=dict)

    @property
    def context_frames(self) -> int:
        """Stacked MFCC frames per regressor input row (51 in the paper)."""
        return self.context_past + 1 + self.context_future

    @property
    def input_size(self) -> int:
        """Width of one input row of the ONNX graph."""
        if self.kind == "regressor":
            return self.context_frames * self.n_mfcc
        return self.window_frames * MOTION_DIM

    @property
    def output_size(self) -> int:
        """Width of one output row of the ONNX graph."""
        if self.kind == "regressor":
            return MOTION_DIM + (self.activity_norm is not None)
        return self.window_frames * MOTION_DIM


def card_path_for(onnx_path: str | Path) -> Path:
    """The card that belongs to a model file: same name, ``.json``."""
    return Path(onnx_path).with_suffix(".json")


def _int(card: dict, key: str, path: Path, lo: int, hi: int) -> int:
    value = card.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(f"{path}: card key {key!r} must be an integer, got {value!r}")
    if not lo <= value <= hi:
        raise InputError(f"{path}: card key {key!r} = {value} is out of range [{lo}, {hi}]")
    return value


def _norm(card: dict, key: str, size: int, path: Path) -> tuple[np.ndarray, np.ndarray]:
    table = card.get(key)
    if not isinstance(table, dict) or "mean" not in table or "std" not in table:
        raise InputError(f"{path}: card key {key!r} must be a table with 'mean' and 'std'")
    try:
        mean = np.asarray(table["mean"], dtype=np.float64)
        std = np.asarray(table["std"], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: card key {key!r}: mean and std must be lists of numbers"
                         ) from None
    for name, arr in (("mean", mean), ("std", std)):
        if arr.shape != (size,):
            raise InputError(f"{path}: card {key}.{name} has {arr.size} values, expected {size}")
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{path}: card {key}.{name} contains NaN or inf")
    if np.any(std <= 0):
        raise InputError(f"{path}: card {key}.std must be > 0, got {std.tolist()}")
    return mean, std


def load_card(path: str | Path, kind: str | None = None) -> ModelCard:
    """Read and validate a model card.

    Args:
        path: the card's JSON file.
        kind: "regressor" or "postfilter" to insist on; ``None`` accepts either.

    Returns:
        The validated card.

    Raises:
        InputError: the file is missing or unreadable, or a key is missing or invalid; the
            message names the file and the key.
    """
    path = Path(path)
    try:
        card = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: model card not found (every .onnx model needs its .json "
                         "card beside it)") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read model card: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: model card is not valid JSON: {exc}") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: model card is not UTF-8 text") from None
    if not isinstance(card, dict):
        raise InputError(f"{path}: model card must be a JSON object")
    card_kind = card.get("kind")
    if card_kind not in KINDS:
        raise InputError(f"{path}: card key 'kind' = {card_kind!r} is not one of {KINDS}")
    if kind is not None and card_kind != kind:
        raise InputError(f"{path}: this is a {card_kind} model, expected a {kind}")
    io = card.get("onnx", {})
    if not isinstance(io, dict):
        raise InputError(f"{path}: card key 'onnx' must be a table")
    common = {
        "path": path,
        "name": str(card.get("name", path.stem)),
        "kind": card_kind,
        "version": str(card.get("version", "")),
        "input_name": str(io.get("input", "x")),
        "output_name": str(io.get("output", "y")),
        "raw": card,
    }
    if card_kind == "regressor":
        n_mfcc = _int(card, "n_mfcc", path, 1, 256)
        past = _int(card, "context_past", path, 0, 1000)
        future = _int(card, "context_future", path, 0, 1000)
        in_mean, in_std = _norm(card, "input_norm", n_mfcc, path)
        out_mean, out_std = _norm(card, "output_norm", MOTION_DIM, path)
        features = card.get("features", {})
        if not isinstance(features, dict):
            raise InputError(f"{path}: card key 'features' must be a table")
        activity = None
        if "activity_norm" in card:
            a_mean, a_std = _norm(card, "activity_norm", 1, path)
            activity = (float(a_mean[0]), float(a_std[0]))
        return ModelCard(**common, input_mean=in_mean, input_std=in_std, output_mean=out_mean,
                         output_std=out_std, context_past=past, context_future=future,
                         n_mfcc=n_mfcc, features=dict(features), activity_norm=activity)
    window = _int(card, "window_frames", path, 1, 10000)
    hop = _int(card, "hop_frames", path, 1, window)
    keep_start = _int(card, "keep_start", path, 0, window - 1)
    keep_stop = _int(card, "keep_stop", path, keep_start + 1, window)
    if hop > keep_stop - keep_start:
        raise InputError(f"{path}: hop_frames {hop} is longer than the kept rows "
                         f"[{keep_start}, {keep_stop}): some frames would get no output")
    in_mean, in_std = _norm(card, "input_norm", MOTION_DIM, path)
    out_mean, out_std = _norm(card, "output_norm", MOTION_DIM, path)
    return ModelCard(**common, input_mean=in_mean, input_std=in_std, output_mean=out_mean,
                     output_std=out_std, window_frames=window, hop_frames=hop,
                     keep_start=keep_start, keep_stop=keep_stop)


class OnnxModel:
    """An onnxruntime session plus its validated card.

    Args:
        onnx_path: the ``.onnx`` file; its card is the ``.json`` beside it.
        kind: "regressor" or "postfilter" to insist on, or ``None``.

    Raises:
        InputError: missing or unreadable files, or a graph whose input or output width does
            not match the card (the message names the file and both sizes).
    """

    def __init__(self, onnx_path: str | Path, kind: str | None = None) -> None:
        import onnxruntime as ort

        self.path = Path(onnx_path)
        if not self.path.is_file():
            raise InputError(f"{self.path}: model file not found")
        self.card = load_card(card_path_for(self.path), kind)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3  # onnxruntime warnings go to stderr, not our log
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=opts,
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types
            raise InputError(f"{self.path}: cannot load ONNX model: {exc}") from None
        self._check_io()
        log.debug("loaded %s (%s %s, input %d, output %d)", self.path, self.card.kind,
                  self.card.version, self.card.input_size, self.card.output_size)

    def _check_io(self) -> None:
        card = self.card
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        if card.input_name not in inputs:
            raise InputError(f"{self.path}: graph has no input {card.input_name!r} named in "
                             f"{card.path} (inputs: {', '.join(inputs)})")
        if card.output_name not in outputs:
            raise InputError(f"{self.path}: graph has no output {card.output_name!r} named in "
                             f"{card.path} (outputs: {', '.join(outputs)})")
        for what, arg, expected in (("input", inputs[card.input_name], card.input_size),
                                    ("output", outputs[card.output_name], card.output_size)):
            shape = arg.shape
            width = shape[-1] if shape else None
            if len(shape) != 2 or (isinstance(width, int) and width != expected):
                raise InputError(
                    f"{self.path}: graph {what} {arg.name!r} has shape {shape}, but {card.path} "
                    f"describes [N, {expected}]")

    def run(self, x: np.ndarray) -> np.ndarray:
        """Run the graph on (N, input_size) normalised float32 rows.

        Raises:
            RuntimeFailure: onnxruntime failed while running.
        """
        try:
            return self.session.run([self.card.output_name], {self.card.input_name: x})[0]
        except Exception as exc:  # onnxruntime's error classes are not exported stably
            raise RuntimeFailure(f"{self.path}: inference failed: {exc}") from exc


# Feature settings added after cards began recording the features, with the value every
# model trained before had: a card without the key was trained so.
FEATURES_BEFORE_THEY_WERE_RECORDED = {"cmn_time_s": 0.0}


def check_features(card: ModelCard, features: FeatureConfig, model_path: Path) -> None:
    """Refuse a regressor trained on other MFCCs than the config computes.

    Raises:
        InputError: naming the model file, the card value and the config value.
    """
    if card.n_mfcc != features.n_mfcc:
        raise InputError(
            f"{model_path}: model expects {card.n_mfcc} MFCC coefficients per frame (input "
            f"size {card.input_size} = {card.context_frames} frames x {card.n_mfcc}), but the "
            f"config has features.n_mfcc = {features.n_mfcc} (input size "
            f"{card.context_frames * features.n_mfcc})")
    # a card from before a setting existed was trained as that setting's "off" value
    trained = dict(card.features)
    for key, value in FEATURES_BEFORE_THEY_WERE_RECORDED.items():
        trained.setdefault(key, value)
    for key, value in trained.items():
        if not hasattr(features, key):
            continue  # a card written by a newer trainer may record more than we configure
        ours = getattr(features, key)
        if isinstance(ours, int | float) and isinstance(value, int | float) \
                and not isinstance(value, bool):
            same = abs(float(ours) - float(value)) <= 1e-9 * max(1.0, abs(float(ours)))
        else:
            same = ours == value
        if not same:
            raise InputError(f"{model_path}: model was trained with features.{key} = {value!r}, "
                             f"the config has features.{key} = {ours!r}")


def model_paths(cfg: PipelineConfig, mode: str | None = None) -> tuple[Path, Path]:
    """The (regressor, postfilter) model files of ``mode`` (default: ``cfg.mode``)."""
    from headsync.core.resources import resolve_path

    pair = cfg.models.for_mode(mode or cfg.mode)
    return resolve_path(pair.regressor), resolve_path(pair.postfilter)


def load_regressor(cfg: PipelineConfig, mode: str | None = None) -> OnnxModel:
    """Load and check the regressor of ``mode`` against the config's features.

    Raises:
        InputError: missing file, bad card, or a size that does not match the config.
    """
    path, _ = model_paths(cfg, mode)
    model = OnnxModel(path, "regressor")
    check_features(model.card, cfg.features, path)
    return model


def load_postfilter(cfg: PipelineConfig, mode: str | None = None) -> OnnxModel:
    """Load and check the post-filter of ``mode``.

    Raises:
        InputError: missing file or a bad card.
    """
    _, path = model_paths(cfg, mode)
    return OnnxModel(path, "postfilter")


class RegressorStage:
    """Streaming regressor: MFCC rows (n, n_mfcc) in, rotation-vector rows (n, 3) out.

    A regressor whose card has ``activity_norm`` also predicts the head's motion activity
    (its speed in deg/s, what :mod:`controller.gestures` scales its gestures by); the values
    for the rows returned by the last ``push``/``flush`` are in :attr:`last_activity`.

    Frame t's input stacks MFCC frames t - past ... t + future. Start-up is defined: before
    the first frame the first MFCC frame is repeated ``past`` times, so the first output comes
    as soon as frame ``future`` has arrived. ``flush`` repeats the last frame ``future`` times
    to finish the stream. Look-ahead: ``latency_frames = context_future``.

    Args:
        model: a regressor :class:`OnnxModel`.
    """

    def __init__(self, model: OnnxModel) -> None:
        card = model.card
        if card.kind != "regressor":
            raise InputError(f"{model.path}: a {card.kind} model cannot be the regressor")
        self.model = model
        self.n_mfcc = card.n_mfcc
        self.past = card.context_past
        self.future = card.context_future
        self.width = card.context_frames
        self.latency_frames = self.future
        self._in_mean = card.input_mean.astype(np.float32)
        self._in_scale = (1.0 / card.input_std).astype(np.float32)
        self._out_mean = card.output_mean
        self._out_std = card.output_std
        self._activity_norm = card.activity_norm
        self.last_activity = np.zeros(0)
        self._reset()

    @property
    def predicts_activity(self) -> bool:
        """Whether the model has the activity output (``last_activity`` is meaningful)."""
        return self._activity_norm is not None

    def _reset(self) -> None:
        # Normalised frames from (next output frame - past) on; None before the first frame.
        self._buf: np.ndarray | None = None
        self._n_in = 0
        self._n_out = 0

    @property
    def frames_emitted(self) -> int:
        """Motion frames released since the stream started."""
        return self._n_out

    def _normalise(self, chunk: np.ndarray) -> np.ndarray:
        x = np.asarray(chunk, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.n_mfcc:
            raise InputError(f"regressor input must have shape (n, {self.n_mfcc}), "
                             f"got {x.shape}")
        return (x - self._in_mean) * self._in_scale

    def _predict(self, buf: np.ndarray, count: int) -> np.ndarray:
        """Rows for the first ``count`` complete contexts of ``buf`` (normalised frames)."""
        if count <= 0:
            self.last_activity = np.zeros(0)
            return np.empty((0, MOTION_DIM))
        # In a C-contiguous (k, n_mfcc) buffer the context of frame i is the flat run
        # buf[i : i + width], so one strided view stacks all contexts without a Python loop.
        if count == 1:  # the real-time case: one frame per 10 ms block, no strided view
            stacked = np.ascontiguousarray(buf[: self.width]).reshape(1, -1)
        else:
            flat = np.ascontiguousarray(buf[: count + self.width - 1]).reshape(-1)
            stacked = np.ascontiguousarray(
                overlapping_rows(flat, count, self.width * self.n_mfcc, self.n_mfcc))
        y = self.model.run(stacked).astype(np.float64)
        if self._activity_norm is not None:
            mean, std = self._activity_norm
            self.last_activity = np.maximum(np.expm1(y[:, MOTION_DIM] * std + mean), 0.0)
        return y[:, :MOTION_DIM] * self._out_std + self._out_mean

    def push(self, chunk: np.ndarray) -> np.ndarray:
        """Consume MFCC rows; return the (m, 3) rotation-vector rows now final."""
        z = self._normalise(chunk)
        if len(z) == 0:
            self.last_activity = np.zeros(0)
            return np.empty((0, MOTION_DIM))
        if self._buf is None:
            self._buf = np.repeat(z[:1], self.past, axis=0)
        self._buf = np.concatenate([self._buf, z], axis=0)
        self._n_in += len(z)
        ready = self._n_in - self.future - self._n_out
        out = self._predict(self._buf, ready)
        if ready > 0:
            self._buf = self._buf[ready:]
            self._n_out += ready
        return out

    def flush(self) -> np.ndarray:
        """Edge-pad the end, return the remaining rows and reset for a new stream."""
        if self._buf is None:
            self._reset()
            self.last_activity = np.zeros(0)
            return np.empty((0, MOTION_DIM))
        remaining = self._n_in - self._n_out
        buf = np.concatenate([self._buf, np.repeat(self._buf[-1:], self.future, axis=0)])
        out = self._predict(buf, remaining)
        self._reset()
        return out

    def offline(self, mfcc: np.ndarray) -> np.ndarray:
        """The offline twin: rotation vectors (n, 3) for a whole MFCC array (n, n_mfcc)
        (and their activity in :attr:`last_activity`)."""
        z = self._normalise(mfcc)
        if len(z) == 0:
            self.last_activity = np.zeros(0)
            return np.empty((0, MOTION_DIM))
        padded = np.pad(z, ((self.past, self.future), (0, 0)), mode="edge")
        blocks, activity = [], []
        for start in range(0, len(z), OFFLINE_BLOCK_ROWS):
            stop = min(start + OFFLINE_BLOCK_ROWS, len(z))
            blocks.append(self._predict(padded[start: stop + self.width - 1], stop - start))
            activity.append(self.last_activity)
        self.last_activity = np.concatenate(activity)
        return np.concatenate(blocks, axis=0)


__all__ = ["ModelCard", "OnnxModel", "RegressorStage", "card_path_for", "check_features",
           "load_card", "load_postfilter", "load_regressor", "model_paths"]
