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
from headsync.controller.gestures import GestureParams
from headsync.core.errors import InputError
from headsync.models.training import export
from headsync.models.training.autoencoder import (
    STILL_WEIGHT,
    AESpec,
    Budget,
    DenoisingAE,
    FixedSet,
    TrainResult,
    count_parameters,
    evaluate_sets,
    fixed_sets,
    low_latency_row_weights,
    train_autoencoder,
)
from headsync.models.training.data import (
    Dataset,
    FrameTable,
    Norm,
    Utterance,
    WindowTable,
    fit_norm,
)
from headsync.models.training.gestures import fit_gesture_params
from headsync.models.training.regressor import RegSpec, predict_table, train_regressor

log = logging.getLogger(__name__)

WINDOW = 50
PAPER_LAYOUT = {"window": WINDOW, "hop": 25, "keep_start": 0, "keep_stop": WINDOW}
# Low-latency layout: rows 44..45 kept (look-ahead 49 - 44 = 5 frames = 50 ms <= 60 ms), hop 2:
# each frame comes from a row with 4-5 frames of look-ahead. Keeping rows 44..49 instead
# (three windows per frame) spends most of the Hann weight on rows 46..48, which see only
# 1-3 frames ahead: on Gaussian noise that filter was 24 % worse than a Gaussian FIR with the
# same 5-frame look-ahead. The low-pass design's fixed smoother is the same at every window
# offset, so one window per frame gives no seams (its 25-50 Hz share stays below the old
# three-window layout's with the previous designs).
LOW_LATENCY_LAYOUT = {"window": WINDOW, "hop": 2, "keep_start": 44, "keep_stop": 46}
# Multiply-accumulates per frame a shipped regressor may cost (about 0.55 ms of onnxruntime
# per 100 frames on one core): see Plan.reg_candidates.
REGRESSOR_MACS_BUDGET = 250_000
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
    augment_copies: int = 2  # augmented copies of each training recording (load_dataset)
    # Candidates within REGRESSOR_MACS_BUDGET. The 512-wide MLPs and conv64-256 of earlier
    # releases won validation by < 0.01 nMSE but cost 0.9-1.5 ms of onnxruntime per 100
    # frames (conv layers run 2-3x slower per multiply than matrix products there), which
    # alone is a third of `headsync predict`'s 1 s budget for 5 minutes of speech (300x).
    reg_candidates: tuple[RegSpec, ...] = (
        RegSpec("mlp", (256, 256), 0.2, label="mlp-256x2"),
        RegSpec("mlp", (256, 256), 0.4, label="mlp-256x2-drop0.4"),
        RegSpec("mlp", (192, 192, 192), 0.3, label="mlp-192x3"),
    )

    @classmethod
    def quick_plan(cls, seed: int = 0, threads: int = 2) -> Plan:
        """Tiny budgets and small candidates: the whole pipeline in well under a minute."""
        tiny = Budget(max_epochs=2, max_seconds=10, patience=2, batch_size=128, lr=1e-3,
                      examples_per_epoch=2000)
        return cls(quick=True, seed=seed, threads=threads, augment_copies=1, reg_budget=tiny,
                   crossfit_budget=replace(tiny, max_epochs=1),
                   ae_budget=Budget(max_epochs=2, max_seconds=15, patience=2, batch_size=64,
                                    lr=1e-4, examples_per_epoch=1000),
                   study=False, reg_candidates=(
                       RegSpec("mlp", (64, 64), 0.1, label="mlp-64x2"),
                       RegSpec("conv", (32,), 0.1, channels=8, label="conv8-32")))

    def with_epochs(self, epochs: int | None) -> Plan:
        """This plan with its epoch caps set to ``epochs`` (None: unchanged); the
        cross-fitting cap is kept within 1..6."""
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
           AESpec(encoder=(150, 256, 64), lowpass=True, noise_mix=mix,
                  still_weight=STILL_WEIGHT, label="lowpass-mixed"),
           AESpec(encoder=(150, 3000, 180), residual=True, noise_mix=mix,
                  still_weight=STILL_WEIGHT, label="residual-mixed")]
    return out[::2] if quick else out


