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
  truth's spread (GV) on the test speakers against their true motion (:func:`evaluate_designs`;
  :func:`real_speech` with ``designs=True`` measures them on recorded speech);
- figure data: per-axis SPARC, distributions of ry and rz, the ry impulse response, a
  trajectory excerpt.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from headsync.controller import metrics
from headsync.core.rates import FRAME_RATE_HZ, SAMPLE_RATE_HZ
from headsync.models.training.data import Dataset, Norm, Utterance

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


def _concat_with_breaks(utts: list[Utterance], arrays: list[np.ndarray]
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate per-utterance arrays; VAD is cut at utterance starts so that no speaking
    region straddles two files."""
    vads = []
    for u in utts:
        v = u.vad.copy()
        v[0] = False
        vads.append(v)
    ref = np.concatenate([u.motion for u in utts])
    return ref, np.concatenate(arrays), np.concatenate(vads)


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


def denoising(utts: list[Utterance], ae_filters: dict, norm: Norm) -> dict:
    """The paper's two noise types on clean test motion, filtered by each post-filter and by
    the best moving average / Gaussian filter (searched on the same test data, which favours
    the baselines)."""
    from headsync.controller.noise import dropout_noise, gaussian_noise

    clean = [u.motion for u in utts]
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


def _std_ratio(ref: np.ndarray, pred: np.ndarray, vad: np.ndarray) -> np.ndarray:
    """Per-axis spread of a prediction against the ground truth's, in speaking regions."""
    return pred[vad].std(axis=0) / np.maximum(ref[vad].std(axis=0), 1e-12)


def _metric_row(ref: np.ndarray, pred: np.ndarray, vad: np.ndarray) -> dict:
    m: dict[str, Any] = metrics.evaluate(ref, pred, vad, FS)
    m["mse_deg2"] = m["mse"] * (180.0 / np.pi) ** 2
    m["sparc_axes"] = sparc_per_axis(pred, vad)
    m["std_ratio"] = _std_ratio(ref, pred, vad).tolist()
    return m


def variance_gain(utts: list[Utterance], reg, ae) -> np.ndarray:
    """Per-axis gain that gives the post-filter's output the ground truth's spread.

    Measured on the given (validation) speakers in speaking regions: under an MSE loss a
    regressor that explains part of the motion predicts a narrower motion than people make;
    scaling about the mean pose restores the spread at some cost in MSE (the global variance
    compensation of statistical speech synthesis).
    """
    ref, out, vad = _concat_with_breaks(utts, [ae.offline(reg.offline(u.mfcc)) for u in utts])
    return 1.0 / np.maximum(_std_ratio(ref, out, vad), 1e-6)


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
    ref, pred_all, vad = _concat_with_breaks(utts, preds)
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
    den = denoising(utts, ae_filters, norm)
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
        "variance_gain": None if gain is None else gain.tolist(),
        "designs": designs,
        "low_latency": low,
        "lookahead": lookahead,
        "denoising": den,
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
    for kind, row in results["denoising"].items():
        gain = row["ProposedF_gain_vs_best_linear"]
        best = min(row["mva_best_nmse"], row["gaussian_best_nmse"])
        # dropout is what the autoencoder is for (it must beat any linear filter clearly);
        # on Gaussian noise a tuned Gaussian is near optimal: not being worse is the target
        need = 0.25 if kind == "dropout" else 0.0
        name = (f">= {100 * need:.0f}% lower MSE than" if need else "MSE not above") + \
            " the best-tuned MVA/Gaussian"
        out.append({"name": f"denoising ({kind}): {name}", "ok": bool(gain >= need),
                    "detail": f"ProposedF {row['ProposedF']:.4f} vs best linear {best:.4f} "
                              f"({100 * gain:.1f}% lower)"})
    return out


# --- real speech: how the shipped models' motion follows recorded human speech ------------

REAL_SPEECH_MODES = ("paper", "low-latency")
# The recorded clips shipped with the simulator (licences in SOURCES.md beside them).
REAL_SPEECH_DIR = "sim/assets/speech"
# Targets against the people of models/reference/speech_coupling.json (median over clips).
CORR_TARGET = (0.15, 0.45)
POSITIVE_SHARE_TARGET = (17, 23)  # at least 17 of 23 clips with a positive correlation
STD_RATIO_TARGET = (0.6, 1.6)  # angle std and 5 Hz velocity std, per axis, over people's
HF_SHARE_MAX_PERCENT = 2.0
# speech_coupling's per-axis measures and the people's numbers they compare with
# (key in models/reference/speech_coupling.json "people", name in the report)
AXIS_MEASURES = {
    "angle_std_deg": ("angle_std_deg_per_clip", "angle std (deg)"),
    "velocity_std_deg_s": ("velocity_std_deg_s_5hz_lowpass", "velocity std, 5 Hz low-passed "
                           "(deg/s)"),
    "pause_over_speaking_velocity_std": ("pause_over_speaking_velocity_std",
                                         "pause / speaking velocity std"),
    "power_share_above_5hz_percent": ("power_share_above_5hz_percent", ">5 Hz power share (%)"),
}


def speech_reference() -> dict:
    """The people's numbers: models/reference/speech_coupling.json (shipped package data).

    Raises:
        InputError: the file is missing or not the expected JSON.
    """
    from headsync.core.errors import InputError
    from headsync.core.resources import package_dir

    path = package_dir("models") / "reference" / "speech_coupling.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        people = data["people"]
        axes_ok = all(len(people[key]["median"]) == 3 for key, _ in AXIS_MEASURES.values())
        corr = people["loudness_speed_corr"]["median"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not the speech-coupling reference ({type(exc).__name__}: "
                         f"{exc})") from None
    if not axes_ok or not isinstance(corr, int | float):
        raise InputError(f"{path}: people's medians must be 3 numbers per axis measure and one "
                         "number for loudness_speed_corr")
    return data


def speech_clips(folder: str | Path | None = None) -> list[Path]:
    """The audio files (WAV, FLAC, OGG, MP3) directly in ``folder``, sorted by name.

    Default: the shipped clips, sim/assets/speech/.

    Raises:
        InputError: the folder is missing or holds no audio file.
    """
    from headsync.controller.audio.ingest import AUDIO_SUFFIXES
    from headsync.core.errors import InputError
    from headsync.core.resources import package_dir

    path = Path(folder) if folder is not None else \
        package_dir("sim").joinpath(*Path(REAL_SPEECH_DIR).parts[1:])
    if not path.is_dir():
        raise InputError(f"{path}: speech folder not found (give --speech DIR)")
    clips = sorted(p for p in path.iterdir()
                   if p.is_file() and p.suffix.lower() in AUDIO_SUFFIXES)
    if not clips:
        raise InputError(f"{path}: no audio file (WAV, FLAC, OGG or MP3) in the speech folder")
    return clips


def _models_config(models_dir: Path | None):
    """The default pipeline config, with the four models taken from ``models_dir`` if given."""
    from headsync.controller.config import load_config

    if models_dir is None:
        return load_config()
    d = Path(models_dir).resolve()

    def pair(stem: str) -> dict[str, str]:
        return {"regressor": str(d / f"regressor{stem}.onnx"),
                "postfilter": str(d / f"postfilter{stem}.onnx")}

    return load_config(overrides={"models": {"paper": pair(""),
                                             "low_latency": pair("_lowlatency")}})


def _median(values: list) -> float:
    """Median of the finite values (NaN if none: e.g. no clip had a pause)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    return float(np.median(v)) if v.size else float("nan")


def _summarise(per_clip: dict[str, dict], people: dict) -> dict:
    """Medians over clips, positive-correlation count and ratios to the people's medians."""
    corrs = [c["loudness_speed_corr"] for c in per_clip.values()]
    corr = _median(corrs)
    out: dict[str, Any] = {
        "clips": len(per_clip),
        "clips_positive": int(sum(1 for c in corrs if np.isfinite(c) and c > 0)),
        "median": {"loudness_speed_corr": corr},
        "ratio_to_people": {"loudness_speed_corr":
                            corr / people["loudness_speed_corr"]["median"]},
    }
    for key, (ref_key, _) in AXIS_MEASURES.items():
        med = [_median([c[key][k] for c in per_clip.values()]) for k in range(3)]
        out["median"][key] = med
        out["ratio_to_people"][key] = [m / p if p else float("nan")
                                       for m, p in zip(med, people[ref_key]["median"],
                                                       strict=True)]
    return out


def _none_for_nan(v: Any) -> Any:
    """NaN as None (JSON null), through dicts and lists."""
    if isinstance(v, dict):
        return {k: _none_for_nan(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_none_for_nan(x) for x in v]
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v


def real_speech(speech_dir: str | Path | None = None, models_dir: str | Path | None = None,
                modes: tuple[str, ...] = REAL_SPEECH_MODES, *, designs: bool = False,
                variance_gain: Sequence[float] | None = None,
                variance_centre: Sequence[float] | None = None) -> dict:
    """How the models' motion follows real recorded speech, against people's numbers.

    Every audio clip of ``speech_dir`` (default the shipped sim/assets/speech/) goes through
    the runtime's offline prediction in each mode, exactly as ``headsync predict`` runs it
    (the file read and conditioned by ``read_conditioned``, the streaming pipeline of
    ``build_pipeline`` with the config's filter, pushed a second at a time), and the motion is
    measured against that clip's audio with :func:`controller.metrics.speech_coupling`. One
    clip is held at a time.

    Args:
        speech_dir: folder of audio clips.
        models_dir: folder holding the four models (``regressor.onnx``, ...); default the
            models the shipped config names (what ``headsync predict`` uses).
        modes: model pairs to run.
        designs: also measure the designs of :data:`DESIGNS` in paper mode (one more
            pass of the paper pipeline, with the gesture sampler switched the other way).
        variance_gain: per-axis gain of the GV design, measured on validation speakers
            (``results.json`` ``variance_gain``); without it the GV design is not measured.
        variance_centre: the pose it scales about (default the regressor card's motion
            mean, what the post-filter's normalisation also holds).

    Returns:
        ``speech_dir``, ``models``, ``people`` (the reference's), ``seconds`` (wall time),
        ``clip_seconds`` per clip, and per mode ``clips`` (per clip :func:`speech_coupling`),
        ``summary`` (medians, ``clips_positive``, ratios to the people) and ``targets``.
        With ``designs``: ``designs`` = ``mode`` ("paper"), ``shipped`` (the design the
        config runs), ``variance_gain`` and per design its ``summary`` and ``targets``
        (None for a design the models cannot run). NaN (e.g. no pause in a clip) is stored
        as None.

    Raises:
        InputError: missing folder or models, an unreadable clip (named).
    """
    import time

    from headsync.controller.audio.ingest import read_conditioned
    from headsync.controller.pipeline import build_pipeline

    t0 = time.perf_counter()
    clips = speech_clips(speech_dir)
    reference = speech_reference()
    people = reference["people"]
    cfg = _models_config(Path(models_dir) if models_dir is not None else None)
    pipelines = {m: build_pipeline(cfg, m) for m in modes}
    runs, design_runs, shipped = _design_runs(cfg, pipelines, build_pipeline) if designs \
        else (dict(pipelines), {}, None)
    per_run: dict[str, dict[str, dict]] = {key: {} for key in runs}
    gv: dict[str, dict] | None = None
    if designs and variance_gain is not None and "mean" in design_runs:
        gain = np.asarray(variance_gain, dtype=float)
        centre = np.asarray(variance_centre if variance_centre is not None else
                            runs[design_runs["mean"]].regressor.model.card.raw[
                                "output_norm"]["mean"][:3], dtype=float)
        gv = {}
    durations = {}
    for clip in clips:
        audio = read_conditioned(clip)
        durations[clip.name] = len(audio) / SAMPLE_RATE_HZ
        for key, pipeline in runs.items():
            # Pipeline.run is what `headsync predict` streams (AudioFileStream documents it
            # gives exactly these frames); the pipeline resets after each flush
            motion = pipeline.run(audio).filtered
            per_run[key][clip.name] = metrics.speech_coupling(audio, motion)
            if gv is not None and key == design_runs["mean"]:
                # the GV design scales what reaches the mapper; the mapper is not measured
                gv[clip.name] = metrics.speech_coupling(audio, centre + (motion - centre) * gain)
        del audio
    results: dict[str, Any] = {
        "speech_dir": str(clips[0].parent),
        "models": "shipped config" if models_dir is None else str(models_dir),
        "people": people,
        "clip_seconds": durations,
        "modes": {},
    }
    for mode in modes:
        per_clip = per_run[mode]
        summary = _summarise(per_clip, people)
        results["modes"][mode] = {"clips": per_clip, "summary": summary,
                                  "targets": real_speech_targets(summary, people)}
    if designs:
        measured = {name: per_run[key] for name, key in design_runs.items()}
        if gv is not None:
            measured["gv"] = gv
        results["designs"] = {
            "mode": "paper", "shipped": shipped,
            "variance_gain": None if variance_gain is None else
            np.asarray(variance_gain, dtype=float).tolist(),
            "designs": {name: None if name not in measured else
                        _design_summary(measured[name], people) for name in DESIGNS}}
    results["seconds"] = time.perf_counter() - t0
    return _none_for_nan(results)


def _design_summary(per_clip: dict[str, dict], people: dict) -> dict:
    """Summary and real-speech targets of one design (per-clip values are not kept)."""
    summary = _summarise(per_clip, people)
    return {"summary": summary, "targets": real_speech_targets(summary, people)}


def _design_runs(cfg, pipelines: dict, build) -> tuple[dict, dict[str, str], str]:
    """Pipelines to run for the designs of :data:`DESIGNS`, reusing the modes' ones.

    Returns:
        All pipelines by key (the modes' and any extra paper pipeline), the key whose
        motion each runnable design is ("mean", "gestures"; a regressor without gesture
        gains has no "gestures"), and the design the config's paper mode runs.
    """
    runs = dict(pipelines)
    paper = pipelines.get("paper")
    sources: dict[str, str] = {}
    for name, enabled in (("mean", False), ("gestures", True)):
        if paper is not None and (paper.gestures is not None) == enabled:
            sources[name] = "paper"
            continue
        extra = build(_gestures_config(cfg, enabled), "paper")
        if enabled and extra.gestures is None:
            continue  # the card has no gesture gains: the design cannot run
        runs[f"design {name}"] = extra
        sources[name] = f"design {name}"
    # what build_pipeline does for the config: the sampler when enabled and the card has it
    return runs, sources, "gestures" if cfg.gestures.enabled and "gestures" in sources \
        else "mean"


def positive_clips_needed(clips: int) -> int:
    """Clips that must correlate positively: 17 of 23, in proportion for another count."""
    need, of = POSITIVE_SHARE_TARGET
    return need if clips == of else int(np.ceil(need * clips / of))


def real_speech_targets(summary: dict, people: dict) -> list[dict]:
    """The real-speech targets of one mode: name, ok, detail (None values are misses)."""
    def num(v: Any) -> float:
        return float("nan") if v is None else float(v)

    med, ratio = summary["median"], summary["ratio_to_people"]
    lo, hi = CORR_TARGET
    corr = num(med["loudness_speed_corr"])
    need = positive_clips_needed(summary["clips"])
    out = [{"name": f"median loudness/speed correlation in [{lo:+.2f}, {hi:+.2f}]",
            "ok": bool(lo <= corr <= hi),
            "detail": f"{corr:+.3f} (people {people['loudness_speed_corr']['median']:+.2f})"},
           {"name": f">= {need} of {summary['clips']} clips with a positive correlation",
            "ok": summary["clips_positive"] >= need,
            "detail": f"{summary['clips_positive']} of {summary['clips']} "
                      f"(people {people['loudness_speed_corr']['clips_positive']})"}]
    r_lo, r_hi = STD_RATIO_TARGET
    for key in ("angle_std_deg", "velocity_std_deg_s"):
        rs = [num(r) for r in ratio[key]]
        out.append({"name": f"{AXIS_MEASURES[key][1]}: {r_lo:g}-{r_hi:g}x people's per axis",
                    "ok": all(r_lo <= r <= r_hi for r in rs),
                    "detail": " / ".join(f"{r:.2f}x" for r in rs) + " (pitch / yaw / roll)"})
    hf = [num(v) for v in med["power_share_above_5hz_percent"]]
    out.append({"name": f">5 Hz power share <= {HF_SHARE_MAX_PERCENT:g} % per axis",
                "ok": all(v <= HF_SHARE_MAX_PERCENT for v in hf),
                "detail": " / ".join(f"{v:.2f} %" for v in hf) + " (pitch / yaw / roll)"})
    return out


# --- designs: what moves like a person ----------------------------------------------------
#
# Three ways of turning the same shipped models' output into head motion, compared on the
# same splits (report section "Designs: what moves like a person"): the regressor's mean
# after the post-filter alone, the shipped gesture sampler (controller/gestures.py: the mean
# scaled so that its velocity is the truth's, plus a seeded sway and gestures for the rest of
# the spread), and the mean scaled per axis about the mean pose to the truth's spread on the
# validation speakers (global-variance compensation alone, ``variance_gain``).

DESIGNS = {
    "mean": "regressor mean only (gestures.enabled = false)",
    "gestures": "mean + gesture sampler",
    "gv": "mean scaled per axis to the truth's spread (GV)",
}
# Targets on the synthetic test speakers, whose true motion is known: the predicted motion
# follows the voice about as the truth does, and is not much narrower than it.
TEST_COUPLING_MIN_RATIO = 0.8  # median loudness/speed correlation >= 0.8x the truth's
TEST_SPREAD_MIN_RATIO = 0.7  # speaking-region angle std >= 0.7x the truth's, per axis


def _gestures_config(config, enabled: bool):
    """``config`` (a PipelineConfig or its GestureConfig) with the sampler on or off."""
    import dataclasses

    if hasattr(config, "gestures"):
        return dataclasses.replace(config, gestures=dataclasses.replace(config.gestures,
                                                                        enabled=enabled))
    return dataclasses.replace(config, enabled=enabled)


def utterance_loudness(ds: Dataset, utts: list[Utterance]) -> tuple[list[np.ndarray], str]:
    """Frame loudness (:func:`controller.metrics.frame_loudness`) of each utterance.

    From the utterance's audio file in the corpus, read and conditioned as the features
    were (so loudness frame t is motion frame t). If a file is no longer there, every
    utterance falls back to its frame log energy as an RMS, ``10^(dB / 20)``: a 25 ms
    Hann-window level instead of the 10 ms RMS, close but not the reference's definition.

    Returns:
        One (n,) array per utterance, and the source: ``"audio"`` or ``"log energy"``.
    """
    from headsync.controller.audio.conditioning import condition
    from headsync.controller.audio.ingest import read_audio
    from headsync.models.training.loaders import find_audio

    root = Path(ds.root)
    out = []
    for u in utts:
        folder = root / u.speaker if (root / u.speaker).is_dir() else root
        path = find_audio(folder, u.name)
        if path is None:
            log.warning("%s: no audio for %s; loudness from the frame log energy", root, u.key)
            return [10.0 ** (np.asarray(v.loudness_db, dtype=float) / 20.0) for v in utts], \
                "log energy"
        audio, _ = condition(read_audio(path, log_level=logging.DEBUG)[0], name=str(path))
        out.append(metrics.frame_loudness(audio, u.n))
    return out, "audio"


def design_row_targets(row: dict) -> list[dict]:
    """The synthetic-test-speaker targets of one design row: name, ok, detail."""
    corr, truth = row["loudness_speed_corr"], row["truth_loudness_speed_corr"]
    ratio = corr / truth if truth is not None and corr is not None and truth > 0 else None
    spread = [float("nan") if v is None else v for v in row["spread"]]
    return [
        {"name": f"loudness/speed correlation >= {TEST_COUPLING_MIN_RATIO:g}x the truth's "
                 "(median over test utterances)",
         "ok": ratio is not None and ratio >= TEST_COUPLING_MIN_RATIO,
         "detail": ("n/a" if corr is None else f"{corr:+.3f}") + " vs truth "
                   + ("n/a" if truth is None else f"{truth:+.3f}")
                   + ("" if ratio is None else f" ({ratio:.2f}x)")},
        {"name": f"spread >= {TEST_SPREAD_MIN_RATIO:g}x the truth's per axis",
         "ok": all(v >= TEST_SPREAD_MIN_RATIO for v in spread),
         "detail": " / ".join(f"{v:.2f}x" for v in spread) + " (pitch / yaw / roll)"},
    ]


def _design_test_row(utts: list[Utterance], motions: list[np.ndarray],
                     loudness: list[np.ndarray]) -> dict:
    """One design's motion on the test utterances against their true motion."""
    ref, pred, vad = _concat_with_breaks(utts, motions)
    # nMSE pooled over the speaking regions of metrics.evaluate (Tables 3-4), spread as the
    # tables' "spread" column: the same numbers for the same motion
    mask = np.zeros(len(vad), dtype=bool)
    for r in metrics.speaking_regions(vad, 2):
        mask[r] = True
    corr, truth, envelope = [], [], []
    for u, m, loud in zip(utts, motions, loudness, strict=True):
        corr.append(metrics.loudness_speed_corr(loud, m))
        truth.append(metrics.loudness_speed_corr(loud, u.motion))
        envelope.append(metrics.speed_envelope_corr(u.motion, m))
    row: dict[str, Any] = {
        "utterances": len(utts),
        "normalised_mse": metrics.normalised_mse(ref[mask], pred[mask]),
        "loudness_speed_corr": _median(corr),
        "truth_loudness_speed_corr": _median(truth),
        "clips_positive": int(sum(1 for c in corr if np.isfinite(c) and c > 0)),
        "truth_clips_positive": int(sum(1 for c in truth if np.isfinite(c) and c > 0)),
        "speed_envelope_corr": _median(envelope),
        "spread": _std_ratio(ref, pred, vad).tolist(),
    }
    row = _none_for_nan(row)
    row["targets"] = design_row_targets(row)
    return row


def design_motions(filtered: list[np.ndarray], activities: list[np.ndarray], sampler,
                   gain: np.ndarray | None, centre: np.ndarray) -> dict[str, list | None]:
    """Each design's motion per utterance from the post-filter's output (None: unavailable).

    ``sampler`` is the runtime's :class:`~controller.gestures.GestureSampler` (None for a
    regressor without gesture gains); each utterance is one stream, so each starts from the
    seed, as ``headsync predict`` runs one file. ``gain`` scales about ``centre``.
    """
    out: dict[str, list | None] = {"mean": filtered, "gestures": None, "gv": None}
    if sampler is not None:
        out["gestures"] = [sampler.offline(f, a) for f, a in zip(filtered, activities,
                                                                 strict=True)]
    if gain is not None:
        out["gv"] = [centre + (f - centre) * gain for f in filtered]
    return out


def evaluate_designs(ds: Dataset, utts: list[Utterance], runs: dict[str, tuple],
                         gestures_config, gain: np.ndarray | None, centre: np.ndarray) -> dict:
    """The designs on the test utterances, through the runtime's stages.

    Args:
        ds: the dataset (for the utterances' audio files).
        utts: the test utterances.
        runs: per mode, (post-filter output per utterance, predicted activity per
            utterance, the :class:`~controller.inference.RegressorStage`).
        gestures_config: the config's ``[gestures]`` (seed and scale of the sampler).
        gain: the per-axis variance gain measured on the validation speakers (None: no GV).
        centre: the mean pose the gain scales about.

    Returns:
        ``shipped`` (per mode the design the config runs), ``seed``, ``scale``,
        ``variance_gain``, ``variance_centre``, ``loudness_source`` and per mode the design
        rows of :func:`_design_test_row` (all designs in paper mode, the shipped one in
        low-latency mode; None for a design the models cannot run).
    """
    from headsync.controller.pipeline import make_gesture_sampler

    loudness, source = utterance_loudness(ds, utts)
    out: dict[str, Any] = {
        "seed": gestures_config.seed, "scale": gestures_config.scale,
        "variance_gain": None if gain is None else np.asarray(gain).tolist(),
        "variance_centre": np.asarray(centre, dtype=float).tolist(),
        "loudness_source": source, "shipped": {}, "modes": {}}
    for mode, (filtered, activities, reg) in runs.items():
        sampler = make_gesture_sampler(_gestures_config(gestures_config, True), reg)
        shipped = "gestures" if gestures_config.enabled and sampler is not None else "mean"
        out["shipped"][mode] = shipped
        motions = design_motions(filtered, activities, sampler,
                                 None if mode != "paper" else gain, centre)
        names = list(DESIGNS) if mode == "paper" else [shipped]
        rows: dict[str, dict | None] = {}
        for name in names:
            motion = motions[name]
            rows[name] = None if motion is None else _design_test_row(utts, motion, loudness)
        out["modes"][mode] = rows
    return out


def design_targets(results: dict) -> list[dict]:
    """The synthetic-test-speaker targets of the shipped design in each mode (Targets table).

    Empty for results saved before the designs were evaluated.
    """
    designs = results.get("designs")
    if not designs:
        return []
    out = []
    for mode, shipped in designs["shipped"].items():
        row = designs["modes"][mode].get(shipped)
        if row is None:
            continue
        for t in row["targets"]:
            out.append({**t, "name": f"test speakers ({mode}, {DESIGNS[shipped]}): "
                                     f"{t['name']}"})
    return out
