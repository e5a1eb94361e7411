"""Benchmarks of the models: post-filter cost per window, regressor cost per frame, and the
total size of the four shipped files (targets: README, "Benchmarks"). Uses the shipped models
when all four exist, else small test models of the same input/output shapes
(tests/model_factory.py), and says which in every row."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

MODELS = Path(__file__).resolve().parents[2] / "models"
SHIPPED = ("regressor", "postfilter", "regressor_lowlatency", "postfilter_lowlatency")


def _median_ms(fn, repeats: int = 300, warmup: int = 20) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000.0 * float(np.median(times))


def _factory_models(folder: Path) -> Path:
    """Test models with the shipped files' names and the paper's shapes."""
    from tests.model_factory import write_postfilter, write_regressor

    write_regressor(folder, "regressor", past=25, future=25, hidden=64)
    write_regressor(folder, "regressor_lowlatency", past=25, future=2, hidden=64, seed=1)
    write_postfilter(folder, "postfilter", window=50, hop=25, hidden=256)
    write_postfilter(folder, "postfilter_lowlatency", window=50, hop=4, keep=(44, 48),
                     hidden=256, seed=1)
    return folder


def run() -> list[dict]:
    import tempfile

    missing = [n for n in SHIPPED if not (MODELS / f"{n}.onnx").exists()]
    if not missing:
        return _rows(MODELS, "shipped models")
    with tempfile.TemporaryDirectory(prefix="bench_models_") as tmp:
        rows = _rows(_factory_models(Path(tmp)), "factory test models (shipped not trained: "
                     f"{', '.join(missing)} missing)")
    return [r for r in rows if "size" not in r["name"]]


def _rows(folder: Path, which: str) -> list[dict]:
    from headsync.controller.inference import OnnxModel

    rows: list[dict] = []
    rng = np.random.default_rng(0)
    for name in ("postfilter", "postfilter_lowlatency"):
        model = OnnxModel(folder / f"{name}.onnx", "postfilter")
        x = rng.normal(size=(1, model.card.input_size)).astype(np.float32)
        ms = _median_ms(lambda m=model, x=x: m.run(x))
        per_s = 100.0 / model.card.hop_frames  # windows per second of motion
        rows.append({"group": "models", "name": f"{name} per window (1 thread)", "value": ms,
                     "unit": "ms", "target": "<= 1", "ok": ms <= 1.0,
                     "detail": f"median of 300; {per_s:g} windows/s -> "
                               f"{ms * per_s:.2f} ms per second of motion; {which}"})
    for name in ("regressor", "regressor_lowlatency"):
        model = OnnxModel(folder / f"{name}.onnx", "regressor")
        x1 = rng.normal(size=(1, model.card.input_size)).astype(np.float32)
        x100 = rng.normal(size=(100, model.card.input_size)).astype(np.float32)
        ms1 = _median_ms(lambda m=model, x=x1: m.run(x))
        ms100 = _median_ms(lambda m=model, x=x100: m.run(x), repeats=100)
        rows.append({"group": "models", "name": f"{name} per frame (batch 1)", "value": ms1,
                     "unit": "ms", "detail": f"median of 300; {which}"})
        rows.append({"group": "models", "name": f"{name} per second of audio (batch 100)",
                     "value": ms100, "unit": "ms", "detail": f"100 frames in one call; {which}"})
    total = sum((folder / f"{n}.onnx").stat().st_size for n in SHIPPED) / 1e6
    rows.append({"group": "models", "name": "four shipped models, total size", "value": total,
                 "unit": "MB", "target": "<= 25", "ok": total <= 25.0})
    return rows