@dataclass
class Stage:
    """One timed step of the run, as the summary lists it."""

    name: str
    seconds: float
    detail: str


@dataclass
class TrainSummary:
    """What a run did, written to ``report_data/training.json`` and read by the report."""

    out: str
    corpus: str
    minutes: dict[str, float]
    problems: list[str]
    stages: list[Stage] = field(default_factory=list)
    models: dict[str, dict] = field(default_factory=dict)
    selection: dict[str, dict] = field(default_factory=dict)
    total_seconds: float = 0.0

    def to_json(self) -> dict:
        """The summary as plain JSON types."""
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


def _selection_score(scores: dict[str, float], best: dict[str, float]) -> float:
    """What the shipped post-filter is chosen on: the mean over the validation noise kinds
    (dropout, Gaussian, the regressor's own output) of its error relative to the best
    candidate's on that kind. Choosing on the regressor's output alone rewarded designs
    that shrink yaw and roll (1 % lower error there) while they were 7x worse than a
    Gaussian filter on Gaussian noise and 30x worse than the low-pass design on dropout."""
    return float(np.mean([v / max(best[k], 1e-12) for k, v in scores.items()]))


def _best_per_kind(scores: dict[str, dict[str, float]]) -> dict[str, float]:
    """The lowest validation error of any candidate, per noise kind."""
    kinds = next(iter(scores.values())).keys()
    return {k: min(s[k] for s in scores.values()) for k in kinds}


def _motions(utts) -> list[np.ndarray]:
    return [u.motion for u in utts]


def crossfit_predictions(spec: RegSpec, ds: Dataset, mfcc_norm: Norm, motion_norm: Norm,
                         budget: Budget, seed: int, progress: bool,
                         activity_norm: Norm | None = None) -> list[np.ndarray]:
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
        t_fit = FrameTable(fit, spec.past, spec.future, mfcc_norm, motion_norm, activity_norm)
        t_out = FrameTable(out, spec.past, spec.future, mfcc_norm, motion_norm, activity_norm)
        res = train_regressor(spec, t_fit, t_out, budget, seed=seed + 100 + i,
                              progress=progress)
        for u, p in zip(out, t_out.split_by_utterance(predict_table(res.model, t_out)),
                        strict=True):
            preds[u.key] = motion_norm.invert(p[:, :3])
    return [preds[u.key] for u in train]


def _predict_utts(model, spec: RegSpec, utts, mfcc_norm: Norm, motion_norm: Norm,
                  activity_norm: Norm) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The regressor's motion (rad) and activity (deg/s) for every utterance."""
    table = FrameTable(utts, spec.past, spec.future, mfcc_norm, motion_norm, activity_norm)
    parts = table.split_by_utterance(predict_table(model, table))
    motion = [motion_norm.invert(p[:, :3]) for p in parts]
    activity = [np.maximum(np.expm1(activity_norm.invert(p[:, 3:4])[:, 0]), 0.0)
                for p in parts]
    return motion, activity


def _feature_dict(cfg: FeatureConfig) -> dict:
    return {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}


def _training_data_text(ds: Dataset) -> str:
    s = ds.splits
    return (f"corpus {ds.name!r} ({ds.root}): {ds.minutes():.1f} min, train speakers "
            f"{', '.join(s['train'])} ({ds.minutes('train'):.1f} min); validation "
            f"{', '.join(s['val'])}; test {', '.join(s['test'])} (held out)")


@dataclass
class _Inputs:
    """What every stage reads: the splits, the normalisations fitted on the train speakers
    and the run's settings."""

    ds: Dataset
    plan: Plan
    progress: bool
    train: list[Utterance]
    val: list[Utterance]
    mfcc_norm: Norm
    motion_norm: Norm
    activity_norm: Norm
    drop_value: np.ndarray
    training_data: str
    features: dict

    @property
    def seed(self) -> int:
        return self.plan.seed

    def frames(self, utts: list[Utterance], spec: RegSpec) -> FrameTable:
        """The regressor's frame table of ``utts`` with the context of ``spec``."""
        return FrameTable(utts, spec.past, spec.future, self.mfcc_norm, self.motion_norm,
                          self.activity_norm)


