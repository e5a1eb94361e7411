"""models/REPORT.md and its figures, rendered from the saved results.

Inputs (all in ``models/report_data/``): ``training.json`` (selection and timings, written
by ``headsync train``), ``study.json`` (Tables 1-2), ``results.json`` (test-split evaluation
of the shipped models, written by :func:`models.training.evaluate.evaluate_models`),
``real_speech.json`` (the shipped models on recorded speech against people's numbers,
:func:`models.training.real_speech.real_speech`; section "Real speech"; with its ``designs``
and those of ``results.json``, section "Designs: what moves like a person") and, when the
corpus module can compute it, the corpus statistics against the real reference.
Misses of the targets are listed at the top, never left out.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
from pathlib import Path

import numpy as np

from headsync.models.training.markdown import fmt, md_table
from headsync.models.training.report_speech import (
    designs_section,
    real_speech_section,
    real_speech_target_rows,
)

log = logging.getLogger(__name__)

AXES = ("rx (pitch)", "ry (yaw)", "rz (roll)")
FIG_DIR = "figures"
# report_data/ file of models.training.real_speech.real_speech, written by `headsync report`
REAL_SPEECH_FILE = "real_speech.json"
# report_data/ file of models.training.reachy_comparison, and its figure in FIG_DIR
REACHY_FILE = "reachy_comparison.json"
REACHY_FIGURE = "reachy_comparison.png"


def _load(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):  # ValueError: not JSON, or not UTF-8 text
        return None


# --- figures --------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig_distributions(results: dict, path: Path) -> None:
    """Fig. 2: distributions of ry and rz in speaking regions, before/after the filters."""
    plt = _plt()
    h = results["figures"]["histograms"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, name in zip(axes, ("ry", "rz"), strict=True):
        edges = np.asarray(h[name]["edges"])
        centres = np.degrees(0.5 * (edges[1:] + edges[:-1]))
        for label, dens in h[name]["density"].items():
            style = {"lw": 2.2, "color": "black"} if label == "GroundTruth" else {"lw": 1.2}
            ax.plot(centres, np.asarray(dens) / (180 / np.pi), label=label, **style)
        ax.set_xlabel(f"{name} (deg)")
        ax.set_ylabel("density (1/deg)")
        ax.set_title(f"{name} in speaking regions (test speakers)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_impulse(results: dict, path: Path) -> None:
    """Fig. 4: impulse on ry; each panel one filter, three axes."""
    plt = _plt()
    imp = results["figures"]["impulse"]
    names = [k for k in imp if k != "input"]
    fig, axes = plt.subplots(1, len(names), figsize=(3.4 * len(names), 3.0), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, names, strict=True):
        y = np.degrees(np.asarray(imp[name]))
        t = np.arange(len(y)) - len(y) // 2
        for k, axis in enumerate(AXES):
            ax.plot(t, y[:, k], label=axis)
        ax.set_title(name)
        ax.set_xlabel("frame from impulse")
        ax.set_xlim(-60, 60)
    axes[0].set_ylabel("output - mean pose (deg)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_sparc(results: dict, path: Path) -> None:
    """Fig. 5: absolute SPARC per axis before/after each filter."""
    plt = _plt()
    rows = {"GroundTruth": results["sparc_ground_truth"]}
    rows.update({k: v["sparc_axes"] for k, v in results["filters"].items()})
    rows.update({k: v["sparc_axes"] for k, v in results["low_latency"].items()})
    names = list(rows)
    x = np.arange(3)
    w = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(10, 3.8))
    for i, name in enumerate(names):
        ax.bar(x + i * w - 0.4 + w / 2, rows[name], w, label=name)
    ax.set_xticks(x, AXES)
    ax.set_ylabel("|SPARC| of axis speed (speaking regions)")
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_excerpt(results: dict, path: Path) -> None:
    """Paper Fig. 3 style: a test excerpt, ground truth and filters, with speaking regions."""
    plt = _plt()
    ex = results["figures"]["excerpt"]
    vad = np.asarray(ex["vad"])
    fig, axes = plt.subplots(3, 1, figsize=(10, 6), sharex=True)
    t = np.arange(len(vad)) / 100.0
    for k, ax in enumerate(axes):
        for name in ("GroundTruth", "NonFilter", "ProposedF", "MVA", "GaussianF"):
            y = np.degrees(np.asarray(ex[name])[:, k])
            style = {"lw": 2, "color": "black"} if name == "GroundTruth" else {"lw": 1}
            ax.plot(t, y, label=name, **style)
        lo, hi = ax.get_ylim()
        ax.fill_between(t, lo, hi, where=vad > 0, color="0.9", zorder=0, step="mid")
        ax.set_ylabel(f"{AXES[k]} (deg)")
    axes[0].legend(fontsize=7, ncol=5)
    axes[-1].set_xlabel("time (s); grey = speaking")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- sections -------------------------------------------------------------------------------


def _targets_section(results: dict | None, bench: dict | None, sizes_mb: float | None,
                     real_speech: dict | None = None) -> str:
    from headsync.models.training.designs import design_targets
    from headsync.models.training.evaluate import targets

    lines = ["## Targets", ""]
    speech_rows = real_speech_target_rows(real_speech)
    if results is None:
        if not speech_rows:
            return "\n".join([*lines, "No evaluation results yet (run `headsync report`)."])
        return "\n".join([*lines, "No test-split evaluation results yet (run `headsync "
                           "report`).", "", md_table(["target", "status", "measured"],
                                                   speech_rows)])
    rows = [[t["name"], "met" if t["ok"] else "**MISSED**", t["detail"]]
            for t in [*targets(results), *design_targets(results)]]
    rows += speech_rows
    if sizes_mb is not None:
        rows.append(["all four shipped models <= 25 MB", "met" if sizes_mb <= 25 else
                     "**MISSED**", f"{sizes_mb:.1f} MB"])
    if bench is not None:
        rows.append(["post-filter inference <= 1 ms per window (one core, onnxruntime)",
                     "met" if bench["ms"] <= 1.0 else "**MISSED**",
                     f"median {bench['ms']:.3f} ms per window (batch of 1)"])
    lines.append(md_table(["target", "status", "measured"], rows))
    why = _missed_targets_explained(results, [t for t in targets(results) if not t["ok"]])
    return "\n".join(lines + why)


def _missed_targets_explained(results: dict, missed: list[dict]) -> list[str]:
    """Why each missed target is missed, from the numbers of this evaluation."""
    if not missed:
        return []
    from headsync.models.training.evaluate import VARIANTS

    rows = results["filters"]
    prop, raw = rows["ProposedF"], rows["NonFilter"]
    others = [k for k in rows if k not in VARIANTS]
    names = " | ".join(t["name"] for t in missed)
    out = ["", "Why the missed targets are missed:", ""]
    if "ProposedF lowest MSE" in names:
        best = min(others, key=lambda k: rows[k]["normalised_mse"])
        b, p = rows[best]["normalised_mse"], prop["normalised_mse"]
        out.append(
            f"- MSE: ProposedF {p:.3f} against {best} {b:.3f} ({100 * (p - b) / b:+.1f} %). "
            "The post-filter sees only the regressor's output. The regressor's errors on "
            "unseen speakers are mostly slow motion that the speech does not determine "
            "(posture shifts, drift), which no filter of its output can remove; the fast "
            "part of the error a linear low-pass removes as well, and the >5 Hz rule makes "
            "MVA and GaussianF exactly as smooth as ProposedF." + _mse_diagnostics_text(
                results.get("mse_diagnostics")))
    if "ProposedF lowest KL" in names:
        ratio = "/".join(f"{v:.2f}" for v in prop["std_ratio"])
        sway = rows.get("LoudnessSway")
        text = (f"- KL: under an MSE loss the regressor predicts the part of the motion that "
                f"the speech determines (it explains {100 * (1 - raw['normalised_mse']):.0f} % "
                "of the variance in speaking regions), so its output is narrower than "
                f"people's: ProposedF's spread is {ratio} of the ground truth's (pitch/yaw/"
                "roll).")
        if sway is not None:
            text += (f" LoudnessSway moves with the training spread whatever the speech "
                     f"(KL {sway['symmetrised_kl']:.3f}, nMSE {sway['normalised_mse']:.3f}).")
        gv = rows.get("ProposedF+GV")
        if gv is not None:
            gains = "/".join(f"{v:.2f}" for v in results["variance_gain"])
            text += (f" ProposedF scaled about the mean pose to the ground truth's spread "
                     f"on the validation speakers (row ProposedF+GV, gains {gains}) reaches "
                     f"KL {gv['symmetrised_kl']:.3f} at nMSE {gv['normalised_mse']:.3f}")
            if sway is not None and gv["symmetrised_kl"] < sway["symmetrised_kl"] and \
                    gv["normalised_mse"] < sway["normalised_mse"]:
                text += ", below LoudnessSway on both"
            text += (": with a regressor this far from perfect no output has both the "
                     "lowest error and the ground truth's distribution.")
        out.append(text)
    if "ProposedF highest local CCA" in names:
        ccas = [r["local_cca"] for r in rows.values()]
        out.append(
            "- Local CCA (first canonical correlation of two 3-D signals over 50 frames, as "
            f"the paper defines it) spans only {min(ccas):.3f}..{max(ccas):.3f} over all rows: "
            "within 500 ms smooth motion is nearly linear and two 3-D lines always correlate, "
            "so the smoothest output wins and the metric cannot rank filters here.")
    if "denoising (gaussian)" in names:
        text = ("- On i.i.d. Gaussian noise over smooth motion a well-chosen linear low-pass "
                "is close to the best any estimator does without knowing the motion's shapes, "
                "and the best Gaussian sigma here is chosen on the test data itself.")
        row = results["denoising"]["gaussian"]
        if "PaperAE_gain_vs_best_linear" in row and \
                row["PaperAE_gain_vs_best_linear"] != row["ProposedF_gain_vs_best_linear"]:
            text += (" The shipped design was chosen for the regressor's output; the paper's "
                     "design, trained on dropout and Gaussian noise only, gets "
                     f"{row['PaperAE']:.4f} ({100 * row['PaperAE_gain_vs_best_linear']:+.1f} % "
                     "against the best linear filter).")
        out.append(text)
    return out


def _mse_diagnostics_text(d: dict | None) -> str:
    """What the learned residual does to the MSE, and what the MSE rewards."""
    if not d or not d.get("test") or "lowpass_base" not in d["test"]:
        return ""
    test, val = d["test"], d.get("val")
    text = (f" ProposedF's own linear start alone (its Gaussian, sigma {d['base_sigma']:g} "
            f"frames) gives {test['lowpass_base']:.4f}: on these speakers the learned residual "
            f"adds {test['ProposedF'] - test['lowpass_base']:+.4f}")
    if val and "lowpass_base" in val:
        text += (f", on the validation speakers {val['ProposedF'] - val['lowpass_base']:+.4f} "
                 "(its effect on the regressor's output is within the spread between speakers)")
    return text + (f". A smoother or a duller output has a lower MSE still (Gaussian sigma "
                   f"{d['smoother_sigma']:g}: {test['smoother']:.4f}; ProposedF scaled by "
                   f"{d['shrink']:g} about its mean: {test['shrunk']:.4f}): this criterion "
                   "rewards a head that moves less, which is why the gesture sampler, not the "
                   "filter, gives the motion its spread.")


def _selection_section(training: dict | None) -> str:
    if training is None:
        return "## Training\n\nNo training summary found."
    sel = training["selection"]
    reg = sel["regressor"]
    reg_rows = [[k, v["architecture"], str(v["params"]), fmt(v["val_nmse"]), str(v["epochs"]),
                 fmt(v["seconds"], 0), v["stopped"]] for k, v in reg.items() if k != "chosen"]
    pf = sel["postfilter"]
    pf_rows = [[k, v["architecture"], fmt(v["val_nmse"].get("dropout")),
                fmt(v["val_nmse"].get("gaussian")), fmt(v["val_nmse"].get("regressor")),
                fmt(v["val_mean"]), str(v["epochs"]), fmt(v["seconds"], 0)]
               for k, v in pf.items() if k != "chosen"]
    stages = [[s["name"], fmt(s["seconds"], 0), s["detail"]] for s in training["stages"]]
    m = training["minutes"]
    problems = training.get("problems", [])
    out = [
        "## Training", "",
        f"Corpus `{training['corpus']}`: train {m['train']:.1f} min, validation "
        f"{m['val']:.1f} min, test {m['test']:.1f} min (speaker-disjoint). "
        f"Skipped files: {len(problems)}" + (" (" + "; ".join(problems[:5]) + ")"
                                             if problems else "") + ".", "",
        "### Regressor selection (validation speakers, normalised MSE)", "",
        md_table(["candidate", "architecture", "params", "val nMSE", "best epoch", "s",
                "stopped"], reg_rows), "",
        f"Chosen: **{reg['chosen']}**, the lowest validation error. The low-latency "
        "regressor uses the same family with 40 past and 2 future frames.", "",
        "### Post-filter design selection (validation speakers, window nMSE)", "",
        "Each design was trained with the same budget (Adam lr 1e-4, batch 128, early "
        "stopping on validation). `regressor` = the paper regressor's output on the "
        "validation speakers as input; training used cross-fitted regressor predictions "
        "(two folds of training speakers) so the errors are those on unseen speakers.", "",
        md_table(["design", "architecture / training", "dropout", "Gaussian", "regressor",
                "mean", "best epoch", "s"], pf_rows), "",
        f"Shipped: **{pf['chosen']}**, the lowest error on the regressor's output (what "
        "the post-filter filters at run time; `mean` when a corpus gives no regressor "
        "errors). The paper's design is kept as the `PaperAE` row below.", "",
        "### Stages and timings", "",
        md_table(["stage", "s", "detail"], stages), "",
        f"Total training time {training['total_seconds'] / 60:.1f} min.",
    ]
    return "\n".join(out)


def _study_section(study: dict | None) -> str:
    if study is None:
        return "## Tables 1 and 2: architecture study\n\nNot run (no `study.json`)."
    b = study["budget"]
    rows1 = [r for r in study["rows"] if r["table"] == "table1"]
    rows2 = sorted([r for r in study["rows"] if r["table"] == "table2"],
                   key=lambda r: r["encoder"][-1])
    t1 = [[f"{r['architecture']} " + ("with input dropout" if r["input_dropout"] else
                                      "no input dropout"), str(r["params"]),
           fmt(r["test_dropout"]), fmt(r["test_gaussian"]), str(r["best_epoch"]),
           fmt(r["seconds"], 0)] for r in rows1]
    t2 = [[str(r["encoder"][-1]), fmt(r["train_dropout"]), fmt(r["test_dropout"]),
           fmt(r["train_gaussian"]), fmt(r["test_gaussian"])] for r in rows2]
    return "\n".join([
        "## Tables 1 and 2: architecture study", "",
        f"Each configuration trained alike on the paper's noise ({study['noise']}), half "
        f"of the examples each; {b['max_epochs']} epochs of {b['examples_per_epoch']} "
        f"examples (batch {b['batch_size']}, Adam lr 1e-4), capped at "
        f"{b['max_seconds']:.0f} s per model to fit the CPU budget, best epoch on "
        f"validation. Input dropout layer p = {study['input_dropout_p']}. Window-level "
        "MSE normalised by the training variance; test = held-out speakers. The 3000-wide "
        "models are the least trained for their size within this budget.", "",
        "Table 1: MSE by architecture (test speakers).", "",
        md_table(["model", "params", "dropout noise", "Gaussian noise", "best epoch", "s"], t1),
        "", "Table 2: 150-3000-n without input dropout (n = middle layer).", "",
        md_table(["n", "train DN", "test DN", "train GN", "test GN"], t2)])


def _filters_section(results: dict) -> str:
    hf = results["hf_match"]
    rows = []
    order = ["NonFilter", "ProposedF", "PaperAE", "ProposedF+GV", "MVA", "GaussianF",
             "OneEuro", "SavitzkyGolay", "LoudnessSway"]
    for name in [n for n in order if n in results["filters"]]:
        r = results["filters"][name]
        spread = "/".join(f"{v:.2f}" for v in r["std_ratio"]) if "std_ratio" in r else "-"
        rows.append([name, fmt(r["normalised_mse"]), fmt(r["mse_deg2"], 2), fmt(r["local_cca"]),
                     fmt(r.get("local_pearson")), fmt(r["symmetrised_kl"]),
                     fmt(r["sparc_prediction"], 2),
                     fmt(r["hf_share_prediction"], 4), spread])
    bp = results["baseline_params"]
    la = results["lookahead"]
    # results saved before the layout was recorded: the layout of that time
    ll_layout = la.get("low_latency_layout", {"hop_frames": 2, "keep_start": 44, "keep_stop": 50})
    ll_rows = []
    for name, r in results["low_latency"].items():
        ll_rows.append([name, fmt(r["normalised_mse"]), fmt(r["mse_deg2"], 2),
                        fmt(r["local_cca"]), fmt(r.get("local_pearson")),
                        fmt(r["symmetrised_kl"]),
                        fmt(r["sparc_prediction"], 2), fmt(la["low_latency_ms"], 1)])
    ll_rows.append(["paper mode (ProposedF), for comparison",
                    fmt(results["filters"]["ProposedF"]["normalised_mse"]),
                    fmt(results["filters"]["ProposedF"]["mse_deg2"], 2),
                    fmt(results["filters"]["ProposedF"]["local_cca"]),
                    fmt(results["filters"]["ProposedF"].get("local_pearson")),
                    fmt(results["filters"]["ProposedF"]["symmetrised_kl"]),
                    fmt(results["filters"]["ProposedF"]["sparc_prediction"], 2),
                    fmt(la["paper_ms"], 1)])
    vad_note = ("voice activity from the corpus' `.vad.csv`" if results["vad_source"] ==
                ["file"] else f"voice activity from {', '.join(results['vad_source'])}")
    return "\n".join([
        "## Tables 3 and 4: filters on the regressor's output (test speakers)", "",
        f"Test speakers {', '.join(results['speakers'])}: {results['frames']} frames, "
        f"{results['speaking_frames']} in speaking regions ({vad_note}); all metrics in "
        "speaking regions. nMSE = MSE per axis / ground-truth variance, averaged over axes; "
        "local CCA over 500 ms windows every 250 ms within each region (first canonical "
        "correlation; local Pearson = mean of the per-axis Pearson correlations over the "
        "same windows, n/a in results saved before it existed); KL = symmetrised "
        "KL of the per-axis histograms (50 bins); |SPARC| of the angular speed per region, "
        f"ground truth {fmt(results['filters']['NonFilter']['sparc_reference'], 2)}.", "",
        f">5 Hz power-share rule: ProposedF output share {hf['target_share']:.4f}; MVA "
        f"window **{hf['mva_window']}** frames (share {hf['mva_share']:.4f}), Gaussian "
        f"sigma **{hf['gaussian_sigma']:g}** frames (share {hf['gaussian_share']:.4f}). "
        f"(Paper: 35 and 8.) One Euro: min cutoff {bp['one_euro']['min_cutoff_hz']:g} Hz, "
        f"beta {bp['one_euro']['beta']:g} (config defaults); Savitzky-Golay window "
        f"{bp['savgol']['window']}, order {bp['savgol']['order']}; LoudnessSway: Reachy "
        "Mini's voice-gated sinusoids (2.2 / 0.6 / 1.3 Hz) scaled by loudness, amplitude = "
        "training spread per axis (it ignores the regressor). ProposedF+GV: ProposedF scaled "
        "about the mean pose by per-axis gains that give it the ground truth's spread on the "
        "validation speakers. Spread = output std / ground-truth std per axis.", "",
        md_table(["filter", "nMSE", "MSE (deg²)", "local CCA", "local Pearson", "KL", "|SPARC|",
                ">5 Hz share", "spread p/y/r"], rows), "",
        "### Low-latency mode", "",
        f"Look-ahead (algorithmic): MFCC {la['mfcc_ms']:.1f} ms + regressor "
        f"{la['regressor_frames']['low_latency']} frames + post-filter "
        f"{la['postfilter_frames']['low_latency']} frames = **{la['low_latency_ms']:.1f} ms** "
        f"(paper mode {la['paper_ms']:.1f} ms). Post-filter layout: window 50, hop "
        f"{ll_layout['hop_frames']}, rows {ll_layout['keep_start']}.."
        f"{ll_layout['keep_stop'] - 1} kept and overlap-added.", "",
        md_table(["mode", "nMSE", "MSE (deg²)", "local CCA", "local Pearson", "KL", "|SPARC|",
                "look-ahead (ms)"], ll_rows)])


def _denoising_rows(table: dict) -> list[list[str]]:
    rows = []
    for kind, r in table.items():
        rows.append([kind, fmt(r["noisy_input"], 4), fmt(r["ProposedF"], 4),
                     fmt(r.get("PaperAE"), 4), fmt(r.get("LowLatencyF"), 4),
                     f"{fmt(r['mva_best_nmse'], 4)} (w={r['mva_best_window']})",
                     f"{fmt(r['gaussian_best_nmse'], 4)} (σ={r['gaussian_best_sigma']:g})",
                     f"{100 * r['ProposedF_gain_vs_best_linear']:.1f}%"])
    return rows


_DENOISING_HEADER = ["noise", "noisy input", "ProposedF", "PaperAE", "LowLatencyF",
                     "best MVA", "best Gaussian", "ProposedF vs best linear"]


def _sharper_text(sharper: dict | None) -> str:
    if not sharper:
        return ""

    def axes(values: list[float]) -> str:
        return " / ".join(f"{v:.3f}" for v in values)

    return "\n".join([
        "### On motion with people's high-frequency content", "",
        "The corpus moves more smoothly than people: share of angle power above 2 Hz "
        f"{axes(sharper['share_corpus'])} on the test motion against "
        f"{axes(sharper['share_reference'])} in the real reference (pitch / yaw / roll). The "
        "same comparison on the test motion with its band above 2 Hz raised by "
        f"{' / '.join(f'{g:.2f}' for g in sharper['gains'])} (`models/training/sharper.py`), "
        "which gives it the reference's share; the best linear filters searched again on "
        "this motion.", "",
        md_table(_DENOISING_HEADER, _denoising_rows(sharper["rows"]))])


def _denoising_section(results: dict) -> str:
    rows = _denoising_rows(results["denoising"])
    return "\n".join([
        "## Denoising (paper Sec. 3.1 noise on clean test motion)", "",
        "Whole test utterances, noise from controller.noise (dropout: half the frames of "
        "every 50-frame block set to the zero pose; Gaussian: N(0, 0.2) in units of the "
        "training std), filtered by the runtime post-filters (overlap-add) and by every "
        "moving-average window 1..101 and Gaussian sigma 0.3..40 (32 values); the best "
        "linear filter is chosen on the test data itself, which favours the baselines. "
        "nMSE over all frames.", "",
        md_table(_DENOISING_HEADER, rows), "",
        _still_text(results.get("still_wobble_deg")), "",
        _sharper_text(results.get("denoising_sharper"))])


def _still_text(wobble: dict | None) -> str:
    if not wobble:
        return ""
    parts = ", ".join(f"{k} {'/'.join(f'{v:.2f}' for v in w)}" for k, w in wobble.items())
    return ("Stillness: the peak-to-peak output (degrees, pitch/yaw/roll) "
            f"for the mean pose held 4 s is {parts} (a linear filter gives 0).")


def _corpus_section(corpus_dir: str | None) -> str:
    head = "## Corpus statistics against real head motion"
    if not corpus_dir:
        return f"{head}\n\nNo corpus given."
    try:
        from headsync.models.corpus import calibrate
    except ImportError:
        return f"{head}\n\nmodels.corpus.calibrate is not available."
    try:
        table = calibrate.format_comparison_markdown(calibrate.compare_to_reference(corpus_dir))
    except Exception as exc:  # a report section must not take the whole report down
        log.warning("corpus statistics failed: %s", exc)
        return f"{head}\n\nCould not compute: {type(exc).__name__}: {exc}"
    return f"{head}\n\n{table}"


def _reachy_section(reachy: dict | None) -> str:
    if reachy is None:
        return ("## headsync and the Reachy Mini SDK's speech sway\n\nNot measured: the "
                "report was written without the Reachy Mini SDK (the `reachy` extra).")
    from headsync.models.training.reachy_comparison import comparison_section

    return comparison_section(reachy, figure=f"{FIG_DIR}/{REACHY_FIGURE}")


def write_report(out: Path, command: str, corpus_dir: str | None = None,
                 bench: dict | None = None) -> Path:
    """Render models/REPORT.md and the PNG figures from ``out/report_data``."""
    out = Path(out)
    data = out / "report_data"
    training = _load(data / "training.json")
    study = _load(data / "study.json")
    results = _load(data / "results.json")
    real_speech = _load(data / REAL_SPEECH_FILE)
    reachy = _load(data / REACHY_FILE)
    fig_dir = out / FIG_DIR
    fig_dir.mkdir(parents=True, exist_ok=True)
    sizes = None
    try:
        from headsync.models.training.train import check_sizes

        sizes = check_sizes(out)
    except Exception:  # missing models are reported by the targets section as n/a
        sizes = None
    parts = [
        "# headsync models: training and evaluation report", "",
        f"Generated {_dt.datetime.now(_dt.UTC).strftime('%Y-%m-%d %H:%M UTC')} by `{command}`"
        " (figures in `figures/`, raw numbers in `report_data/`).", "",
        "Shipped models: `regressor.onnx` + `postfilter.onnx` (paper mode), "
        "`regressor_lowlatency.onnx` + `postfilter_lowlatency.onnx` (low-latency mode), each "
        "with its JSON card.", "",
        _targets_section(results, bench, sizes, real_speech), "",
    ]
    if results is not None:
        fig_distributions(results, fig_dir / "fig2_distributions.png")
        fig_excerpt(results, fig_dir / "fig3_excerpt.png")
        fig_impulse(results, fig_dir / "fig4_impulse_ry.png")
        fig_sparc(results, fig_dir / "fig5_sparc.png")
        parts += [_filters_section(results), "",
                  "![distributions](figures/fig2_distributions.png)", "",
                  "Fig. 2: distributions of ry and rz in speaking regions.", "",
                  "![excerpt](figures/fig3_excerpt.png)", "",
                  "Fig. 3: an excerpt of a test utterance.", "",
                  "![impulse](figures/fig4_impulse_ry.png)", "",
                  "Fig. 4: response to an impulse of 3 std on ry over the mean pose; a "
                  "response on rx or rz is a cross-axis effect (the linear filters have "
                  "none).", "",
                  "![sparc](figures/fig5_sparc.png)", "",
                  "Fig. 5: |SPARC| per axis in speaking regions (lower = smoother).", "",
                  _denoising_section(results), ""]
    parts += [real_speech_section(real_speech), "",
              designs_section(None if results is None else results.get("designs"),
                              real_speech), "",
              _reachy_section(reachy), "",
              _study_section(study), "", _selection_section(training), "",
              _corpus_section(corpus_dir), ""]
    path = out / "REPORT.md"
    path.write_text("\n".join(parts))
    return path
