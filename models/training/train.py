"""The whole training pipeline behind ``headsync train``.

Steps (each with a progress bar, timings in the summary):

1. corpus: load and check every file (``loaders``), MFCC with the runtime's code (``data``);
2. regressor: candidates trained on the train speakers, the best on validation is kept;
   the low-latency regressor (context_future <= 2) uses the winning family;
3. the regressors' own errors for the post-filter: each regressor design is re-trained on
   two halves of the training speakers and predicts the other half (cross-fitting), so the
   autoencoder sees errors like those on unseen speakers, not the smaller training errors;
4. post-filter: the paper's design (150-3000-180-3000-150, dropout + Gaussian noise) and the
   alternatives (residual connection, mixed noise including the regressor's errors) trained
   alike; the one with the lowest validation MSE on the regressor's own output (what it
   filters at run time) ships; the low-latency post-filter uses the same design with its
   loss on the rows the runtime keeps;
5. export: ONNX (opset 17, dynamic batch) + model card per model, each checked against torch;
6. the architecture study (Tables 1-2), the test-split evaluation and the report.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from headsync.controller.config import FeatureConfig
from headsync.core.errors import InputError
from headsync.models.training import export
from headsync.models.training.autoencoder import (
    STILL_WEIGHT,
    AESpec,
    Budget,
    DenoisingAE,
    TrainResult,
    count_parameters,
    fixed_sets,
    low_latency_row_weights,
    train_autoencoder,
)
from headsync.models.training.data import Dataset, FrameTable, Norm, WindowTable, fit_norm
from headsync.models.training.regressor import RegSpec, predict_table, train_regressor

log = logging.getLogger(__name__)

WINDOW = 50
PAPER_LAYOUT = {"window": WINDOW, "hop": 25, "keep_start": 0, "keep_stop": WINDOW}
# Low-latency layout: rows 44..49 kept (look-ahead 49 - 44 = 5 frames = 50 ms <= 60 ms), hop 2
# so every frame is the overlap-add of three windows instead of the single window a hop of 4
# over rows 44..47 would give (no seams every 40 ms).
LOW_LATENCY_LAYOUT = {"window": WINDOW, "hop": 2, "keep_start": 44, "keep_stop": WINDOW}
LOW_LATENCY_PAST = 40
LOW_LATENCY_FUTURE = 2
SHIPPED = ("regressor", "postfilter", "regressor_lowlatency", "postfilter_lowlatency")
VAL_KINDS = ["dropout", "gaussian", "regressor"]


@dataclass
class Plan:
    """Budgets of one training run (full or quick)."""

    quick: bool = False
    seed: int = 0
    threads: int = 2
    reg_budget: Budget = field(default_factory=lambda: Budget(
        max_epochs=12, max_seconds=120, patience=2, batch_size=256, lr=1e-3,
        examples_per_epoch=120_000))
    crossfit_budget: Budget = field(default_factory=lambda: Budget(
        max_epochs=6, max_seconds=60, patience=2, batch_size=256, lr=1e-3,
        examples_per_epoch=120_000))
    ae_budget: Budget = field(default_factory=lambda: Budget(
        max_epochs=40, max_seconds=200, patience=4, batch_size=128, lr=1e-4,
        examples_per_epoch=40_000))
    study: bool = True
    reg_candidates: tuple[RegSpec, ...] = (
        RegSpec("mlp", (512, 512), 0.2, label="mlp-512x2"),
        # 512 wide, not 1024: a 1024x3 MLP (11 MB) wins validation by 0.004 nMSE but puts the
        # four shipped models over the 25 MB budget
        RegSpec("mlp", (512, 512, 512), 0.3, label="mlp-512x3"),
        RegSpec("conv", (256,), 0.2, channels=64, label="conv64-256"),
    )

    @classmethod
    def quick_plan(cls, seed: int = 0, threads: int = 2) -> Plan:
        tiny = Budget(max_epochs=2, max_seconds=10, patience=2, batch_size=128, lr=1e-3,
                      examples_per_epoch=2000)
        return cls(quick=True, seed=seed, threads=threads, reg_budget=tiny,
                   crossfit_budget=replace(tiny, max_epochs=1),
                   ae_budget=Budget(max_epochs=2, max_seconds=15, patience=2, batch_size=64,
                                    lr=1e-4, examples_per_epoch=1000),
                   study=False, reg_candidates=(
                       RegSpec("mlp", (64, 64), 0.1, label="mlp-64x2"),
                       RegSpec("conv", (32,), 0.1, channels=8, label="conv8-32")))

    def with_epochs(self, epochs: int | None) -> Plan:
        if epochs is None:
            return self
        return replace(self, reg_budget=replace(self.reg_budget, max_epochs=epochs),
                       ae_budget=replace(self.ae_budget, max_epochs=epochs),
                       crossfit_budget=replace(self.crossfit_budget,
                                               max_epochs=max(1, min(epochs, 6))))


def ae_candidates(quick: bool) -> list[AESpec]:
    """The post-filter designs compared on validation (the first is the paper's)."""
    paper = AESpec(encoder=(150, 3000, 180), residual=False,
                   noise_mix=(("dropout", 0.5), ("gaussian", 0.5)), label="paper")
    mix = (("dropout", 0.3), ("gaussian", 0.3), ("regressor", 0.4))
    out = [paper,
           AESpec(encoder=(150, 3000, 180), residual=False, noise_mix=mix,
                  still_weight=STILL_WEIGHT, label="mixed"),
           AESpec(encoder=(150, 3000, 180), residual=True, noise_mix=mix,
                  still_weight=STILL_WEIGHT, label="residual-mixed")]
    return out[::2] if quick else out


@dataclass
class Stage:
    name: str
    seconds: float
    detail: str


@dataclass
class TrainSummary:
    out: str
    corpus: str
    minutes: dict[str, float]
    problems: list[str]
    stages: list[Stage] = field(default_factory=list)
    models: dict[str, dict] = field(default_factory=dict)
    selection: dict[str, dict] = field(default_factory=dict)
    total_seconds: float = 0.0

    def to_json(self) -> dict:
        d = asdict(self)
        return d


class _Timer:
    def __init__(self, summary: TrainSummary, name: str) -> None:
        self.summary, self.name, self.detail = summary, name, ""

    def __enter__(self) -> _Timer:
        self.t0 = time.perf_counter()
        log.info("== %s", self.name)
        return self

    def __exit__(self, *exc) -> None:
        dt = time.perf_counter() - self.t0
        self.summary.stages.append(Stage(self.name, round(dt, 1), self.detail))


def _selection_score(scores: dict[str, float]) -> float:
    """What the shipped post-filter is chosen on: its error on the regressor's own output on
    the validation speakers, which is what it filters at run time (the paper's synthetic
    noises are the report's denoising tables); the mean over kinds when there is none."""
    if "regressor" in scores:
        return scores["regressor"]
    return float(np.mean(list(scores.values())))


def _motions(utts) -> list[np.ndarray]:
    return [u.motion for u in utts]


def crossfit_predictions(spec: RegSpec, ds: Dataset, mfcc_norm: Norm, motion_norm: Norm,
                         budget: Budget, seed: int, progress: bool) -> list[np.ndarray]:
    """Regressor predictions (raw motion units) of every training utterance, each made by a
    model that did not see that utterance's speaker (two folds of training speakers)."""
    train = ds.split("train")
    speakers = sorted({u.speaker for u in train})
    if len(speakers) >= 2:
        folds = [set(speakers[0::2]), set(speakers[1::2])]
        key = "speaker"
    else:  # one training speaker: fold by utterance (reported as such in the card)
        folds = [{u.key for u in train[0::2]}, {u.key for u in train[1::2]}]
        key = "key"
    preds: dict[str, np.ndarray] = {}
    for i, held in enumerate(folds):
        fit = [u for u in train if getattr(u, key) not in held]
        out = [u for u in train if getattr(u, key) in held]
        if not fit or not out:
            continue
        t_fit = FrameTable(fit, spec.past, spec.future, mfcc_norm, motion_norm)
        t_out = FrameTable(out, spec.past, spec.future, mfcc_norm, motion_norm)
        res = train_regressor(spec, t_fit, t_out, budget, seed=seed + 100 + i,
                              progress=progress)
        for u, p in zip(out, t_out.split_by_utterance(predict_table(res.model, t_out)),
                        strict=True):
            preds[u.key] = motion_norm.invert(p)
    return [preds[u.key] for u in train]


def _predict_utts(model, spec: RegSpec, utts, mfcc_norm: Norm, motion_norm: Norm
                  ) -> list[np.ndarray]:
    table = FrameTable(utts, spec.past, spec.future, mfcc_norm, motion_norm)
    return [motion_norm.invert(p) for p in
            table.split_by_utterance(predict_table(model, table))]


def _feature_dict(cfg: FeatureConfig) -> dict:
    return {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}


def _training_data_text(ds: Dataset) -> str:
    s = ds.splits
    return (f"corpus {ds.name!r} ({ds.root}): {ds.minutes():.1f} min, train speakers "
            f"{', '.join(s['train'])} ({ds.minutes('train'):.1f} min); validation "
            f"{', '.join(s['val'])}; test {', '.join(s['test'])} (held out)")


def run_training(ds: Dataset, out: Path, plan: Plan, progress: bool = True,
                 candidates_dir: Path | None = None) -> TrainSummary:
    """Train, select and export the four shipped models from a loaded dataset.

    Args:
        ds: the featurised corpus.
        out: where the shipped ONNX files and cards go (``models/``).
        plan: budgets.
        progress: tqdm bars.
        candidates_dir: where non-shipped candidates (the paper's design, for the report's
            comparison row) are exported; default ``out/report_data/candidates``.

    Returns:
        The summary (also written to ``out/report_data/training.json``).
    """
    t_start = time.perf_counter()
    torch.set_num_threads(plan.threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = out / "report_data"
    data_dir.mkdir(exist_ok=True)
    cand_dir = candidates_dir or data_dir / "candidates"
    cand_dir.mkdir(parents=True, exist_ok=True)
    summary = TrainSummary(out=str(out), corpus=ds.root,
                           minutes={k: round(ds.minutes(k), 2) for k in ("train", "val", "test")},
                           problems=[str(p) for p in ds.problems])
    train, val = ds.split("train"), ds.split("val")
    mfcc_norm = fit_norm([u.mfcc for u in train])
    motion_norm = fit_norm(_motions(train))
    drop_value = ((0.0 - motion_norm.mean) / motion_norm.std).astype(np.float32)
    seed = plan.seed
    text = _training_data_text(ds)
    features = _feature_dict(ds.features)

    # --- regressor: pick the family on validation ------------------------------------------
    reg_results: dict[str, TrainResult] = {}
    with _Timer(summary, "regressor selection") as tm:
        for i, spec in enumerate(plan.reg_candidates):
            t_train = FrameTable(train, spec.past, spec.future, mfcc_norm, motion_norm)
            t_val = FrameTable(val, spec.past, spec.future, mfcc_norm, motion_norm)
            reg_results[spec.label] = train_regressor(spec, t_train, t_val, plan.reg_budget,
                                                      seed=seed + i, progress=progress)
        best_label = min(reg_results, key=lambda k: reg_results[k].best_val)
        tm.detail = ", ".join(f"{k} {r.best_val:.3f}" for k, r in reg_results.items()) + \
            f" -> {best_label}"
    best_spec = next(s for s in plan.reg_candidates if s.label == best_label)
    summary.selection["regressor"] = {
        k: {"val_nmse": r.best_val, "epochs": r.best_epoch, "seconds": round(r.seconds, 1),
            "stopped": r.stopped, "architecture": s.describe(train[0].mfcc.shape[1]),
            "params": count_parameters(r.model)}
        for (k, r), s in zip(reg_results.items(), plan.reg_candidates, strict=True)}
    summary.selection["regressor"]["chosen"] = best_label
    reg_model = reg_results[best_label].model

    ll_spec = replace(best_spec, past=LOW_LATENCY_PAST, future=LOW_LATENCY_FUTURE,
                      label=f"{best_spec.label}-ll")
    with _Timer(summary, "low-latency regressor") as tm:
        t_train = FrameTable(train, ll_spec.past, ll_spec.future, mfcc_norm, motion_norm)
        t_val = FrameTable(val, ll_spec.past, ll_spec.future, mfcc_norm, motion_norm)
        ll_res = train_regressor(ll_spec, t_train, t_val, plan.reg_budget, seed=seed + 10,
                                 progress=progress)
        tm.detail = f"{ll_spec.label} val {ll_res.best_val:.3f}"

    # --- the regressors' own errors for the post-filter ------------------------------------
    with _Timer(summary, "cross-fitted regressor errors") as tm:
        xfit = crossfit_predictions(best_spec, ds, mfcc_norm, motion_norm,
                                    plan.crossfit_budget, seed, progress)
        xfit_ll = crossfit_predictions(ll_spec, ds, mfcc_norm, motion_norm,
                                       plan.crossfit_budget, seed + 50, progress)
        val_pred = _predict_utts(reg_model, best_spec, val, mfcc_norm, motion_norm)
        val_pred_ll = _predict_utts(ll_res.model, ll_spec, val, mfcc_norm, motion_norm)
        tm.detail = "2 folds of training speakers, paper and low-latency regressors"

    ae_train = WindowTable(_motions(train), motion_norm, WINDOW, preds=xfit)
    ae_val = WindowTable(_motions(val), motion_norm, WINDOW, preds=val_pred)
    val_sets = fixed_sets(ae_val, VAL_KINDS, drop_value, hop=5, seed=seed + 7,
                          max_windows=4000)

    # --- post-filter designs ---------------------------------------------------------------
    ae_results: dict[str, TrainResult] = {}
    from headsync.models.training.autoencoder import evaluate_sets

    inv_var = torch.from_numpy(1.0 / np.maximum(ae_train.clean.var(axis=0), 1e-8)).float()
    ae_val_scores: dict[str, dict[str, float]] = {}
    with _Timer(summary, "post-filter selection") as tm:
        for i, spec in enumerate(ae_candidates(plan.quick)):
            ae_results[spec.label] = train_autoencoder(
                spec, ae_train, val_sets, drop_value, plan.ae_budget, seed=seed + 20 + i,
                progress=progress)
            ae_val_scores[spec.label] = evaluate_sets(ae_results[spec.label].model, val_sets,
                                                      inv_var)
        chosen = min(ae_val_scores, key=lambda k: _selection_score(ae_val_scores[k]))
        tm.detail = ", ".join(f"{k} {_selection_score(v):.3f}"
                              for k, v in ae_val_scores.items()) + f" -> {chosen}"
    specs = {s.label: s for s in ae_candidates(plan.quick)}
    summary.selection["postfilter"] = {
        k: {"val_nmse": {kk: round(vv, 5) for kk, vv in ae_val_scores[k].items()},
            "val_mean": float(np.mean(list(ae_val_scores[k].values()))),
            "epochs": r.best_epoch, "seconds": round(r.seconds, 1), "stopped": r.stopped,
            "architecture": specs[k].describe(), "params": count_parameters(r.model)}
        for k, r in ae_results.items()}
    summary.selection["postfilter"]["chosen"] = chosen
    chosen_spec = specs[chosen]

    ll_layout = LOW_LATENCY_LAYOUT
    ll_ae_spec = replace(chosen_spec, label=f"{chosen}-lowlatency",
                         row_weights=low_latency_row_weights(
                             WINDOW, ll_layout["keep_start"], ll_layout["keep_stop"]))
    with _Timer(summary, "low-latency post-filter") as tm:
        ll_train = WindowTable(_motions(train), motion_norm, WINDOW, preds=xfit_ll)
        ll_val = WindowTable(_motions(val), motion_norm, WINDOW, preds=val_pred_ll)
        ll_sets = fixed_sets(ll_val, VAL_KINDS, drop_value, hop=5, seed=seed + 8,
                             max_windows=4000)
        ll_ae = train_autoencoder(ll_ae_spec, ll_train, ll_sets, drop_value, plan.ae_budget,
                                  seed=seed + 30, progress=progress)
        tm.detail = f"{ll_ae_spec.label} val {ll_ae.best_val:.3f} (rows 44..49 weighted)"

    # --- export -----------------------------------------------------------------------------
    with _Timer(summary, "export + checks") as tm:
        n_mfcc = train[0].mfcc.shape[1]
        real_reg = FrameTable(val, best_spec.past, best_spec.future, mfcc_norm, motion_norm)
        real_ll = FrameTable(val, ll_spec.past, ll_spec.future, mfcc_norm, motion_norm)
        sel_text = (f"chosen on validation speakers ({', '.join(ds.splits['val'])}) among "
                    f"{', '.join(reg_results)}")
        for name, model, spec, res, table in (
                ("regressor", reg_model, best_spec, reg_results[best_label], real_reg),
                ("regressor_lowlatency", ll_res.model, ll_spec, ll_res, real_ll)):
            path = export.export_onnx(model, out / f"{name}.onnx", table.input_dim)
            diffs = export.verify_export(model, path, table.inputs(
                np.arange(0, len(table), max(1, len(table) // 512))[:512]), seed=seed)
            export.write_card(path, export.regressor_card(
                architecture=spec.describe(n_mfcc), past=spec.past, future=spec.future,
                n_mfcc=n_mfcc, features=features, input_norm=mfcc_norm.to_json(),
                output_norm=motion_norm.to_json(), training_data=text,
                metrics={"val_nmse": round(res.best_val, 5), "best_epoch": res.best_epoch,
                         "onnx_vs_torch_max_abs": diffs, "params": count_parameters(model)},
                seed=seed, selection=sel_text))
            summary.models[name] = {"path": str(path), "val_nmse": res.best_val,
                                    "architecture": spec.describe(n_mfcc),
                                    "onnx_vs_torch": diffs, "bytes": path.stat().st_size}
        on = "the regressor's output" if "regressor" in ae_val_scores[chosen] else \
            "the mean over noise kinds"
        ae_sel = f"design chosen on validation MSE on {on} among {', '.join(ae_results)}"
        exports = [("postfilter", ae_results[chosen], chosen_spec, PAPER_LAYOUT, out,
                    ae_val),
                   ("postfilter_lowlatency", ll_ae, ll_ae_spec, LOW_LATENCY_LAYOUT, out,
                    ll_val)]
        if "paper" in ae_results and chosen != "paper":  # else postfilter.onnx is that design
            exports.append(("postfilter_paperdesign", ae_results["paper"], specs["paper"],
                            PAPER_LAYOUT, cand_dir, ae_val))
        for name, res, spec, layout, folder, table in exports:
            path = export.export_onnx(res.model, folder / f"{name}.onnx", WINDOW * 3)
            real = table.clean_windows(table.grid(10)[:512]).reshape(-1, WINDOW * 3)
            diffs = export.verify_export(res.model, path, real, seed=seed)
            export.write_card(path, export.postfilter_card(
                architecture=spec.describe(), window=layout["window"], hop=layout["hop"],
                keep_start=layout["keep_start"], keep_stop=layout["keep_stop"],
                norm=motion_norm.to_json(), training_data=text,
                metrics={"val_nmse": {k: round(v, 5) for k, v in res.history[
                    res.best_epoch - 1].items() if k.startswith("val_")},
                    "best_epoch": res.best_epoch, "onnx_vs_torch_max_abs": diffs,
                    "params": count_parameters(res.model)},
                seed=seed, selection=ae_sel))
            summary.models[name] = {"path": str(path), "val_nmse": res.best_val,
                                    "architecture": spec.describe(), "onnx_vs_torch": diffs,
                                    "bytes": path.stat().st_size}
        total = sum(summary.models[n]["bytes"] for n in SHIPPED)
        tm.detail = f"4 shipped models, {total / 1e6:.1f} MB"
    summary.total_seconds = round(time.perf_counter() - t_start, 1)
    (data_dir / "training.json").write_text(json.dumps(summary.to_json(), indent=1) + "\n")
    return summary


def load_dataset(corpus: str | Path, features: FeatureConfig | None = None,
                 progress: bool = True) -> Dataset:
    """Load, check and featurise a corpus folder.

    Raises:
        InputError: nothing usable in the folder, or a split without utterances.
    """
    from headsync.models.training.data import build_dataset
    from headsync.models.training.loaders import load_corpus

    raw = load_corpus(corpus, progress=progress)
    return build_dataset(raw, features or FeatureConfig(), progress=progress)


def check_sizes(out: Path, limit_mb: float = 25.0) -> float:
    """Total size of the four shipped models in MB; InputError if one is missing."""
    total = 0
    for name in SHIPPED:
        p = Path(out) / f"{name}.onnx"
        if not p.exists():
            raise InputError(f"{p}: shipped model missing")
        total += p.stat().st_size
    mb = total / 1e6
    if mb > limit_mb:
        log.warning("shipped models total %.1f MB > %.0f MB", mb, limit_mb)
    return mb


__all__ = ["LOW_LATENCY_LAYOUT", "PAPER_LAYOUT", "SHIPPED", "DenoisingAE", "Plan",
           "TrainSummary", "ae_candidates", "check_sizes", "load_dataset", "run_training"]