@dataclass
class _Regressors:
    """The regressor candidates, the one chosen, and the low-latency regressor."""

    results: dict[str, TrainResult]
    best_spec: RegSpec
    ll_spec: RegSpec
    ll: TrainResult

    @property
    def best(self) -> TrainResult:
        return self.results[self.best_spec.label]


@dataclass
class _RegressorErrors:
    """Regressor outputs (raw motion units) the post-filters train and validate on."""

    xfit: list[np.ndarray]
    xfit_ll: list[np.ndarray]
    val_pred: list[np.ndarray]
    val_pred_ll: list[np.ndarray]
    gestures: GestureParams  # fitted on the paper regressor's validation output
    gestures_ll: GestureParams
    gesture_fit: dict  # what each was fitted to, for the cards


@dataclass
class _PostfilterChoice:
    """The post-filter candidates and the one chosen, with the validation windows the
    exports are checked on."""

    results: dict[str, TrainResult]
    scores: dict[str, dict[str, float]]
    specs: dict[str, AESpec]
    chosen: str
    val_table: WindowTable

    @property
    def chosen_spec(self) -> AESpec:
        return self.specs[self.chosen]


@dataclass
class _LowLatencyPostfilter:
    """The chosen design trained for the low-latency runtime."""

    spec: AESpec
    result: TrainResult
    val_table: WindowTable


@dataclass
class _Postfilters:
    """Both post-filter stages' results."""

    choice: _PostfilterChoice
    low_latency: _LowLatencyPostfilter


