"""Test-split evaluation of the shipped models, through the runtime's own stages.

Everything here runs what users run: the regressor through
:class:`controller.inference.RegressorStage` and the post-filters through
:class:`controller.filters.autoencoder.AutoencoderFilter` (onnxruntime, overlap-add), the
classical filters through controller.filters. torch is not used.

Results (written to ``models/report_data/results.json`` and rendered by ``report``):

- ``filters``: Tables 3-4 style rows on the paper regressor's output, in speaking regions:
  NonFilter, ProposedF (shipped), the paper's design, MVA and GaussianF (window and sigma by
  the >5 Hz power-share rule), One Euro, Savitzky-Golay, a procedural loudness-driven sway,
  and ProposedF+GV (ProposedF scaled to the ground truth's spread on the validation split);
- ``low_latency``: the low-latency pair, with its algorithmic look-ahead;
- ``denoising``: dropout and Gaussian noise on clean test motion, the post-filters against
  the best moving average and Gaussian filter over a grid of windows and sigmas;
- ``designs``: the regressor's mean, mean + gesture sampler and the mean scaled to the
  truth's spread (GV) on the test speakers against their true motion
  (:func:`models.training.designs.evaluate_designs`; :func:`models.training.real_speech.
  real_speech` with ``designs=True`` measures them on recorded speech);
- figure data: per-axis SPARC, distributions of ry and rz, the ry impulse response, a
  trajectory excerpt.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from headsync.controller import metrics
from headsync.core.rates import FRAME_RATE_HZ
from headsync.models.training.data import Dataset, Norm, Utterance
from headsync.models.training.designs import evaluate_designs
from headsync.models.training.measures import concat_with_breaks, speech_nmse, spread_in_speech
from headsync.models.training.sharper import sharper_test_motion

if TYPE_CHECKING:
    from headsync.controller.stream import Stage

log = logging.getLogger(__name__)

FS = float(FRAME_RATE_HZ)
MVA_GRID = (*tuple(range(1, 102, 2)), 4, 6, 8, 10, 12)
SIGMA_GRID = tuple(float(s) for s in np.round(np.geomspace(0.3, 40.0, 32), 3))
NOISE_SEED = 1234

# Reachy Mini's speech sway (Pollen Robotics conversation app, "SwayRollRT"): voice-activity
# hysteresis at -35/-45 dB with 40 ms attack and 250 ms release, a loudness envelope, and one
# sinusoid per axis at 2.2 Hz (pitch), 0.6 Hz (yaw), 1.3 Hz (roll). Amplitudes here are the
# training speakers' per-axis spread instead of Reachy's fixed degrees, so the baseline moves
# as much as people in the corpus do.
SWAY_FREQ_HZ = (2.2, 0.6, 1.3)
SWAY_PHASE = (0.0, 1.3, 2.6)
SWAY_VAD_ON_DB, SWAY_VAD_OFF_DB = -35.0, -45.0
SWAY_ATTACK_S, SWAY_RELEASE_S = 0.04, 0.25


def loudness_sway(loudness_db: np.ndarray, mean: np.ndarray, std: np.ndarray,
                  fs: float = FS) -> np.ndarray:
    """Procedural head sway driven by loudness, gated by voice activity (causal)."""
    db = np.asarray(loudness_db, dtype=float)
    n = len(db)
    gate = np.zeros(n)
    env = np.zeros(n)
    on = False
    g = e = 0.0
    a_att = 1.0 - np.exp(-1.0 / (SWAY_ATTACK_S * fs))
    a_rel = 1.0 - np.exp(-1.0 / (SWAY_RELEASE_S * fs))
    for t in range(n):
        if on and db[t] < SWAY_VAD_OFF_DB:
            on = False
        elif not on and db[t] > SWAY_VAD_ON_DB:
            on = True
        target = 1.0 if on else 0.0
        g += (a_att if target > g else a_rel) * (target - g)
        level = np.clip((db[t] - SWAY_VAD_OFF_DB) / 30.0, 0.0, 1.0)
        e += (a_att if level > e else a_rel) * (level - e)
        gate[t], env[t] = g, e
    t_s = np.arange(n) / fs
    amp = np.sqrt(2.0) * np.asarray(std, dtype=float)  # a sinusoid of this amplitude has std
    out = np.empty((n, 3))
    for k in range(3):
        out[:, k] = mean[k] + amp[k] * gate * env * np.sin(
            2 * np.pi * SWAY_FREQ_HZ[k] * t_s + SWAY_PHASE[k])
    return out




def sparc_per_axis(motion: np.ndarray, vad: np.ndarray) -> list[float]:
    """Absolute SPARC of each axis' speed |d r_k / dt| in speaking regions (length-weighted)."""
    regions = metrics.speaking_regions(vad, 50)
    out = []
    for k in range(3):
        vals, w = [], []
        for r in regions:
            speed = np.abs(np.diff(motion[r, k])) * FS
            vals.append(abs(metrics.sparc(speed, FS)))
            w.append(r.stop - r.start)
        out.append(float(np.average(vals, weights=w)) if vals else 0.0)
    return out


