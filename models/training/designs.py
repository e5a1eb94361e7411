"""Designs: three ways of turning the same shipped models' output into head motion.

Compared on the same splits (report section "Designs: what moves like a person"): the
regressor's mean after the post-filter alone, the shipped gesture sampler
(controller/gestures.py: the mean scaled so that its velocity is the truth's, plus a seeded
sway and gestures for the rest of the spread), and the mean scaled per axis about the mean
pose to the truth's spread on the validation speakers (global-variance compensation alone,
``variance_gain``). :func:`evaluate_designs` measures them on the synthetic test speakers,
:func:`models.training.real_speech.real_speech` with ``designs=True`` on recorded speech.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from headsync.controller import metrics
from headsync.models.training.data import Dataset, Utterance
from headsync.models.training.measures import (
    concat_with_breaks,
    finite_median,
    nan_to_none,
    speech_mask,
    spread_in_speech,
)

log = logging.getLogger(__name__)

DESIGNS = {
    "mean": "regressor mean only (gestures.enabled = false)",
    "gestures": "mean + gesture sampler",
    "gv": "mean scaled per axis to the truth's spread (GV)",
}
# Targets on the synthetic test speakers, whose true motion is known: the predicted motion
# follows the voice about as the truth does, and is not much narrower than it.
TEST_COUPLING_MIN_RATIO = 0.8  # median loudness/speed correlation >= 0.8x the truth's
TEST_SPREAD_MIN_RATIO = 0.7  # speaking-region angle std >= 0.7x the truth's, per axis


def with_gestures(config, enabled: bool):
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
    ref, pred, vad = concat_with_breaks(utts, motions)
    # nMSE pooled over the speaking regions of metrics.evaluate (Tables 3-4), spread as the
    # tables' "spread" column: the same numbers for the same motion
    mask = speech_mask(vad)
    corr, truth, envelope = [], [], []
    for u, m, loud in zip(utts, motions, loudness, strict=True):
        corr.append(metrics.loudness_speed_corr(loud, m))
        truth.append(metrics.loudness_speed_corr(loud, u.motion))
        envelope.append(metrics.speed_envelope_corr(u.motion, m))
    row: dict[str, Any] = {
        "utterances": len(utts),
        "normalised_mse": metrics.normalised_mse(ref[mask], pred[mask]),
        "loudness_speed_corr": finite_median(corr),
        "truth_loudness_speed_corr": finite_median(truth),
        "clips_positive": int(sum(1 for c in corr if np.isfinite(c) and c > 0)),
        "truth_clips_positive": int(sum(1 for c in truth if np.isfinite(c) and c > 0)),
        "speed_envelope_corr": finite_median(envelope),
        "spread": spread_in_speech(ref, pred, vad).tolist(),
    }
    row = nan_to_none(row)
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
        sampler = make_gesture_sampler(with_gestures(gestures_config, True), reg)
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