def _prepare_folders(out: Path, candidates_dir: Path | None) -> tuple[Path, Path, Path]:
    """Create the output folders.

    Returns:
        ``(out, report_data, candidates)``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = out / "report_data"
    data_dir.mkdir(exist_ok=True)
    cand_dir = candidates_dir or data_dir / "candidates"
    cand_dir.mkdir(parents=True, exist_ok=True)
    return out, data_dir, cand_dir


def _fit_inputs(ds: Dataset, plan: Plan, progress: bool) -> _Inputs:
    """Normalisations from the train speakers only, so validation and test stay unseen."""
    train, val = ds.split("train"), ds.split("val")
    mfcc_norm = fit_norm([u.mfcc for u in train])
    motion_norm = fit_norm(_motions(train))
    activity_norm = fit_norm([u.activity[:, None] for u in train])
    # a dropped frame is motion 0 (the head at rest), in the normalised units the AE sees
    drop_value = ((0.0 - motion_norm.mean) / motion_norm.std).astype(np.float32)
    return _Inputs(ds=ds, plan=plan, progress=progress, train=train, val=val,
                   mfcc_norm=mfcc_norm, motion_norm=motion_norm, activity_norm=activity_norm,
                   drop_value=drop_value,
                   training_data=_training_data_text(ds), features=_feature_dict(ds.features))


def _train_regressor_candidates(inp: _Inputs) -> dict[str, TrainResult]:
    """Train every regressor candidate of the plan on the train speakers.

    Returns:
        ``{label: result}`` in the plan's order.
    """
    results: dict[str, TrainResult] = {}
    for i, spec in enumerate(inp.plan.reg_candidates):
        results[spec.label] = train_regressor(
            spec, inp.frames(inp.train, spec), inp.frames(inp.val, spec), inp.plan.reg_budget,
            seed=inp.seed + i, progress=inp.progress)
    return results


def _regressor_selection_record(inp: _Inputs, results: dict[str, TrainResult],
                                chosen: str) -> dict:
    """The ``selection.regressor`` entry of the summary: every candidate and the choice."""
    n_mfcc = inp.train[0].mfcc.shape[1]
    record: dict = {
        k: {"val_nmse": r.best_val, "epochs": r.best_epoch, "seconds": round(r.seconds, 1),
            "stopped": r.stopped, "architecture": s.describe(n_mfcc),
            "params": count_parameters(r.model), "macs_per_frame": s.macs_per_frame(n_mfcc)}
        for (k, r), s in zip(results.items(), inp.plan.reg_candidates, strict=True)}
    record["chosen"] = chosen
    return record


def _select_regressor(inp: _Inputs, summary: TrainSummary
                      ) -> tuple[dict[str, TrainResult], RegSpec]:
    """Train the regressor candidates and keep the lowest validation error.

    Returns:
        The candidates' results and the chosen spec (recorded in ``summary``).
    """
    with _Timer(summary, "regressor selection") as tm:
        results = _train_regressor_candidates(inp)
        best_label = min(results, key=lambda k: results[k].best_val)
        tm.detail = ", ".join(f"{k} {r.best_val:.3f}" for k, r in results.items()) + \
            f" -> {best_label}"
    summary.selection["regressor"] = _regressor_selection_record(inp, results, best_label)
    return results, next(s for s in inp.plan.reg_candidates if s.label == best_label)


def _train_low_latency_regressor(inp: _Inputs, best_spec: RegSpec, summary: TrainSummary
                                 ) -> tuple[RegSpec, TrainResult]:
    """Train the winning family with the low-latency context (little look-ahead)."""
    ll_spec = replace(best_spec, past=LOW_LATENCY_PAST, future=LOW_LATENCY_FUTURE,
                      label=f"{best_spec.label}-ll")
    with _Timer(summary, "low-latency regressor") as tm:
        ll_res = train_regressor(ll_spec, inp.frames(inp.train, ll_spec),
                                 inp.frames(inp.val, ll_spec), inp.plan.reg_budget,
                                 seed=inp.seed + 10, progress=inp.progress)
        tm.detail = f"{ll_spec.label} val {ll_res.best_val:.3f}"
    return ll_spec, ll_res


def _train_regressors(inp: _Inputs, summary: TrainSummary) -> _Regressors:
    """Regressor stage: choose the family on validation, then its low-latency variant."""
    results, best_spec = _select_regressor(inp, summary)
    ll_spec, ll_res = _train_low_latency_regressor(inp, best_spec, summary)
    return _Regressors(results=results, best_spec=best_spec, ll_spec=ll_spec, ll=ll_res)


def _regressor_errors(inp: _Inputs, regs: _Regressors, summary: TrainSummary
                      ) -> _RegressorErrors:
    """The regressors' own outputs for the post-filters.

    Training utterances get cross-fitted predictions (by models that did not see their
    speaker) so the post-filter learns errors like those on unseen speakers; validation
    utterances get the shipped regressors' predictions.
    """
    with _Timer(summary, "cross-fitted regressor errors") as tm:
        xfit = crossfit_predictions(regs.best_spec, inp.ds, inp.mfcc_norm, inp.motion_norm,
                                    inp.plan.crossfit_budget, inp.seed, inp.progress,
                                    inp.activity_norm)
        xfit_ll = crossfit_predictions(regs.ll_spec, inp.ds, inp.mfcc_norm, inp.motion_norm,
                                       inp.plan.crossfit_budget, inp.seed + 50, inp.progress,
                                       inp.activity_norm)
        val_pred, val_act = _predict_utts(regs.best.model, regs.best_spec, inp.val,
                                          inp.mfcc_norm, inp.motion_norm, inp.activity_norm)
        val_pred_ll, val_act_ll = _predict_utts(regs.ll.model, regs.ll_spec, inp.val,
                                                inp.mfcc_norm, inp.motion_norm,
                                                inp.activity_norm)
        tm.detail = "2 folds of training speakers, paper and low-latency regressors"
    with _Timer(summary, "gesture sampler gains") as tm:
        truth = _motions(inp.val)
        gestures, fit = fit_gesture_params(truth, val_pred, val_act)
        gestures_ll, fit_ll = fit_gesture_params(truth, val_pred_ll, val_act_ll)
        tm.detail = (f"drift {np.round(gestures.drift_deg, 2).tolist()} deg, gestures "
                     f"{np.round(gestures.gesture_deg, 2).tolist()} deg")
    summary.selection["gestures"] = {"regressor": {**gestures.to_card(), **fit},
                                     "regressor_lowlatency": {**gestures_ll.to_card(), **fit_ll}}
    return _RegressorErrors(xfit=xfit, xfit_ll=xfit_ll, val_pred=val_pred,
                            val_pred_ll=val_pred_ll, gestures=gestures, gestures_ll=gestures_ll,
                            gesture_fit={"regressor": fit, "regressor_lowlatency": fit_ll})


def _window_tables(inp: _Inputs, train_preds: list[np.ndarray], val_preds: list[np.ndarray],
                   seed: int) -> tuple[WindowTable, WindowTable, list[FixedSet]]:
    """Post-filter training and validation windows, and the fixed validation sets.

    Returns:
        ``(train_table, val_table, val_sets)``.
    """
    train_table = WindowTable(_motions(inp.train), inp.motion_norm, WINDOW, preds=train_preds)
    val_table = WindowTable(_motions(inp.val), inp.motion_norm, WINDOW, preds=val_preds)
    val_sets = fixed_sets(val_table, VAL_KINDS, inp.drop_value, hop=5, seed=seed,
                          max_windows=4000)
    return train_table, val_table, val_sets


def _train_postfilter_candidates(inp: _Inputs, train_table: WindowTable,
                                 val_sets: list[FixedSet]
                                 ) -> tuple[dict[str, TrainResult], dict[str, dict[str, float]]]:
    """Train every post-filter design and score it on each validation set.

    Returns:
        ``({label: result}, {label: {noise kind: validation nMSE}})``.
    """
    # scores weighted by each channel's inverse variance, as the training loss is
    inv_var = torch.from_numpy(1.0 / np.maximum(train_table.clean.var(axis=0), 1e-8)).float()
    results: dict[str, TrainResult] = {}
    scores: dict[str, dict[str, float]] = {}
    for i, spec in enumerate(ae_candidates(inp.plan.quick)):
        results[spec.label] = train_autoencoder(
            spec, train_table, val_sets, inp.drop_value, inp.plan.ae_budget,
            seed=inp.seed + 20 + i, progress=inp.progress)
        scores[spec.label] = evaluate_sets(results[spec.label].model, val_sets, inv_var)
    return results, scores


def _postfilter_selection_record(pfs: _PostfilterChoice) -> dict:
    """The ``selection.postfilter`` entry of the summary: every design and the choice."""
    record: dict = {
        k: {"val_nmse": {kk: round(vv, 5) for kk, vv in pfs.scores[k].items()},
            "val_mean": float(np.mean(list(pfs.scores[k].values()))),
            "epochs": r.best_epoch, "seconds": round(r.seconds, 1), "stopped": r.stopped,
            "architecture": _ae_spec(r).describe(), "params": count_parameters(r.model)}
        for k, r in pfs.results.items()}
    record["chosen"] = pfs.chosen
    return record


def _select_postfilter(inp: _Inputs, errors: _RegressorErrors, summary: TrainSummary
                       ) -> _PostfilterChoice:
    """Train the post-filter designs on the cross-fitted errors and keep the best one on
    validation (:func:`_selection_score`)."""
    train_table, val_table, val_sets = _window_tables(inp, errors.xfit, errors.val_pred,
                                                      seed=inp.seed + 7)
    with _Timer(summary, "post-filter selection") as tm:
        results, scores = _train_postfilter_candidates(inp, train_table, val_sets)
        best = _best_per_kind(scores)
        chosen = min(scores, key=lambda k: _selection_score(scores[k], best))
        tm.detail = ", ".join(f"{k} {_selection_score(v, best):.3f}"
                              for k, v in scores.items()) + f" -> {chosen}"
    pfs = _PostfilterChoice(results=results, scores=scores,
                            specs={s.label: s for s in ae_candidates(inp.plan.quick)},
                            chosen=chosen, val_table=val_table)
    summary.selection["postfilter"] = _postfilter_selection_record(pfs)
    return pfs


def _train_low_latency_postfilter(inp: _Inputs, errors: _RegressorErrors,
                                  choice: _PostfilterChoice, summary: TrainSummary
                                  ) -> _LowLatencyPostfilter:
    """Train the chosen design on the low-latency regressor's errors, its loss weighted to
    the rows the low-latency runtime keeps."""
    layout = LOW_LATENCY_LAYOUT
    spec = replace(choice.chosen_spec, label=f"{choice.chosen}-lowlatency",
                   row_weights=low_latency_row_weights(
                       WINDOW, layout["keep_start"], layout["keep_stop"]))
    with _Timer(summary, "low-latency post-filter") as tm:
        train_table, val_table, val_sets = _window_tables(
            inp, errors.xfit_ll, errors.val_pred_ll, seed=inp.seed + 8)
        result = train_autoencoder(spec, train_table, val_sets, inp.drop_value,
                                   inp.plan.ae_budget, seed=inp.seed + 30,
                                   progress=inp.progress)
        tm.detail = (f"{spec.label} val {result.best_val:.3f} (rows {layout['keep_start']}.."
                     f"{layout['keep_stop'] - 1} weighted)")
    return _LowLatencyPostfilter(spec=spec, result=result, val_table=val_table)


def _train_postfilters(inp: _Inputs, errors: _RegressorErrors, summary: TrainSummary
                       ) -> _Postfilters:
    """Post-filter stage: choose the design on validation, then its low-latency variant."""
    choice = _select_postfilter(inp, errors, summary)
    return _Postfilters(choice=choice,
                        low_latency=_train_low_latency_postfilter(inp, errors, choice, summary))


def _export_regressors(inp: _Inputs, regs: _Regressors, errors: _RegressorErrors, out: Path,
                       summary: TrainSummary) -> None:
    """Export both regressors to ONNX with their cards, each checked against torch on real
    validation inputs; recorded in ``summary.models``."""
    n_mfcc = inp.train[0].mfcc.shape[1]
    sel_text = (f"chosen on validation speakers ({', '.join(inp.ds.splits['val'])}) among "
                f"{', '.join(regs.results)}")
    for name, spec, res, gestures in (
            ("regressor", regs.best_spec, regs.best, errors.gestures),
            ("regressor_lowlatency", regs.ll_spec, regs.ll, errors.gestures_ll)):
        table = inp.frames(inp.val, spec)
        model = res.model
        path = export.export_onnx(model, out / f"{name}.onnx", table.input_dim)
        diffs = export.verify_export(model, path, table.inputs(
            np.arange(0, len(table), max(1, len(table) // 512))[:512]), seed=inp.seed)
        export.write_card(path, export.regressor_card(
            architecture=spec.describe(n_mfcc), past=spec.past, future=spec.future,
            n_mfcc=n_mfcc, features=inp.features, input_norm=inp.mfcc_norm.to_json(),
            output_norm=inp.motion_norm.to_json(), training_data=inp.training_data,
            metrics={"val_nmse": round(res.best_val, 5), "best_epoch": res.best_epoch,
                     "onnx_vs_torch_max_abs": diffs, "params": count_parameters(model),
                     "macs_per_frame": spec.macs_per_frame(n_mfcc)},
            seed=inp.seed, selection=sel_text, activity_norm=inp.activity_norm.to_json(),
            gestures={**gestures.to_card(), "fit": errors.gesture_fit[name]}))
        summary.models[name] = {"path": str(path), "val_nmse": res.best_val,
                                "architecture": spec.describe(n_mfcc),
                                "onnx_vs_torch": diffs, "bytes": path.stat().st_size}


def _ae_spec(result: TrainResult) -> AESpec:
    """The spec a trained autoencoder carries (with its tuned low-pass sigma)."""
    model = result.model
    if not isinstance(model, DenoisingAE):
        raise TypeError(f"not a post-filter model: {type(model).__name__}")
    return model.spec


def _export_postfilters(inp: _Inputs, pfs: _Postfilters, out: Path, cand_dir: Path,
                        summary: TrainSummary) -> None:
    """Export both post-filters (and the paper's design when another won, for the report's
    comparison row) to ONNX with their cards, each checked against torch."""
    choice, ll = pfs.choice, pfs.low_latency
    ae_sel = ("design chosen on validation MSE relative to the best candidate, averaged over "
              f"the noise kinds, among {', '.join(choice.results)}")
    exports = [("postfilter", choice.results[choice.chosen], choice.chosen_spec, PAPER_LAYOUT,
                out, choice.val_table),
               ("postfilter_lowlatency", ll.result, ll.spec, LOW_LATENCY_LAYOUT, out,
                ll.val_table)]
    if "paper" in choice.results and choice.chosen != "paper":  # else postfilter.onnx is it
        exports.append(("postfilter_paperdesign", choice.results["paper"],
                        choice.specs["paper"], PAPER_LAYOUT, cand_dir, choice.val_table))
    for name, res, _spec, layout, folder, table in exports:
        path = export.export_onnx(res.model, folder / f"{name}.onnx", WINDOW * 3)
        real = table.clean_windows(table.grid(10)[:512]).reshape(-1, WINDOW * 3)
        diffs = export.verify_export(res.model, path, real, seed=inp.seed)
        trained = _ae_spec(res)  # the spec with its tuned low-pass sigma
        export.write_card(path, export.postfilter_card(
            architecture=trained.describe(), window=layout["window"], hop=layout["hop"],
            keep_start=layout["keep_start"], keep_stop=layout["keep_stop"],
            norm=inp.motion_norm.to_json(), training_data=inp.training_data,
            metrics={"val_nmse": {k: round(v, 5) for k, v in res.best_record().items()
                                  if k.startswith("val_")},
                "best_epoch": res.best_epoch, "onnx_vs_torch_max_abs": diffs,
                "params": count_parameters(res.model)},
            seed=inp.seed, selection=ae_sel, structure=trained.structure()))
        summary.models[name] = {"path": str(path), "val_nmse": res.best_val,
                                "architecture": trained.describe(), "onnx_vs_torch": diffs,
                                "bytes": path.stat().st_size}


def _export_models(inp: _Inputs, regs: _Regressors, errors: _RegressorErrors,
                   pfs: _Postfilters, out: Path, cand_dir: Path, summary: TrainSummary) -> None:
    """Export stage: every model to ONNX + card, checked against torch."""
    with _Timer(summary, "export + checks") as tm:
        _export_regressors(inp, regs, errors, out, summary)
        _export_postfilters(inp, pfs, out, cand_dir, summary)
        total = sum(summary.models[n]["bytes"] for n in SHIPPED)
        tm.detail = f"4 shipped models, {total / 1e6:.1f} MB"


def _write_summary(summary: TrainSummary, data_dir: Path, t_start: float) -> None:
    """Stamp the total time and write ``training.json`` (read by the report)."""
    summary.total_seconds = round(time.perf_counter() - t_start, 1)
    (data_dir / "training.json").write_text(json.dumps(summary.to_json(), indent=1) + "\n")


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
    out, data_dir, cand_dir = _prepare_folders(out, candidates_dir)
    summary = TrainSummary(out=str(out), corpus=ds.root,
                           minutes={k: round(ds.minutes(k), 2) for k in ("train", "val", "test")},
                           problems=[str(p) for p in ds.problems])
    inp = _fit_inputs(ds, plan, progress)
    regs = _train_regressors(inp, summary)
    errors = _regressor_errors(inp, regs, summary)
    pfs = _train_postfilters(inp, errors, summary)
    _export_models(inp, regs, errors, pfs, out, cand_dir, summary)
    _write_summary(summary, data_dir, t_start)
    return summary


def load_dataset(corpus: str | Path, features: FeatureConfig | None = None,
                 progress: bool = True, augment_copies: int = 0, seed: int = 0) -> Dataset:
    """Load, check and featurise a corpus folder.

    Args:
        augment_copies: augmented copies of every training recording to add (noise,
            reverberation, microphone colouring, level, MP3 coding: ``training/augment.py``;
            same motion, so the models learn to move alike whatever the microphone);
            validation and test stay clean.

    Raises:
        InputError: nothing usable in the folder, or a split without utterances.
    """
    from headsync.models.training.data import build_dataset
    from headsync.models.training.loaders import augment_corpus, load_corpus

    raw = load_corpus(corpus, progress=progress)
    if augment_copies:
        raw = augment_corpus(raw, augment_copies, seed=seed)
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