def _histograms(arrays: dict[str, np.ndarray], vad: np.ndarray, bins: int = 40) -> dict:
    sel = {k: v[vad] for k, v in arrays.items()}
    out = {}
    for axis, name in ((1, "ry"), (2, "rz")):
        allv = np.concatenate([v[:, axis] for v in sel.values()])
        lo, hi = np.percentile(allv, [0.5, 99.5])
        edges = np.linspace(lo, hi, bins + 1)
        out[name] = {"edges": edges.tolist(),
                     "density": {k: np.histogram(v[:, axis], bins=edges, density=True)[0]
                                 .tolist() for k, v in sel.items()}}
    return out


def impulse_response(filters: dict, mean: np.ndarray, std: np.ndarray, n: int = 200,
                     amplitude_std: float = 3.0) -> dict:
    """Response of each filter to an impulse on ry over the mean pose (paper Fig. 4)."""
    x = np.tile(np.asarray(mean, dtype=float), (n, 1))
    x[n // 2, 1] += amplitude_std * std[1]
    out = {"input": (x - mean).tolist()}
    for name, f in filters.items():
        out[name] = (f.offline(x) - mean).tolist()
    return out


def _nmse(ref: np.ndarray, pred: np.ndarray, var: np.ndarray) -> float:
    return metrics.normalised_mse(ref, pred, variance=var)


def _best_linear(clean: list[np.ndarray], noisy: list[np.ndarray], var: np.ndarray) -> dict:
    from headsync.controller.filters import gaussian, moving_average

    ref = np.concatenate(clean)

    def score(make) -> float:
        return _nmse(ref, np.concatenate([make().offline(x) for x in noisy]), var)

    mva = {w: score(lambda w=w: moving_average(w)) for w in MVA_GRID}
    gau = {s: score(lambda s=s: gaussian(s)) for s in SIGMA_GRID}
    w_best = min(mva, key=mva.__getitem__)
    s_best = min(gau, key=gau.__getitem__)
    return {"mva_best_window": int(w_best), "mva_best_nmse": mva[w_best],
            "gaussian_best_sigma": float(s_best), "gaussian_best_nmse": gau[s_best]}


def denoising(clean: list[np.ndarray], ae_filters: dict, norm: Norm) -> dict:
    """The paper's two noise types on clean test motion (one (n, 3) array per utterance),
    filtered by each post-filter and by the best moving average / Gaussian filter (searched
    on the same test data, which favours the baselines)."""
    from headsync.controller.noise import dropout_noise, gaussian_noise

    ref = np.concatenate(clean)
    var = ref.var(axis=0)
    out = {}
    for kind in ("dropout", "gaussian"):
        rng = np.random.default_rng(NOISE_SEED)
        if kind == "dropout":
            noisy = [dropout_noise(m, rng) for m in clean]
        else:
            noisy = [gaussian_noise(m, rng, 0.2, std=norm.std) for m in clean]
        row = {"noisy_input": _nmse(ref, np.concatenate(noisy), var)}
        for name, f in ae_filters.items():
            row[name] = _nmse(ref, np.concatenate([f.offline(x) for x in noisy]), var)
        row.update(_best_linear(clean, noisy, var))
        best_lin = min(row["mva_best_nmse"], row["gaussian_best_nmse"])
        for name in ae_filters:
            row[f"{name}_gain_vs_best_linear"] = 1.0 - row[name] / best_lin
        out[kind] = row
    return out


def still_wobble_deg(f, pose: np.ndarray, n: int = 400) -> list[float]:
    """Peak-to-peak output (degrees per axis) of a filter fed one pose held still."""
    y = f.offline(np.tile(np.asarray(pose, dtype=float), (n, 1)))[n // 4:-n // 4]
    return np.degrees(y.max(axis=0) - y.min(axis=0)).tolist()


def _load_filter(path: Path):
    from headsync.controller.filters.autoencoder import AutoencoderFilter
    from headsync.controller.inference import OnnxModel

    return AutoencoderFilter(OnnxModel(path, "postfilter"))


def _load_regressor(path: Path):
    from headsync.controller.inference import OnnxModel, RegressorStage

    return RegressorStage(OnnxModel(path, "regressor"))




def _metric_row(ref: np.ndarray, pred: np.ndarray, vad: np.ndarray) -> dict:
    m: dict[str, Any] = metrics.evaluate(ref, pred, vad, FS)
    m["mse_deg2"] = m["mse"] * (180.0 / np.pi) ** 2
    m["sparc_axes"] = sparc_per_axis(pred, vad)
    m["std_ratio"] = spread_in_speech(ref, pred, vad).tolist()
    return m


def variance_gain(utts: list[Utterance], reg, ae) -> np.ndarray:
    """Per-axis gain that gives the post-filter's output the ground truth's spread.

    Measured on the given (validation) speakers in speaking regions: under an MSE loss a
    regressor that explains part of the motion predicts a narrower motion than people make;
    scaling about the mean pose restores the spread at some cost in MSE (the global variance
    compensation of statistical speech synthesis).
    """
    ref, out, vad = concat_with_breaks(utts, [ae.offline(reg.offline(u.mfcc)) for u in utts])
    return 1.0 / np.maximum(spread_in_speech(ref, out, vad), 1e-6)


# What the MSE of Table 3 rewards, beside the filters: a heavier smoother, and the
# post-filter's output shrunk towards the mean pose.
SMOOTHER_SIGMA = 12.0
SHRINK = 0.9


def mse_diagnostics(splits: dict[str, tuple[list[Utterance], list[np.ndarray],
                                             list[np.ndarray]]],
                    base_sigma: float | None) -> dict:
    """nMSE (speaking regions) per split of the post-filter, of its own linear start alone
    (the Gaussian of the card's sigma), of a Gaussian of :data:`SMOOTHER_SIGMA` frames and of
    the post-filter's output scaled by :data:`SHRINK` about its mean: where the learned
    residual stands, and what the criterion rewards.

    Args:
        splits: per split name, its utterances, the regressor's output and the post-filter's.
        base_sigma: the post-filter's low-pass sigma (frames), None for a design without one.
    """
    from headsync.controller.filters import gaussian

    out: dict[str, Any] = {"base_sigma": base_sigma, "smoother_sigma": SMOOTHER_SIGMA,
                           "shrink": SHRINK}
    for split, (utts, preds, filtered) in splits.items():
        mean = np.concatenate(filtered).mean(axis=0)
        row = {"ProposedF": speech_nmse(utts, filtered),
               "smoother": speech_nmse(utts, [gaussian(SMOOTHER_SIGMA).offline(p)
                                              for p in preds]),
               "shrunk": speech_nmse(utts, [mean + SHRINK * (f - mean) for f in filtered])}
        if base_sigma is not None:
            row["lowpass_base"] = speech_nmse(utts, [gaussian(base_sigma).offline(p)
                                                     for p in preds])
        out[split] = row
    return out


def _filtered_split(ds: Dataset, split: str, reg, ae) -> dict:
    """``{split: (utterances, regressor output, post-filter output)}``, or {} if it is empty."""
    utts = ds.split(split) if ds.splits.get(split) else []
    if not utts:
        return {}
    preds = [reg.offline(u.mfcc) for u in utts]
    return {split: (utts, preds, [ae.offline(p) for p in preds])}


def _shipped_postfilter_design(models_dir: Path) -> str | None:
    """Label of the post-filter design that training shipped, from its training record."""
    record = models_dir / "report_data" / "training.json"
    if not record.exists():
        return None
    try:
        data = json.loads(record.read_text(encoding="utf-8"))
        return data.get("selection", {}).get("postfilter", {}).get("chosen")
    except (OSError, ValueError, AttributeError):  # unreadable, not JSON, not UTF-8, no dict
        return None


def evaluate_models(ds: Dataset, models_dir: Path, candidates_dir: Path | None = None,
                    split: str = "test") -> dict:
    """Evaluate the shipped models on ``split``; returns the results dictionary."""
    from headsync.controller.config import PipelineConfig
    from headsync.controller.features import StreamingMfcc
    from headsync.controller.filters import OneEuroFilter, gaussian, moving_average, savitzky_golay
    from headsync.controller.filters.matching import match_hf_share

    models_dir = Path(models_dir)
    candidates_dir = candidates_dir or models_dir / "report_data" / "candidates"
    utts = ds.split(split)
    cfg = PipelineConfig()
    reg = _load_regressor(models_dir / "regressor.onnx")
    reg_ll = _load_regressor(models_dir / "regressor_lowlatency.onnx")
    ae = _load_filter(models_dir / "postfilter.onnx")
    ae_ll = _load_filter(models_dir / "postfilter_lowlatency.onnx")
    paper_path = candidates_dir / "postfilter_paperdesign.onnx"
    paper_ae = _load_filter(paper_path) if paper_path.exists() else None
    if paper_ae is None and _shipped_postfilter_design(models_dir) == "paper":
        paper_ae = ae  # the shipped post-filter is the paper's design: no separate copy kept
    norm = Norm.from_json(ae.model.card.raw["input_norm"])

    # the predicted activity of each utterance is kept for the gesture sampler (designs)
    preds, acts, preds_ll, acts_ll = [], [], [], []
    for u in utts:
        preds.append(reg.offline(u.mfcc))
        acts.append(reg.last_activity)
        preds_ll.append(reg_ll.offline(u.mfcc))
        acts_ll.append(reg_ll.last_activity)
    proposed = [ae.offline(p) for p in preds]
    ref, pred_all, vad = concat_with_breaks(utts, preds)
    prop_all = np.concatenate(proposed)

    # the paper's rule: baselines smoothed to the proposed filter's >5 Hz power share
    target = metrics.hf_power_share(prop_all)
    match = match_hf_share(pred_all, target)
    fe = cfg.filter
    linear: dict[str, Stage] = {
        "MVA": moving_average(match.mva_window),
        "GaussianF": gaussian(match.gaussian_sigma),
        "OneEuro": OneEuroFilter(fe.one_euro.min_cutoff_hz, fe.one_euro.beta,
                                 fe.one_euro.d_cutoff_hz, FS),
        "SavitzkyGolay": savitzky_golay(fe.savgol.window, fe.savgol.order),
    }
    outputs: dict[str, np.ndarray] = {"NonFilter": pred_all, "ProposedF": prop_all}
    gain = variance_gain(ds.split("val"), reg, ae) if ds.splits.get("val") else None
    if gain is not None:
        outputs["ProposedF+GV"] = norm.mean + (prop_all - norm.mean) * gain
    if paper_ae is not None:
        outputs["PaperAE"] = np.concatenate([paper_ae.offline(p) for p in preds])
    for name, f in linear.items():
        # filters run per utterance, like the runtime on one stream per file
        outputs[name] = np.concatenate([f.offline(p) for p in preds])
    outputs["LoudnessSway"] = np.concatenate([loudness_sway(u.loudness_db, norm.mean, norm.std)
                                              for u in utts])
    rows = {name: _metric_row(ref, out, vad) for name, out in outputs.items()}

    # low-latency mode: look-ahead = MFCC window + regressor future + post-filter rows
    mfcc_ms = StreamingMfcc(ds.features).lookahead_ms
    proposed_ll = [ae_ll.offline(p) for p in preds_ll]
    ll_out = np.concatenate(proposed_ll)
    ll_raw = np.concatenate(preds_ll)
    lookahead = {
        "paper_ms": mfcc_ms + 10.0 * (reg.latency_frames + ae.latency_frames),
        "low_latency_ms": mfcc_ms + 10.0 * (reg_ll.latency_frames + ae_ll.latency_frames),
        "mfcc_ms": mfcc_ms,
        "regressor_frames": {"paper": reg.latency_frames, "low_latency": reg_ll.latency_frames},
        "postfilter_frames": {"paper": ae.latency_frames, "low_latency": ae_ll.latency_frames},
        "low_latency_layout": {"hop_frames": ae_ll.hop, "keep_start": ae_ll.keep_start,
                               "keep_stop": ae_ll.keep_stop},
    }
    low = {"LowLatency NonFilter": _metric_row(ref, ll_raw, vad),
           "LowLatency ProposedF": _metric_row(ref, ll_out, vad)}

    ae_filters = {"ProposedF": ae, "LowLatencyF": ae_ll}
    if paper_ae is not None:
        ae_filters["PaperAE"] = paper_ae
    den = denoising([u.motion for u in utts], ae_filters, norm)
    sharper, den_sharper = sharper_test_motion([u.motion for u in utts])
    den_sharper["rows"] = denoising(sharper, ae_filters, norm)
    designs = evaluate_designs(
        ds, utts, {"paper": (proposed, acts, reg),
                    "low-latency": (proposed_ll, acts_ll, reg_ll)},
        cfg.gestures, gain, norm.mean)

    impulse_filters = {"ProposedF": ae, "GaussianF": linear["GaussianF"], "MVA": linear["MVA"]}
    if paper_ae is not None:
        impulse_filters["PaperAE"] = paper_ae
    # an excerpt of the longest test utterance with speech in it (paper Fig. 3)
    longest = int(np.argmax([u.n for u in utts]))
    start = int(sum(u.n for u in utts[:longest])) + min(500, max(0, utts[longest].n - 600))
    seg = slice(start, start + min(600, utts[longest].n))
    excerpt = {k: outputs[k][seg].tolist() for k in ("NonFilter", "ProposedF", "MVA",
                                                        "GaussianF")}
    excerpt["GroundTruth"] = ref[seg].tolist()
    excerpt["vad"] = vad[seg].astype(int).tolist()
    hist_inputs = {"GroundTruth": ref, **{k: outputs[k] for k in
                                         ("NonFilter", "ProposedF", "MVA", "GaussianF")}}
    results = {
        "split": split,
        "speakers": ds.splits[split],
        "frames": len(ref),
        "speaking_frames": int(vad.sum()),
        "vad_source": sorted({u.vad_source for u in utts}),
        "hf_match": {"target_share": match.target_share, "mva_window": match.mva_window,
                     "mva_share": match.mva_share, "gaussian_sigma": match.gaussian_sigma,
                     "gaussian_share": match.gaussian_share},
        "baseline_params": {"one_euro": {"min_cutoff_hz": fe.one_euro.min_cutoff_hz,
                                         "beta": fe.one_euro.beta,
                                         "d_cutoff_hz": fe.one_euro.d_cutoff_hz},
                            "savgol": {"window": fe.savgol.window, "order": fe.savgol.order},
                            "sway": {"freq_hz": SWAY_FREQ_HZ}},
        "filters": rows,
        "mse_diagnostics": mse_diagnostics(
            {split: (utts, preds, proposed),
             **(_filtered_split(ds, "val", reg, ae) if split != "val" else {})},
            ae.model.card.raw.get("architecture_detail", {}).get("lowpass", {})
            .get("sigma_frames")),
        "variance_gain": None if gain is None else gain.tolist(),
        "designs": designs,
        "low_latency": low,
        "lookahead": lookahead,
        "denoising": den,
        "denoising_sharper": den_sharper,
        "still_wobble_deg": {k: still_wobble_deg(f, norm.mean) for k, f in ae_filters.items()},
        "sparc_ground_truth": sparc_per_axis(ref, vad),
        "figures": {
            "histograms": _histograms(hist_inputs, vad),
            "impulse": impulse_response(impulse_filters, norm.mean, norm.std),
            "excerpt": excerpt,
        },
        "cards": {name: json.loads((models_dir / f"{name}.json").read_text())
                  .get("architecture", "") for name in
                  ("regressor", "postfilter", "regressor_lowlatency", "postfilter_lowlatency")},
    }
    return results


VARIANTS = ("ProposedF", "NonFilter", "PaperAE", "ProposedF+GV")


def targets(results: dict) -> list[dict]:
    """The targets, checked against the results: name, ok, detail."""
    rows = results["filters"]
    # PaperAE and ProposedF+GV are variants of the proposed filter (PaperAE is the same model
    # when the paper's design wins), not competitors
    others = [k for k in rows if k not in VARIANTS]
    p = rows["ProposedF"]
    out = []
    for key, better, label in (("normalised_mse", min, "lowest MSE"),
                               ("symmetrised_kl", min, "lowest KL"),
                               ("local_cca", max, "highest local CCA")):
        best_other = better(others, key=lambda k: rows[k][key])
        ok = (p[key] <= rows[best_other][key]) if better is min else \
            (p[key] >= rows[best_other][key])
        out.append({"name": f"ProposedF {label} of all filters", "ok": bool(ok),
                    "detail": f"ProposedF {p[key]:.4f}; best other {best_other} "
                              f"{rows[best_other][key]:.4f}"})
    sharper = results.get("denoising_sharper")
    for motion, table in (("", results["denoising"]),
                          (", motion with people's >2 Hz share", sharper and sharper["rows"])):
        for kind, row in (table or {}).items():
            gain = row["ProposedF_gain_vs_best_linear"]
            best = min(row["mva_best_nmse"], row["gaussian_best_nmse"])
            # dropout is what the autoencoder is for (it must beat any linear filter clearly);
            # on Gaussian noise a tuned Gaussian is near optimal: not being worse is the target
            need = 0.25 if kind == "dropout" else 0.0
            name = (f">= {100 * need:.0f}% lower MSE than" if need else "MSE not above") + \
                " the best-tuned MVA/Gaussian"
            out.append({"name": f"denoising ({kind}{motion}): {name}", "ok": bool(gain >= need),
                        "detail": f"ProposedF {row['ProposedF']:.4f} vs best linear "
                                  f"{best:.4f} ({100 * gain:.1f}% lower)"})
    return out
